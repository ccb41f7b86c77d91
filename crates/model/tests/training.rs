//! The model's inputs from a real batch, gradients against finite differences, and a tiny
//! model overfitting one real batch.

use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use scenemotion_model::network::loss::{Winner, loss};
use scenemotion_model::{Inputs, ModelConfig, SceneMotion};
use scenemotion_samples::BatchRef;

mod common;
mod scenes;

use common::{assert_close, values};
use scenes::{batch_bytes, real_scenario};

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().unwrap()[0]
}

/// A token set's rows against the batch array it came from: every valid token once, in batch
/// order, with its features and position; padding after them, masked, with zero features.
fn assert_compacted(
    name: &str,
    set: &scenemotion_model::TokenSet,
    features: &[f32],
    mask: &[u8],
    position: impl Fn(usize) -> usize,
) -> usize {
    let [n, rows, f] = set.features.dims();
    let got = values(set.features.clone());
    let valid = set.valid.clone().into_data().try_to_vec::<bool>().unwrap();
    let positions = set.position.clone().into_data().iter::<i64>().collect::<Vec<_>>();
    let per_view = mask.len() / n;
    for v in 0..n {
        let kept: Vec<usize> = (0..per_view).filter(|&j| mask[v * per_view + j] == 1).collect();
        assert!(kept.len() <= rows, "{name} view {v}: {} valid tokens in {rows} rows", kept.len());
        for r in 0..rows {
            let row = v * rows + r;
            let at = &got[row * f..(row + 1) * f];
            match kept.get(r) {
                Some(&j) => {
                    assert!(valid[row], "{name} view {v} row {r}: valid");
                    assert_eq!(at, &features[(v * per_view + j) * f..(v * per_view + j + 1) * f], "{name} {v} {r}");
                    assert_eq!(positions[row], position(j) as i64, "{name} view {v} row {r}: position");
                }
                None => assert!(!valid[row] && at.iter().all(|&x| x == 0.0), "{name} view {v} row {r}: padding"),
            }
        }
    }
    rows
}

#[test]
fn inputs_keep_each_valid_token_once_and_leave_the_invalid_ones_out() {
    use scenemotion_samples::Array;
    let Some(scenario) = real_scenario("inputs_keep_each_valid_token_once_and_leave_the_invalid_ones_out") else {
        return;
    };
    let bytes = batch_bytes(&scenario);
    let batch = BatchRef::parse(bytes.as_slice()).unwrap();
    let x = Inputs::from_batch(&batch, &Device::flex()).unwrap();
    let d = batch.dims;
    let (h, l, k) = (d.history, d.lights, d.nodes);
    let sets = [
        (&x.focal, Array::FocalCont, Array::FocalMask, &(|j| j) as &dyn Fn(usize) -> usize),
        (&x.other, Array::OtherCont, Array::OtherMask, &|j| j % h),
        (&x.light, Array::LightCont, Array::LightMask, &|j| j / l),
        (&x.map, Array::MapCont, Array::MapMask, &|j| j % k),
    ];
    let (mut rows, mut tokens) = (0, 0);
    for (set, features, mask, position) in sets {
        let mask_values = batch.u8s(mask);
        rows += assert_compacted(features.name(), set, batch.f32s(features).unwrap(), mask_values, position);
        tokens += mask_values.len() / x.views;
    }
    eprintln!("{rows} token rows a view of {tokens}");
    assert!(rows < tokens, "the real scene has invalid tokens to leave out");
}

#[test]
fn padding_rows_change_no_output() {
    let config = ModelConfig::tiny();
    let device = Device::flex();
    device.seed(9);
    let model = SceneMotion::new(&config, &device);
    let Some(scenario) = real_scenario("padding_rows_change_no_output") else { return };
    let bytes = batch_bytes(&scenario);
    let x = Inputs::from_batch(&BatchRef::parse(bytes.as_slice()).unwrap(), &device).unwrap();
    let valid = x.map.valid.clone().into_data().try_to_vec::<bool>().unwrap();
    assert!(valid.contains(&false), "the real scene's views have map padding");
    // Any finite values in the padding rows: the outputs stay the same to the bit.
    let [n, rows, f] = x.map.features.dims();
    let mut features = x.map.features.clone().into_data().try_to_vec::<f32>().unwrap();
    for (row, _) in valid.iter().enumerate().filter(|(_, v)| !**v) {
        features[row * f..(row + 1) * f].iter_mut().enumerate().for_each(|(i, v)| *v = 100.0 + i as f32);
    }
    let mut padded = x.clone();
    padded.map.features = Tensor::from_data(TensorData::new(features, [n, rows, f]), &device);
    let (a, b) = (model.forward(&x, &config), model.forward(&padded, &config));
    let bits =
        |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(a.trajectories), bits(b.trajectories));
}

