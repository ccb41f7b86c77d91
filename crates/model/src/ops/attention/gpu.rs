//! Attention on the GPU backend (CubeCL on wgpu), fused: the scores are never written out. The
//! forward pass keeps a running maximum and sum per query (an online softmax) while it sweeps
//! the keys; the backward pass gets the per-query log-sum-exp from the same kernel run without
//! its output, then recomputes the weights from q, k, that and `D = rowsum(dO * O)`, in three
//! kernels that need no atomics:
//! dQ with a thread per query, dK and dV with a thread per key (wgpu allows 8 storage buffers a
//! kernel, metadata included, so dK and dV are apart).
//!
//! Keys are masked by a per-key validity (1 or 0) of each batch entry; a query that sees no key
//! gets the log-sum-exp `NO_KEY`, so its weights are exactly 0: its output is 0 and it passes
//! no gradient back, as on the CPU. Inputs are made contiguous [B, h, L, d] first; one thread
//! holds a query's (or key's) vectors in registers, which suits this model's heads of 64.
//! The loops over a head's width are unrolled at compile time: registers, not memory, and no
//! loop counter (Mesa's software Vulkan also stops an invocation after 65,535 loop iterations
//! in all, which a 64-wide loop per key reaches at 500 keys).

use burn::backend::Cube;
use burn::backend::ops::{BoolTensorOps, FloatTensorOps};
use burn::backend::tensor::{BoolTensor, FloatTensor};
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::{CubeDim, prelude::*};

use crate::kernels::gpu_tensors::{address_type, elementwise_launch, empty_f32};

/// The log-sum-exp of a query with no visible key: exp(s - NO_KEY) is 0 for every score.
const NO_KEY: f32 = 3.0e38;

#[cube(launch, address_type = "dynamic")]
fn forward_kernel<E: Float>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    valid: &Tensor<E>,
    out: &mut Tensor<E>,
    lse: &mut Tensor<E>,
    #[comptime] head_dim: usize,
    #[comptime] val_dim: usize,
    #[comptime] masked: bool,
    #[comptime] with_output: bool,
    #[define(E)] _dtype: ElemType,
) {
    let row = ABSOLUTE_POS;
    if row >= lse.len() {
        terminate!();
    }
    let seq_q = q.shape(2);
    let seq_k = k.shape(2);
    let heads = q.shape(1);
    let bh = row / seq_q;
    let b = bh / heads;
    let q_base = row * head_dim;
    let mut query = Array::new(head_dim);
    #[unroll]
    for t in 0..head_dim {
        query[t] = q[q_base + t];
    }
    let mut acc = Array::new(val_dim);
    #[unroll]
    for t in 0..val_dim {
        acc[t] = E::new(0.0_f32);
    }
    let mut max = E::new(-1.0e30_f32);
    let mut sum = E::new(0.0_f32);
    for j in 0..seq_k {
        let seen = !masked || valid[b * seq_k + j] > E::new(0.5_f32);
        if seen {
            let k_base = (bh * seq_k + j) * head_dim;
            let mut s = E::new(0.0_f32);
            #[unroll]
            for t in 0..head_dim {
                s += query[t] * k[k_base + t];
            }
            let top = max.max(s);
            let rescale = (max - top).exp();
            let p = (s - top).exp();
            sum = sum * rescale + p;
            if with_output {
                let v_base = (bh * seq_k + j) * val_dim;
                #[unroll]
                for t in 0..val_dim {
                    acc[t] = acc[t] * rescale + p * v[v_base + t];
                }
            }
            max = top;
        }
    }
    let o_base = row * val_dim;
    if sum > E::new(0.0_f32) {
        if with_output {
            let inv = E::new(1.0_f32) / sum;
            #[unroll]
            for t in 0..val_dim {
                out[o_base + t] = acc[t] * inv;
            }
        }
        lse[row] = max + sum.ln();
    } else {
        if with_output {
            #[unroll]
            for t in 0..val_dim {
                out[o_base + t] = E::new(0.0_f32);
            }
        }
        lse[row] = E::new(NO_KEY);
    }
}

