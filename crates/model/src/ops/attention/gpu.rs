//! Attention on the GPU backend (CubeCL on wgpu) in FlashAttention-2's structure: the scores
//! are never written out, and each cube (workgroup) stages tiles in shared memory that all of
//! its threads then read.
//!
//! - Forward and dQ: a cube per block of `rows` queries of one (batch entry, head), a thread per
//!   query holding its vectors in registers; tiles of `cols` keys with their values (and the
//!   keys' validity) are loaded into shared memory by all threads together, so a key is read
//!   from global memory once per block instead of once per query. The forward pass keeps a
//!   running maximum and sum per query (an online softmax, in f32).
//! - dK and dV: a cube per block of `rows` keys, a thread per key, tiles of `cols` queries with
//!   their output gradients and statistics staged the same way; both gradients come out of one
//!   kernel, which computes each weight once.
//!
//! The backward pass gets each query's log-sum-exp from the forward kernel run without its
//! output, and `D = rowsum(dO * O)` from tensor operations; no atomics anywhere.
//!
//! Keys are masked by a per-key validity (1 or 0) of each batch entry; a query that sees no key
//! gets the log-sum-exp `NO_KEY`, so its weights are exactly 0: its output is 0 and it passes
//! no gradient back, as on the CPU. Inputs are made contiguous [B, h, L, d] first. Threads past
//! the last query (or key) of a block still load tiles and meet every barrier; they only skip
//! their writes. The loops over a head's width are unrolled at compile time (registers, and
//! fewer loop iterations: Mesa's software Vulkan stops an invocation after 65,535 of them).

use burn::backend::Cube;
use burn::backend::ops::{BoolTensorOps, FloatTensorOps};
use burn::backend::tensor::{BoolTensor, FloatTensor};
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::{CubeDim, prelude::*};

use super::tiles::GpuTiles;
use crate::kernels::gpu_tensors::{address_type, empty_f32};
use burn::tensor::{DType, FloatDType};
use burn_cubecl::ops::numeric::empty_device_dtype;

/// The log-sum-exp of a query with no visible key: exp(s - NO_KEY) is 0 for every score.
const NO_KEY: f32 = 3.0e38;

/// `width` zeros in registers.
#[cube]
fn zeroed(#[comptime] width: usize) -> Array<f32> {
    let mut a = Array::<f32>::new(width);
    #[unroll]
    for t in 0..width {
        a[t] = 0.0_f32;
    }
    a
}

/// Row `row` of a contiguous [rows, width] tensor in registers, as f32; zeros for a thread past
/// the last row.
#[cube]
fn row_of<E: Float>(source: &Tensor<E>, row: usize, active: bool, #[comptime] width: usize) -> Array<f32> {
    let mut a = zeroed(width);
    if active {
        #[unroll]
        for t in 0..width {
            a[t] = f32::cast_from(source[row * width + t]);
        }
    }
    a
}

/// Copies the `cols` rows of `width` values from `start` of a [rows_total, width] block at
/// `base` (rows past `end` as zeros) into `tile`, every thread of the cube taking its share.
#[cube]
fn stage_rows<E: Float>(
    source: &Tensor<E>,
    tile: &mut Shared<[E]>,
    base: usize,
    start: usize,
    end: usize,
    #[comptime] width: usize,
    #[comptime] cols: usize,
) {
    let threads = CUBE_DIM as usize;
    let mut e = UNIT_POS as usize;
    while e < cols * width {
        let mut x = E::new(0.0_f32);
        if start + e / width < end {
            x = source[(base + start) * width + e];
        }
        tile[e] = x;
        e += threads;
    }
}

/// 1.0 for each of the tile's `cols` keys from `start` that exists and is visible, else 0.0.
#[cube]
fn stage_visibility(
    valid: &Tensor<f32>,
    seen: &mut Shared<[f32]>,
    base: usize,
    start: usize,
    end: usize,
    #[comptime] masked: bool,
    #[comptime] cols: usize,
) {
    let threads = CUBE_DIM as usize;
    let mut c = UNIT_POS as usize;
    while c < cols {
        let j = start + c;
        let mut s = 0.0_f32;
        if j < end {
            s = 1.0_f32;
            if masked {
                s = valid[base + j];
            }
        }
        seen[c] = s;
        c += threads;
    }
}

