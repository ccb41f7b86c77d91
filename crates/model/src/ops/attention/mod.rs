//! Scaled dot-product attention as one backend operation, so that the CPU backend runs it fused
//! (scores are never written out whole) and training keeps no score tensors between the forward
//! and the backward pass.
//!
//! burn's autodiff decomposes attention into matmul, mask, softmax and matmul and keeps each of
//! their [views, heads, queries, keys] outputs until the backward pass: for the reduction decoder
//! that is 55 MB per tensor and layer for one scene. Here the forward pass keeps only its inputs
//! and output, and the backward pass recomputes the attention weights once.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::ops::{AttentionModuleOptions, ModuleOps};
use burn::backend::tensor::{BoolTensor, FloatTensor};
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn_flex::FlexTensor;

use crate::compute::Compute;

mod cpu;
#[cfg(feature = "wgpu")]
mod gpu;
mod tiles;

pub use tiles::{GpuTiles, GpuTilesError};

/// `softmax(q k^T) v` per batch and head: `q` [B, h, Lq, d] (already scaled), `k` [B, h, Lk, d],
/// `v` [B, h, Lk, dv]; `hidden` (broadcast to [B, h, Lq, Lk]) is true where a key is masked. A
/// query whose keys are all masked outputs 0 and passes no gradient back. `compute` gives the
/// GPU kernels' tiles and the CPU kernels' product count.
#[backend_extension(Flex, Autodiff, Cube: cfg(feature = "wgpu"))]
pub trait AttentionBackend: Backend {
    fn masked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        hidden: BoolTensor<Self>,
        _compute: Compute,
    ) -> FloatTensor<Self> {
        composed_attention::<Self>(q, k, v, hidden)
    }

    /// The same with every key visible.
    fn unmasked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        _compute: Compute,
    ) -> FloatTensor<Self> {
        composed_unmasked::<Self>(q, k, v)
    }
}

/// Unmasked attention out of tensor operations.
fn composed_unmasked<B: Backend>(q: FloatTensor<B>, k: FloatTensor<B>, v: FloatTensor<B>) -> FloatTensor<B> {
    B::float_matmul(attention_weights::<B>(q, k, None), v)
}

/// Masked attention out of tensor operations.
fn composed_attention<B: Backend>(
    q: FloatTensor<B>,
    k: FloatTensor<B>,
    v: FloatTensor<B>,
    hidden: BoolTensor<B>,
) -> FloatTensor<B> {
    let out = B::float_matmul(attention_weights::<B>(q, k, Some(hidden.clone())), v);
    B::float_mul(out, seen_queries::<B>(hidden))
}

/// `softmax(q k^T)` with masked keys at a large negative value (a row with every key masked
/// stays finite; its output and gradient are zeroed by the callers).
fn attention_weights<B: Backend>(
    q: FloatTensor<B>,
    k: FloatTensor<B>,
    hidden: Option<BoolTensor<B>>,
) -> FloatTensor<B> {
    let scores = B::float_matmul(q, B::float_transpose(k));
    let scores = match hidden {
        Some(hidden) => B::float_mask_fill(scores, hidden, (-1.0e30f32).into()),
        None => scores,
    };
    B::softmax(scores, 3)
}

/// 1 for a query that sees at least one key, 0 otherwise: [B, 1 or h, Lq or 1, 1].
fn seen_queries<B: Backend>(hidden: BoolTensor<B>) -> FloatTensor<B> {
    let seen = B::bool_any_dim(B::bool_not(hidden), 3);
    let dtype = burn::tensor::FloatDType::F32;
    B::bool_into_float(seen, dtype)
}