/// Central differences of `f` at `values[i]`, against the backward gradient `analytic[i]`.
fn check_gradient(f: &dyn Fn(Vec<f32>) -> f32, values: &[f32], analytic: &[f32], indices: &[usize], eps: f32) {
    for &i in indices {
        let (mut up, mut down) = (values.to_vec(), values.to_vec());
        up[i] += eps;
        down[i] -= eps;
        let numeric = (f(up) - f(down)) / (2.0 * eps);
        let tolerance = 3e-2 * numeric.abs().max(analytic[i].abs()) + 2e-4;
        assert!(
            (numeric - analytic[i]).abs() <= tolerance,
            "element {i}: finite differences {numeric}, backward {}",
            analytic[i]
        );
    }
}

#[test]
fn model_gradients_match_finite_differences_on_a_tiny_model() {
    let config = ModelConfig::tiny();
    let device = Device::flex().autodiff();
    device.seed(7);
    let model = SceneMotion::new(&config, &device);
    let Some(scenario) = real_scenario("model_gradients_match_finite_differences_on_a_tiny_model") else { return };
    let bytes = batch_bytes(&scenario);
    let base = Inputs::from_batch(&BatchRef::parse(bytes.as_slice()).unwrap(), &device).unwrap();
    // A fixed random linear read-out of every output keeps the value near 1, where f32 central
    // differences resolve small gradients (the loss itself is in the hundreds at initialisation).
    let [n, k, f, _] = model.forward(&base, &config).trajectories.dims();
    let weights = Tensor::<4>::random([n, k, f, 5], burn::tensor::Distribution::Normal(0.0, 1.0), &device).detach();
    let logit_weights = Tensor::<2>::random([n, k], burn::tensor::Distribution::Normal(0.0, 1.0), &device).detach();
    let readout = |x: &Inputs| {
        let out = model.forward(x, &config);
        (out.trajectories * weights.clone()).mean() + (out.logits * logit_weights.clone()).mean()
    };
    // With respect to the focal agent's current-step features of the first view: the gradient
    // runs through heads, motion decoder, latent context, reduction decoder and encoder.
    let mut x = base.clone();
    x.focal.features = x.focal.features.detach().require_grad();
    let grads = readout(&x).backward();
    let analytic = x.focal.features.grad(&grads).expect("a gradient").into_data().try_to_vec::<f32>().unwrap();
    let values = base.focal.features.clone().detach().into_data().try_to_vec::<f32>().unwrap();
    let shape = base.focal.features.dims();
    let at = |v: Vec<f32>| {
        let mut x = base.clone();
        x.focal.features = Tensor::from_data(TensorData::new(v, shape), &device);
        scalar(readout(&x))
    };
    // Invalid steps are left out of the inputs: find the first view's row of step 10.
    let positions = base.focal.position.clone().into_data().iter::<i64>().collect::<Vec<_>>();
    let row = positions.iter().position(|&p| p == 10).expect("the first view sees its current step");
    let current_step = row * shape[2];
    check_gradient(
        &at,
        &values,
        &analytic,
        &[current_step, current_step + 1, current_step + 4, current_step + 6],
        1e-2,
    );
}