/// A cube per (block of `rows` queries, batch entry x head); writes each query's log-sum-exp
/// and, `with_output`, its output.
#[cube(launch, address_type = "dynamic")]
fn forward_kernel<E: Float>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    valid: &Tensor<f32>,
    out: &mut Tensor<E>,
    lse: &mut Tensor<f32>,
    #[comptime] head_dim: usize,
    #[comptime] val_dim: usize,
    #[comptime] masked: bool,
    #[comptime] with_output: bool,
    #[comptime] rows: usize,
    #[comptime] cols: usize,
    #[define(E)] _dtype: ElemType,
) {
    let seq_q = q.shape(2);
    let seq_k = k.shape(2);
    let batch_heads = q.shape(0) * q.shape(1);
    let i = CUBE_POS_X as usize * rows + UNIT_POS as usize;
    let active = i < seq_q;
    let mut keys = Shared::<[E]>::new_slice(cols * head_dim);
    let mut values = Shared::<[E]>::new_slice(cols * val_dim);
    let mut seen = Shared::<[f32]>::new_slice(cols);
    let mut bh = CUBE_POS_Y as usize;
    while bh < batch_heads {
        let b = bh / q.shape(1);
        let row = bh * seq_q + i;
        let query = row_of::<E>(q, row, active, head_dim);
        let mut acc = zeroed(val_dim);
        let mut max = f32::new(-1.0e30_f32);
        let mut sum = 0.0_f32;
        let mut start = 0usize;
        while start < seq_k {
            stage_rows::<E>(k, &mut keys, bh * seq_k, start, seq_k, head_dim, cols);
            if with_output {
                stage_rows::<E>(v, &mut values, bh * seq_k, start, seq_k, val_dim, cols);
            }
            stage_visibility(valid, &mut seen, b * seq_k, start, seq_k, masked, cols);
            sync_cube();
            for c in 0..cols {
                if seen[c] > 0.5_f32 {
                    let mut s = 0.0_f32;
                    #[unroll]
                    for t in 0..head_dim {
                        s += query[t] * f32::cast_from(keys[c * head_dim + t]);
                    }
                    let mut top = max;
                    if s > max {
                        top = s;
                    }
                    let rescale = (max - top).exp();
                    let p = (s - top).exp();
                    sum = sum * rescale + p;
                    if with_output {
                        #[unroll]
                        for t in 0..val_dim {
                            acc[t] = acc[t] * rescale + p * f32::cast_from(values[c * val_dim + t]);
                        }
                    }
                    max = top;
                }
            }
            sync_cube();
            start += cols;
        }
        if active {
            if sum > 0.0_f32 {
                if with_output {
                    let inv = 1.0_f32 / sum;
                    #[unroll]
                    for t in 0..val_dim {
                        out[row * val_dim + t] = E::cast_from(acc[t] * inv);
                    }
                }
                lse[row] = max + sum.ln();
            } else {
                if with_output {
                    #[unroll]
                    for t in 0..val_dim {
                        out[row * val_dim + t] = E::new(0.0_f32);
                    }
                }
                lse[row] = NO_KEY;
            }
        }
        bh += CUBE_COUNT_Y as usize;
    }
}

