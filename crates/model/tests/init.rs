//! A fresh default model starts where the reference's PyTorch model starts: every parameter
//! group's scale against the formula of the reference's initialisation
//! (KIT-MRT/future-motion on KIT-MRT/hptr).

use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;
use scenemotion_model::network::layers::{Attention, CrossLayer, DecoderLayer};
use scenemotion_model::{ModelConfig, SceneMotion};

/// The values of a group of tensors, pooled.
#[derive(Default)]
struct Group(Vec<f64>);

impl Group {
    fn add<const D: usize>(&mut self, p: &Param<Tensor<D>>) -> &mut Self {
        self.0.extend(p.val().into_data().iter::<f32>().map(f64::from));
        self
    }

    fn std(&self) -> f64 {
        let n = self.0.len() as f64;
        let mean = self.0.iter().sum::<f64>() / n;
        (self.0.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt()
    }

    /// The sample standard deviation is within four of its own standard errors of `expected`
    /// (at most about 7 % for the smallest group, under 2 % for 256-wide layers).
    fn assert_std(&self, name: &str, expected: f64) {
        let std = self.std();
        let tolerance = 4.0 * (0.5 / self.0.len() as f64).sqrt();
        assert!(
            (std / expected - 1.0).abs() < tolerance,
            "{name}: std {std:.5}, the reference's {expected:.5} (tolerance {:.1} %, {} values)",
            100.0 * tolerance,
            self.0.len()
        );
    }

    fn assert_all(&self, name: &str, value: f64) {
        assert!(self.0.iter().all(|&v| v == value), "{name}: every value should be {value}");
    }
}

/// torch's `nn.Linear` default: weight and bias U(-k, k) with k = 1 / sqrt(fan_in).
fn linear_std(fan_in: usize) -> f64 {
    1.0 / (3.0 * fan_in as f64).sqrt()
}

/// Xavier-uniform over (fan_in, fan_out): U(-a, a), a = sqrt(6 / (fan_in + fan_out)).
fn xavier_uniform_std(fan_in: usize, fan_out: usize) -> f64 {
    (2.0 / (fan_in + fan_out) as f64).sqrt()
}

fn attention_layers(model: &SceneMotion) -> Vec<&Attention> {
    let decoders = model.reduction.iter().chain(&model.motion);
    let crosses: Vec<&CrossLayer> = decoders.clone().map(|d: &DecoderLayer| &d.cross).chain(&model.context).collect();
    decoders.map(|d| &d.self_attention).chain(crosses.into_iter().map(|c| &c.attention)).collect()
}

fn linears<'a>(layers: impl IntoIterator<Item = &'a Linear>, weights: &mut Group, biases: &mut Group) {
    for l in layers {
        weights.add(&l.weight);
        biases.add(l.bias.as_ref().expect("biases are on"));
    }
}