#[test]
fn loss_gradients_match_finite_differences() {
    let device = Device::flex().autodiff();
    let Some(scenario) = real_scenario("loss_gradients_match_finite_differences") else { return };
    let x = Inputs::from_batch(&BatchRef::parse(batch_bytes(&scenario).as_slice()).unwrap(), &device).unwrap();
    let [n, f] = x.targets.target_valid.dims();
    let k = 6;
    // Outputs near the targets, sigmas about 1: a loss of a few units.
    let targets = x.targets.target.clone().detach().reshape([n, 1, f, 2]).repeat_dim(1, k);
    let offsets = Tensor::<4>::random([n, k, f, 2], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
    let spread = Tensor::<4>::random([n, k, f, 3], burn::tensor::Distribution::Uniform(0.5, 1.5), &device);
    let trajectories = Tensor::cat(vec![targets + offsets, spread], 3).detach();
    let logits = Tensor::<2>::random([n, k], burn::tensor::Distribution::Normal(0.0, 1.0), &device).detach();
    let shape = trajectories.dims();
    let values = trajectories.clone().into_data().try_to_vec::<f32>().unwrap();
    let total = |t: Tensor<4>| {
        let out = scenemotion_model::Output { trajectories: t, logits: logits.clone() };
        loss(&out, &x.targets, Winner::Marginal).total
    };
    let tracked = trajectories.require_grad();
    let grads = total(tracked.clone()).backward();
    let analytic = tracked.grad(&grads).expect("a gradient").into_data().try_to_vec::<f32>().unwrap();
    let at = |v: Vec<f32>| scalar(total(Tensor::from_data(TensorData::new(v, shape), &device)));
    // Mean, sigma and correlation terms of the first view's modes at its first steps.
    let indices: Vec<usize> = (0..k).flat_map(|mode| (0..5).map(move |c| mode * f * 5 + c)).collect();
    check_gradient(&at, &values, &analytic, &indices, 1e-2);
}

#[test]
fn a_tiny_model_overfits_one_real_batch() {
    let config = ModelConfig::tiny();
    let device = Device::flex().autodiff();
    device.seed(3);
    let mut model = SceneMotion::new(&config, &device);
    let mut optimizer = AdamWConfig::new().with_weight_decay(0.01).init();
    let Some(scenario) = real_scenario("a_tiny_model_overfits_one_real_batch") else { return };
    let bytes = batch_bytes(&scenario);
    let x = Inputs::from_batch(&BatchRef::parse(bytes.as_slice()).unwrap(), &device).unwrap();
    // The lowest loss possible: NLL with both sigmas at their floor of exp(-1.609) and no error,
    // cross-entropy 0. "Cut by 90 %" is measured against it, since the NLL can go below 0.
    let floor = (2.0 * std::f32::consts::PI).ln() - 2.0 * 1.609;
    let mut first = None;
    let mut last = 0.0;
    for step in 0..300 {
        let parts = loss(&model.forward(&x, &config), &x.targets, Winner::Joint);
        last = scalar(parts.total.clone());
        first.get_or_insert(last);
        let grads = GradientsParams::from_grads(parts.total.backward(), &model);
        model = optimizer.step(1e-3, model, grads);
        if step % 50 == 0 {
            eprintln!("step {step}: loss {last:.3}");
        }
    }
    let first = first.unwrap();
    assert!(last - floor <= 0.1 * (first - floor), "loss {first:.3} -> {last:.3} (floor {floor:.3})");
}

#[test]
fn predictions_come_back_in_the_world_frame_with_normalised_scores() {
    let config = ModelConfig::tiny();
    let device = Device::flex();
    device.seed(5);
    let model = SceneMotion::new(&config, &device);
    let Some(s) = real_scenario("predictions_come_back_in_the_world_frame_with_normalised_scores") else { return };
    let bytes = batch_bytes(&s);
    let batch = BatchRef::parse(bytes.as_slice()).unwrap();
    let x = Inputs::from_batch(&batch, &device).unwrap();
    let out = model.forward(&x, &config);
    let local = out.trajectories.clone().into_data().try_to_vec::<f32>().unwrap();
    let scenes = scenemotion_model::network::predict::postprocess(&out, &batch).unwrap();
    assert_eq!(scenes.len(), 1);
    assert_eq!(scenes[0].scenario_id, s.scenario_id);
    let poses = batch.f64s(scenemotion_samples::Array::WorldPose).unwrap();
    for (v, agent) in scenes[0].agents.iter().enumerate() {
        assert_eq!(agent.modes.len(), config.modes);
        let total: f32 = agent.modes.iter().map(|m| m.score).sum();
        assert!((total - 1.0).abs() < 1e-5);
        assert!(agent.modes.windows(2).all(|w| w[0].score >= w[1].score), "sorted by score");
        // Every mode's world positions are its local means rotated and moved by the view's pose.
        let (px, py, yaw) = (poses[3 * v], poses[3 * v + 1], poses[3 * v + 2]);
        for mode in &agent.modes {
            let t = 40;
            let [wx, wy] = mode.positions[t];
            let (dx, dy) = (wx - px, wy - py);
            let (lx, ly) = (dx * yaw.cos() + dy * yaw.sin(), -dx * yaw.sin() + dy * yaw.cos());
            let matches = (0..config.modes).any(|m| {
                let i = ((v * config.modes + m) * config.future + t) * 5;
                (f64::from(local[i]) - lx).abs() < 1e-3 && (f64::from(local[i + 1]) - ly).abs() < 1e-3
            });
            assert!(matches, "view {v}: world point maps back to one of the modes");
            let [xx, xy, yy] = mode.covariances[t];
            assert!(xx > 0.0 && yy > 0.0 && xx * yy - xy * xy > 0.0, "a covariance");
        }
    }
}

#[test]
fn padded_views_of_a_small_scene_leave_loss_and_gradients_finite() {
    // A generated scene cut to fewer agents than views: its last views are padding, whose
    // outputs (sigmas included) are zeros.
    let mut s = scenemotion_synth::generate(1, 2);
    s.tracks.truncate(5);
    s.tracks_to_predict.retain(|r| r.track_index < 5);
    if s.sdc_track_index >= 5 {
        s.sdc_track_index = 0;
    }
    let bytes = batch_bytes(&s);
    let batch = BatchRef::parse(bytes.as_slice()).unwrap();
    assert!(batch.u8s(scenemotion_samples::Array::ViewValid).contains(&0), "the scene should have padded views");
    let config = ModelConfig::tiny();
    let device = Device::flex().autodiff();
    let model = SceneMotion::new(&config, &device);
    let x = Inputs::from_batch(&batch, &device).unwrap();
    for winner in [Winner::Joint, Winner::Marginal] {
        let total = loss(&model.forward(&x, &config), &x.targets, winner).total;
        assert!(scalar(total.clone()).is_finite(), "{winner:?} loss is not finite");
        let grads = GradientsParams::from_grads(total.backward(), &model);
        let grad = grads.get::<2>(model.anchors.id).expect("anchors get a gradient");
        assert!(grad.into_data().iter::<f32>().all(f32::is_finite), "{winner:?} gradient is not finite");
    }
}

/// Every float parameter of a model, in module order.
fn parameters(model: &SceneMotion) -> Vec<f32> {
    struct Collect(Vec<f32>);
    impl burn::module::ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            self.0.extend(param.val().into_data().iter::<f32>());
        }
    }
    let mut collect = Collect(Vec::new());
    model.visit(&mut collect);
    collect.0
}

