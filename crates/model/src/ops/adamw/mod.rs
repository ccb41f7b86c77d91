//! AdamW over all of a module's parameters in as few backend operations as the backend allows.
//! burn's AdamW takes a dozen tensor operations per parameter, each a pass over it on one thread
//! (about 85 ms a step for the default model on the CPU). Here the optimizer (`optimizer`)
//! takes every parameter out of the module and updates them together (`update_all`): the CPU
//! backend reads each parameter, its gradient and both moments once and writes the three
//! results once, all parameters in one parallel pass (`cpu`), and the GPU backend runs one
//! kernel per group of parameters (`gpu`). The arithmetic and the optimizer state are burn's
//! (`AdamWState`), so burn's records load and save unchanged.

use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, DispatchDevice, Flex, backend_extension};
use burn::prelude::*;
use burn_flex::FlexTensor;

use crate::kernels::cpu_tensors::contiguous;

mod cpu;
#[cfg(feature = "wgpu")]
mod gpu;
mod optimizer;
mod step;

pub use optimizer::{MultiTensorAdamW, StateError};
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
        match cpu::update_all(&[[&param, &grad, &moment_1, &moment_2]], step) {
            Some(mut updated) => updated.remove(0),
            None => composed_update::<Self>(param, grad, moment_1, moment_2, step),
        }
    }
}

/// Every slot's (parameter, gradient, first moment, second moment), all flat, updated in as few
/// operations as the backend allows: one parallel pass over all of them on flex, one launch per
/// group on the GPU (`gpu::group_size`), one operation each on any other backend. Returns each
/// slot's (parameter, first moment, second moment): as they were when `skip`, a one-element
/// tensor, is not 0.
pub fn update_all(mut slots: Vec<[Tensor<1>; 4]>, step: AdamWStep, skip: Option<Tensor<1>>) -> Vec<[Tensor<1>; 3]> {
    let on = |slots: &[[Tensor<1>; 4]], device: fn(&DispatchDevice) -> bool| {
        slots.iter().flatten().all(|t| device(t.device().as_dispatch()))
    };
    // The slots are taken apart, not cloned: the GPU kernel writes in place only into tensors
    // nothing else holds.
    if on(&slots, |d| matches!(d, DispatchDevice::Flex(_))) {
        // On the CPU the flag is a value in memory: reading it waits for nothing.
        if skip.as_ref().is_some_and(|flag| flag.to_data().iter::<f32>().next().is_some_and(|f| f != 0.0)) {
            return slots.into_iter().map(|[p, _, m, v]| [p, m, v]).collect();
        }
        let flex: Vec<[FlexTensor; 4]> =
            slots.into_iter().map(|slot| slot.map(|t| contiguous(primitive::<Flex>(t)))).collect();
        let borrowed: Vec<cpu::Slot<'_>> = flex.iter().map(|[p, g, m, v]| [p, g, m, v]).collect();
        if let Some(updated) = cpu::update_all(&borrowed, step) {
            return updated.into_iter().map(|(p, m, v)| [p, m, v].map(Tensor::from_primitive::<Flex>)).collect();
        }
        slots = flex.into_iter().map(|slot| slot.map(Tensor::from_primitive::<Flex>)).collect();
    }
    #[cfg(feature = "wgpu")]
    if on(&slots, |d| matches!(d, DispatchDevice::Cube(_))) {
        use burn::backend::Cube;
        let cubes: Vec<[FloatTensor<Cube>; 4]> = slots.into_iter().map(|slot| slot.map(primitive::<Cube>)).collect();
        if cubes.iter().all(|[p, g, m, v]| gpu::supports([p, g, m, v])) {
            let skip = skip.clone().map(primitive::<Cube>);
            let updated = gpu::update_all(cubes, step, skip);
            return updated.into_iter().map(|(p, m, v)| [p, m, v].map(Tensor::from_primitive::<Cube>)).collect();
        }
        slots = cubes.into_iter().map(|slot| slot.map(Tensor::from_primitive::<Cube>)).collect();
    }
    slots
        .into_iter()
        .map(|[p, g, m, v]| {
            let before = skip.as_ref().map(|_| [p.clone(), m.clone(), v.clone()]);
            let (p, m, v) = <Dispatch as AdamWBackend>::adamw_update(
                p.into_dispatch(),
                g.into_dispatch(),
                m.into_dispatch(),
                v.into_dispatch(),
                step,
            );
            let after = [p, m, v].map(Tensor::from_dispatch);
            match (before, &skip) {
                (Some(before), Some(flag)) => {
                    let kept = flag.clone().not_equal_elem(0.0);
                    let mut before = before.into_iter();
                    after.map(|new| {
                        let old = before.next().expect("three before, three after");
                        let kept = kept.clone().expand(new.shape());
                        new.mask_where(kept, old)
                    })
                }
                _ => after,
            }
        })
        .collect()
}

/// The backend's own tensor of `t`, a float tensor on one of `B`'s devices without autodiff.
fn primitive<B: Backend>(t: Tensor<1>) -> FloatTensor<B>
where
    burn::tensor::Float: burn::tensor::BackendPrimitive<B, Primitive = FloatTensor<B>>,
    burn::backend::DispatchTensor: burn::backend::DispatchKindConversion<B>,
{
    t.inner().try_into_primitive::<B>().expect("a float tensor on the backend's device is the backend's")
}

/// The optimizer runs on the inner backend; an autodiff tensor never gets here, but the
/// extension must name the autodiff backend to be dispatched at all.
impl<B: Backend + AdamWBackend, C: CheckpointStrategy> AdamWBackend for Autodiff<B, C> {}

/// AdamW's settings as burn's `AdamWConfig` builds them (no AMSGrad, no cautious weight
/// decay); `init` makes the optimizer.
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
    pub fn step_scalars(&self, learning_rate: f64, time: usize) -> AdamWStep {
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

    pub fn init(self) -> MultiTensorAdamW {
        MultiTensorAdamW::new(self)
    }
}
