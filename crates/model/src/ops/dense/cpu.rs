//! Dense layers on flex tensors: `x W + b`, with an optional ReLU, in blocks of rows spread over
//! the threads. Each block's bias is written, its product accumulated onto it and its ReLU
//! applied while the block is in cache. flex's own linear runs the product, then a one-threaded
//! pass for the bias (and one more for a ReLU), and zero-fills and copies each output it
//! allocates; here an output is written once.

use std::mem::MaybeUninit;

use burn::tensor::{DType, Shape};
use burn_flex::FlexTensor;
use rayon::prelude::*;

use crate::compute::ProductCount;
use crate::kernels::cpu_gemm::product;
use crate::kernels::cpu_tensors::{Rows, filled_in_blocks, sum_in_order, tensor, vector};

/// Rows per block, about: enough for gemm to run at full speed on one thread.
const BLOCK_ROWS: usize = 256;

/// A 2-D f32 tensor read in place through its strides (a weight, or a view of one).
struct Matrix<'a> {
    values: &'a [f32],
    offset: usize,
    rows: usize,
    cols: usize,
    row: isize,
    col: isize,
}

impl<'a> Matrix<'a> {
    fn of(t: &'a FlexTensor) -> Option<Self> {
        let layout = t.layout();
        let (shape, strides) = (layout.shape(), layout.strides());
        if t.dtype() != DType::F32 || shape.num_dims() != 2 || strides.iter().any(|&s| s < 0) {
            return None;
        }
        let (rows, cols, row, col) = (shape[0], shape[1], strides[0], strides[1]);
        let values = t.storage::<f32>();
        let offset = layout.start_offset();
        let last = offset + (rows.checked_sub(1)? * row as usize) + (cols.checked_sub(1)? * col as usize);
        (last < values.len()).then_some(Matrix { values, offset, rows, cols, row, col })
    }

    /// The matrix as a gemm operand, or its transpose.
    fn operand(&self, transposed: bool) -> (*const f32, isize, isize) {
        let start = self.values[self.offset..].as_ptr();
        if transposed { (start, self.col, self.row) } else { (start, self.row, self.col) }
    }
}

/// Rows per block: near BLOCK_ROWS, in a number of blocks that the threads share evenly.
fn block_rows(rows: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let blocks = rows.div_ceil(BLOCK_ROWS).next_multiple_of(threads);
    rows.div_ceil(blocks).max(1)
}

/// `chunk` as floats, once every element of it has been written.
///
/// # Safety
/// Every element of `chunk` must have been initialised.
unsafe fn assume_init(chunk: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    // SAFETY: MaybeUninit<f32> has f32's layout; the caller vouches for initialisation.
    unsafe { &mut *(chunk as *mut [MaybeUninit<f32>] as *mut [f32]) }
}

/// Column sums of rows of `width` values: by blocks of BLOCK_ROWS rows, then over the blocks.
/// A running f32 sum down thousands of rows would round the nearly cancelling sums of bias
/// gradients into visible noise; blocking keeps the error near that of a pairwise sum.
fn column_sums(values: &[f32], width: usize) -> Vec<f32> {
    let (mut total, mut block_sums) = (vec![0.0f32; width], vec![0.0f32; width]);
    for block in values.chunks(BLOCK_ROWS * width) {
        block_sums.fill(0.0);
        for row in block.chunks_exact(width) {
            block_sums.iter_mut().zip(row).for_each(|(s, v)| *s += v);
        }
        total.iter_mut().zip(&block_sums).for_each(|(t, s)| *t += s);
    }
    total
}

/// `x W + b`, then ReLU if `relu`: x [..., in] (stored contiguously), W [in, out], b [out].
/// None where the tensors are not of that form. The products' operations go to `count`.
pub fn dense(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    relu: bool,
    count: Option<&ProductCount>,
) -> Option<FlexTensor> {
    let (x_rows, w, b) = (Rows::of(x)?, Matrix::of(weight)?, vector(bias)?);
    let (rows, inputs, outputs) = (x_rows.rows, w.rows, w.cols);
    if x_rows.cols != inputs || b.len() != outputs {
        return None;
    }
    let block = block_rows(rows);
    let out = filled_in_blocks(rows, outputs, block, |first, chunk| {
        let n = chunk.len() / outputs;
        // SAFETY: the chunk holds n x out floats, x's block n x in, W in x out with its strides.
        // Without accumulation gemm only writes the destination, every element of it (in >= 1).
        unsafe {
            product(
                [n, outputs, inputs],
                (chunk.as_mut_ptr().cast::<f32>(), outputs as isize, false),
                (x_rows.block(first, n), inputs as isize, 1),
                w.operand(false),
                count,
            );
        }
        // SAFETY: gemm wrote the whole chunk.
        let chunk = unsafe { assume_init(chunk) };
        // The bias (and ReLU) while the block is still in cache.
        for row in chunk.chunks_exact_mut(outputs) {
            if relu {
                // `< 0` keeps a NaN a NaN, as a ReLU must not hide one.
                row.iter_mut().zip(&b).for_each(|(v, b)| *v = if *v + b < 0.0 { 0.0 } else { *v + b });
            } else {
                row.iter_mut().zip(&b).for_each(|(v, b)| *v += b);
            }
        }
    });
    let mut shape = x.layout().shape().clone();
    let last = shape.num_dims() - 1;
    shape[last] = outputs;
    Some(tensor(out, shape))
}

