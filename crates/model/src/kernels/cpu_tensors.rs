//! What the CPU kernels share of flex's tensors: contiguous rows read in place, vectors, new
//! tensors, buffers filled block by block on every thread, and partial sums added in order.

use std::mem::MaybeUninit;

use burn::tensor::{DType, Shape, TensorData};
use burn_flex::FlexTensor;
use rayon::prelude::*;

/// `t`, copied into one contiguous buffer if it is a strided view (the kernels read rows).
pub(crate) fn contiguous(t: FlexTensor) -> FlexTensor {
    if t.is_contiguous() { t } else { t.to_contiguous() }
}

/// An f32 tensor stored contiguously, read as rows of its last dimension.
pub(crate) struct Rows<'a> {
    pub values: &'a [f32],
    pub rows: usize,
    pub cols: usize,
}

impl<'a> Rows<'a> {
    pub fn of(t: &'a FlexTensor) -> Option<Self> {
        let layout = t.layout();
        let shape = layout.shape();
        if t.dtype() != DType::F32 || !layout.is_contiguous() || shape.num_dims() == 0 {
            return None;
        }
        let (len, cols) = (shape.num_elements(), shape[shape.num_dims() - 1]);
        if len == 0 {
            return None;
        }
        let start = layout.start_offset();
        Some(Rows { values: t.storage::<f32>().get(start..start + len)?, rows: len / cols, cols })
    }

    pub(crate) fn block(&self, first: usize, rows: usize) -> *const f32 {
        self.values[first * self.cols..][..rows * self.cols].as_ptr()
    }
}

/// A 1-D f32 tensor's values.
pub(crate) fn vector(t: &FlexTensor) -> Option<Vec<f32>> {
    let layout = t.layout();
    let shape = layout.shape();
    if t.dtype() != DType::F32 || shape.num_dims() != 1 || layout.strides()[0] < 0 {
        return None;
    }
    let (values, start, stride) = (t.storage::<f32>(), layout.start_offset(), layout.strides()[0] as usize);
    (0..shape[0]).map(|i| values.get(start + i * stride).copied()).collect()
}

/// A buffer of `len` floats that `fill` initialises whole, block by block on rayon's threads:
/// `fill(first row, block)` gets each block of `block` rows of `width` values.
pub(crate) fn filled_in_blocks(
    rows: usize,
    width: usize,
    block: usize,
    fill: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    let len = rows * width;
    let mut buffer = Vec::<f32>::with_capacity(len);
    buffer.spare_capacity_mut()[..len]
        .par_chunks_mut(block * width)
        .enumerate()
        .for_each(|(i, chunk)| fill(i * block, chunk));
    // SAFETY: `fill` wrote every element of the first `len` (its contract above).
    unsafe { buffer.set_len(len) };
    buffer
}

/// Pairs of partial sums added up in their order (the same sums on every run); None for none.
pub(crate) fn sum_in_order(partials: Vec<(Vec<f32>, Vec<f32>)>) -> Option<(Vec<f32>, Vec<f32>)> {
    let mut partials = partials.into_iter();
    let (mut first, mut second) = partials.next()?;
    for (a, b) in partials {
        first.iter_mut().zip(&a).for_each(|(s, p)| *s += p);
        second.iter_mut().zip(&b).for_each(|(s, p)| *s += p);
    }
    Some((first, second))
}

pub(crate) fn tensor(values: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}
