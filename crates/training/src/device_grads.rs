//! The step's gradients kept on the device (`backend.gradients = "device"`): summed over
//! micro-batches, unscaled, measured and clipped by tensor operations queued on the device, so
//! that nothing of them crosses to the host; the optimizer takes them as they are. The norm is
//! an f32 sum of squares here (the host path sums in f64), so the two paths round apart.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::prelude::*;

/// The gradients of one model's parameters, in burn's form, on the model's device.
pub struct DeviceGradients {
    grads: GradientsParams,
}

/// Multiplies every gradient by a constant.
struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(grad) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, grad.mul_scalar(self.factor));
        }
    }
}

/// Multiplies every gradient by a one-element tensor computed on the device.
struct ScaleByTensor<'a> {
    grads: &'a mut GradientsParams,
    factor: Tensor<1>,
}

impl ModuleVisitor for ScaleByTensor<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(grad) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, grad * self.factor.clone().unsqueeze::<D>());
        }
    }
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

struct SquaredNorms<'a> {
    grads: &'a GradientsParams,
    norms: Vec<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorms<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(grad) = self.grads.get::<D>(param.id) {
            self.norms.push((grad.clone() * grad).sum());
        }
    }
}

impl DeviceGradients {
    pub fn new(grads: GradientsParams) -> Self {
        DeviceGradients { grads }
    }

    /// Adds another micro-batch's gradients of the same model.
    pub fn add<M: Module>(&mut self, module: &M, more: GradientsParams) {
        module.visit(&mut Add { sum: &mut self.grads, more });
    }

    /// Divides every gradient by a loss scale (multiplies by its inverse, exactly so for the
    /// powers of two the scaler uses).
    pub fn unscale<M: Module>(&mut self, module: &M, scale: f32) {
        module.visit(&mut Scale { grads: &mut self.grads, factor: 1.0 / scale });
    }

    /// The global L2 norm as a one-element tensor on the device; not finite when any gradient
    /// is not. None when no parameter has a gradient.
    pub fn norm<M: Module>(&self, module: &M) -> Option<Tensor<1>> {
        let mut visitor = SquaredNorms { grads: &self.grads, norms: Vec::new() };
        module.visit(&mut visitor);
        (!visitor.norms.is_empty()).then(|| Tensor::cat(visitor.norms, 0).sum().sqrt())
    }

    /// Scales the gradients so that their global norm is at most `max_norm`, as PyTorch's
    /// `clip_grad_norm_` (factor `max_norm / (norm + 1e-6)`, never above 1), `norm` being
    /// theirs from [`DeviceGradients::norm`]. A factor of 1 multiplies by exactly 1.
    pub fn clip<M: Module>(&mut self, module: &M, norm: Tensor<1>, max_norm: f64) {
        if max_norm > 0.0 {
            let factor = norm.add_scalar(1e-6).recip().mul_scalar(max_norm).clamp_max(1.0);
            module.visit(&mut ScaleByTensor { grads: &mut self.grads, factor });
        }
    }

    pub fn into_params(self) -> GradientsParams {
        self.grads
    }
}