#[test]
fn every_parameter_group_starts_at_the_reference_scale() {
    let c = ModelConfig::default();
    let model = SceneMotion::new(&c, &Device::flex());
    let h = c.hidden;

    let mut red = Group::default();
    red.add(&model.red_tokens).assert_std("RED tokens", 5.0 * (2.0 / (h * (c.red_tokens + 1)) as f64).sqrt());
    let mut anchors = Group::default();
    anchors.add(&model.anchors).assert_std("motion anchors", 5.0 * (2.0 / (h * (c.modes + 1)) as f64).sqrt());

    // The encoder's first layers: one nn.Linear over the whole one-hot input (26, 26, 23, 38).
    let e = &model.encoder;
    for (name, mlp, width) in [
        ("focal", &e.focal, 12 + 3 + c.history),
        ("other", &e.other, 12 + 3 + c.history),
        ("light", &e.light, 7 + 5 + c.history),
        ("map", &e.map, 7 + 11 + c.nodes),
    ] {
        let expected = linear_std(width);
        Group::default().add(&mlp.input.weight).assert_std(&format!("{name} continuous columns"), expected);
        Group::default().add(&mlp.class.weight).assert_std(&format!("{name} class columns"), expected);
        Group::default().add(&mlp.position.weight).assert_std(&format!("{name} position columns"), expected);
        let mut bias = Group::default();
        bias.add(mlp.input.bias.as_ref().unwrap()).assert_std(&format!("{name} first bias"), expected);
        let (mut weights, mut biases) = (Group::default(), Group::default());
        linears([&mlp.hidden1, &mlp.hidden2], &mut weights, &mut biases);
        weights.assert_std(&format!("{name} hidden weights"), linear_std(h));
        biases.assert_std(&format!("{name} hidden biases"), linear_std(h));
    }
    let mut positions = Group::default();
    for table in [&e.focal_position, &e.other_position, &e.light_position, &e.map_position] {
        positions.add(table);
    }
    positions.assert_all("positional tables", 0.0);

    let layers = attention_layers(&model);
    assert_eq!(layers.len(), 2 * c.reduction_layers + 2 * c.motion_layers + c.context_layers);
    let (mut qkv, mut out, mut biases) = (Group::default(), Group::default(), Group::default());
    for a in &layers {
        for l in [&a.query, &a.key, &a.value] {
            qkv.add(&l.weight);
        }
        out.add(&a.output.weight);
        for l in [&a.query, &a.key, &a.value, &a.output] {
            biases.add(l.bias.as_ref().unwrap());
        }
    }
    qkv.assert_std("attention query/key/value weights", xavier_uniform_std(h, 3 * h));
    out.assert_std("attention output weights", xavier_uniform_std(h, h));
    biases.assert_all("attention biases", 0.0);

    let crosses: Vec<&CrossLayer> =
        model.reduction.iter().chain(&model.motion).map(|d| &d.cross).chain(&model.context).collect();
    let (mut fc1, mut fc1_bias) = (Group::default(), Group::default());
    let (mut fc2, mut fc2_bias) = (Group::default(), Group::default());
    for x in &crosses {
        linears([&x.feed_forward.fc1], &mut fc1, &mut fc1_bias);
        linears([&x.feed_forward.fc2], &mut fc2, &mut fc2_bias);
    }
    fc1.assert_std("feed-forward fc1 weights", linear_std(h));
    fc1_bias.assert_std("feed-forward fc1 biases", linear_std(h));
    fc2.assert_std("feed-forward fc2 weights", linear_std(c.feed_forward));
    fc2_bias.assert_std("feed-forward fc2 biases", linear_std(c.feed_forward));

    let (mut gains, mut shifts) = (Group::default(), Group::default());
    let decoders = model.reduction.iter().chain(&model.motion);
    let norms = decoders.map(|d| &d.norm_self).chain(crosses.iter().flat_map(|x| [&x.norm1, &x.norm_kv, &x.norm2]));
    for n in norms {
        gains.add(&n.gamma);
        shifts.add(n.beta.as_ref().unwrap());
    }
    gains.assert_all("layer-norm gains", 1.0);
    shifts.assert_all("layer-norm biases", 0.0);

    for (name, layer, fan_in) in [("ref_pos", &model.ref_pos, 2), ("ref_rot", &model.ref_rot, 4)] {
        let (mut w, mut b) = (Group::default(), Group::default());
        linears([layer], &mut w, &mut b);
        w.assert_std(&format!("{name} weights"), linear_std(fan_in));
    }

    for (name, head) in [("pred", &model.pred), ("conf", &model.conf)] {
        for (layer, fan_in) in [(&head.fc1, h), (&head.fc2, c.head_hidden), (&head.fc3, c.head_hidden)] {
            let (mut w, mut b) = (Group::default(), Group::default());
            linears([layer], &mut w, &mut b);
            w.assert_std(&format!("{name} head weights (fan-in {fan_in})"), linear_std(fan_in));
        }
    }
}
