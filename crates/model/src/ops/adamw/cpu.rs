//! AdamW's update on flex tensors: the parameter, its gradient and both moments read once and
//! the three results written once, on every thread.

use burn::backend::TensorMetadata;
use burn::tensor::TensorData;
use burn_flex::FlexTensor;
use rayon::prelude::*;

use super::step::AdamWStep;
use crate::kernels::cpu_tensors::Rows;

/// Parameters per task.
const CHUNK: usize = 1 << 15;

/// The updated (parameter, first moment, second moment), for contiguous f32 tensors of one
/// shape; None for others.
pub fn update(
    param: &FlexTensor,
    grad: &FlexTensor,
    moment_1: &FlexTensor,
    moment_2: &FlexTensor,
    s: AdamWStep,
) -> Option<(FlexTensor, FlexTensor, FlexTensor)> {
    let shape = param.shape();
    let inputs = [param, grad, moment_1, moment_2];
    // `Rows` reads from the tensor's start offset: a gradient may be a slice of a larger one.
    let [Some(p), Some(g), Some(m), Some(v)] = inputs.map(|t| Rows::of(t).filter(|_| t.shape() == shape)) else {
        return None;
    };
    let (p, g, m, v) = (p.values, g.values, m.values, v.values);
    let len = shape.num_elements();
    let mut outputs = [(); 3].map(|_| Vec::<f32>::with_capacity(len));
    let [new_p, new_m, new_v] = &mut outputs;
    let (f1, f2) = (1.0 - s.beta_1, 1.0 - s.beta_2);
    new_p.spare_capacity_mut()[..len]
        .par_chunks_mut(CHUNK)
        .zip(new_m.spare_capacity_mut()[..len].par_chunks_mut(CHUNK))
        .zip(new_v.spare_capacity_mut()[..len].par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(chunk, ((out_p, out_m), out_v))| {
            let first = chunk * CHUNK;
            for i in 0..out_p.len() {
                let j = first + i;
                let m = m[j] * s.beta_1 + g[j] * f1;
                let v = v[j] * s.beta_2 + (g[j] * g[j]) * f2;
                let delta = (m / s.correction_1) / ((v / s.correction_2).sqrt() + s.epsilon);
                out_p[i].write(p[j] * s.keep - delta * s.learning_rate);
                out_m[i].write(m);
                out_v[i].write(v);
            }
        });
    let [new_p, new_m, new_v] = outputs.map(|mut values| {
        // SAFETY: the loop above wrote every one of the first `len` elements.
        unsafe { values.set_len(len) };
        FlexTensor::from_data(TensorData::new(values, shape.clone()))
    });
    Some((new_p, new_m, new_v))
}