/// Our kernel (`cpu`) where the mask is per key, flex's own otherwise.
impl AttentionBackend for Flex {
    fn masked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        hidden: BoolTensor<Self>,
        compute: Compute,
    ) -> FloatTensor<Self> {
        let keys = hidden_keys(&hidden);
        let count = compute.product_count.as_ref();
        match keys.as_deref().and_then(|keys| cpu::attention(&q, &k, &v, Some(keys), count)) {
            Some(out) => out,
            None => <Self as ModuleOps<Self>>::attention(q, k, v, Some(hidden), None, UNSCALED),
        }
    }

    fn unmasked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        compute: Compute,
    ) -> FloatTensor<Self> {
        match cpu::attention(&q, &k, &v, None, compute.product_count.as_ref()) {
            Some(out) => out,
            None => <Self as ModuleOps<Self>>::attention(q, k, v, None, None, UNSCALED),
        }
    }
}

/// A [B, 1, 1, Lk] mask as B x Lk bytes; None for other shapes.
fn hidden_keys(hidden: &FlexTensor) -> Option<Vec<u8>> {
    let layout = hidden.layout();
    let shape = layout.shape();
    if shape.num_dims() != 4 || shape[1] != 1 || shape[2] != 1 {
        return None;
    }
    let bytes = hidden.bytes();
    let (batch, keys) = (shape[0], shape[3]);
    Some((0..batch * keys).map(|i| bytes[layout.index(&[i / keys, 0, 0, i % keys])]).collect())
}

/// The callers scale q.
const UNSCALED: AttentionModuleOptions = AttentionModuleOptions { scale: Some(1.0), softcap: None, is_causal: false };

/// Our kernels (`gpu`) where the mask is per key and the inputs are f32 or f16, tensor
/// operations otherwise.
#[cfg(feature = "wgpu")]
impl AttentionBackend for burn::backend::Cube {
    fn masked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        hidden: BoolTensor<Self>,
        compute: Compute,
    ) -> FloatTensor<Self> {
        match gpu::takes(&q, &k, &v).then(|| gpu::key_validity(hidden.clone())).flatten() {
            Some(valid) => gpu::attention(q, k, v, Some(valid), compute.attention_tiles),
            None => composed_attention::<Self>(q, k, v, hidden),
        }
    }

    fn unmasked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        compute: Compute,
    ) -> FloatTensor<Self> {
        match gpu::takes(&q, &k, &v) {
            true => gpu::attention(q, k, v, None, compute.attention_tiles),
            false => composed_unmasked::<Self>(q, k, v),
        }
    }
}

/// The gradients of q, k and v of an attention given its inputs, output and the output's
/// gradient, computing as the forward pass did; by default out of tensor operations.
pub trait AttentionGradients: Backend {
    fn attention_gradients(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        out: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        hidden: Option<BoolTensor<Self>>,
        _compute: &Compute,
    ) -> [FloatTensor<Self>; 3] {
        composed_gradients::<Self>(q, k, v, out, grad_out, hidden)
    }
}

/// The weights recomputed once; d scores = P * (dP - rowsum(dO * O)), with dP = dO v^T.
fn composed_gradients<B: Backend>(
    q: FloatTensor<B>,
    k: FloatTensor<B>,
    v: FloatTensor<B>,
    out: FloatTensor<B>,
    grad_out: FloatTensor<B>,
    hidden: Option<BoolTensor<B>>,
) -> [FloatTensor<B>; 3] {
    let grad_out = match &hidden {
        Some(hidden) => B::float_mul(grad_out, seen_queries::<B>(hidden.clone())),
        None => grad_out,
    };
    let weights = attention_weights::<B>(q.clone(), k.clone(), hidden);
    let grad_v = B::float_matmul(B::float_transpose(weights.clone()), grad_out.clone());
    let grad_weights = B::float_matmul(grad_out.clone(), B::float_transpose(v));
    let row_dot = B::float_sum_dim(B::float_mul(grad_out, out), 3);
    let grad_scores = B::float_mul(weights, B::float_sub(grad_weights, row_dot));
    let grad_q = B::float_matmul(grad_scores.clone(), k);
    let grad_k = B::float_matmul(B::float_transpose(grad_scores), q);
    [grad_q, grad_k, grad_v]
}

