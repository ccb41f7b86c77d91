//! Gradients as one flat `f32` buffer in module order: the form in which they are clipped by
//! their global norm and averaged across trainers, and from which the optimizer's gradients
//! are rebuilt. Keyed on module order, never on parameter ids (ids differ between processes).
//!
//! They come out of the device either one parameter at a time (`collect`, the host path) or
//! packed on the device into one tensor per all-reduce bucket (`pack_summed`); they go back one
//! upload per bucket, which the optimizer reads through views (`into_params`).

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;
use scenemotion_collective::{Collective, CollectiveError, Pending};

use crate::timeline::{Lane, Timeline};
use crate::transfers::Transfers;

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
    transfers: &'a mut Transfers,
    slots: Vec<Slot>,
    device: Option<Device>,
    /// The bucket being filled, and how many elements the buckets before it hold.
    bucket: Vec<f32>,
    before: usize,
    /// Full buckets go to the collective while the rest is still being copied out.
    reduce: Option<Reduce<'c>>,
}

struct Reduce<'a> {
    collective: &'a Collective,
    bucket_elements: usize,
    pending: Vec<(Pending<Vec<f32>>, std::time::Instant)>,
}

impl ModuleVisitor for Collect<'_, '_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let shape = param.shape().dims::<D>().to_vec();
        let len: usize = shape.iter().product();
        let offset = self.before + self.bucket.len();
        let grad = self.grads.get::<D>(param.id);
        let present = grad.is_some();
        match grad {
            Some(grad) => {
                self.device.get_or_insert_with(|| grad.device());
                extend_with(&mut self.bucket, self.transfers.read(grad));
            }
            None => self.bucket.resize(self.bucket.len() + len, 0.0),
        }
        self.slots.push(Slot { id: param.id, shape, offset, present });
        if let Some(r) = &mut self.reduce
            && self.bucket.len() >= r.bucket_elements
        {
            // Hand the bucket over as it is (no copy) and start the next one.
            let full = std::mem::replace(&mut self.bucket, Vec::with_capacity(r.bucket_elements));
            self.before += full.len();
            r.pending.push((r.collective.all_reduce_sum(full), std::time::Instant::now()));
        }
    }
}

/// Flattens the gradients on the device and concatenates them into one tensor per bucket.
struct Pack<'a> {
    grads: &'a GradientsParams,
    bucket_elements: usize,
    slots: Vec<Slot>,
    device: Option<Device>,
    /// The flattened gradients of the bucket being filled, and how many elements they hold.
    parts: Vec<Tensor<1>>,
    filled: usize,
    before: usize,
    buckets: Vec<Tensor<1>>,
}

impl ModuleVisitor for Pack<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let shape = param.shape().dims::<D>().to_vec();
        let len: usize = shape.iter().product();
        let offset = self.before + self.filled;
        let grad = self.grads.get::<D>(param.id);
        let present = grad.is_some();
        let part = match grad {
            Some(grad) => {
                self.device.get_or_insert_with(|| grad.device());
                grad.reshape([len])
            }
            None => Tensor::zeros([len], &param.val().inner().device()),
        };
        self.parts.push(part);
        self.filled += len;
        self.slots.push(Slot { id: param.id, shape, offset, present });
        if self.filled >= self.bucket_elements {
            self.cut();
        }
    }
}

impl Pack<'_> {
    fn cut(&mut self) {
        if !self.parts.is_empty() {
            self.buckets.push(Tensor::cat(std::mem::take(&mut self.parts), 0));
            self.before += std::mem::take(&mut self.filled);
        }
    }
}

/// The buckets' sums in order, each a span of the collective's lane from its hand-off to the
/// moment it was seen done; also the time spent blocked on them.
fn wait_for_sums(
    pending: Vec<(Pending<Vec<f32>>, std::time::Instant)>,
    len: usize,
    timeline: &Timeline,
) -> Result<(Vec<f32>, std::time::Duration), CollectiveError> {
    let mut values = Vec::with_capacity(len);
    let waiting = std::time::Instant::now();
    for (k, (p, handed)) in pending.into_iter().enumerate() {
        values.extend_from_slice(&p.wait()?);
        if timeline.is_on() {
            timeline.span(format!("all-reduce bucket {k}"), Lane::Collective, handed);
        }
    }
    Ok((values, waiting.elapsed()))
}