/// The multi-tensor AdamW takes burn's AdamW's step, and each continues from the other's saved
/// state.
#[test]
fn the_multi_tensor_adamw_steps_as_burns_adamw_and_each_continues_from_the_others_state() {
    use burn::optim::ModuleOptimizer;
    use scenemotion_model::ops::adamw::{FusedAdamW, MultiTensorAdamW};
    let config = ModelConfig::tiny();
    let device = Device::flex().autodiff();
    device.seed(4);
    let start = SceneMotion::new(&config, &device);
    let Some(scenario) =
        real_scenario("the_multi_tensor_adamw_steps_as_burns_adamw_and_each_continues_from_the_others_state")
    else {
        return;
    };
    let bytes = batch_bytes(&scenario);
    let x = Inputs::from_batch(&BatchRef::parse(bytes.as_slice()).unwrap(), &device).unwrap();
    let gradients = |model: &SceneMotion| {
        let total = loss(&model.forward(&x, &config), &x.targets, Winner::Joint).total;
        GradientsParams::from_grads(total.backward(), model)
    };
    let by_burn = |mut optimizer: ModuleOptimizer, mut model: SceneMotion, steps: usize| {
        for _ in 0..steps {
            let grads = gradients(&model);
            model = optimizer.step(1e-3, model, grads);
        }
        (model, optimizer)
    };
    let by_ours = |mut optimizer: MultiTensorAdamW, mut model: SceneMotion, steps: usize| {
        for _ in 0..steps {
            let grads = gradients(&model);
            optimizer.step(1e-3, &mut model, grads, None);
        }
        (model, optimizer)
    };
    let burns = || AdamWConfig::new().with_epsilon(1e-8).with_weight_decay(0.01).init();
    let ours = || FusedAdamW::new(0.01).init();
    // One step from the same weights and moments (the same gradients, then): a second step
    // would differ in the parameters softmax ignores, whose gradients are rounding noise that
    // AdamW turns into full steps.
    let (burn_once, _) = by_burn(burns(), start.clone(), 1);
    let (ours_once, _) = by_ours(ours(), start.clone(), 1);
    let moved = parameters(&burn_once).iter().zip(&parameters(&start)).any(|(a, b)| a != b);
    assert!(moved, "the step changes the weights");
    assert_close("a first step", parameters(&ours_once), parameters(&burn_once), 1e-6);

    let folder = tempfile::tempdir().unwrap();
    // burn's state after three steps, read by ours, takes the same fourth step.
    let (model, burn_optimizer) = by_burn(burns(), start.clone(), 3);
    let burn_file = folder.path().join("burn.bpk");
    burn_optimizer.save(&burn_file).unwrap();
    let resumed = ours().load(&burn_file, &device).unwrap();
    let (a, _) = by_ours(resumed, model.clone(), 1);
    let (b, _) = by_burn(burn_optimizer, model, 1);
    assert_close("a fourth step from burn's state", parameters(&a), parameters(&b), 1e-6);

    // Ours after three steps, read by burn, takes the same fourth step; read by ours, the very
    // same, and written again, the same bytes.
    let (model, our_optimizer) = by_ours(ours(), start, 3);
    let our_file = folder.path().join("ours.bpk");
    our_optimizer.save(&our_file).unwrap();
    let (a, _) = by_burn(burns().load(&our_file).unwrap(), model.clone(), 1);
    let reloaded = ours().load(&our_file, &device).unwrap();
    let again = folder.path().join("again.bpk");
    reloaded.save(&again).unwrap();
    assert_eq!(std::fs::read(&our_file).unwrap(), std::fs::read(&again).unwrap(), "a state read and written again");
    let (b, _) = by_ours(reloaded, model.clone(), 1);
    let (c, _) = by_ours(our_optimizer, model, 1);
    assert_close("a fourth step from our state, by burn", parameters(&a), parameters(&c), 1e-6);
    assert_eq!(parameters(&b), parameters(&c), "a fourth step from our state read back");
}

