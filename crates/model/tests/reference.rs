//! Weights of the authors' PyTorch SceneMotion: the fixture written by
//! `tests/fixtures/reference/make_fixture.py` (their model, small, random weights) loads into
//! ours and gives their outputs; the maps between the two name sets are exact both ways.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::pytorch_reader::PytorchReader;
use scenemotion_model::reference::{HostTensor, ReferenceLayout, Tensors, infer_config, unsupported_variants};
use scenemotion_model::weights::{Container, WeightsError, load_named, named_tensors, read_reference};
use scenemotion_model::{Inputs, ModelConfig, SceneMotion, TokenSet};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/reference").join(name)
}

fn fixture_config() -> ModelConfig {
    ModelConfig::from_toml(&std::fs::read_to_string(fixture("model.toml")).unwrap()).unwrap()
}

fn device() -> Device {
    Device::flex()
}

#[test]
fn every_tensor_of_ours_makes_exactly_one_reference_tensor_and_the_count_is_the_papers() {
    for c in [ModelConfig::default(), ModelConfig::tiny(), fixture_config()] {
        let ours = named_tensors(&SceneMotion::new(&c, &device())).unwrap();
        let layout = ReferenceLayout::new(&c);
        let mut used: Vec<(String, Vec<usize>)> = layout.our_shapes();
        used.sort();
        let model: Vec<(String, Vec<usize>)> = ours.iter().map(|(n, t)| (n.clone(), t.shape.clone())).collect();
        assert_eq!(used, model, "every parameter, each once, with its shape");
        let parameters: usize = layout.reference_shapes().values().map(|s| s.iter().product::<usize>()).sum();
        let ours_count: usize = ours.values().map(|t| t.data.len()).sum();
        assert_eq!(parameters, ours_count);
        if c == ModelConfig::default() {
            assert_eq!(parameters, 18_989_457);
        }
    }
}

#[test]
fn ours_to_reference_names_and_back_gives_every_bit() {
    let c = ModelConfig::tiny();
    let ours = named_tensors(&SceneMotion::new(&c, &device())).unwrap();
    let layout = ReferenceLayout::new(&c);
    let reference = layout.to_reference(&ours).unwrap();
    assert!(reference.contains_key("motion_decoder._decoders.0.tf_anchor.layers.0.attn_src.in_proj_weight"));
    assert_eq!(reference["local_encoder.fc_map.fc_layers.0.weight"].shape, vec![c.hidden, 7 + 11 + c.nodes]);
    assert_eq!(layout.from_reference(&reference).unwrap(), ours);
}

#[test]
fn the_reference_state_dict_fits_the_configuration_read_off_its_shapes() {
    let weights = read_reference(&fixture("scene_motion.pt"), None).unwrap();
    assert!(unsupported_variants(&weights.tensors).is_empty());
    assert_eq!(weights.container, Container::StateDict);
    assert_eq!(weights.prefix, "");
    assert!(weights.ignored.is_empty());
    assert_eq!(weights.converted_from, None);
    // The weights fix every size but the heads and the token counts.
    let base = ModelConfig { heads: 2, others: 4, lights: 3, polylines: 6, views_per_scene: 3, ..Default::default() };
    assert_eq!(infer_config(&weights.tensors, &base), Some(fixture_config()));
    // Every reference tensor comes back bit for bit through ours.
    let layout = ReferenceLayout::new(&fixture_config());
    let ours = layout.from_reference(&weights.tensors).unwrap();
    assert_eq!(layout.to_reference(&ours).unwrap(), weights.tensors);
}

#[test]
fn a_lightning_checkpoint_gives_the_same_weights_as_the_state_dict() {
    let state_dict = read_reference(&fixture("scene_motion.pt"), None).unwrap();
    let ckpt = read_reference(&fixture("scene_motion.ckpt"), None).unwrap();
    assert_eq!(ckpt.container, Container::Lightning);
    assert_eq!(ckpt.prefix, "model.");
    assert_eq!(ckpt.ignored, vec!["pre_processing.1.history_step_ohe", "pre_processing.1.pl_node_ohe"]);
    assert!(ckpt.other_state > 0, "the optimizer's moments are in the file, not read");
    assert_eq!(ckpt.tensors, state_dict.tensors);
    // The prefix given by hand, in either spelling.
    for prefix in ["model", "model.", "state_dict.model."] {
        assert_eq!(read_reference(&fixture("scene_motion.ckpt"), Some(prefix)).unwrap().tensors, state_dict.tensors);
    }
    let wrong = read_reference(&fixture("scene_motion.ckpt"), Some("net")).unwrap_err().to_string();
    assert!(wrong.contains("no tensor of the state dict begins with the prefix `net.`"), "{wrong}");
}

