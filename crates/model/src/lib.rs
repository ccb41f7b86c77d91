//! SceneMotion in burn: the model (`model`), its building blocks (`layers`, `encoder`,
//! `attention`, `dense`, `dropout` and `norm`: fused operations with their own backward passes), inputs
//! read from batches (`input`), the loss (`loss`), inference post-processing (`predict`),
//! weights (`weights`) and the parameter summary (`summary`).
//!
//! Invariant: the only crate that builds burn modules; the model code is generic over the
//! device (flex on CPU, wgpu with the `wgpu` feature); no I/O besides weights.

pub mod adamw;
pub mod attention;
pub mod config;
mod cpu_attention;
mod cpu_dense;
mod cpu_gemm;
mod cpu_norm;
pub mod dense;
pub mod dropout;
pub mod encoder;
#[cfg(feature = "wgpu")]
mod gpu_adamw;
#[cfg(feature = "wgpu")]
mod gpu_attention;
#[cfg(feature = "wgpu")]
mod gpu_dense;
#[cfg(feature = "wgpu")]
mod gpu_dropout;
#[cfg(feature = "wgpu")]
mod gpu_norm;
#[cfg(feature = "wgpu")]
mod gpu_tensors;
pub mod input;
pub mod layers;
pub mod loss;
pub mod model;
pub mod norm;
pub mod predict;
pub mod summary;
pub mod weights;

pub use config::ModelConfig;
pub use input::{Inputs, TokenSet};
pub use model::{Output, SceneMotion};

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model config: {0}")]
    Config(String),
    #[error(transparent)]
    Layout(#[from] scenemotion_samples::LayoutError),
}