/// Our kernel: block by block in cache, never a whole [heads, queries, keys] tensor.
impl AttentionGradients for Flex {
    fn attention_gradients(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        out: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        hidden: Option<BoolTensor<Self>>,
        compute: &Compute,
    ) -> [FloatTensor<Self>; 3] {
        let keys = match &hidden {
            Some(hidden) => hidden_keys(hidden).map(Some),
            None => Some(None),
        };
        let count = compute.product_count.as_ref();
        let fused = keys.and_then(|keys| cpu::attention_gradients(&q, &k, &v, &out, &grad_out, keys.as_deref(), count));
        match fused {
            Some(grads) => grads,
            None => composed_gradients::<Self>(q, k, v, out, grad_out, hidden),
        }
    }
}

#[cfg(feature = "wgpu")]
impl AttentionGradients for burn::backend::Cube {
    fn attention_gradients(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        out: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        hidden: Option<BoolTensor<Self>>,
        compute: &Compute,
    ) -> [FloatTensor<Self>; 3] {
        if !gpu::takes(&q, &k, &v) {
            return composed_gradients::<Self>(q, k, v, out, grad_out, hidden);
        }
        let tiles = compute.attention_tiles;
        match hidden {
            None => gpu::gradients(q, k, v, out, grad_out, None, tiles),
            Some(hidden) => match gpu::key_validity(hidden.clone()) {
                Some(valid) => gpu::gradients(q, k, v, out, grad_out, Some(valid), tiles),
                None => composed_gradients::<Self>(q, k, v, out, grad_out, Some(hidden)),
            },
        }
    }
}

#[derive(Debug)]
struct AttentionGradient;

impl<B: Backend + AttentionGradients> Backward<B, 3> for AttentionGradient {
    /// q, k, v, the output, the mask and how the forward pass computed.
    type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, Option<BoolTensor<B>>, Compute);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (q, k, v, out, hidden, compute) = ops.state;
        let grad_out = grads.consume::<B>(&ops.node);
        let gradients = B::attention_gradients(q, k, v, out, grad_out, hidden, &compute);
        for (node, grad) in ops.parents.into_iter().zip(gradients) {
            if let Some(node) = node {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

impl<B: Backend + AttentionBackend + AttentionGradients, C: CheckpointStrategy> AttentionBackend for Autodiff<B, C> {
    fn masked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        hidden: BoolTensor<Self>,
        compute: Compute,
    ) -> FloatTensor<Self> {
        tracked_attention::<B, C>(q, k, v, Some(hidden), compute)
    }

    fn unmasked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        compute: Compute,
    ) -> FloatTensor<Self> {
        tracked_attention::<B, C>(q, k, v, None, compute)
    }
}

fn tracked_attention<B: Backend + AttentionBackend + AttentionGradients, C: CheckpointStrategy>(
    q: FloatTensor<Autodiff<B, C>>,
    k: FloatTensor<Autodiff<B, C>>,
    v: FloatTensor<Autodiff<B, C>>,
    hidden: Option<BoolTensor<B>>,
    compute: Compute,
) -> FloatTensor<Autodiff<B, C>> {
    let forward = |q, k, v, hidden: Option<BoolTensor<B>>, compute| match hidden {
        Some(hidden) => B::masked_attention(q, k, v, hidden, compute),
        None => B::unmasked_attention(q, k, v, compute),
    };
    match AttentionGradient.prepare::<C>([q.node(), k.node(), v.node()]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let (q, k, v) = (q.into_primitive(), k.into_primitive(), v.into_primitive());
            let out = forward(q.clone(), k.clone(), v.clone(), hidden.clone(), compute.clone());
            prep.finish((q, k, v, out.clone(), hidden, compute), out)
        }
        OpsKind::UnTracked(prep) => {
            prep.finish(forward(q.into_primitive(), k.into_primitive(), v.into_primitive(), hidden, compute))
        }
    }
}
