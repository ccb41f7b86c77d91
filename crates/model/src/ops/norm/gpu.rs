//! Layer normalisation on the GPU backend in three kernels instead of the tensor-operation
//! form's nine forward and nineteen backward: a cube normalises one row at a time, its threads taking
//! every `THREADS`-th column and summing through shared memory, so each row is read from memory
//! a few times and no [rows, width] intermediate exists. The backward pass writes dx and each
//! row's (mean, 1 / spread) in one kernel, then sums dgamma and dbeta per block of rows with a
//! thread per column (neighbouring threads read neighbouring columns), and burn adds the
//! blocks' partial sums.

use burn::backend::Cube;
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::{CubeDim, prelude::*};

use crate::kernels::gpu_tensors::{address_type, elementwise_launch, empty_f32};

/// Threads of a cube, which share a row's columns.
const THREADS: u32 = 64;
/// Cubes in a launch (within every API's limit of one grid dimension); a cube takes rows
/// `CUBE_POS`, `CUBE_POS + CUBE_COUNT`, ...
const MAX_CUBES: usize = 65_535;
/// Rows per partial sum of dgamma and dbeta.
const BLOCK_ROWS: u32 = 256;

/// Leaves the sums over the cube's threads of each one's `a` in `shared[0]` and of its `b` in
/// `shared[CUBE_DIM]`; `shared` holds 2 * CUBE_DIM values. Every thread must call it, and must
/// sync before the shared memory is written again.
#[cube]
fn cube_sums(shared: &mut Shared<[f32]>, a: f32, b: f32) {
    let unit = UNIT_POS as usize;
    let threads = CUBE_DIM as usize;
    shared[unit] = a;
    shared[threads + unit] = b;
    sync_cube();
    let mut step = threads / 2;
    while step > 0 {
        if unit < step {
            shared[unit] += shared[unit + step];
            shared[threads + unit] += shared[threads + unit + step];
        }
        sync_cube();
        step /= 2;
    }
}

/// The row's mean and 1 / sqrt(var + epsilon), in two sweeps (the variance of the centred
/// values, as flex computes it).
#[cube]
fn row_statistics(
    x: &Tensor<f32>,
    base: usize,
    width: usize,
    epsilon: f32,
    shared: &mut Shared<[f32]>,
) -> RowStatistics {
    let unit = UNIT_POS as usize;
    let threads = CUBE_DIM as usize;
    let count = f32::cast_from(width);
    let mut sum = 0.0f32;
    let mut c = unit;
    while c < width {
        sum += x[base + c];
        c += threads;
    }
    cube_sums(shared, sum, 0.0f32);
    let mean = shared[0] / count;
    sync_cube();
    let mut squares = 0.0f32;
    let mut c = unit;
    while c < width {
        let d = x[base + c] - mean;
        squares += d * d;
        c += threads;
    }
    cube_sums(shared, squares, 0.0f32);
    let spread = 1.0f32 / (shared[0] / count + epsilon).sqrt();
    sync_cube();
    RowStatistics { mean, spread }
}

#[derive(CubeType)]
struct RowStatistics {
    mean: f32,
    spread: f32,
}

#[cube(launch, address_type = "dynamic")]
fn forward_kernel(x: &Tensor<f32>, gamma: &Tensor<f32>, beta: &Tensor<f32>, out: &mut Tensor<f32>, epsilon: f32) {
    let width = gamma.len();
    let rows = x.len() / width;
    let unit = UNIT_POS as usize;
    let threads = CUBE_DIM as usize;
    let mut shared = Shared::new_slice(2 * THREADS as usize);
    let mut row = CUBE_POS;
    while row < rows {
        let base = row * width;
        let s = row_statistics(x, base, width, epsilon, &mut shared);
        let mut c = unit;
        while c < width {
            out[base + c] = (x[base + c] - s.mean) * s.spread * gamma[c] + beta[c];
            c += threads;
        }
        row += CUBE_COUNT;
    }
}

/// dx = r (dy gamma - mean(dy gamma) - x^ mean(dy gamma x^)), and each row's (mean, r) in
/// `stats` for the column sums.
#[cube(launch, address_type = "dynamic")]
fn grad_x_kernel(
    x: &Tensor<f32>,
    gamma: &Tensor<f32>,
    grad_out: &Tensor<f32>,
    grad_x: &mut Tensor<f32>,
    stats: &mut Tensor<f32>,
    epsilon: f32,
) {
    let width = gamma.len();
    let rows = x.len() / width;
    let unit = UNIT_POS as usize;
    let threads = CUBE_DIM as usize;
    let count = f32::cast_from(width);
    let mut shared = Shared::new_slice(2 * THREADS as usize);
    let mut row = CUBE_POS;
    while row < rows {
        let base = row * width;
        let s = row_statistics(x, base, width, epsilon, &mut shared);
        let mut scaled = 0.0f32;
        let mut scaled_normalised = 0.0f32;
        let mut c = unit;
        while c < width {
            let g = grad_out[base + c] * gamma[c];
            scaled += g;
            scaled_normalised += g * (x[base + c] - s.mean) * s.spread;
            c += threads;
        }
        cube_sums(&mut shared, scaled, scaled_normalised);
        let mean_scaled = shared[0] / count;
        let mean_scaled_normalised = shared[threads] / count;
        sync_cube();
        let mut c = unit;
        while c < width {
            let normalised = (x[base + c] - s.mean) * s.spread;
            grad_x[base + c] =
                s.spread * (grad_out[base + c] * gamma[c] - mean_scaled - normalised * mean_scaled_normalised);
            c += threads;
        }
        if unit == 0 {
            stats[row * 2] = s.mean;
            stats[row * 2 + 1] = s.spread;
        }
        row += CUBE_COUNT;
    }
}

