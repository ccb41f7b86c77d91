//! Gradients as one flat `f32` buffer in module order: the form in which they are clipped by
//! their global norm and averaged across trainers, and from which the optimizer's gradients
//! are rebuilt. Keyed on module order, never on parameter ids (ids differ between processes).

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;
use scenemotion_collective::{Collective, CollectiveError, Pending};

/// One parameter's place in the buffer.
#[derive(Clone, Debug)]
struct Slot {
    id: ParamId,
    shape: Vec<usize>,
    offset: usize,
    /// Whether the parameter had a gradient (absent ones are zeros in the buffer and stay
    /// absent for the optimizer).
    present: bool,
}

pub struct FlatGradients {
    pub values: Vec<f32>,
    slots: Vec<Slot>,
    device: Option<Device>,
}

struct Collect<'a, 'c> {
    grads: &'a GradientsParams,
    out: &'a mut FlatGradients,
    /// Buckets handed to the collective while the rest is still being copied out.
    reduce: Option<Reduce<'c>>,
}

struct Reduce<'a> {
    collective: &'a Collective,
    bucket_elements: usize,
    bucket_start: usize,
    pending: Vec<(usize, Pending<Vec<f32>>)>,
}

impl Reduce<'_> {
    fn submit(&mut self, values: &[f32], upto: usize) {
        if upto > self.bucket_start {
            let bucket = values[self.bucket_start..upto].to_vec();
            self.pending.push((self.bucket_start, self.collective.all_reduce_sum(bucket)));
            self.bucket_start = upto;
        }
    }
}

impl ModuleVisitor for Collect<'_, '_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let shape = param.shape().dims::<D>().to_vec();
        let len: usize = shape.iter().product();
        let offset = self.out.values.len();
        let grad = self.grads.get::<D>(param.id);
        let present = grad.is_some();
        match grad {
            Some(grad) => {
                self.out.device.get_or_insert_with(|| grad.device());
                let data = grad.into_data();
                match data.as_slice::<f32>() {
                    Ok(values) => self.out.values.extend_from_slice(values),
                    Err(_) => self.out.values.extend(data.iter::<f32>()),
                }
            }
            None => self.out.values.resize(offset + len, 0.0),
        }
        self.out.slots.push(Slot { id: param.id, shape, offset, present });
        if let Some(r) = &mut self.reduce {
            let filled = self.out.values.len();
            if filled - r.bucket_start >= r.bucket_elements {
                r.submit(&self.out.values, filled);
            }
        }
    }
}

impl FlatGradients {
    /// Copies the gradients of `module`'s parameters out of `grads`.
    pub fn collect<M: Module>(module: &M, grads: &GradientsParams) -> Self {
        let mut out =
            FlatGradients { values: Vec::with_capacity(module.num_params()), slots: Vec::new(), device: None };
        module.visit(&mut Collect { grads, out: &mut out, reduce: None });
        out
    }

    /// Copies the gradients out and sums them over all ranks of `collective`, bucket by
    /// bucket: each full bucket is reduced while the next one is copied.
    pub fn collect_summed<M: Module>(
        module: &M,
        grads: &GradientsParams,
        collective: &Collective,
        bucket_elements: usize,
    ) -> Result<Self, CollectiveError> {
        let mut out =
            FlatGradients { values: Vec::with_capacity(module.num_params()), slots: Vec::new(), device: None };
        let reduce =
            Reduce { collective, bucket_elements: bucket_elements.max(1), bucket_start: 0, pending: Vec::new() };
        let mut visitor = Collect { grads, out: &mut out, reduce: Some(reduce) };
        module.visit(&mut visitor);
        let mut reduce = visitor.reduce.take().expect("set above");
        reduce.submit(&out.values, out.values.len());
        for (start, pending) in reduce.pending {
            let summed = pending.wait()?;
            out.values[start..start + summed.len()].copy_from_slice(&summed);
        }
        Ok(out)
    }

    /// The global L2 norm, in f64 so that millions of squares do not lose precision; not finite
    /// when any gradient is not.
    pub fn norm(&self) -> f64 {
        self.values.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>().sqrt()
    }

    /// Scales the gradients so that their global norm is at most `max_norm` (as PyTorch's
    /// `clip_grad_norm_`: factor `max_norm / (norm + 1e-6)`, never above 1). Returns the norm
    /// before clipping.
    pub fn clip(&mut self, max_norm: f64) -> f64 {
        let norm = self.norm();
        if max_norm > 0.0 && norm.is_finite() {
            let factor = max_norm / (norm + 1e-6);
            if factor < 1.0 {
                let factor = factor as f32;
                self.values.iter_mut().for_each(|v| *v *= factor);
            }
        }
        norm
    }

    /// The gradients for the optimizer, on the device they came from.
    pub fn into_params(self) -> GradientsParams {
        let mut grads = GradientsParams::new();
        let Some(device) = self.device else { return grads };
        for slot in self.slots.iter().filter(|s| s.present) {
            let len: usize = slot.shape.iter().product();
            let values = self.values[slot.offset..slot.offset + len].to_vec();
            let data = TensorData::new(values, slot.shape.clone());
            match slot.shape.len() {
                1 => grads.register::<1>(slot.id, Tensor::from_data(data, &device)),
                2 => grads.register::<2>(slot.id, Tensor::from_data(data, &device)),
                3 => grads.register::<3>(slot.id, Tensor::from_data(data, &device)),
                4 => grads.register::<4>(slot.id, Tensor::from_data(data, &device)),
                rank => unreachable!("the model has no parameter of rank {rank}"),
            }
        }
        grads
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(values: Vec<f32>) -> FlatGradients {
        FlatGradients { values, slots: Vec::new(), device: None }
    }

    #[test]
    fn clipping_scales_to_the_global_norm_like_pytorch() {
        let mut g = flat(vec![3.0, 4.0]);
        assert_eq!(g.clip(0.5), 5.0);
        let factor = (0.5 / (5.0 + 1e-6)) as f32;
        assert_eq!(g.values, vec![3.0 * factor, 4.0 * factor]);
        let mut small = flat(vec![0.1, 0.2]);
        small.clip(0.5);
        assert_eq!(small.values, vec![0.1, 0.2], "a norm below the limit is left alone");
        let mut bad = flat(vec![1.0, f32::NAN]);
        assert!(!bad.clip(0.5).is_finite());
    }
}
