//! Dropout whose mask is one backend operation. burn's dropout draws a Bernoulli tensor from
//! the backend's generator one element at a time on one thread, then multiplies and scales in
//! two more passes; on the CPU that was about a tenth of a training step. Here the CPU backend
//! draws one seed from its generator (so `device.seed` still fixes every mask) and fills the
//! mask, already scaled, on every thread from a hash of (seed, element index).

use burn::backend::TensorMetadata;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend, Dispatch, Flex, backend_extension};
use burn::nn::Dropout;
use burn::prelude::*;
use burn::tensor::Distribution;

mod cpu;
#[cfg(feature = "wgpu")]
mod gpu;

/// A tensor of x's shape holding `1 / (1 - probability)` where an element is kept (with
/// probability `1 - probability`) and 0 where it is dropped; x's values are not read.
#[backend_extension(Flex, Autodiff, Cube: cfg(feature = "wgpu"))]
pub trait DropoutBackend: Backend {
    fn dropout_mask(x: FloatTensor<Self>, probability: f64) -> FloatTensor<Self> {
        bernoulli_mask::<Self>(x, probability)
    }
}

/// burn's way: a Bernoulli tensor from the backend's generator, then scaled.
fn bernoulli_mask<B: Backend>(x: FloatTensor<B>, probability: f64) -> FloatTensor<B> {
    let keep = 1.0 - probability;
    let drawn = B::float_random(x.shape(), Distribution::Bernoulli(keep), &x.device(), x.dtype().into());
    B::float_mul_scalar(drawn, (1.0 / keep).into())
}

#[cfg(feature = "wgpu")]
impl DropoutBackend for burn::backend::Cube {
    fn dropout_mask(x: FloatTensor<Self>, probability: f64) -> FloatTensor<Self> {
        if x.dtype == burn::tensor::DType::F32 {
            let keep = 1.0 - probability;
            gpu::mask(&x, keep_threshold(keep), (1.0 / keep) as f32)
        } else {
            bernoulli_mask::<Self>(x, probability)
        }
    }
}

impl DropoutBackend for Flex {
    fn dropout_mask(x: FloatTensor<Self>, probability: f64) -> FloatTensor<Self> {
        let keep = 1.0 - probability;
        cpu::mask(&x, keep_threshold(keep), (1.0 / keep) as f32)
    }
}

/// An element is kept when its 32-bit hash falls below keep * 2^32.
fn keep_threshold(keep: f64) -> u32 {
    (keep * 4_294_967_296.0).min(4_294_967_295.0) as u32
}

/// The mask is a constant of the graph: x * mask's backward pass is g * mask.
impl<B: Backend + DropoutBackend, C: CheckpointStrategy> DropoutBackend for Autodiff<B, C> {
    fn dropout_mask(x: FloatTensor<Self>, probability: f64) -> FloatTensor<Self> {
        Self::from_inner(B::dropout_mask(x.into_primitive(), probability))
    }
}

/// `layer.forward(x)`: in training (an autodiff device and the layer's training flag) x times
/// a fresh mask, otherwise x.
pub fn dropout<const D: usize>(layer: &Dropout, x: Tensor<D>) -> Tensor<D> {
    if !layer.training.is_enabled() || !x.device().is_autodiff() || layer.prob == 0.0 {
        return x;
    }
    let mask =
        Tensor::<D>::from_dispatch(<Dispatch as DropoutBackend>::dropout_mask(x.clone().into_dispatch(), layer.prob));
    x * mask
}