/// dQ, a cube per block of queries as in the forward pass; `stats` holds (log-sum-exp, D) per
/// query.
#[cube(launch, address_type = "dynamic")]
fn dq_kernel<E: Float>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    grad_out: &Tensor<E>,
    stats: &Tensor<f32>,
    valid: &Tensor<f32>,
    dq: &mut Tensor<E>,
    #[comptime] head_dim: usize,
    #[comptime] val_dim: usize,
    #[comptime] masked: bool,
    #[comptime] rows: usize,
    #[comptime] cols: usize,
    #[define(E)] _dtype: ElemType,
) {
    let seq_q = q.shape(2);
    let seq_k = k.shape(2);
    let batch_heads = q.shape(0) * q.shape(1);
    let i = CUBE_POS_X as usize * rows + UNIT_POS as usize;
    let active = i < seq_q;
    let mut keys = Shared::<[E]>::new_slice(cols * head_dim);
    let mut values = Shared::<[E]>::new_slice(cols * val_dim);
    let mut seen = Shared::<[f32]>::new_slice(cols);
    let mut bh = CUBE_POS_Y as usize;
    while bh < batch_heads {
        let b = bh / q.shape(1);
        let row = bh * seq_q + i;
        let query = row_of::<E>(q, row, active, head_dim);
        let grad = row_of::<E>(grad_out, row, active, val_dim);
        let mut acc = zeroed(head_dim);
        let mut lse = f32::new(NO_KEY);
        let mut d = 0.0_f32;
        if active {
            lse = stats[row * 2];
            d = stats[row * 2 + 1];
        }
        let mut start = 0usize;
        while start < seq_k {
            stage_rows::<E>(k, &mut keys, bh * seq_k, start, seq_k, head_dim, cols);
            stage_rows::<E>(v, &mut values, bh * seq_k, start, seq_k, val_dim, cols);
            stage_visibility(valid, &mut seen, b * seq_k, start, seq_k, masked, cols);
            sync_cube();
            for c in 0..cols {
                if seen[c] > 0.5_f32 {
                    let mut s = 0.0_f32;
                    #[unroll]
                    for t in 0..head_dim {
                        s += query[t] * f32::cast_from(keys[c * head_dim + t]);
                    }
                    let p = (s - lse).exp();
                    let mut dp = 0.0_f32;
                    #[unroll]
                    for t in 0..val_dim {
                        dp += grad[t] * f32::cast_from(values[c * val_dim + t]);
                    }
                    let ds = p * (dp - d);
                    #[unroll]
                    for t in 0..head_dim {
                        acc[t] += ds * f32::cast_from(keys[c * head_dim + t]);
                    }
                }
            }
            sync_cube();
            start += cols;
        }
        if active {
            #[unroll]
            for t in 0..head_dim {
                dq[row * head_dim + t] = E::cast_from(acc[t]);
            }
        }
        bh += CUBE_COUNT_Y as usize;
    }
}