/// The gradients of `dense` for x (when `want_x`), W and b, given x, W, the output when a ReLU
/// followed (its zeros mask the gradient) and the output's gradient (stored contiguously).
pub fn dense_gradients(
    x: &FlexTensor,
    weight: &FlexTensor,
    relu_out: Option<&FlexTensor>,
    grad_out: &FlexTensor,
    want_x: bool,
    count: Option<&ProductCount>,
) -> Option<(Option<FlexTensor>, FlexTensor, FlexTensor)> {
    let (x_rows, w, given) = (Rows::of(x)?, Matrix::of(weight)?, Rows::of(grad_out)?);
    let (rows, inputs, outputs) = (x_rows.rows, w.rows, w.cols);
    if x_rows.cols != inputs || given.cols != outputs || given.rows != rows {
        return None;
    }
    let block = block_rows(rows);
    // The gradient before the ReLU: zero where the ReLU's output is not positive.
    let masked: Option<Vec<f32>> = match relu_out {
        Some(out) => {
            let out = Rows::of(out)?;
            if out.rows != rows || out.cols != outputs {
                return None;
            }
            Some(filled_in_blocks(rows, outputs, block, |first, chunk| {
                let span = first * outputs..first * outputs + chunk.len();
                let pairs = given.values[span.clone()].iter().zip(&out.values[span]);
                for (slot, (&g, &o)) in chunk.iter_mut().zip(pairs) {
                    slot.write(if o > 0.0 { g } else { 0.0 });
                }
            }))
        }
        None => None,
    };
    let grad = Rows { values: masked.as_deref().unwrap_or(given.values), rows, cols: outputs };

    // W and b: x^T g and g's column sums over every row. Each thread takes one span of rows
    // (gemm does not spread a product this shape over threads); the partial sums then add up
    // in span order, the same sums on every run with the same thread count.
    let span = rows.div_ceil(rayon::current_num_threads().max(1)).max(BLOCK_ROWS);
    let partials: Vec<(Vec<f32>, Vec<f32>)> = (0..rows.div_ceil(span))
        .into_par_iter()
        .map(|i| {
            let (first, n) = (i * span, span.min(rows - i * span));
            let mut weight = vec![0.0f32; inputs * outputs];
            // SAFETY: weight holds in x out floats; x^T of the span is in x n (x read column-wise),
            // g's span n x out.
            unsafe {
                product(
                    [inputs, outputs, n],
                    (weight.as_mut_ptr(), outputs as isize, false),
                    (x_rows.block(first, n), 1, inputs as isize),
                    (grad.block(first, n), outputs as isize, 1),
                    count,
                );
            }
            (weight, column_sums(&grad.values[first * outputs..(first + n) * outputs], outputs))
        })
        .collect();
    let (grad_weight, grad_bias) = sum_in_order(partials)?;

    // x: g W^T, by blocks of rows.
    let grad_x = want_x.then(|| {
        let values = filled_in_blocks(rows, inputs, block, |first, chunk| {
            let n = chunk.len() / inputs;
            // SAFETY: the chunk holds n x in floats, g's block n x out, W^T out x in. Without
            // accumulation gemm only writes the destination, every element of it (out >= 1).
            unsafe {
                product(
                    [n, inputs, outputs],
                    (chunk.as_mut_ptr().cast::<f32>(), inputs as isize, false),
                    (grad.block(first, n), outputs as isize, 1),
                    w.operand(true),
                    count,
                );
            }
        });
        tensor(values, x.layout().shape().clone())
    });
    Some((grad_x, tensor(grad_weight, Shape::new([inputs, outputs])), tensor(grad_bias, Shape::new([outputs]))))
}