#[test]
fn tensors_that_do_not_fit_are_named() {
    let mut tensors = read_reference(&fixture("scene_motion.pt"), None).unwrap().tensors;
    tensors.remove("latent_context_module.layers.0.norm2.bias");
    tensors.insert("motion_decoder._decoders.1.anchors.anchors".into(), HostTensor { shape: vec![1], data: vec![0.0] });
    let ours = ReferenceLayout::new(&fixture_config()).from_reference(&tensors).unwrap_err();
    assert_eq!(ours.missing, vec![("latent_context_module.layers.0.norm2.bias".to_owned(), vec![16])]);
    assert_eq!(ours.extra, vec![("motion_decoder._decoders.1.anchors.anchors".to_owned(), vec![1])]);
    assert!(unsupported_variants(&tensors).iter().any(|v| v.contains("n_decoders > 1")));
    let tiny = ReferenceLayout::new(&ModelConfig::tiny()).from_reference(&tensors).unwrap_err();
    assert!(tiny.wrong_shape.contains(&("to_ref_pos_emb.weight".to_owned(), vec![16, 2], vec![32, 2])));
    // The tiny model has one motion layer, the fixture two.
    assert!(tiny.extra.iter().any(|(n, _)| n.starts_with("motion_decoder._decoders.0.tf_anchor.layers.1.")));
    let message = tiny.to_string();
    assert!(message.contains(&format!("{} of another shape: ", tiny.wrong_shape.len())), "{message}");
    assert!(message.contains(", and "), "long lists are cut: {message}");
}

/// A reference input array of the forward fixture.
fn array(reader: &PytorchReader, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = reader.get(name).unwrap_or_else(|| panic!("{name} in forward.pt"));
    (t.shape().to_vec(), bytemuck::pod_collect_to_vec(&t.read().unwrap()))
}

/// One token set from the reference's [views, tokens, F + C + P] attributes (continuous, class
/// one-hot, position one-hot) and validity: each view's valid tokens in order, then padding.
fn token_set(reader: &PytorchReader, attr: &str, valid: &str, features: usize, classes: usize) -> TokenSet {
    let (shape, values) = array(reader, attr);
    let (_, mask) = array(reader, valid);
    let width = *shape.last().unwrap();
    let views = shape[0] * shape[1];
    let per_view = mask.len() / views;
    let argmax = |row: &[f32]| row.iter().position(|&v| v == 1.0).expect("a one-hot block");
    let kept: Vec<Vec<usize>> =
        (0..views).map(|v| (0..per_view).filter(|j| mask[v * per_view + j] == 1.0).collect()).collect();
    let longest = kept.iter().map(Vec::len).max().unwrap().max(1);
    let (mut f, mut class, mut position, mut ok) = (
        vec![0.0; views * longest * features],
        vec![0i64; views * longest],
        vec![0i64; views * longest],
        vec![false; views * longest],
    );
    for (v, tokens) in kept.iter().enumerate() {
        for (slot, &j) in tokens.iter().enumerate() {
            let row = &values[(v * per_view + j) * width..(v * per_view + j + 1) * width];
            let at = v * longest + slot;
            f[at * features..(at + 1) * features].copy_from_slice(&row[..features]);
            class[at] = argmax(&row[features..features + classes]) as i64;
            position[at] = argmax(&row[features + classes..]) as i64;
            ok[at] = true;
        }
    }
    let d = device();
    TokenSet {
        features: Tensor::from_data(TensorData::new(f, [views, longest, features]), &d),
        class: Tensor::from_data(TensorData::new(class, [views, longest]), &d),
        position: Tensor::from_data(TensorData::new(position, [views, longest]), &d),
        valid: Tensor::from_data(TensorData::new(ok, [views, longest]), &d),
    }
}