/// dK and dV, a cube per block of `rows` keys and tiles of `cols` queries. `side` holds the
/// (log-sum-exp, D) of every query, then the keys' validity [B, Lk] (wgpu allows 8 storage
/// buffers a kernel, metadata included).
#[cube(launch, address_type = "dynamic")]
fn dkv_kernel<E: Float>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    grad_out: &Tensor<E>,
    side: &Tensor<f32>,
    dk: &mut Tensor<E>,
    dv: &mut Tensor<E>,
    #[comptime] head_dim: usize,
    #[comptime] val_dim: usize,
    #[comptime] masked: bool,
    #[comptime] rows: usize,
    #[comptime] cols: usize,
    #[define(E)] _dtype: ElemType,
) {
    let seq_q = q.shape(2);
    let seq_k = k.shape(2);
    let batch_heads = q.shape(0) * q.shape(1);
    let j = CUBE_POS_X as usize * rows + UNIT_POS as usize;
    let active = j < seq_k;
    let threads = CUBE_DIM as usize;
    let validity = q.shape(0) * q.shape(1) * seq_q * 2;
    let mut queries = Shared::<[E]>::new_slice(cols * head_dim);
    let mut grads_out = Shared::<[E]>::new_slice(cols * val_dim);
    let mut tile_lse = Shared::<[f32]>::new_slice(cols);
    let mut tile_d = Shared::<[f32]>::new_slice(cols);
    let mut bh = CUBE_POS_Y as usize;
    while bh < batch_heads {
        let b = bh / q.shape(1);
        let key_row = bh * seq_k + j;
        let key = row_of::<E>(k, key_row, active, head_dim);
        let value = row_of::<E>(v, key_row, active, val_dim);
        let mut acc_k = zeroed(head_dim);
        let mut acc_v = zeroed(val_dim);
        let mut seen = false;
        if active {
            seen = true;
            if masked {
                seen = side[validity + b * seq_k + j] > 0.5_f32;
            }
        }
        let mut start = 0usize;
        while start < seq_q {
            stage_rows::<E>(q, &mut queries, bh * seq_q, start, seq_q, head_dim, cols);
            stage_rows::<E>(grad_out, &mut grads_out, bh * seq_q, start, seq_q, val_dim, cols);
            // A row past the last query gets NO_KEY, so its weight is 0.
            let mut c = UNIT_POS as usize;
            while c < cols {
                let r = bh * seq_q + start + c;
                let mut lse = f32::new(NO_KEY);
                let mut d = 0.0_f32;
                if start + c < seq_q {
                    lse = side[r * 2];
                    d = side[r * 2 + 1];
                }
                tile_lse[c] = lse;
                tile_d[c] = d;
                c += threads;
            }
            sync_cube();
            if seen {
                for c in 0..cols {
                    let mut s = 0.0_f32;
                    #[unroll]
                    for t in 0..head_dim {
                        s += key[t] * f32::cast_from(queries[c * head_dim + t]);
                    }
                    let p = (s - tile_lse[c]).exp();
                    let mut dp = 0.0_f32;
                    #[unroll]
                    for t in 0..val_dim {
                        let g = f32::cast_from(grads_out[c * val_dim + t]);
                        dp += value[t] * g;
                        acc_v[t] += p * g;
                    }
                    let ds = p * (dp - tile_d[c]);
                    #[unroll]
                    for t in 0..head_dim {
                        acc_k[t] += ds * f32::cast_from(queries[c * head_dim + t]);
                    }
                }
            }
            sync_cube();
            start += cols;
        }
        if active {
            #[unroll]
            for t in 0..head_dim {
                dk[key_row * head_dim + t] = E::cast_from(acc_k[t]);
            }
            #[unroll]
            for t in 0..val_dim {
                dv[key_row * val_dim + t] = E::cast_from(acc_v[t]);
            }
        }
        bh += CUBE_COUNT_Y as usize;
    }
}

/// The per-key validity [B, Lk] (1.0 seen, 0.0 masked) of a [B, 1, 1, Lk] mask of hidden keys;
/// None for another mask shape (then the tensor-operation form runs).
pub fn key_validity(hidden: BoolTensor<Cube>) -> Option<CubeTensor> {
    let shape = hidden.meta.shape().clone();
    if shape.num_dims() != 4 || shape[1] != 1 || shape[2] != 1 {
        return None;
    }
    let seen = Cube::bool_not(hidden);
    let valid = Cube::bool_into_float(seen, FloatDType::F32);
    Some(into_contiguous(Cube::float_reshape(valid, [shape[0], shape[3]].into())))
}

/// Whether these kernels take q, k and v: all f32, or all f16 on a device with f16 arithmetic.
pub fn takes(q: &CubeTensor, k: &CubeTensor, v: &CubeTensor) -> bool {
    let same = q.dtype == k.dtype && k.dtype == v.dtype;
    let f16 = || q.client.properties().supports_type(half::f16::elem_type_native());
    same && (q.dtype == DType::F32 || (q.dtype == DType::F16 && f16()))
}

struct Problem {
    q: CubeTensor,
    k: CubeTensor,
    v: CubeTensor,
    /// A one-element placeholder when no key is masked.
    valid: CubeTensor,
    masked: bool,
    head_dim: usize,
    val_dim: usize,
    /// The blocks as this device can run them.
    tiles: GpuTiles,
    /// q's, k's and v's type, and so the output's and the gradients': f32, or f16 (computed in
    /// f32 all the same).
    dtype: DType,
}

