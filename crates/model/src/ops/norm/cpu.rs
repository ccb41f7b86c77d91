//! The backward pass of layer normalisation on flex tensors, row by row on every thread. burn's
//! autodiff writes layer normalisation as nine tensor operations and keeps their outputs; here
//! the backward pass keeps only the input and recomputes each row's mean and spread.

use rayon::prelude::*;

use burn::tensor::Shape;
use burn_flex::FlexTensor;

use crate::kernels::cpu_tensors::{Rows, sum_in_order, tensor, vector};

/// Rows per block.
const BLOCK_ROWS: usize = 256;

/// The gradients of x, gamma and beta of `gamma (x - mean) / sqrt(var + epsilon) + beta` over
/// the last dimension, given x, gamma and the output's gradient (both stored contiguously).
/// With x^ the normalised row and r = 1 / sqrt(var + epsilon):
/// dx = r (dy gamma - mean(dy gamma) - x^ mean(dy gamma x^)), dgamma = sum dy x^, dbeta = sum dy.
pub fn layer_norm_gradients(
    x: &FlexTensor,
    gamma: &FlexTensor,
    grad_out: &FlexTensor,
    epsilon: f64,
) -> Option<[FlexTensor; 3]> {
    let (x_rows, given, gamma) = (Rows::of(x)?, Rows::of(grad_out)?, vector(gamma)?);
    let (rows, width) = (x_rows.rows, x_rows.cols);
    if given.rows != rows || given.cols != width || gamma.len() != width {
        return None;
    }
    let epsilon = epsilon as f32;
    // Blocks of rows over the threads; the blocks' partial sums of dgamma and dbeta add up in
    // block order (the same sums on every run, and no running f32 sum down thousands of rows).
    let span = BLOCK_ROWS;
    let mut grad_x = vec![0.0f32; rows * width];
    let partials: Vec<(Vec<f32>, Vec<f32>)> = grad_x
        .par_chunks_mut(span * width)
        .enumerate()
        .map(|(i, out)| {
            let first = i * span * width;
            let (xs, dys) = (&x_rows.values[first..first + out.len()], &given.values[first..first + out.len()]);
            let (mut grad_gamma, mut grad_beta) = (vec![0.0f32; width], vec![0.0f32; width]);
            let mut normalised = vec![0.0f32; width];
            for ((x, dy), dx) in xs.chunks_exact(width).zip(dys.chunks_exact(width)).zip(out.chunks_exact_mut(width)) {
                let mean = x.iter().sum::<f32>() / width as f32;
                let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / width as f32;
                let r = 1.0 / (var + epsilon).sqrt();
                normalised.iter_mut().zip(x).for_each(|(n, v)| *n = (v - mean) * r);
                let (mut mean_dy, mut mean_dy_n) = (0.0f32, 0.0f32);
                for (((&d, &g), &n), (gg, gb)) in
                    dy.iter().zip(&gamma).zip(&normalised).zip(grad_gamma.iter_mut().zip(grad_beta.iter_mut()))
                {
                    mean_dy += d * g;
                    mean_dy_n += d * g * n;
                    *gg += d * n;
                    *gb += d;
                }
                let (mean_dy, mean_dy_n) = (mean_dy / width as f32, mean_dy_n / width as f32);
                for (((dx, &d), &g), &n) in dx.iter_mut().zip(dy).zip(&gamma).zip(&normalised) {
                    *dx = r * (d * g - mean_dy - n * mean_dy_n);
                }
            }
            (grad_gamma, grad_beta)
        })
        .collect();
    let (grad_gamma, grad_beta) = sum_in_order(partials)?;
    Some([
        tensor(grad_x, x.layout().shape().clone()),
        tensor(grad_gamma, Shape::new([width])),
        tensor(grad_beta, Shape::new([width])),
    ])
}
