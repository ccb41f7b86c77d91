//! Mixed precision as autocast does it, for a model's forward passes (its [`crate::Compute`]):
//! in `F16Mixed`, every matrix product's operands (the dense layers' inputs and
//! weights) and attention's q, k and v are cast to f16 where they are used; products accumulate
//! in f32 inside the kernels and come back as f16, and are cast to f32 at once, so biases,
//! residual sums, layer normalisation, softmax statistics and the loss stay f32, as do the
//! parameters (the master weights) and the optimizer's moments. The casts are differentiable:
//! a gradient comes back through them in the type of what was cast.
//!
//! Only the GPU backend runs f16 (the CPU backend computes in f32; callers refuse the mode
//! there).

use burn::prelude::*;
use burn::tensor::DType;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Precision {
    /// Everything in f32.
    #[default]
    #[serde(rename = "f32")]
    F32,
    /// Matrix-product operands and attention's inputs in f16, the rest in f32.
    #[serde(rename = "f16-mixed")]
    F16Mixed,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::F16Mixed => "f16-mixed",
        })
    }
}

#[derive(Debug, thiserror::Error)]
#[error("precision `{0}`: expected `f32` or `f16-mixed`")]
pub struct PrecisionError(String);

impl std::str::FromStr for Precision {
    type Err = PrecisionError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "f32" => Ok(Precision::F32),
            "f16-mixed" => Ok(Precision::F16Mixed),
            other => Err(PrecisionError(other.to_owned())),
        }
    }
}

/// `t` as a matrix-product operand: f16 in the mixed mode, unchanged otherwise.
pub(crate) fn operand<const D: usize>(precision: Precision, t: Tensor<D>) -> Tensor<D> {
    match precision {
        Precision::F16Mixed => t.cast(DType::F16),
        Precision::F32 => t,
    }
}

/// A product's result back in f32 (a no-op in f32 mode).
pub(crate) fn result<const D: usize>(t: Tensor<D>) -> Tensor<D> {
    if t.dtype() == DType::F32 { t } else { t.cast(DType::F32) }
}