impl Problem {
    fn new(
        q: FloatTensor<Cube>,
        k: FloatTensor<Cube>,
        v: FloatTensor<Cube>,
        valid: Option<CubeTensor>,
        tiles: GpuTiles,
    ) -> Self {
        let (q, k, v) = (into_contiguous(q), into_contiguous(k), into_contiguous(v));
        let head_dim = q.meta.shape()[3];
        let val_dim = v.meta.shape()[3];
        let masked = valid.is_some();
        let valid = valid.unwrap_or_else(|| empty_f32(&q, [1]));
        let dtype = q.dtype;
        let tiles = device_tiles(&q, tiles, (head_dim + val_dim) * dtype.size());
        Problem { q, k, v, valid, masked, head_dim, val_dim, tiles, dtype }
    }

    /// An uninitialised tensor of the inputs' type.
    fn empty(&self, shape: [usize; 4]) -> CubeTensor {
        empty_device_dtype(self.q.client.clone(), self.q.device.clone(), shape.into(), self.dtype)
    }

    /// The kernels' element type.
    fn elem(&self) -> ElemType {
        match self.dtype {
            DType::F16 => half::f16::elem_type_native(),
            _ => f32::elem_type_native(),
        }
    }

    /// A cube per block of `len` rows (queries or keys) and per batch entry x head.
    fn launch_size(&self, len: usize) -> (CubeCount, CubeDim) {
        let [b, h, _, _] = self.q.meta.shape().dims();
        let rows = self.tiles.rows;
        let most = self.q.client.properties().hardware.max_cube_count;
        let blocks = len.div_ceil(rows as usize) as u32;
        let batch_heads = ((b * h) as u32).min(most.1);
        (CubeCount::Static(blocks, batch_heads, 1), CubeDim::new_1d(rows))
    }

    fn rows(&self) -> usize {
        self.tiles.rows as usize
    }

    fn cols(&self) -> usize {
        self.tiles.cols as usize
    }
}

/// `tiles` within the device's threads per cube and shared memory: a tile of `cols` rows of
/// `row_bytes` and two f32 statistics per row (the dK/dV kernel's, the largest).
fn device_tiles(like: &CubeTensor, tiles: GpuTiles, row_bytes: usize) -> GpuTiles {
    let hardware = &like.client.properties().hardware;
    let rows = tiles.rows.min(hardware.max_units_per_cube).max(1);
    let fits = hardware.max_shared_memory_size / (row_bytes + 2 * size_of::<f32>());
    let cols = (tiles.cols as usize).min(fits).max(1) as u32;
    GpuTiles { rows, cols }
}

/// `softmax(q k^T) v` with keys hidden where `valid` is 0 (see the module documentation).
pub fn attention(
    q: FloatTensor<Cube>,
    k: FloatTensor<Cube>,
    v: FloatTensor<Cube>,
    valid: Option<CubeTensor>,
    tiles: GpuTiles,
) -> FloatTensor<Cube> {
    let p = Problem::new(q, k, v, valid, tiles);
    let [b, h, lq, _] = p.q.meta.shape().dims();
    let out = p.empty([b, h, lq, p.val_dim]);
    if out.meta.shape().num_elements() == 0 {
        return out;
    }
    let lse = empty_f32(&p.q, [b, h, lq]);
    let (count, dim) = p.launch_size(lq);
    let address = address_type(&[&p.q, &p.k, &p.v, &out]);
    forward_kernel::launch(
        &p.q.client,
        count,
        dim,
        address,
        p.q.clone().into_tensor_arg(),
        p.k.clone().into_tensor_arg(),
        p.v.clone().into_tensor_arg(),
        p.valid.clone().into_tensor_arg(),
        out.clone().into_tensor_arg(),
        lse.into_tensor_arg(),
        p.head_dim,
        p.val_dim,
        p.masked,
        true,
        p.rows(),
        p.cols(),
        p.elem(),
    );
    out
}