/// Block b's sums of dy x^ and of dy over rows [b BLOCK_ROWS, (b + 1) BLOCK_ROWS), a thread per
/// (block, column).
#[cube(launch, address_type = "dynamic")]
fn column_sums_kernel(
    x: &Tensor<f32>,
    grad_out: &Tensor<f32>,
    stats: &Tensor<f32>,
    grad_gamma: &mut Tensor<f32>,
    grad_beta: &mut Tensor<f32>,
) {
    let i = ABSOLUTE_POS;
    if i >= grad_gamma.len() {
        terminate!();
    }
    let width = grad_gamma.shape(1);
    let rows = x.len() / width;
    let column = i % width;
    let first = (i / width) * BLOCK_ROWS as usize;
    let mut last = first + BLOCK_ROWS as usize;
    if last > rows {
        last = rows;
    }
    let mut gamma_sum = 0.0f32;
    let mut beta_sum = 0.0f32;
    for row in first..last {
        let at = row * width + column;
        let dy = grad_out[at];
        gamma_sum += dy * (x[at] - stats[row * 2]) * stats[row * 2 + 1];
        beta_sum += dy;
    }
    grad_gamma[i] = gamma_sum;
    grad_beta[i] = beta_sum;
}

/// Whether the kernels take these tensors: f32, gamma the width of x's last dimension.
pub fn supports(x: &FloatTensor<Cube>, gamma: &FloatTensor<Cube>) -> bool {
    let f32 = |t: &CubeTensor| t.dtype == burn::tensor::DType::F32;
    let shape = x.meta.shape();
    let gamma_shape = gamma.meta.shape();
    f32(x)
        && f32(gamma)
        && shape.num_dims() > 0
        && shape[shape.num_dims() - 1] > 0
        && gamma_shape.num_dims() == 1
        && gamma_shape[0] == shape[shape.num_dims() - 1]
}

/// A cube per row, at most `MAX_CUBES` of them.
fn row_launch(rows: usize) -> (CubeCount, CubeDim) {
    (CubeCount::Static(rows.clamp(1, MAX_CUBES) as u32, 1, 1), CubeDim::new_1d(THREADS))
}

/// `gamma (x - mean) / sqrt(var + epsilon) + beta` over x's last dimension, for tensors
/// `supports` takes.
pub fn normalise(
    x: FloatTensor<Cube>,
    gamma: FloatTensor<Cube>,
    beta: FloatTensor<Cube>,
    epsilon: f64,
) -> FloatTensor<Cube> {
    let (x, gamma, beta) = (into_contiguous(x), into_contiguous(gamma), into_contiguous(beta));
    let shape = x.meta.shape().clone();
    let rows = shape.num_elements() / gamma.meta.shape()[0];
    let out = empty_f32(&x, shape.clone());
    let (count, dim) = row_launch(rows);
    forward_kernel::launch(
        &x.client,
        count,
        dim,
        address_type(&[&x, &out]),
        x.clone().into_tensor_arg(),
        gamma.into_tensor_arg(),
        beta.into_tensor_arg(),
        out.clone().into_tensor_arg(),
        epsilon as f32,
    );
    out
}

/// The gradients of x, gamma and beta given x, gamma and the output's gradient, for tensors
/// `supports` takes.
pub fn gradients(
    x: FloatTensor<Cube>,
    gamma: FloatTensor<Cube>,
    grad_out: FloatTensor<Cube>,
    epsilon: f64,
) -> [FloatTensor<Cube>; 3] {
    let (x, gamma, grad_out) = (into_contiguous(x), into_contiguous(gamma), into_contiguous(grad_out));
    let client = x.client.clone();
    let shape = x.meta.shape().clone();
    let width = gamma.meta.shape()[0];
    let rows = shape.num_elements() / width;
    let grad_x = empty_f32(&x, shape.clone());
    let stats = empty_f32(&x, [rows.max(1), 2]);
    let (count, dim) = row_launch(rows);
    let rows_address = address_type(&[&x, &grad_out, &grad_x]);
    grad_x_kernel::launch(
        &client,
        count,
        dim,
        rows_address,
        x.clone().into_tensor_arg(),
        gamma.into_tensor_arg(),
        grad_out.clone().into_tensor_arg(),
        grad_x.clone().into_tensor_arg(),
        stats.clone().into_tensor_arg(),
        epsilon as f32,
    );
    let blocks = rows.div_ceil(BLOCK_ROWS as usize).max(1);
    let (partial_gamma, partial_beta) = (empty_f32(&x, [blocks, width]), empty_f32(&x, [blocks, width]));
    let threads = blocks * width;
    let (count, dim) = elementwise_launch(&x, threads);
    column_sums_kernel::launch(
        &client,
        count,
        dim,
        rows_address,
        x.into_tensor_arg(),
        grad_out.into_tensor_arg(),
        stats.into_tensor_arg(),
        partial_gamma.clone().into_tensor_arg(),
        partial_beta.clone().into_tensor_arg(),
    );
    let total = |partial: CubeTensor| Cube::float_reshape(Cube::float_sum_dim(partial, 0), [width].into());
    [grad_x, total(partial_gamma), total(partial_beta)]
}