/// On the CPU, one pass over all parameters gives the bits of one parameter at a time.
#[test]
fn adamw_over_all_parameters_at_once_gives_the_bits_of_one_at_a_time() {
    use scenemotion_model::ops::adamw::{FusedAdamW, update_all};
    let device = Device::flex();
    device.seed(9);
    // Sizes on either side of a task's chunk (2^15), gradients as views of one flat buffer.
    let sizes = [1usize, 7, 300, 40_000, 65_536, 5];
    let random = |n: usize, low: f64| Tensor::<1>::random([n], burn::tensor::Distribution::Uniform(low, 1.0), &device);
    let flat = random(sizes.iter().sum(), -1.0);
    let mut offset = 0;
    let slots: Vec<[Tensor<1>; 4]> = sizes
        .iter()
        .map(|&n| {
            let grad = flat.clone().slice(offset..offset + n);
            offset += n;
            [random(n, -1.0), grad, random(n, -0.1), random(n, 0.0)]
        })
        .collect();
    // A large step (learning rate 0.5, the third), so that a wrong update could not hide in
    // the tolerance.
    let step = FusedAdamW::new(0.02).step_scalars(0.5, 3);
    let read = |updated: Vec<[Tensor<1>; 3]>| -> Vec<[Vec<f32>; 3]> {
        updated.into_iter().map(|out| out.map(|t| t.into_data().try_to_vec::<f32>().unwrap())).collect()
    };
    let together = read(update_all(slots.clone(), step, None));
    let one_at_a_time: Vec<_> = slots.into_iter().flat_map(|slot| read(update_all(vec![slot], step, None))).collect();
    assert_eq!(together.len(), sizes.len());
    assert!(together == one_at_a_time, "the pass over all parameters changed some bits");
}
