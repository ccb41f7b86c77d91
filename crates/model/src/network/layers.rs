//! Transformer blocks: masked multi-head attention, the cross-attention layer and the decoder
//! layer (pre-LayerNorm, ReLU feed-forward, dropout, biases on), and the context a stack of
//! them reads.

use burn::backend::Dispatch;
use burn::nn::{Dropout, DropoutConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;

use crate::ops::attention::AttentionBackend;
use crate::ops::dense::{dense, with_weights};
use crate::ops::dropout::dropout;
use crate::ops::norm::normalise;
use crate::precision::{operand, result};
use crate::{Compute, ModelConfig};

/// Multi-head attention with separate Q, K and V projections. Keys can be masked; a query
/// whose keys are all masked outputs 0.
#[derive(Module, Debug)]
pub struct Attention {
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    pub output: Linear,
    heads: usize,
}

impl Attention {
    /// The reference's initialisation (`nn.MultiheadAttention`'s): the query, key and value
    /// weights are one xavier-uniform [3H, H] matrix, so each is drawn with the fans (H, 3H);
    /// the output weights are xavier-uniform over (H, H); every bias starts at zero.
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        let h = c.hidden;
        let linear = |fan_out: usize| Linear {
            weight: Initializer::XavierUniform { gain: 1.0 }.init_with([h, h], Some(h), Some(fan_out), device),
            bias: Some(Initializer::Zeros.init([h], device)),
        };
        Attention { query: linear(3 * h), key: linear(3 * h), value: linear(3 * h), output: linear(h), heads: c.heads }
    }

    /// `q`: [B, Lq, H], `kv`: [B, Lk, H], `key_valid`: [B, Lk] (true where a key may be seen).
    pub fn forward(
        &self,
        q: Tensor<3>,
        kv: Tensor<3>,
        key_valid: Option<&Tensor<2, Bool>>,
        compute: &Compute,
    ) -> Tensor<3> {
        let mask = key_valid.map(|valid| KeyMask::new(valid.clone()));
        let (k, v) = (dense(&self.key, kv.clone(), false, compute), dense(&self.value, kv, false, compute));
        self.attend(q, k, v, mask.as_ref(), compute)
    }

    /// The same with keys and values already projected ([B, Lk, H] each).
    pub fn attend(
        &self,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        mask: Option<&KeyMask>,
        compute: &Compute,
    ) -> Tensor<3> {
        let [b, lq, hidden] = q.dims();
        let [_, lk, _] = k.dims();
        let d = hidden / self.heads;
        let split = |x: Tensor<3>, l: usize| x.reshape([b, l, self.heads, d]).swap_dims(1, 2);
        // The scores' 1/sqrt(d) scales the query projection's weights, not every query; exactly
        // so where sqrt(d) is a power of two (the paper's 64-wide heads).
        let scale = 1.0 / (d as f32).sqrt();
        let bias = match &self.query.bias {
            Some(bias) => bias.val().mul_scalar(scale),
            None => Tensor::zeros([hidden], &q.device()),
        };
        let q = split(with_weights(q, self.query.weight.val().mul_scalar(scale), bias, false, compute), lq);
        let precision = compute.precision;
        let (q, k, v) = (operand(precision, q), operand(precision, split(k, lk)), operand(precision, split(v, lk)));
        let (q, k, v) = (q.into_dispatch(), k.into_dispatch(), v.into_dispatch());
        let context = Tensor::<4>::from_dispatch(match mask {
            Some(mask) => {
                let hidden = mask.hidden.clone().into_dispatch();
                <Dispatch as AttentionBackend>::masked_attention(q, k, v, hidden, compute.clone())
            }
            None => <Dispatch as AttentionBackend>::unmasked_attention(q, k, v, compute.clone()),
        });
        let context = result(context).swap_dims(1, 2).reshape([b, lq, hidden]);
        let out = dense(&self.output, context, false, compute);
        match mask {
            // Zero the output of a query whose keys are all masked.
            Some(mask) => out * mask.seen.clone(),
            None => out,
        }
    }
}

/// Which keys a batch entry may see, in the forms attention uses: hidden keys [B, 1, 1, Lk] and
/// 1 or 0 per entry for "sees at least one key" [B, 1, 1]. Built once per context, not per layer.
pub struct KeyMask {
    hidden: Tensor<4, Bool>,
    seen: Tensor<3>,
}

impl KeyMask {
    /// `valid`: [B, Lk], true where a key may be seen.
    pub fn new(valid: Tensor<2, Bool>) -> Self {
        let [b, lk] = valid.dims();
        let seen = valid.clone().any_dim(1).float().reshape([b, 1, 1]);
        KeyMask { hidden: valid.bool_not().reshape([b, 1, 1, lk]), seen }
    }
}

