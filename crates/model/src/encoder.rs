//! The local encoder: one MLP per token set (focal, other agents, traffic lights, map) whose
//! first layer takes the continuous features plus embeddings of the class indices (the compact
//! form of MODEL.md's one-hot inputs), then learned positional embeddings.

use burn::module::Param;
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::prelude::*;

use crate::ModelConfig;
use crate::dense::{dense, with_weights};
use crate::input::Inputs;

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
    fn new(features: usize, classes: usize, positions: usize, c: &ModelConfig, device: &Device) -> Self {
        TokenMlp {
            input: LinearConfig::new(features, c.hidden).init(device),
            class: EmbeddingConfig::new(classes, c.hidden).init(device),
            position: EmbeddingConfig::new(positions, c.hidden).init(device),
            hidden1: LinearConfig::new(c.hidden, c.hidden).init(device),
            hidden2: LinearConfig::new(c.hidden, c.hidden).init(device),
            classes,
        }
    }

    /// `x`: [N, T, features]; `class`, `position`: [N, T] indices (a class index of
    /// `classes` or more stands for "none" and adds nothing); `valid`: [N, T].
    ///
    /// The first layer runs as one product: the features with the indices' one-hot columns
    /// appended, against the input weights stacked over both embedding tables. A few dozen
    /// columns more in the product replace two gathers and three passes over [N, T, H].
    pub fn forward(
        &self,
        x: Tensor<3>,
        class: Tensor<2, Int>,
        position: Tensor<2, Int>,
        valid: &Tensor<2, Bool>,
    ) -> Tensor<3> {
        let [n, t, _] = x.dims();
        let [positions, _] = self.position.weight.dims();
        let features = Tensor::cat(vec![x, one_hot(class, self.classes), one_hot(position, positions)], 2);
        let weight = Tensor::cat(vec![self.input.weight.val(), self.class.weight.val(), self.position.weight.val()], 0);
        let bias = match &self.input.bias {
            Some(bias) => bias.val(),
            None => Tensor::zeros([weight.dims()[1]], &weight.device()),
        };
        let h = with_weights(features, weight, bias, true);
        let h = dense(&self.hidden2, dense(&self.hidden1, h, true), true);
        h * valid.clone().float().reshape([n, t, 1])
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

/// Index tensor [n, t] whose value at (i, j) is `f(j)`.
fn positions(n: usize, t: usize, f: impl Fn(usize) -> usize, device: &Device) -> Tensor<2, Int> {
    let row: Vec<i64> = (0..t).map(|j| f(j) as i64).collect();
    Tensor::<1, Int>::from_data(TensorData::new(row, [t]), device).reshape([1, t]).repeat_dim(0, n)
}

impl LocalEncoder {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        LocalEncoder {
            focal: TokenMlp::new(12, 3, c.history, c, device),
            other: TokenMlp::new(12, 3, c.history, c, device),
            light: TokenMlp::new(7, 5, c.history, c, device),
            map: TokenMlp::new(7, 11, c.nodes, c, device),
            focal_position: zeros_param(c.history, c, device),
            other_position: zeros_param(c.history, c, device),
            light_position: zeros_param(c.history, c, device),
            map_position: zeros_param(c.nodes, c, device),
        }
    }

    /// The view's tokens [N, 3363, H] (focal | others | lights | map) and their validity.
    pub fn forward(&self, x: &Inputs, c: &ModelConfig) -> (Tensor<3>, Tensor<2, Bool>) {
        let n = x.views;
        let device = x.focal_cont.device();
        let (h, o, l, p, k) = (c.history, c.others, c.lights, c.polylines, c.nodes);
        // Class indices per token: agent types repeat over steps, polyline classes over nodes.
        let focal_class = x.focal_type.clone().reshape([n, 1]).repeat_dim(1, h);
        let other_class = x.other_type.clone().reshape([n, o, 1]).repeat_dim(2, h).reshape([n, o * h]);
        let map_class = x.map_class.clone().reshape([n, p, 1]).repeat_dim(2, k).reshape([n, p * k]);
        let focal =
            self.focal.forward(x.focal_cont.clone(), focal_class, positions(n, h, |j| j, &device), &x.focal_valid);
        let other = self.other.forward(
            x.other_cont.clone(),
            other_class,
            positions(n, o * h, |j| j % h, &device),
            &x.other_valid,
        );
        let light = self.light.forward(
            x.light_cont.clone(),
            x.light_state.clone(),
            positions(n, h * l, |j| j / l, &device),
            &x.light_valid,
        );
        let map =
            self.map.forward(x.map_cont.clone(), map_class, positions(n, p * k, |j| j % k, &device), &x.map_valid);
        let hidden = c.hidden;
        let add_position =
            |tokens: Tensor<3>, table: &Param<Tensor<2>>, groups: usize, per_group: usize, step_major: bool| {
                let table = table.val();
                let pos = if step_major {
                    // lights: [step, light] order, one embedding per step
                    table.reshape([per_group, 1, hidden]).repeat_dim(1, groups).reshape([1, per_group * groups, hidden])
                } else {
                    table.reshape([1, per_group, hidden]).repeat_dim(0, groups).reshape([1, groups * per_group, hidden])
                };
                tokens + pos
            };
        let focal = add_position(focal, &self.focal_position, 1, h, false);
        let other = add_position(other, &self.other_position, o, h, false);
        let light = add_position(light, &self.light_position, l, h, true);
        let map = add_position(map, &self.map_position, p, k, false);
        let tokens = Tensor::cat(vec![focal, other, light, map], 1);
        let valid = Tensor::cat(
            vec![x.focal_valid.clone(), x.other_valid.clone(), x.light_valid.clone(), x.map_valid.clone()],
            1,
        );
        (tokens, valid)
    }
}
