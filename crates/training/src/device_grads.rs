//! The step's gradients kept on the device (`backend.gradients = "device"`, one rank): summed
//! over micro-batches, then flattened into one tensor in module order, unscaled, measured and
//! clipped by a handful of tensor operations over all of them, queued on the device, so that
//! nothing of them crosses to the host; the optimizer takes views of the flat tensor. The norm
//! is an f32 sum of squares here (the host path sums in f64), so the two paths round apart.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;

use crate::grads::register_view;

/// The gradients of one model's parameters, in burn's form, on the model's device.
pub struct DeviceGradients {
    grads: GradientsParams,
}

struct Add<'a> {
    sum: &'a mut GradientsParams,
    more: GradientsParams,
}

impl ModuleVisitor for Add<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let summed = match (self.sum.remove::<D>(param.id), self.more.remove::<D>(param.id)) {
            (Some(a), Some(b)) => a + b,
            (Some(g), None) | (None, Some(g)) => g,
            (None, None) => return,
        };
        self.sum.register::<D>(param.id, summed);
    }
}

/// Takes the gradients out, flattened, in module order.
struct Flatten<'a> {
    grads: &'a mut GradientsParams,
    parts: Vec<Tensor<1>>,
    slots: Vec<(ParamId, Vec<usize>)>,
}

impl ModuleVisitor for Flatten<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(grad) = self.grads.remove::<D>(param.id) {
            let shape = grad.dims().to_vec();
            self.parts.push(grad.reshape([shape.iter().product::<usize>()]));
            self.slots.push((param.id, shape));
        }
    }
}

/// What the optimizer takes, and the norm that decides whether it may.
pub struct Clipped {
    pub grads: GradientsParams,
    /// The global L2 norm of the unscaled gradients, before clipping: not finite when any
    /// gradient is not.
    pub norm: Tensor<1>,
}

impl DeviceGradients {
    pub fn new(grads: GradientsParams) -> Self {
        DeviceGradients { grads }
    }

    /// Adds another micro-batch's gradients of the same model.
    pub fn add<M: Module>(&mut self, module: &M, more: GradientsParams) {
        module.visit(&mut Add { sum: &mut self.grads, more });
    }

    /// The gradients divided by f16-mixed's loss `scale` (multiplied by its inverse, exactly so
    /// for the powers of two the scaler uses) and scaled so that their global norm is at most
    /// `max_norm`, as PyTorch's `clip_grad_norm_` (factor `max_norm / (norm + 1e-6)`, never above
    /// 1; none for a `max_norm` of 0), with that norm. None when no parameter has a gradient.
    pub fn clipped<M: Module>(mut self, module: &M, scale: Option<f32>, max_norm: f64) -> Option<Clipped> {
        let mut flatten = Flatten { grads: &mut self.grads, parts: Vec::new(), slots: Vec::new() };
        module.visit(&mut flatten);
        let Flatten { parts, slots, .. } = flatten;
        if parts.is_empty() {
            return None;
        }
        let mut flat = Tensor::cat(parts, 0);
        if let Some(scale) = scale {
            flat = flat.mul_scalar(1.0 / scale);
        }
        let norm = flat.clone().powi_scalar(2).sum().sqrt();
        if max_norm > 0.0 {
            let factor = norm.clone().add_scalar(1e-6).recip().mul_scalar(max_norm).clamp_max(1.0);
            flat = flat * factor;
        }
        let mut grads = GradientsParams::new();
        let mut offset = 0;
        for (id, shape) in slots {
            let len = shape.iter().product::<usize>();
            register_view(&mut grads, id, flat.clone().slice(offset..offset + len), &shape);
            offset += len;
        }
        Some(Clipped { grads, norm })
    }

    pub fn into_params(self) -> GradientsParams {
        self.grads
    }
}