#[derive(Module, Debug)]
pub struct FeedForward {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl FeedForward {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        FeedForward {
            fc1: LinearConfig::new(c.hidden, c.feed_forward).init(device),
            fc2: LinearConfig::new(c.feed_forward, c.hidden).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<3>, compute: &Compute) -> Tensor<3> {
        dense(&self.fc2, dense(&self.fc1, x, true, compute), false, compute)
    }
}

/// LayerNorm's epsilon everywhere in the model (PyTorch's default).
const LAYER_NORM_EPSILON: f64 = 1e-5;

/// `norm.forward(x)` as one operation (its backward pass keeps only x).
fn normalised(norm: &LayerNorm, x: Tensor<3>) -> Tensor<3> {
    let gamma = norm.gamma.val();
    let beta = match &norm.beta {
        Some(beta) => beta.val(),
        None => gamma.zeros_like(),
    };
    normalise(x, gamma, beta, LAYER_NORM_EPSILON)
}

fn layer_norm(c: &ModelConfig, device: &Device) -> LayerNorm {
    LayerNormConfig::new(c.hidden).with_epsilon(LAYER_NORM_EPSILON).init(device)
}

/// What every layer of a stack cross-attends to: its tokens layer-normalised once, without gain
/// and bias, and their validity. Each layer's `LN_kv` gain and bias fold into its key and value
/// projections (`LN(x) W + b = norm(x) (gamma W) + (beta W + b)`), so a stack of L layers
/// normalises its context once instead of L times, in the forward and the backward pass.
pub struct Context {
    normalised: Tensor<3>,
    mask: Option<KeyMask>,
}

impl Context {
    /// `tokens`: [B, Lk, H]; `key_valid`: [B, Lk], None when every key may be seen.
    pub fn new(tokens: Tensor<3>, key_valid: Option<Tensor<2, Bool>>) -> Self {
        let [_, _, hidden] = tokens.dims();
        let device = tokens.device();
        let normalised =
            normalise(tokens, Tensor::ones([hidden], &device), Tensor::zeros([hidden], &device), LAYER_NORM_EPSILON);
        Context { normalised, mask: key_valid.map(KeyMask::new) }
    }

    /// `norm.forward(tokens)` then `linear`, as one projection of the normalised tokens.
    fn project(&self, norm: &LayerNorm, linear: &Linear, compute: &Compute) -> Tensor<3> {
        let weight = linear.weight.val();
        let [inputs, outputs] = weight.dims();
        let gamma = norm.gamma.val();
        let mut bias = match &norm.beta {
            Some(beta) => beta.val().reshape([1, inputs]).matmul(weight.clone()).reshape([outputs]),
            None => Tensor::zeros([outputs], &weight.device()),
        };
        if let Some(linear_bias) = &linear.bias {
            bias = bias + linear_bias.val();
        }
        let folded = weight * gamma.reshape([inputs, 1]);
        with_weights(self.normalised.clone(), folded, bias, false, compute)
    }
}

/// `s += Drop(Attn(LN1(s), LN_kv(ctx)))`; `s += Drop(FFN(LN2(s)))`.
#[derive(Module, Debug)]
pub struct CrossLayer {
    pub norm1: LayerNorm,
    pub norm_kv: LayerNorm,
    pub attention: Attention,
    pub norm2: LayerNorm,
    pub feed_forward: FeedForward,
    dropout: Dropout,
}

impl CrossLayer {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        CrossLayer {
            norm1: layer_norm(c, device),
            norm_kv: layer_norm(c, device),
            attention: Attention::new(c, device),
            norm2: layer_norm(c, device),
            feed_forward: FeedForward::new(c, device),
            dropout: DropoutConfig::new(c.dropout).init(),
        }
    }

    pub fn forward(&self, s: Tensor<3>, ctx: &Context, compute: &Compute) -> Tensor<3> {
        let keys = ctx.project(&self.norm_kv, &self.attention.key, compute);
        let values = ctx.project(&self.norm_kv, &self.attention.value, compute);
        let query = normalised(&self.norm1, s.clone());
        let attended = self.attention.attend(query, keys, values, ctx.mask.as_ref(), compute);
        let s = s + dropout(&self.dropout, attended);
        let fed = self.feed_forward.forward(normalised(&self.norm2, s.clone()), compute);
        s + dropout(&self.dropout, fed)
    }
}

/// Self-attention first, then a cross-attention layer.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    pub norm_self: LayerNorm,
    pub self_attention: Attention,
    pub cross: CrossLayer,
    dropout: Dropout,
}

impl DecoderLayer {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        DecoderLayer {
            norm_self: layer_norm(c, device),
            self_attention: Attention::new(c, device),
            cross: CrossLayer::new(c, device),
            dropout: DropoutConfig::new(c.dropout).init(),
        }
    }

    pub fn forward(&self, s: Tensor<3>, ctx: &Context, compute: &Compute) -> Tensor<3> {
        let normed = normalised(&self.norm_self, s.clone());
        let s = s + dropout(&self.dropout, self.self_attention.forward(normed.clone(), normed, None, compute));
        self.cross.forward(s, ctx, compute)
    }
}