/// The gradients of q, k and v, recomputing the weights per block of queries and of keys.
pub fn gradients(
    q: FloatTensor<Cube>,
    k: FloatTensor<Cube>,
    v: FloatTensor<Cube>,
    out: FloatTensor<Cube>,
    grad_out: FloatTensor<Cube>,
    valid: Option<CubeTensor>,
    tiles: GpuTiles,
) -> [FloatTensor<Cube>; 3] {
    let p = Problem::new(q, k, v, valid, tiles);
    let [b, h, lq, _] = p.q.meta.shape().dims();
    let lk = p.k.meta.shape()[2];
    let (hd, vd) = (p.head_dim, p.val_dim);
    if b * h == 0 || lq == 0 || lk == 0 {
        let dtype = if p.dtype == DType::F16 { FloatDType::F16 } else { FloatDType::F32 };
        let zeros = |shape: [usize; 4]| Cube::float_zeros(shape.into(), &p.q.device, dtype);
        return [zeros([b, h, lq, hd]), zeros([b, h, lk, hd]), zeros([b, h, lk, vd])];
    }
    let grad_out = into_contiguous(grad_out);
    let dq = p.empty([b, h, lq, hd]);
    let dk = p.empty([b, h, lk, hd]);
    let dv = p.empty([b, h, lk, vd]);
    let lse = empty_f32(&p.q, [b, h, lq, 1]);
    let (query_blocks, dim) = p.launch_size(lq);
    // The forward kernel again, writing only each query's log-sum-exp (v and the output are
    // bound but not read or written).
    forward_kernel::launch(
        &p.q.client,
        query_blocks.clone(),
        dim,
        address_type(&[&p.q, &p.k]),
        p.q.clone().into_tensor_arg(),
        p.k.clone().into_tensor_arg(),
        p.v.clone().into_tensor_arg(),
        p.valid.clone().into_tensor_arg(),
        p.empty([1, 1, 1, 1]).into_tensor_arg(),
        lse.clone().into_tensor_arg(),
        hd,
        vd,
        p.masked,
        false,
        p.rows(),
        p.cols(),
        p.elem(),
    );
    // D in f32 whatever the inputs' type (the statistics are f32).
    let in_f32 = |t: CubeTensor| if t.dtype == DType::F32 { t } else { Cube::float_cast(t, FloatDType::F32) };
    let d = Cube::float_sum_dim(Cube::float_mul(in_f32(grad_out.clone()), in_f32(out)), 3);
    let stats = into_contiguous(Cube::float_cat(vec![lse, d], 3));
    let address = address_type(&[&p.q, &p.k, &p.v, &grad_out]);
    dq_kernel::launch(
        &p.q.client,
        query_blocks,
        dim,
        address,
        p.q.clone().into_tensor_arg(),
        p.k.clone().into_tensor_arg(),
        p.v.clone().into_tensor_arg(),
        grad_out.clone().into_tensor_arg(),
        stats.clone().into_tensor_arg(),
        p.valid.clone().into_tensor_arg(),
        dq.clone().into_tensor_arg(),
        hd,
        vd,
        p.masked,
        p.rows(),
        p.cols(),
        p.elem(),
    );
    let (key_blocks, dim) = p.launch_size(lk);
    let flat = |t: CubeTensor| {
        let len = t.meta.shape().num_elements();
        Cube::float_reshape(t, [len].into())
    };
    let side = into_contiguous(Cube::float_cat(vec![flat(stats), flat(p.valid.clone())], 0));
    dkv_kernel::launch(
        &p.q.client,
        key_blocks,
        dim,
        address,
        p.q.clone().into_tensor_arg(),
        p.k.clone().into_tensor_arg(),
        p.v.clone().into_tensor_arg(),
        grad_out.into_tensor_arg(),
        side.into_tensor_arg(),
        dk.clone().into_tensor_arg(),
        dv.clone().into_tensor_arg(),
        hd,
        vd,
        p.masked,
        p.rows(),
        p.cols(),
        p.elem(),
    );
    [dq, dk, dv]
}
