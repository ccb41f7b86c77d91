//! Transformer blocks: masked multi-head attention, the cross-attention layer and the decoder
//! layer (pre-LayerNorm, ReLU feed-forward, dropout, biases on).

use burn::backend::Dispatch;
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::attention::AttentionBackend;

use crate::ModelConfig;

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
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        let linear = || LinearConfig::new(c.hidden, c.hidden).init(device);
        Attention { query: linear(), key: linear(), value: linear(), output: linear(), heads: c.heads }
    }

    /// `q`: [B, Lq, H], `kv`: [B, Lk, H], `key_valid`: [B, Lk] (true where a key may be seen).
    pub fn forward(&self, q: Tensor<3>, kv: Tensor<3>, key_valid: Option<&Tensor<2, Bool>>) -> Tensor<3> {
        let [b, lq, hidden] = q.dims();
        let [_, lk, _] = kv.dims();
        let d = hidden / self.heads;
        let split = |x: Tensor<3>, l: usize| x.reshape([b, l, self.heads, d]).swap_dims(1, 2);
        let q = split(self.query.forward(q), lq);
        let k = split(self.key.forward(kv.clone()), lk);
        let v = split(self.value.forward(kv), lk);
        // 1/sqrt(d) is a power of two for the model's head sizes, so scaling q first is exact.
        let q = q.div_scalar((d as f32).sqrt());
        let (q, k, v) = (q.into_dispatch(), k.into_dispatch(), v.into_dispatch());
        let context = Tensor::<4>::from_dispatch(match key_valid {
            Some(valid) => {
                let hidden_keys = valid.clone().bool_not().reshape([b, 1, 1, lk]).into_dispatch();
                <Dispatch as AttentionBackend>::masked_attention(q, k, v, hidden_keys)
            }
            None => <Dispatch as AttentionBackend>::unmasked_attention(q, k, v),
        });
        let context = context.swap_dims(1, 2).reshape([b, lq, hidden]);
        let out = self.output.forward(context);
        match key_valid {
            // Zero the output of a query whose keys are all masked.
            Some(valid) => out * valid.clone().any_dim(1).float().reshape([b, 1, 1]),
            None => out,
        }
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

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.fc2.forward(relu(self.fc1.forward(x)))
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
        let norm = || LayerNormConfig::new(c.hidden).init(device);
        CrossLayer {
            norm1: norm(),
            norm_kv: norm(),
            attention: Attention::new(c, device),
            norm2: norm(),
            feed_forward: FeedForward::new(c, device),
            dropout: DropoutConfig::new(c.dropout).init(),
        }
    }

    pub fn forward(&self, s: Tensor<3>, ctx: Tensor<3>, key_valid: Option<&Tensor<2, Bool>>) -> Tensor<3> {
        let attended = self.attention.forward(self.norm1.forward(s.clone()), self.norm_kv.forward(ctx), key_valid);
        let s = s + self.dropout.forward(attended);
        let fed = self.feed_forward.forward(self.norm2.forward(s.clone()));
        s + self.dropout.forward(fed)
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
            norm_self: LayerNormConfig::new(c.hidden).init(device),
            self_attention: Attention::new(c, device),
            cross: CrossLayer::new(c, device),
            dropout: DropoutConfig::new(c.dropout).init(),
        }
    }

    pub fn forward(&self, s: Tensor<3>, ctx: Tensor<3>, key_valid: Option<&Tensor<2, Bool>>) -> Tensor<3> {
        let normed = self.norm_self.forward(s.clone());
        let s = s + self.dropout.forward(self.self_attention.forward(normed.clone(), normed, None));
        self.cross.forward(s, ctx, key_valid)
    }
}