#[test]
fn the_imported_reference_model_gives_the_references_outputs() {
    let c = fixture_config();
    let weights = read_reference(&fixture("scene_motion.ckpt"), None).unwrap();
    let mut model = SceneMotion::new(&c, &device());
    let ours: Tensors = ReferenceLayout::new(&c).from_reference(&weights.tensors).unwrap();
    load_named(&mut model, &ours, &fixture("scene_motion.ckpt")).unwrap();

    let reader = PytorchReader::new(fixture("forward.pt")).unwrap();
    let (valid_shape, valid) = array(&reader, "valid");
    let (scenes, views) = (valid_shape[0], valid_shape[0] * valid_shape[1]);
    let d = device();
    let floats = |name: &str, width: usize| -> Tensor<2> {
        Tensor::from_data(TensorData::new(array(&reader, name).1, [views, width]), &d)
    };
    let inputs = Inputs {
        views,
        scenes,
        focal: token_set(&reader, "target_attr", "target_valid", 12, 3),
        other: token_set(&reader, "other_attr", "other_valid", 12, 3),
        light: token_set(&reader, "tl_attr", "tl_valid", 7, 5),
        map: token_set(&reader, "map_attr", "map_valid", 7, 11),
        ref_pos: floats("ref_pos", 2),
        ref_rot: floats("ref_rot", 4),
        view_valid: Tensor::from_data(TensorData::new(valid.iter().map(|&v| v == 1.0).collect(), [views]), &d),
        targets: scenemotion_model::network::input::Targets {
            scenes,
            target: Tensor::zeros([views, c.future, 2], &d),
            target_valid: Tensor::<2, Int>::zeros([views, c.future], &d).bool(),
            has_role: Tensor::<1, Int>::zeros([views], &d).bool(),
        },
    };
    let out = model.forward(&inputs, &c);
    let trajectories: Vec<f32> = out.trajectories.into_data().try_to_vec::<f32>().unwrap();
    let logits: Vec<f32> = out.logits.into_data().try_to_vec::<f32>().unwrap();

    // The reference's heads are raw: its post-processing takes the same exp and clamps ours
    // take in the model, whose outputs are zero for a padded view.
    let (_, pred) = array(&reader, "pred");
    let (_, conf) = array(&reader, "conf");
    let per_view = c.modes * c.future;
    let expected: Vec<f32> = pred
        .chunks_exact(5)
        .enumerate()
        .flat_map(|(i, p)| {
            let view = valid[i / per_view];
            [p[0], p[1], p[2].clamp(-1.609, 5.0).exp(), p[3].clamp(-1.609, 5.0).exp(), p[4].clamp(-5.0, 5.0)]
                .map(|v| v * view)
        })
        .collect();
    for (what, ours, theirs) in [("trajectories", &trajectories, &expected), ("confidence logits", &logits, &conf)] {
        assert_eq!(ours.len(), theirs.len(), "{what}");
        let scale = theirs.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = scenemotion_testkit::largest_difference(what, ours, theirs);
        assert!(scale > 0.1, "{what}: the reference's outputs are not trivial");
        assert!(worst <= 1e-5 * scale, "{what}: largest difference {worst:e} against a scale of {scale}");
        eprintln!("{what}: largest difference {worst:e}, scale {scale}");
    }
    // The padded view's outputs are zero on both sides.
    assert_eq!(valid[views - 1], 0.0);
    assert!(logits[(views - 1) * c.modes..].iter().all(|&v| v == 0.0));
}

#[test]
fn loading_names_what_is_missing_or_extra() {
    let c = ModelConfig::tiny();
    let mut model = SceneMotion::new(&c, &device());
    let mut ours = named_tensors(&model).unwrap();
    ours.remove("anchors");
    ours.insert("anchors_typo".into(), HostTensor { shape: vec![6, 32], data: vec![0.0; 192] });
    let e = load_named(&mut model, &ours, Path::new("x.safetensors")).unwrap_err();
    assert!(matches!(e, WeightsError::Mismatch { .. }));
    let message = e.to_string();
    assert!(message.starts_with("x.safetensors: "), "{message}");
    assert!(message.contains("1 missing: anchors [6, 32]"), "{message}");
    assert!(message.contains("1 not part of the model: anchors_typo [6, 32]"), "{message}");
}

#[test]
fn half_precision_weights_are_read_as_f32() {
    let theirs = read_reference(&fixture("scene_motion.pt"), None).unwrap().tensors;
    let bf16: Vec<(String, Vec<usize>, Vec<u8>)> = theirs
        .iter()
        .map(|(n, t)| {
            (n.clone(), t.shape.clone(), t.data.iter().flat_map(|&v| half::bf16::from_f32(v).to_le_bytes()).collect())
        })
        .collect();
    let views: Vec<(&str, safetensors::tensor::TensorView<'_>)> = bf16
        .iter()
        .map(|(n, shape, bytes)| {
            (n.as_str(), safetensors::tensor::TensorView::new(safetensors::Dtype::BF16, shape.clone(), bytes).unwrap())
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bf16.safetensors");
    safetensors::serialize_to_file(views, None, &path).unwrap();
    let read = read_reference(&path, None).unwrap();
    assert_eq!(read.container, Container::Safetensors);
    assert_eq!(read.converted_from.as_deref(), Some("BF16"));
    for (name, t) in &theirs {
        let expected: Vec<f32> = t.data.iter().map(|&v| half::bf16::from_f32(v).to_f32()).collect();
        assert_eq!(read.tensors[name].data, expected, "{name}");
    }
}
