//! The model's shape rules, masking, rearrangement and loss on cases with known answers.

use burn::module::Param;
use burn::prelude::*;
use burn::tensor::Distribution;
use scenemotion_model::network::input::Targets;
use scenemotion_model::network::layers::{Attention, Context, CrossLayer};
use scenemotion_model::network::loss::{Winner, loss, winners};
use scenemotion_model::summary::Summary;
use scenemotion_model::{Compute, ModelConfig, Output, SceneMotion};

fn device() -> Device {
    Device::flex()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn the_default_configuration_has_the_papers_parameter_count() {
    let model = SceneMotion::new(&ModelConfig::default(), &device());
    let s = Summary::of(&model);
    assert_eq!(s.local_encoder, 569_856);
    assert_eq!(s.reference_tokens, 2_048);
    assert_eq!(s.reduction_decoder, 4_248_576);
    assert_eq!(s.latent_context, 4_741_632);
    assert_eq!(s.motion_decoder_layers_and_anchors, 8_433_152);
    assert_eq!(s.motion_heads, 994_193);
    assert_eq!(s.motion_decoder, 9_427_345);
    assert_eq!(s.total, 18_989_457);
}

#[test]
fn a_query_whose_keys_are_all_masked_outputs_zero() {
    let c = ModelConfig::tiny();
    let attention = Attention::new(&c, &device());
    let q = Tensor::<3>::random([2, 3, c.hidden], burn::tensor::Distribution::Default, &device());
    let kv = Tensor::<3>::random([2, 5, c.hidden], burn::tensor::Distribution::Default, &device());
    let valid = Tensor::<2, Bool>::from_data(
        TensorData::new(vec![false, false, false, false, false, true, true, false, false, false], [2, 5]),
        &device(),
    );
    let out = values(attention.forward(q, kv, Some(&valid), &Compute::default()));
    let per_batch = 3 * c.hidden;
    assert!(out[..per_batch].iter().all(|&v| v == 0.0), "all keys masked: zeros");
    assert!(out[per_batch..].iter().any(|&v| v != 0.0));
    assert!(out.iter().all(|v| v.is_finite()));
}

#[test]
fn padded_keys_do_not_change_the_output_of_valid_queries() {
    let c = ModelConfig::tiny();
    let d = device();
    let attention = Attention::new(&c, &d);
    let q = Tensor::<3>::random([1, 4, c.hidden], burn::tensor::Distribution::Default, &d);
    let kv = Tensor::<3>::random([1, 3, c.hidden], burn::tensor::Distribution::Default, &d);
    let garbage = Tensor::<3>::random([1, 2, c.hidden], burn::tensor::Distribution::Uniform(-100.0, 100.0), &d);
    let padded = Tensor::cat(vec![kv.clone(), garbage], 1);
    let valid = Tensor::<2, Bool>::from_data(TensorData::new(vec![true, true, true, false, false], [1, 5]), &d);
    let all = Tensor::<2, Bool>::from_data(TensorData::new(vec![true; 3], [1, 3]), &d);
    let a = values(attention.forward(q.clone(), padded, Some(&valid), &Compute::default()));
    let b = values(attention.forward(q, kv, Some(&all), &Compute::default()));
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-5, "{x} != {y}");
    }
}

#[test]
fn a_layer_reading_a_shared_context_equals_layer_norm_then_projection() {
    let c = ModelConfig::tiny();
    let d = device();
    let random = |shape: [usize; 1]| Param::from_tensor(Tensor::<1>::random(shape, Distribution::Normal(0.0, 1.0), &d));
    let mut layer = CrossLayer::new(&c, &d);
    layer.norm_kv.gamma = random([c.hidden]);
    layer.norm_kv.beta = Some(random([c.hidden]));
    let s = Tensor::<3>::random([2, 3, c.hidden], Distribution::Normal(0.0, 1.0), &d);
    let ctx = Tensor::<3>::random([2, 7, c.hidden], Distribution::Normal(3.0, 2.0), &d);
    let valid = Tensor::<3>::random([2, 7, 1], Distribution::Uniform(0.0, 1.0), &d).lower_elem(0.7).reshape([2, 7]);

    let got = values(layer.forward(s.clone(), &Context::new(ctx.clone(), Some(valid.clone())), &Compute::default()));
    // The layer as MODEL.md writes it (dropout is inactive without autodiff).
    let (query, keys) = (layer.norm1.forward(s.clone()), layer.norm_kv.forward(ctx));
    let attended = layer.attention.forward(query, keys, Some(&valid), &Compute::default());
    let s = s + attended;
    let want = values(s.clone() + layer.feed_forward.forward(layer.norm2.forward(s), &Compute::default()));
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() <= 1e-5 * scale, "{g} != {w}");
    }
}

