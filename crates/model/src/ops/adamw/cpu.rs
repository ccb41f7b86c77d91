//! AdamW's update on flex tensors, any number of parameters in one parallel pass: each
//! parameter, its gradient and both moments read once and the three results written once, the
//! work cut into chunks across all of them so that small parameters share the threads too.

use std::mem::MaybeUninit;

use burn::backend::TensorMetadata;
use burn::tensor::TensorData;
use burn_flex::FlexTensor;
use rayon::prelude::*;

use super::step::AdamWStep;
use crate::kernels::cpu_tensors::Rows;

/// Parameters per task.
const CHUNK: usize = 1 << 15;

/// One parameter's (parameter, gradient, first moment, second moment).
pub type Slot<'a> = [&'a FlexTensor; 4];

/// The updated (parameter, first moment, second moment) of every slot, in order, for contiguous
/// f32 tensors of one shape a slot; None when a slot has others.
pub fn update_all(slots: &[Slot<'_>], s: AdamWStep) -> Option<Vec<(FlexTensor, FlexTensor, FlexTensor)>> {
    let mut inputs = Vec::with_capacity(slots.len());
    for slot in slots {
        let shape = slot[0].shape();
        // `Rows` reads from the tensor's start offset: a gradient may be a slice of a larger one.
        let [Some(p), Some(g), Some(m), Some(v)] = slot.map(|t| Rows::of(t).filter(|_| t.shape() == shape)) else {
            return None;
        };
        inputs.push([p.values, g.values, m.values, v.values]);
    }
    let mut outputs: Vec<[Vec<f32>; 3]> =
        inputs.iter().map(|[p, ..]| [(); 3].map(|_| Vec::with_capacity(p.len()))).collect();
    let mut tasks = Vec::new();
    for (input, [out_p, out_m, out_v]) in inputs.iter().zip(&mut outputs) {
        let len = input[0].len();
        let chunks = out_p.spare_capacity_mut()[..len]
            .chunks_mut(CHUNK)
            .zip(out_m.spare_capacity_mut()[..len].chunks_mut(CHUNK))
            .zip(out_v.spare_capacity_mut()[..len].chunks_mut(CHUNK));
        for (k, ((p, m), v)) in chunks.enumerate() {
            tasks.push((input, k * CHUNK, [p, m, v]));
        }
    }
    tasks.into_par_iter().for_each(|(input, first, out)| update_chunk(input, first, out, s));
    let updated = outputs
        .into_iter()
        .zip(slots)
        .map(|(written, slot)| {
            let [p, m, v] = written.map(|mut values| {
                let len = slot[0].shape().num_elements();
                // SAFETY: the tasks above wrote every one of the first `len` elements.
                unsafe { values.set_len(len) };
                FlexTensor::from_data(TensorData::new(values, slot[0].shape()))
            });
            (p, m, v)
        })
        .collect();
    Some(updated)
}

/// burn's AdamW arithmetic, in its order, on elements `first..` of one parameter.
fn update_chunk(
    [p, g, m, v]: &[&[f32]; 4],
    first: usize,
    [out_p, out_m, out_v]: [&mut [MaybeUninit<f32>]; 3],
    s: AdamWStep,
) {
    let (f1, f2) = (1.0 - s.beta_1, 1.0 - s.beta_2);
    for i in 0..out_p.len() {
        let j = first + i;
        let moment_1 = m[j] * s.beta_1 + g[j] * f1;
        let moment_2 = v[j] * s.beta_2 + (g[j] * g[j]) * f2;
        let delta = (moment_1 / s.correction_1) / ((moment_2 / s.correction_2).sqrt() + s.epsilon);
        out_p[i].write(p[j] * s.keep - delta * s.learning_rate);
        out_m[i].write(moment_1);
        out_v[i].write(moment_2);
    }
}
