//! AdamW with each parameter's update as one backend operation. burn's AdamW takes a dozen
//! tensor operations per parameter, each a pass over it on one thread (about 85 ms a step for
//! the default model on the CPU); the CPU backend here reads the parameter, its gradient and
//! both moments once and writes the three results once, on every thread, and the GPU backend
//! runs two kernels (`gpu`). The arithmetic and
//! the optimizer state are burn's (`AdamWState`), so its records load and save unchanged.

use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::optim::{AdamWState, AdaptiveMomentumState, ModuleOptimizer, Optimizer};
use burn::prelude::*;

use crate::kernels::cpu_tensors::contiguous;

mod cpu;
#[cfg(feature = "wgpu")]
mod gpu;
mod step;

pub use step::AdamWStep;

/// `m = b1 m + (1 - b1) g; v = b2 v + (1 - b2) g^2; p = keep p - lr (m / c1) / (sqrt(v / c2) + eps)`;
/// returns (p, m, v).
#[backend_extension(Flex, Autodiff, Cube: cfg(feature = "wgpu"))]
pub trait AdamWBackend: Backend {
    fn adamw_update(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        step: AdamWStep,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        composed_update::<Self>(param, grad, moment_1, moment_2, step)
    }
}

/// burn's AdamW, operation by operation.
fn composed_update<B: Backend>(
    param: FloatTensor<B>,
    grad: FloatTensor<B>,
    moment_1: FloatTensor<B>,
    moment_2: FloatTensor<B>,
    s: AdamWStep,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let moment_1 = B::float_add(
        B::float_mul_scalar(moment_1, s.beta_1.into()),
        B::float_mul_scalar(grad.clone(), (1.0 - s.beta_1).into()),
    );
    let squared = B::float_mul(grad.clone(), grad);
    let moment_2 = B::float_add(
        B::float_mul_scalar(moment_2, s.beta_2.into()),
        B::float_mul_scalar(squared, (1.0 - s.beta_2).into()),
    );
    let corrected_1 = B::float_div_scalar(moment_1.clone(), s.correction_1.into());
    let corrected_2 = B::float_div_scalar(moment_2.clone(), s.correction_2.into());
    let delta = B::float_div(corrected_1, B::float_add_scalar(B::float_sqrt(corrected_2), s.epsilon.into()));
    let param =
        B::float_sub(B::float_mul_scalar(param, s.keep.into()), B::float_mul_scalar(delta, s.learning_rate.into()));
    (param, moment_1, moment_2)
}

/// Two kernels (`gpu`) where the tensors allow, burn's operations otherwise.
#[cfg(feature = "wgpu")]
impl AdamWBackend for burn::backend::Cube {
    fn adamw_update(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        step: AdamWStep,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        if gpu::supports([&param, &grad, &moment_1, &moment_2]) {
            gpu::update(param, grad, moment_1, moment_2, step)
        } else {
            composed_update::<Self>(param, grad, moment_1, moment_2, step)
        }
    }
}

impl AdamWBackend for Flex {
    fn adamw_update(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        step: AdamWStep,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (param, grad, moment_1, moment_2) =
            (contiguous(param), contiguous(grad), contiguous(moment_1), contiguous(moment_2));
        match cpu::update(&param, &grad, &moment_1, &moment_2, step) {
            Some(updated) => updated,
            None => composed_update::<Self>(param, grad, moment_1, moment_2, step),
        }
    }
}

/// The optimizer runs on the inner backend; an autodiff tensor never gets here, but the
/// extension must name the autodiff backend to be dispatched at all.
impl<B: Backend + AdamWBackend, C: CheckpointStrategy> AdamWBackend for Autodiff<B, C> {}

/// AdamW as burn's `AdamWConfig` builds it (no AMSGrad, no cautious weight decay), with each
/// parameter's update fused.
#[derive(Clone, Debug)]
pub struct FusedAdamW {
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    pub weight_decay: f32,
}

impl FusedAdamW {
    /// PyTorch's defaults (betas 0.9 and 0.999, epsilon 1e-8) with this weight decay.
    pub fn new(weight_decay: f32) -> Self {
        FusedAdamW { beta_1: 0.9, beta_2: 0.999, epsilon: 1e-8, weight_decay }
    }

    /// The scalars of step `time` at this learning rate, computed as burn's AdamW computes them.
    fn step_scalars(&self, learning_rate: f64, time: usize) -> AdamWStep {
        let time = time as i32;
        AdamWStep {
            beta_1: self.beta_1,
            beta_2: self.beta_2,
            epsilon: self.epsilon,
            keep: (1.0 - learning_rate * f64::from(self.weight_decay)) as f32,
            learning_rate: learning_rate as f32,
            correction_1: 1.0 - self.beta_1.powi(time),
            correction_2: 1.0 - self.beta_2.powi(time),
        }
    }

    pub fn init(self) -> ModuleOptimizer {
        ModuleOptimizer::from(self)
    }
}

impl Optimizer for FusedAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        learning_rate: f64,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        // The first step starts from zero moments: b m + (1 - b) g is then (1 - b) g exactly.
        let (time, moment_1, moment_2) = match state {
            Some(state) => (state.momentum.time + 1, state.momentum.moment_1, state.momentum.moment_2),
            None => (1, grad.zeros_like(), grad.zeros_like()),
        };
        let (param, moment_1, moment_2) = <Dispatch as AdamWBackend>::adamw_update(
            tensor.into_dispatch(),
            grad.into_dispatch(),
            moment_1.into_dispatch(),
            moment_2.into_dispatch(),
            self.step_scalars(learning_rate, time),
        );
        let momentum =
            AdaptiveMomentumState::new(time, Tensor::from_dispatch(moment_1), Tensor::from_dispatch(moment_2));
        (Tensor::from_dispatch(param), Some(AdamWState::new(momentum)))
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}
