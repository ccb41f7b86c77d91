//! The local encoder: one MLP per token set (focal, other agents, traffic lights, map) whose
//! first layer takes the continuous features plus embeddings of the class indices (the compact
//! form of MODEL.md's one-hot inputs), then learned positional embeddings.

use burn::module::Param;
use burn::nn::{Embedding, EmbeddingConfig, Initializer, Linear, LinearConfig};
use burn::prelude::*;

use scenemotion_samples::layout::{AGENT_FEATURES, GEO_FEATURES};

use super::input::Inputs;
use crate::ops::dense::{dense, with_weights};
use crate::{Compute, ModelConfig};

/// Agent types: vehicle, pedestrian, cyclist.
pub const AGENT_TYPES: usize = 3;
/// Traffic-light states: unknown, stop, caution, go, flashing.
pub const LIGHT_STATES: usize = 5;
/// Polyline classes (MODEL.md's order, freeway to crosswalk).
pub const MAP_CLASSES: usize = 11;

/// input -> hidden -> hidden -> hidden with ReLU after every layer. The first layer is a
/// linear map of the continuous features plus one embedding row per class of each index (a
/// one-hot block times its weights), so its parameters equal a linear layer on the one-hot input.
#[derive(Module, Debug)]
pub struct TokenMlp {
    pub input: Linear,
    /// Class of the token (agent type, light state, polyline class).
    pub class: Embedding,
    /// Position of the token in its set (history step or node index).
    pub position: Embedding,
    pub hidden1: Linear,
    pub hidden2: Linear,
    classes: usize,
}

impl TokenMlp {
    /// The first layer starts as the reference's `nn.Linear` on the whole one-hot input: the
    /// continuous weights, both embedding tables and the bias are U(-k, k) with
    /// k = 1 / sqrt(features + classes + positions).
    fn new(features: usize, classes: usize, positions: usize, c: &ModelConfig, device: &Device) -> Self {
        let k = 1.0 / ((features + classes + positions) as f64).sqrt();
        let first = Initializer::Uniform { min: -k, max: k };
        TokenMlp {
            input: LinearConfig::new(features, c.hidden).with_initializer(first.clone()).init(device),
            class: EmbeddingConfig::new(classes, c.hidden).with_initializer(first.clone()).init(device),
            position: EmbeddingConfig::new(positions, c.hidden).with_initializer(first).init(device),
            hidden1: LinearConfig::new(c.hidden, c.hidden).init(device),
            hidden2: LinearConfig::new(c.hidden, c.hidden).init(device),
            classes,
        }
    }

    /// `x`: [N, T, features]; `class`, `position`: [N, T] indices (a class index of
    /// `classes` or more stands for "none" and adds nothing).
    ///
    /// The first layer runs as one product: the features with the indices' one-hot columns
    /// appended, against the input weights stacked over both embedding tables. A few dozen
    /// columns more in the product replace two gathers and three passes over [N, T, H].
    ///
    /// Invalid tokens never get here (the inputs leave them out, see [`crate::TokenSet`]), and
    /// the padding rows are not zeroed: they are masked keys, so they reach no output and get
    /// a gradient of exactly 0.
    pub fn forward(
        &self,
        x: Tensor<3>,
        class: Tensor<2, Int>,
        position: Tensor<2, Int>,
        compute: &Compute,
    ) -> Tensor<3> {
        let [positions, _] = self.position.weight.dims();
        self.encode(x, class, one_hot(position, positions), compute)
    }

    /// `forward` with the positions already as one-hot rows [N, T, positions].
    fn encode(&self, x: Tensor<3>, class: Tensor<2, Int>, position_rows: Tensor<3>, compute: &Compute) -> Tensor<3> {
        let features = Tensor::cat(vec![x, one_hot(class, self.classes), position_rows], 2);
        let weight = Tensor::cat(vec![self.input.weight.val(), self.class.weight.val(), self.position.weight.val()], 0);
        let bias = match &self.input.bias {
            Some(bias) => bias.val(),
            None => Tensor::zeros([weight.dims()[1]], &weight.device()),
        };
        let h = with_weights(features, weight, bias, true, compute);
        dense(&self.hidden2, dense(&self.hidden1, h, true, compute), true, compute)
    }
}

/// [N, T] indices as [N, T, classes] one-hot rows; an index of `classes` or more gives a zero row.
fn one_hot(index: Tensor<2, Int>, classes: usize) -> Tensor<3> {
    let [n, t] = index.dims();
    let all =
        Tensor::<1, Int>::arange(0..classes as i64, &index.device()).reshape([1, 1, classes]).expand([n, t, classes]);
    index.reshape([n, t, 1]).expand([n, t, classes]).equal(all).float()
}

#[derive(Module, Debug)]
pub struct LocalEncoder {
    pub focal: TokenMlp,
    pub other: TokenMlp,
    pub light: TokenMlp,
    pub map: TokenMlp,
    pub focal_position: Param<Tensor<2>>,
    pub other_position: Param<Tensor<2>>,
    pub light_position: Param<Tensor<2>>,
    pub map_position: Param<Tensor<2>>,
}

fn zeros_param(rows: usize, c: &ModelConfig, device: &Device) -> Param<Tensor<2>> {
    Param::from_tensor(Tensor::zeros([rows, c.hidden], device))
}

impl LocalEncoder {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        LocalEncoder {
            focal: TokenMlp::new(AGENT_FEATURES, AGENT_TYPES, c.history, c, device),
            other: TokenMlp::new(AGENT_FEATURES, AGENT_TYPES, c.history, c, device),
            light: TokenMlp::new(GEO_FEATURES, LIGHT_STATES, c.history, c, device),
            map: TokenMlp::new(GEO_FEATURES, MAP_CLASSES, c.nodes, c, device),
            focal_position: zeros_param(c.history, c, device),
            other_position: zeros_param(c.history, c, device),
            light_position: zeros_param(c.history, c, device),
            map_position: zeros_param(c.nodes, c, device),
        }
    }

    /// The view's tokens [N, T, H] (focal | others | lights | map, each set without its invalid
    /// tokens, see [`crate::TokenSet`]) and their validity [N, T].
    pub fn forward(&self, x: &Inputs, compute: &Compute) -> (Tensor<3>, Tensor<2, Bool>) {
        let sets = [
            (&self.focal, &self.focal_position, &x.focal),
            (&self.other, &self.other_position, &x.other),
            (&self.light, &self.light_position, &x.light),
            (&self.map, &self.map_position, &x.map),
        ];
        // Positional embeddings as a product of the positions' one-hot rows (the same rows the
        // MLP's first layer reads) with the table: its gradient is then summed by the dense
        // backward pass, in blocks (a row-by-row gather's backward adds tens of thousands of
        // rows into each table row one after another, and data-parallel ranks, each summing
        // part of them, would drift apart).
        let tokens = sets
            .iter()
            .map(|(mlp, table, set)| {
                let [positions, hidden] = table.dims();
                let position_rows = one_hot(set.position.clone(), positions);
                let encoded = mlp.encode(set.features.clone(), set.class.clone(), position_rows.clone(), compute);
                let no_bias = Tensor::zeros([hidden], &encoded.device());
                encoded + with_weights(position_rows, table.val(), no_bias, false, compute)
            })
            .collect();
        let valid = sets.iter().map(|(_, _, set)| set.valid.clone()).collect();
        (Tensor::cat(tokens, 1), Tensor::cat(valid, 1))
    }
}