/// Registers `view`, a parameter's gradient flattened, as that parameter's gradient of `shape`.
pub(crate) fn register_view(grads: &mut GradientsParams, id: ParamId, view: Tensor<1>, shape: &[usize]) {
    match *shape {
        [_] => grads.register::<1>(id, view),
        [a, b] => grads.register::<2>(id, view.reshape([a, b])),
        [a, b, c] => grads.register::<3>(id, view.reshape([a, b, c])),
        [a, b, c, d] => grads.register::<4>(id, view.reshape([a, b, c, d])),
        _ => unreachable!("the model has no parameter of rank {}", shape.len()),
    }
}

/// Appends the values read back to `values`.
fn extend_with(values: &mut Vec<f32>, data: TensorData) {
    match data.as_slice::<f32>() {
        Ok(read) => values.extend_from_slice(read),
        Err(_) => values.extend(data.iter::<f32>()),
    }
}

impl<'a, 'c> Collect<'a, 'c> {
    fn new(
        grads: &'a GradientsParams,
        transfers: &'a mut Transfers,
        capacity: usize,
        reduce: Option<Reduce<'c>>,
    ) -> Self {
        let bucket = Vec::with_capacity(capacity);
        Collect { grads, transfers, slots: Vec::new(), device: None, bucket, before: 0, reduce }
    }
}

impl FlatGradients {
    /// Copies the gradients of `module`'s parameters out of `grads`.
    pub fn collect<M: Module>(module: &M, grads: &GradientsParams, transfers: &mut Transfers) -> Self {
        let mut visitor = Collect::new(grads, transfers, module.num_params(), None);
        module.visit(&mut visitor);
        FlatGradients { values: visitor.bucket, slots: visitor.slots, device: visitor.device }
    }

    /// Copies the gradients out and sums them over all ranks of `collective`, bucket by
    /// bucket: each full bucket is reduced while the next one is copied. Also returns the time
    /// spent blocked on the sums after the copying was done.
    pub fn collect_summed<M: Module>(
        module: &M,
        grads: &GradientsParams,
        collective: &Collective,
        bucket_elements: usize,
        transfers: &mut Transfers,
        timeline: &Timeline,
    ) -> Result<(Self, std::time::Duration), CollectiveError> {
        let started = std::time::Instant::now();
        let bucket_elements = bucket_elements.max(1);
        let reduce = Reduce { collective, bucket_elements, pending: Vec::new() };
        let mut visitor = Collect::new(grads, transfers, bucket_elements.min(module.num_params()), Some(reduce));
        module.visit(&mut visitor);
        let Collect { slots, device, bucket, reduce, .. } = visitor;
        let mut pending = reduce.expect("set above").pending;
        if !bucket.is_empty() {
            pending.push((collective.all_reduce_sum(bucket), std::time::Instant::now()));
        }
        timeline.span("read back gradients", Lane::Step, started);
        let (values, waited) = wait_for_sums(pending, module.num_params(), timeline)?;
        Ok((FlatGradients { values, slots, device }, waited))
    }