#[test]
fn a_token_mlps_first_layer_adds_the_embedding_rows_of_its_indices() {
    let c = ModelConfig::tiny();
    let d = device();
    let encoder = scenemotion_model::network::encoder::LocalEncoder::new(&c, &d);
    let mlp = &encoder.map;
    let (n, t, classes) = (2, 5, 11);
    let x = Tensor::<3>::random([n, t, 7], Distribution::Normal(0.0, 1.0), &d);
    // Index 11 is "no class": it adds nothing.
    let class = Tensor::<2, Int>::from_ints([[0, 3, 10, 11, 5], [11, 1, 2, 7, 9]], &d);
    let position = Tensor::<2, Int>::from_ints([[0, 1, 2, 3, 4], [4, 3, 2, 1, 0]], &d);

    let got = values(mlp.forward(x.clone(), class.clone(), position.clone(), &Compute::default()));
    // MODEL.md's form: a linear layer of the continuous features plus one embedding row per index.
    let known = class.clone().lower_elem(classes as i64).float().reshape([n, t, 1]);
    let class_rows = mlp.class.forward(class.clamp_max(classes as i64 - 1)) * known;
    let h = burn::tensor::activation::relu(mlp.input.forward(x) + class_rows + mlp.position.forward(position));
    let h = burn::tensor::activation::relu(mlp.hidden1.forward(h));
    let h = burn::tensor::activation::relu(mlp.hidden2.forward(h));
    let want = values(h);
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(scale > 0.0);
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() <= 1e-5 * scale, "{g} != {w}");
    }
}

#[test]
fn views_rearrange_to_scenes_agent_major_and_back() {
    let (scenes, agents, tokens, hidden) = (2, 3, 4, 2);
    let data: Vec<f32> = (0..scenes * agents * tokens * hidden).map(|v| v as f32).collect();
    let views = Tensor::<3>::from_data(TensorData::new(data.clone(), [scenes * agents, tokens, hidden]), &device());
    let scene = views.clone().reshape([scenes, agents * tokens, hidden]);
    let s = values(scene.clone());
    // Token t of agent a in scene k sits at place a * tokens + t of scene k.
    for k in 0..scenes {
        for a in 0..agents {
            for t in 0..tokens {
                let view_index = ((k * agents + a) * tokens + t) * hidden;
                let scene_index = (k * agents * tokens + a * tokens + t) * hidden;
                assert_eq!(s[scene_index], data[view_index]);
            }
        }
    }
    assert_eq!(values(scene.reshape([scenes * agents, tokens, hidden])), data);
}

/// Outputs for `n` views of `k` modes and `f` steps from (mu_x, mu_y, sigma_x, sigma_y, c) per
/// (view, mode), the same at every step.
fn output(n: usize, k: usize, f: usize, modes: &[[f32; 5]], logits: Vec<f32>) -> Output {
    let mut data = Vec::new();
    for m in modes {
        for _ in 0..f {
            data.extend_from_slice(m);
        }
    }
    Output {
        trajectories: Tensor::from_data(TensorData::new(data, [n, k, f, 5]), &device()),
        logits: Tensor::from_data(TensorData::new(logits, [n, k]), &device()),
    }
}

fn targets(scenes: usize, gt: &[[f32; 2]], f: usize, valid: Vec<bool>, roles: Vec<bool>) -> Targets {
    let n = gt.len();
    let target: Vec<f32> = gt.iter().flat_map(|p| (0..f).flat_map(move |_| *p)).collect();
    Targets {
        scenes,
        target: Tensor::from_data(TensorData::new(target, [n, f, 2]), &device()),
        target_valid: Tensor::from_data(TensorData::new(valid, [n, f]), &device()),
        has_role: Tensor::from_data(TensorData::new(roles, [n]), &device()),
    }
}