/// `stats` holds (log-sum-exp, D) per query.
#[cube(launch, address_type = "dynamic")]
fn dq_kernel<E: Float>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    grad_out: &Tensor<E>,
    stats: &Tensor<E>,
    valid: &Tensor<E>,
    dq: &mut Tensor<E>,
    #[comptime] head_dim: usize,
    #[comptime] val_dim: usize,
    #[comptime] masked: bool,
    #[define(E)] _dtype: ElemType,
) {
    let row = ABSOLUTE_POS;
    if row * head_dim >= dq.len() {
        terminate!();
    }
    let seq_q = q.shape(2);
    let seq_k = k.shape(2);
    let bh = row / seq_q;
    let b = bh / q.shape(1);
    let lse = stats[row * 2];
    let d = stats[row * 2 + 1];
    let q_base = row * head_dim;
    let o_base = row * val_dim;
    let mut acc = Array::new(head_dim);
    #[unroll]
    for t in 0..head_dim {
        acc[t] = E::new(0.0_f32);
    }
    for j in 0..seq_k {
        let seen = !masked || valid[b * seq_k + j] > E::new(0.5_f32);
        if seen {
            let k_base = (bh * seq_k + j) * head_dim;
            let v_base = (bh * seq_k + j) * val_dim;
            let mut s = E::new(0.0_f32);
            #[unroll]
            for t in 0..head_dim {
                s += q[q_base + t] * k[k_base + t];
            }
            let p = (s - lse).exp();
            let mut dp = E::new(0.0_f32);
            #[unroll]
            for t in 0..val_dim {
                dp += grad_out[o_base + t] * v[v_base + t];
            }
            let ds = p * (dp - d);
            #[unroll]
            for t in 0..head_dim {
                acc[t] += ds * k[k_base + t];
            }
        }
    }
    #[unroll]
    for t in 0..head_dim {
        dq[q_base + t] = acc[t];
    }
}

#[cube(launch, address_type = "dynamic")]
fn dk_kernel<E: Float>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    v: &Tensor<E>,
    grad_out: &Tensor<E>,
    stats: &Tensor<E>,
    valid: &Tensor<E>,
    dk: &mut Tensor<E>,
    #[comptime] head_dim: usize,
    #[comptime] val_dim: usize,
    #[comptime] masked: bool,
    #[define(E)] _dtype: ElemType,
) {
    let row = ABSOLUTE_POS;
    if row * head_dim >= dk.len() {
        terminate!();
    }
    let seq_q = q.shape(2);
    let seq_k = k.shape(2);
    let j = row % seq_k;
    let bh = row / seq_k;
    let b = bh / q.shape(1);
    let k_base = row * head_dim;
    let v_base = row * val_dim;
    let mut acc = Array::new(head_dim);
    #[unroll]
    for t in 0..head_dim {
        acc[t] = E::new(0.0_f32);
    }
    let seen = !masked || valid[b * seq_k + j] > E::new(0.5_f32);
    if seen {
        for i in 0..seq_q {
            let r = bh * seq_q + i;
            let q_base = r * head_dim;
            let o_base = r * val_dim;
            let mut s = E::new(0.0_f32);
            #[unroll]
            for t in 0..head_dim {
                s += q[q_base + t] * k[k_base + t];
            }
            let p = (s - stats[r * 2]).exp();
            let mut dp = E::new(0.0_f32);
            #[unroll]
            for t in 0..val_dim {
                dp += grad_out[o_base + t] * v[v_base + t];
            }
            let ds = p * (dp - stats[r * 2 + 1]);
            #[unroll]
            for t in 0..head_dim {
                acc[t] += ds * q[q_base + t];
            }
        }
    }
    #[unroll]
    for t in 0..head_dim {
        dk[k_base + t] = acc[t];
    }
}

#[cube(launch, address_type = "dynamic")]
fn dv_kernel<E: Float>(
    q: &Tensor<E>,
    k: &Tensor<E>,
    grad_out: &Tensor<E>,
    stats: &Tensor<E>,
    valid: &Tensor<E>,
    dv: &mut Tensor<E>,
    #[comptime] head_dim: usize,
    #[comptime] val_dim: usize,
    #[comptime] masked: bool,
    #[define(E)] _dtype: ElemType,
) {
    let row = ABSOLUTE_POS;
    if row * val_dim >= dv.len() {
        terminate!();
    }
    let seq_q = q.shape(2);
    let seq_k = k.shape(2);
    let j = row % seq_k;
    let bh = row / seq_k;
    let b = bh / q.shape(1);
    let k_base = row * head_dim;
    let mut acc = Array::new(val_dim);
    #[unroll]
    for t in 0..val_dim {
        acc[t] = E::new(0.0_f32);
    }
    let seen = !masked || valid[b * seq_k + j] > E::new(0.5_f32);
    if seen {
        for i in 0..seq_q {
            let r = bh * seq_q + i;
            let mut s = E::new(0.0_f32);
            #[unroll]
            for t in 0..head_dim {
                s += q[r * head_dim + t] * k[k_base + t];
            }
            let p = (s - stats[r * 2]).exp();
            #[unroll]
            for t in 0..val_dim {
                acc[t] += p * grad_out[r * val_dim + t];
            }
        }
    }
    #[unroll]
    for t in 0..val_dim {
        dv[row * val_dim + t] = acc[t];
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
    let valid = Cube::bool_into_float(seen, burn::tensor::FloatDType::F32);
    Some(into_contiguous(Cube::float_reshape(valid, [shape[0], shape[3]].into())))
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
}

impl Problem {
    fn new(q: FloatTensor<Cube>, k: FloatTensor<Cube>, v: FloatTensor<Cube>, valid: Option<CubeTensor>) -> Self {
        let (q, k, v) = (into_contiguous(q), into_contiguous(k), into_contiguous(v));
        let head_dim = q.meta.shape()[3];
        let val_dim = v.meta.shape()[3];
        let masked = valid.is_some();
        let valid = valid.unwrap_or_else(|| empty_f32(&q, [1]));
        Problem { q, k, v, valid, masked, head_dim, val_dim }
    }

    fn rows(&self, tensor: &CubeTensor) -> usize {
        let s = tensor.meta.shape();
        s[0] * s[1] * s[2]
    }

    fn launch_size(&self, rows: usize) -> (CubeCount, CubeDim) {
        elementwise_launch(&self.q, rows)
    }
}

/// `softmax(q k^T) v` with keys hidden where `valid` is 0 (see the module documentation).
pub fn attention(
    q: FloatTensor<Cube>,
    k: FloatTensor<Cube>,
    v: FloatTensor<Cube>,
    valid: Option<CubeTensor>,
) -> FloatTensor<Cube> {
    let p = Problem::new(q, k, v, valid);
    let [b, h, lq, _] = p.q.meta.shape().dims();
    let out = empty_f32(&p.q, [b, h, lq, p.val_dim]);
    let lse = empty_f32(&p.q, [b, h, lq]);
    let (count, dim) = p.launch_size(p.rows(&p.q));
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
        f32::elem_type_native(),
    );
    out
}