    /// Packs the gradients on the device into buckets of at least `bucket_elements` (whole
    /// parameters, in module order), reads each bucket back once and sums it over all ranks of
    /// `collective`. Every bucket's packing and read is queued before the first read is waited
    /// on, and each bucket's sum runs while the next one is still on its way. Also returns the time spent blocked
    /// on the sums after the reading was done.
    pub fn pack_summed<M: Module>(
        module: &M,
        grads: &GradientsParams,
        collective: &Collective,
        bucket_elements: usize,
        transfers: &mut Transfers,
        timeline: &Timeline,
    ) -> Result<(Self, std::time::Duration), CollectiveError> {
        let packing = std::time::Instant::now();
        let mut pack = Pack {
            grads,
            bucket_elements: bucket_elements.max(1),
            slots: Vec::new(),
            device: None,
            parts: Vec::new(),
            filled: 0,
            before: 0,
            buckets: Vec::new(),
        };
        module.visit(&mut pack);
        pack.cut();
        timeline.span("pack buckets", Lane::Step, packing);
        let mut pending = Vec::new();
        transfers.read_in_turn(std::mem::take(&mut pack.buckets), |k, data, waiting| {
            let mut values = Vec::new();
            extend_with(&mut values, data);
            if timeline.is_on() {
                let name = format!("read back bucket {k} ({} B, waits for the device)", values.len() * 4);
                timeline.span(name, Lane::Step, waiting);
            }
            pending.push((collective.all_reduce_sum(values), std::time::Instant::now()));
        });
        let (values, waited) = wait_for_sums(pending, module.num_params(), timeline)?;
        Ok((FlatGradients { values, slots: pack.slots, device: pack.device }, waited))
    }

    /// Adds another micro-batch's gradients (same model, so the same layout).
    pub fn add(&mut self, other: &FlatGradients) {
        self.values.iter_mut().zip(&other.values).for_each(|(a, b)| *a += *b);
        for (slot, o) in self.slots.iter_mut().zip(&other.slots) {
            slot.present |= o.present;
        }
        if self.device.is_none() {
            self.device.clone_from(&other.device);
        }
    }

    /// These gradients summed over all ranks of `collective`, in buckets that are reduced one
    /// after another; also the time spent blocked on them.
    pub fn summed_over(
        self,
        collective: &Collective,
        bucket_elements: usize,
        timeline: &Timeline,
    ) -> Result<(Self, std::time::Duration), CollectiveError> {
        let pending: Vec<_> = self
            .values
            .chunks(bucket_elements.max(1))
            .map(|b| (collective.all_reduce_sum(b.to_vec()), std::time::Instant::now()))
            .collect();
        let (values, waited) = wait_for_sums(pending, self.values.len(), timeline)?;
        Ok((FlatGradients { values, slots: self.slots, device: self.device }, waited))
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

    /// Divides every gradient by a loss scale (multiplies by its inverse, exactly so for the
    /// powers of two the scaler uses).
    pub fn unscale(&mut self, scale: f32) {
        let inverse = 1.0 / scale;
        self.values.iter_mut().for_each(|v| *v *= inverse);
    }

    /// The gradients for the optimizer, on the device they came from: uploaded one bucket of
    /// at least `bucket_elements` (whole parameters, as `pack_summed` cuts them) at a time, each
    /// parameter's gradient a view of its bucket.
    pub fn into_params(self, bucket_elements: usize, transfers: &mut Transfers) -> GradientsParams {
        let mut grads = GradientsParams::new();
        let Some(device) = self.device else { return grads };
        // The buckets as (first slot, end slot, first value), cut as `pack_summed` cuts them.
        let mut buckets = Vec::new();
        let mut first = 0;
        while first < self.slots.len() {
            let start = self.slots[first].offset;
            let mut end = first;
            while end < self.slots.len() && self.slots[end].offset - start < bucket_elements.max(1) {
                end += 1;
            }
            buckets.push((first, end, start));
            first = end;
        }
        // Last bucket first, each split off the end of the values: the first (with one bucket,
        // all of them) is uploaded from the buffer itself, without a copy.
        let mut values = self.values;
        for &(first, end, start) in buckets.iter().rev() {
            let bucket_values = if start == 0 { std::mem::take(&mut values) } else { values.split_off(start) };
            let len = bucket_values.len();
            let bucket: Tensor<1> = transfers.upload(TensorData::new(bucket_values, [len]), &device);
            for slot in self.slots[first..end].iter().filter(|s| s.present) {
                let from = slot.offset - start;
                let view = bucket.clone().slice(from..from + slot.shape.iter().product::<usize>());
                register_view(&mut grads, slot.id, view, &slot.shape);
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
