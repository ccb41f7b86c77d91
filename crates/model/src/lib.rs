//! SceneMotion in burn, in three levels that depend one way:
//! - `network`: the model itself (the local encoder, the transformer layers, the reduction,
//!   latent-context and motion decoders in `scene_motion`), its inputs read from batches, the
//!   loss and inference post-processing;
//! - `ops`: the fused operations the network is built from (attention, dense layers, layer
//!   normalisation, dropout masks, the AdamW update), one folder each with its backend
//!   extension and autodiff glue, its CPU kernel and its GPU kernel;
//! - `kernels`: what the kernels of several operations share.
//!
//! Beside them: the model's dimensions (`config`), weights on disk (`weights`), the parameter
//! summary (`summary`), how a model computes (`compute`: its precision, from `precision`, its
//! attention tiles and the CPU kernels' product count, a value each model carries) and, with wgpu, the route a GPU device's
//! kernels take (`gpu`); reads back to the host that start before they are waited on
//! (`readback`).
//!
//! Invariant: the only crate that builds burn modules; the model code is generic over the
//! device (flex on CPU, wgpu with the `wgpu` feature); no I/O besides weights.

pub mod compute;
pub mod config;
#[cfg(feature = "wgpu")]
pub mod gpu;
mod kernels;
pub mod network;
pub mod ops;
pub mod precision;
pub mod readback;
pub mod reference;
pub mod summary;
pub mod weights;

pub use compute::{Compute, ProductCount};
pub use config::ModelConfig;
pub use kernels::cpu_gemm::{product_rate as cpu_product_rate, vector_kernels as cpu_vector_kernels};
pub use network::input::{Inputs, TokenSet};
pub use network::scene_motion::{Output, SceneMotion};

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model config: {0}")]
    Config(String),
    #[error(transparent)]
    Layout(#[from] scenemotion_samples::LayoutError),
}