/// The gradients of q, k and v, recomputing the weights per query and key.
pub fn gradients(
    q: FloatTensor<Cube>,
    k: FloatTensor<Cube>,
    v: FloatTensor<Cube>,
    out: FloatTensor<Cube>,
    grad_out: FloatTensor<Cube>,
    valid: Option<CubeTensor>,
) -> [FloatTensor<Cube>; 3] {
    let p = Problem::new(q, k, v, valid);
    let [b, h, lq, _] = p.q.meta.shape().dims();
    let grad_out = into_contiguous(grad_out);
    let lse = empty_f32(&p.q, [b, h, lq, 1]);
    let (count, dim) = p.launch_size(p.rows(&p.q));
    // The forward kernel again, writing only each query's log-sum-exp (v and the output are
    // bound but not read or written).
    forward_kernel::launch(
        &p.q.client,
        count.clone(),
        dim,
        address_type(&[&p.q, &p.k]),
        p.q.clone().into_tensor_arg(),
        p.k.clone().into_tensor_arg(),
        p.v.clone().into_tensor_arg(),
        p.valid.clone().into_tensor_arg(),
        empty_f32(&p.q, [1]).into_tensor_arg(),
        lse.clone().into_tensor_arg(),
        p.head_dim,
        p.val_dim,
        p.masked,
        false,
        f32::elem_type_native(),
    );
    let d = Cube::float_sum_dim(Cube::float_mul(grad_out.clone(), out), 3);
    let stats = into_contiguous(Cube::float_cat(vec![lse, d], 3));
    let dq = empty_f32(&p.q, [b, h, lq, p.head_dim]);
    let address = address_type(&[&p.q, &p.k, &p.v, &grad_out]);
    dq_kernel::launch(
        &p.q.client,
        count,
        dim,
        address,
        p.q.clone().into_tensor_arg(),
        p.k.clone().into_tensor_arg(),
        p.v.clone().into_tensor_arg(),
        grad_out.clone().into_tensor_arg(),
        stats.clone().into_tensor_arg(),
        p.valid.clone().into_tensor_arg(),
        dq.clone().into_tensor_arg(),
        p.head_dim,
        p.val_dim,
        p.masked,
        f32::elem_type_native(),
    );
    let lk = p.k.meta.shape()[2];
    let dk = empty_f32(&p.q, [b, h, lk, p.head_dim]);
    let dv = empty_f32(&p.q, [b, h, lk, p.val_dim]);
    let (count, dim) = p.launch_size(p.rows(&p.k));
    dk_kernel::launch(
        &p.q.client,
        count.clone(),
        dim,
        address,
        p.q.clone().into_tensor_arg(),
        p.k.clone().into_tensor_arg(),
        p.v.clone().into_tensor_arg(),
        grad_out.clone().into_tensor_arg(),
        stats.clone().into_tensor_arg(),
        p.valid.clone().into_tensor_arg(),
        dk.clone().into_tensor_arg(),
        p.head_dim,
        p.val_dim,
        p.masked,
        f32::elem_type_native(),
    );
    dv_kernel::launch(
        &p.q.client,
        count,
        dim,
        address,
        p.q.clone().into_tensor_arg(),
        p.k.clone().into_tensor_arg(),
        grad_out.into_tensor_arg(),
        stats.into_tensor_arg(),
        p.valid.clone().into_tensor_arg(),
        dv.clone().into_tensor_arg(),
        p.head_dim,
        p.val_dim,
        p.masked,
        f32::elem_type_native(),
    );
    [dq, dk, dv]
}