#[test]
fn nll_matches_the_closed_form_of_the_cholesky_gaussian() {
    // sigma_x = 2, sigma_y = 0.5, c = 1; ground truth (2, 3) from the mean (0, 0):
    // z1 = 2 / 2 = 1, z2 = (3 - 1 * 1) / 0.5 = 4; nll = log 2pi + ln 2 + ln 0.5 + (1 + 16) / 2.
    let out = output(1, 2, 1, &[[0.0, 0.0, 2.0, 0.5, 1.0], [50.0, 50.0, 1.0, 1.0, 0.0]], vec![0.0, 0.0]);
    let t = targets(1, &[[2.0, 3.0]], 1, vec![true], vec![true]);
    let parts = loss(&out, &t, Winner::Marginal);
    let nll = values(parts.nll)[0];
    let expected = (2.0 * std::f32::consts::PI).ln() + 8.5;
    assert!((nll - expected).abs() < 1e-5, "{nll} vs {expected}");
    let ce = values(parts.ce)[0];
    assert!((ce - 2f32.ln()).abs() < 1e-6, "equal logits over 2 modes: ln 2");
    // Invalid steps and agents without a role add nothing.
    let t = targets(1, &[[2.0, 3.0]], 1, vec![false], vec![true]);
    assert_eq!(values(loss(&out, &t, Winner::Marginal).total)[0], 0.0);
}

#[test]
fn joint_and_marginal_pick_their_winners_differently() {
    // Agent A is 1 m from mode 0 and 10 m from mode 1; agent B 5 m and 1 m.
    let modes =
        [[1.0, 0.0, 1.0, 1.0, 0.0], [10.0, 0.0, 1.0, 1.0, 0.0], [5.0, 0.0, 1.0, 1.0, 0.0], [1.0, 0.0, 1.0, 1.0, 0.0]];
    let out = output(2, 2, 3, &modes, vec![0.0; 4]);
    let t = targets(1, &[[0.0, 0.0], [0.0, 0.0]], 3, vec![true; 6], vec![true, true]);
    let ints = |w: Tensor<2, Int>| w.into_data().iter::<i64>().collect::<Vec<i64>>();
    assert_eq!(ints(winners(&out, &t, Winner::Marginal)), vec![0, 1]);
    // Summed over the scene: mode 0 costs 6 m a step, mode 1 11 m: both agents take mode 0.
    assert_eq!(ints(winners(&out, &t, Winner::Joint)), vec![0, 0]);
}

#[test]
fn weights_survive_records_and_safetensors_round_trips() {
    use scenemotion_model::weights::*;
    let c = ModelConfig::tiny();
    let d = device();
    d.seed(11);
    let model = SceneMotion::new(&c, &d);
    let dir = tempfile::tempdir().unwrap();
    let flat = |m: &SceneMotion| values(m.pred.fc3.weight.val().reshape([-1]));
    for (name, save, load) in [
        (
            "model.bpk",
            save_record as fn(&SceneMotion, &std::path::Path) -> _,
            load_record as fn(&mut SceneMotion, &std::path::Path) -> _,
        ),
        ("model.safetensors", export_safetensors, import_safetensors),
    ] {
        let path = dir.path().join(name);
        save(&model, &path).unwrap();
        let mut other = SceneMotion::new(&c, &d);
        assert_ne!(flat(&other), flat(&model));
        load(&mut other, &path).unwrap();
        assert_eq!(flat(&other), flat(&model), "{name}");
        assert_eq!(values(other.red_tokens.val().reshape([-1])), values(model.red_tokens.val().reshape([-1])));
    }
    // The safetensors header names tensors by module path, linear weights as [out, in].
    let bytes = std::fs::read(dir.path().join("model.safetensors")).unwrap();
    let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + len]).unwrap();
    assert_eq!(header["encoder.focal.input.weight"]["shape"], serde_json::json!([c.hidden, 12]));
    assert_eq!(header["pred.fc3.weight"]["shape"], serde_json::json!([c.future * 5, c.head_hidden]));
    assert!(header.get("reduction.0.self_attention.query.bias").is_some());
    assert!(header.get("red_tokens").is_some() && header.get("anchors").is_some());
}
