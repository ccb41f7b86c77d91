//! The wgpu path computes what the CPU path computes (run with `--features wgpu`, or `vulkan` for
//! the SPIR-V route; on a machine without a GPU, Mesa's software Vulkan serves, where the SPIR-V
//! route runs only the kernels without shared memory: docs/gpu.md).
#![cfg(feature = "wgpu")]

use burn::prelude::*;
use burn::tensor::DType;
use scenemotion_model::ops::attention::GpuTiles;
use scenemotion_model::precision::Precision;
use scenemotion_model::weights::{load_record, save_record};
use scenemotion_model::{Compute, Inputs, ModelConfig, SceneMotion};
use scenemotion_samples::BatchRef;

mod scenes;

use scenes::{batch_bytes, real_scenario};

/// burn's CPU generator is one per process: each test here seeds it and draws from it, so they
/// take turns, or one test's draws would interleave with another's (the model gradient test
/// measures its bounds from seeded draws).
static GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn take_the_generator() -> std::sync::MutexGuard<'static, ()> {
    GENERATOR.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The `vulkan` feature compiles to SPIR-V on a Vulkan adapter that has what that needs (the
/// software Vulkan has); without it every kernel goes through WGSL.
#[test]
fn the_device_runs_on_the_route_of_the_build() {
    let device = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice);
    let route = scenemotion_model::gpu::route(&device).expect("a wgpu device has a route");
    let expected = if cfg!(feature = "vulkan") { "spirv" } else { "wgsl" };
    assert_eq!(route.compiler(), expected, "runtime {} on {}", route.runtime, route.adapter);
}

#[test]
fn wgpu_and_cpu_give_the_same_outputs() {
    let _generator = take_the_generator();
    let config = ModelConfig::tiny();
    let cpu = Device::flex();
    let gpu = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice);
    cpu.seed(2);
    let model = SceneMotion::new(&config, &cpu);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.bpk");
    save_record(&model, &path).unwrap();
    let mut on_gpu = SceneMotion::new(&config, &gpu);
    load_record(&mut on_gpu, &path).unwrap();

    let bytes = batch_bytes(&scenemotion_synth::generate(4, 0));
    let batch = BatchRef::parse(bytes.as_slice()).unwrap();
    let a = model.forward(&Inputs::from_batch(&batch, &cpu).unwrap(), &config);
    let b = on_gpu.forward(&Inputs::from_batch(&batch, &gpu).unwrap(), &config);
    let a = a.trajectories.into_data().try_to_vec::<f32>().unwrap();
    let b = b.trajectories.into_data().try_to_vec::<f32>().unwrap();
    let worst = scenemotion_testkit::largest_relative_difference("trajectories", &b, &a);
    assert!(worst < 1e-3, "largest relative difference {worst}");
}

/// The tiled attention kernels on wgpu give the outputs and gradients of flex's kernel on the
/// real scenario's key masks (its eight views' tokens, as the reduction decoder reads them, and
/// a ninth view that sees no key), at the model's 4 heads of 64 and its 128 queries, and the
/// same inputs unmasked; with the default blocks and with blocks that divide neither the 128
/// queries nor the keys.
#[test]
fn attention_kernels_on_wgpu_match_the_cpu_on_the_real_scenario() {
    let _generator = take_the_generator();
    for (masked, tiles) in [(true, "64x32"), (false, "64x32"), (true, "48x24"), (false, "48x24")] {
        attention_on_the_real_scenario(1, 4, masked, tiles);
    }
}

/// The same at 64 views (the real scenario's eight, eight times over, and one without keys),
/// with blocks of 128 threads and tiles larger than the software Vulkan's shared memory holds
/// (cut to what fits). Two heads of 64 here: at four, k and v (65 x 4 x 2,985 x 64 f32, 199 MB
/// each) are past the largest buffer the software Vulkan allocates.
#[test]
fn attention_kernels_on_wgpu_match_the_cpu_at_64_views() {
    let _generator = take_the_generator();
    attention_on_the_real_scenario(8, 2, true, "128x256");
}

fn attention_on_the_real_scenario(repeats: usize, heads: usize, masked: bool, tiles: &str) {
    attention_in(DType::F32, repeats, heads, masked, tiles);
}

/// q, k, v and the output's gradient as f16 on wgpu (the kernels compute in f32 and write f16),
/// against flex in f32 on the same values (rounded to f16 first). The outputs and gradients are
/// rounded to f16 once, a relative 2^-11 (4.9e-4); beyond that, D = rowsum(dO * O) is summed
/// from the f16 output, which moves ds = p (dp - D) by up to 2^-11 of sum |dO O|.
#[test]
fn f16_attention_kernels_on_wgpu_match_the_cpu_on_the_real_scenario() {
    let _generator = take_the_generator();
    for masked in [true, false] {
        attention_in(DType::F16, 1, 4, masked, "64x32");
    }
}

/// Largest difference in the f16 test, relative to each value with magnitudes under 1 taken as 1.
const F16_TOLERANCE: f32 = 2e-3;

fn attention_in(dtype: DType, repeats: usize, heads: usize, masked: bool, tiles: &str) {
    use burn::tensor::Distribution;

    let cpu = Device::flex().autodiff();
    let Some(scenario) = real_scenario("attention_kernels_on_wgpu_match_the_cpu (the real scenario)") else { return };
    let bytes = batch_bytes(&scenario);
    let x = Inputs::from_batch(&BatchRef::parse(bytes.as_slice()).unwrap(), &Device::flex()).unwrap();
    let valid = Tensor::cat(vec![x.focal.valid, x.other.valid, x.light.valid, x.map.valid], 1).repeat_dim(0, repeats);
    let [views, lk] = valid.dims();
    let valid = Tensor::cat(
        vec![valid, Tensor::<2, Bool>::from_data(TensorData::new(vec![false; lk], [1, lk]), &Device::flex())],
        0,
    );
    let hidden = Tensor::<4, Bool>::from_data(valid.bool_not().reshape([views + 1, 1, 1, lk]).into_data(), &cpu);

    let (batch, lq, d) = (views + 1, 128, 64);
    cpu.seed(3);
    let random = |shape: [usize; 4], std: f64| Tensor::<4>::random(shape, Distribution::Normal(0.0, std), &cpu);
    // Scores of a few units, as the model's scaled queries give.
    let (q, k, v) =
        (random([batch, heads, lq, d], 0.3), random([batch, heads, lk, d], 0.3), random([batch, heads, lk, d], 1.0));
    let weights = random([batch, heads, lq, d], 1.0);
    let to_f16 = |t: Tensor<4>| {
        let shape = t.dims();
        let rounded = values_f32(t).into_iter().map(|x| half::f16::from_f32(x).to_f32()).collect::<Vec<_>>();
        Tensor::<4>::from_data(TensorData::new(rounded, shape), &cpu)
    };
    let (q, k, v, weights) = match dtype {
        DType::F16 => (to_f16(q), to_f16(k), to_f16(v), to_f16(weights)),
        _ => (q, k, v, weights),
    };
    let hidden = masked.then_some(hidden);
    let on_cpu = attention_and_gradients(&cpu, [&q, &k, &v], &weights, hidden.as_ref(), DType::F32, Compute::default());
    let gpu = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice).autodiff();
    let compute = Compute::new(Precision::F32, tiles.parse().unwrap());
    let on_gpu = attention_and_gradients(&gpu, [&q, &k, &v], &weights, hidden.as_ref(), dtype, compute);
    eprintln!(
        "{views} views and one without keys, {heads} heads, {lk} keys, masked {masked}, tiles {tiles}, {dtype:?}"
    );
    if masked {
        // The view that sees no key: output 0 and no gradient to its queries.
        let last = views * heads * lq * d;
        assert!(on_gpu[0][last..].iter().all(|&x| x == 0.0), "output of queries without keys");
        assert!(on_gpu[1][last..].iter().all(|&x| x == 0.0), "dq of queries without keys");
    }
    match dtype {
        DType::F16 => assert_within(&["output", "dq", "dk", "dv"], &on_cpu, &on_gpu, F16_TOLERANCE),
        _ => assert_same(&["output", "dq", "dk", "dv"], &on_cpu, &on_gpu),
    }
}

fn values_f32(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Output and the gradients of q, k and v of `sum(attention * weights)` on `device`, with every
/// input in `dtype` (the values returned as f32), computing as `compute` says.
fn attention_and_gradients(
    device: &Device,
    [q, k, v]: [&Tensor<4>; 3],
    weights: &Tensor<4>,
    hidden: Option<&Tensor<4, Bool>>,
    dtype: DType,
    compute: Compute,
) -> [Vec<f32>; 4] {
    use burn::backend::Dispatch;
    use scenemotion_model::ops::attention::AttentionBackend;

    let on = |t: &Tensor<4>| Tensor::<4>::from_data(t.to_data(), device).cast(dtype);
    let (q, k, v) = (on(q).require_grad(), on(k).require_grad(), on(v).require_grad());
    let (qd, kd, vd) = (q.clone().into_dispatch(), k.clone().into_dispatch(), v.clone().into_dispatch());
    let out = Tensor::<4>::from_dispatch(match hidden {
        Some(hidden) => <Dispatch as AttentionBackend>::masked_attention(
            qd,
            kd,
            vd,
            Tensor::<4, Bool>::from_data(hidden.to_data(), device).into_dispatch(),
            compute,
        ),
        None => <Dispatch as AttentionBackend>::unmasked_attention(qd, kd, vd, compute),
    });
    assert_eq!(out.dtype(), dtype, "the output's type");
    let grads = (out.clone() * on(weights)).sum().backward();
    let values = |t: Tensor<4>| values_f32(t.cast(DType::F32));
    [values(out), values(q.grad(&grads).unwrap()), values(k.grad(&grads).unwrap()), values(v.grad(&grads).unwrap())]
}

/// The paper's model on the real scenario: the loss and trajectories on wgpu equal flex's to
/// 1e-4, and every parameter's gradient to 1e-3 of its norm (each is a sum over thousands of
/// tokens through 18 layers, added in another order on the GPU: 0.6 to 1.1e-4 measured), or,
/// where the gradient jumps under a rounding-sized change, to three times that jump. Its
/// attention is masked over the views' tokens and unmasked in the decoder, with the kernels on
/// both sides.
///
/// The jumps are measured, not assumed: the CPU gradient is taken again at weights moved by a
/// relative 1e-5 (two random directions), which moves most gradients by 1e-4 to 2e-4 of their
/// norm, as the GPU's rounding does. The confidence head's first two layers move by 1.1e-2 to
/// 2.4e-2 there, every other parameter by under 1.5e-3: their gradients sum terms over the
/// modes that cancel (softmax minus one-hot sums to zero, and the modes' features are nearly
/// equal at initialisation), so one ReLU input near zero that rounds to the other side moves
/// them by 1e-2.
#[test]
fn model_gradients_on_wgpu_match_the_cpu_on_the_real_scenario() {
    let _generator = take_the_generator();
    use scenemotion_model::network::loss::{Winner, loss};

    let config = ModelConfig { dropout: 0.0, ..ModelConfig::default() };
    let cpu = Device::flex().autodiff();
    cpu.seed(4);
    let model = SceneMotion::new(&config, &cpu);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("paper.bpk");
    save_record(&model, &path).unwrap();
    let gpu = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice).autodiff();
    let mut on_gpu = SceneMotion::new(&config, &gpu);
    load_record(&mut on_gpu, &path).unwrap();

    let Some(scenario) = real_scenario("model_gradients_on_wgpu_match_the_cpu_on_the_real_scenario") else { return };
    let bytes = batch_bytes(&scenario);
    let batch = BatchRef::parse(bytes.as_slice()).unwrap();
    let run = |model: &SceneMotion, device: &Device| {
        let x = Inputs::from_batch(&batch, device).unwrap();
        let out = model.forward(&x, &config);
        let trajectories = out.trajectories.clone().into_data().try_to_vec::<f32>().unwrap();
        let total = loss(&out, &x.targets, Winner::Joint).total;
        let value = total.clone().into_data().try_to_vec::<f32>().unwrap();
        let grads = burn::optim::GradientsParams::from_grads(total.backward(), model);
        ([value, trajectories], parameter_gradients(model, &grads))
    };
    let (outputs_cpu, gradients_cpu) = run(&model, &cpu);
    let (outputs_gpu, gradients_gpu) = run(&on_gpu, &gpu);
    assert_same(&["loss", "trajectories"], &outputs_cpu, &outputs_gpu);
    assert_eq!(gradients_cpu.len(), gradients_gpu.len());

    let norm = |g: &[f32]| g.iter().map(|x| x * x).sum::<f32>().sqrt();
    let distance = |a: &[f32], b: &[f32]| norm(&a.iter().zip(b).map(|(x, y)| x - y).collect::<Vec<_>>());
    let mut jump = vec![0.0f32; gradients_cpu.len()];
    for seed in [11, 12] {
        cpu.seed(seed);
        let moved = model.clone().map(&mut Nudge { relative: 1e-5 });
        for (jump, (a, b)) in jump.iter_mut().zip(gradients_cpu.iter().zip(&run(&moved, &cpu).1)) {
            *jump = jump.max(distance(a, b));
        }
    }
    // Parameters the loss does not depend on (the keys' biases, which softmax cancels) get
    // rounding noise on both sides: theirs is held to an absolute bound, 1e-6 of the whole
    // gradient's norm.
    let noise = 1e-6 * norm(&gradients_cpu.concat());
    let (mut worst, mut loose) = (0.0f32, 0);
    for (i, (a, b)) in gradients_cpu.iter().zip(&gradients_gpu).enumerate() {
        let error = distance(a, b);
        if norm(a) > noise {
            let bound = (1e-3 * norm(a)).max(3.0 * jump[i]);
            loose += usize::from(bound > 1e-2 * norm(a));
            worst = worst.max(error / norm(a));
            assert!(
                error < bound,
                "parameter {i} ({} values): gradient differs by {:.2e} of its norm, a 1e-5 change of the weights moves it by {:.2e}",
                a.len(),
                error / norm(a),
                jump[i] / norm(a)
            );
        } else {
            assert!(
                error < noise,
                "parameter {i}: a gradient of {:.2e} (rounding noise) differs by {error:.2e}",
                norm(a)
            );
        }
    }
    // Measured: the confidence head's first two layers, weights and biases; more would mean the
    // bound no longer checks the model.
    assert!(loose <= 4, "{loose} parameters' gradients jump by over 1e-2 under a 1e-5 change of the weights");
    eprintln!("largest gradient difference {worst:.2e} of a parameter's gradient norm; {loose} held to over 1e-2");
}

/// Moves every float parameter by a random relative amount of at most `relative`, from the
/// device's generator.
struct Nudge {
    relative: f64,
}

impl burn::module::ModuleMapper for Nudge {
    fn map_float<const D: usize>(&mut self, param: burn::module::Param<Tensor<D>>) -> burn::module::Param<Tensor<D>> {
        use burn::tensor::Distribution;
        param.map(|t| {
            let factor =
                Tensor::<D>::random(t.shape(), Distribution::Uniform(-self.relative, self.relative), &t.device());
            (t.clone() * (factor + 1.0)).detach().require_grad()
        })
    }
}

/// Every float parameter's gradient in module order (zeros where a parameter has none).
fn parameter_gradients(model: &SceneMotion, grads: &burn::optim::GradientsParams) -> Vec<Vec<f32>> {
    struct Collect<'a>(&'a burn::optim::GradientsParams, Vec<Vec<f32>>);
    impl burn::module::ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            self.1.push(match self.0.get::<D>(param.id) {
                Some(grad) => grad.into_data().try_to_vec::<f32>().unwrap(),
                None => vec![0.0; param.val().shape().num_elements()],
            });
        }
    }
    let mut collect = Collect(grads, Vec::new());
    model.visit(&mut collect);
    collect.1
}

/// The dense operation's output and gradients on wgpu (burn's matrix product, then our bias and
/// ReLU kernel; burn's linear backward passes) equal those of the CPU kernel, with and without
/// the ReLU.
#[test]
fn dense_gradients_on_wgpu_match_the_cpu() {
    let _generator = take_the_generator();
    use burn::tensor::Distribution;
    use scenemotion_model::ops::dense::with_weights;

    let cpu = Device::flex().autodiff();
    cpu.seed(5);
    let x = Tensor::<3>::random([2, 30, 12], Distribution::Normal(0.0, 1.0), &cpu);
    let w = Tensor::<2>::random([12, 20], Distribution::Normal(0.0, 0.3), &cpu);
    let b = Tensor::<1>::random([20], Distribution::Normal(0.0, 0.5), &cpu);
    let weights = Tensor::<3>::random([2, 30, 20], Distribution::Normal(0.0, 1.0), &cpu);

    for relu in [true, false] {
        let gradients = |device: &Device| {
            let (x, w, b) = (
                Tensor::<3>::from_data(x.to_data(), device).require_grad(),
                Tensor::<2>::from_data(w.to_data(), device).require_grad(),
                Tensor::<1>::from_data(b.to_data(), device).require_grad(),
            );
            let out = with_weights(x.clone(), w.clone(), b.clone(), relu, &Compute::default());
            let grads = (out.clone() * Tensor::from_data(weights.to_data(), device)).sum().backward();
            let values = |data: TensorData| data.try_to_vec::<f32>().unwrap();
            [
                values(out.into_data()),
                values(x.grad(&grads).unwrap().into_data()),
                values(w.grad(&grads).unwrap().into_data()),
                values(b.grad(&grads).unwrap().into_data()),
            ]
        };
        let on_cpu = gradients(&cpu);
        let on_gpu = gradients(&Device::wgpu(burn::tensor::DeviceKind::DefaultDevice).autodiff());
        let names = ["output", "dx", "dW", "db"].map(|n| format!("{n} (ReLU: {relu})"));
        assert_same(&names.each_ref().map(String::as_str), &on_cpu, &on_gpu);
    }
}

/// Layer normalisation's output and gradients on wgpu (its kernels) equal those of the CPU
/// kernel: a row narrower than a cube's threads, and the model's width of 256 over more rows
/// than one block of the column sums, read through a transposed (strided) view.
#[test]
fn layer_norm_gradients_on_wgpu_match_the_cpu() {
    let _generator = take_the_generator();
    use burn::tensor::Distribution;
    use scenemotion_model::ops::norm::normalise;

    let cpu = Device::flex().autodiff();
    cpu.seed(9);
    for (shape, transposed) in [([2, 30, 16], false), ([3, 700, 256], true)] {
        let width = shape[2];
        let x = Tensor::<3>::random(shape, Distribution::Normal(1.0, 2.0), &cpu);
        let gamma = Tensor::<1>::random([width], Distribution::Normal(1.0, 0.5), &cpu);
        let beta = Tensor::<1>::random([width], Distribution::Normal(0.0, 0.5), &cpu);
        let weights = Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), &cpu);

        let gradients = |device: &Device| {
            // x's values, or the same values as a transposed view of a tensor holding their
            // transpose.
            let leaf = if transposed { x.clone().swap_dims(0, 1) } else { x.clone() };
            let (leaf, gamma, beta) = (
                Tensor::<3>::from_data(leaf.to_data(), device).require_grad(),
                Tensor::<1>::from_data(gamma.to_data(), device).require_grad(),
                Tensor::<1>::from_data(beta.to_data(), device).require_grad(),
            );
            let view = |t: Tensor<3>| if transposed { t.swap_dims(0, 1) } else { t };
            let out = normalise(view(leaf.clone()), gamma.clone(), beta.clone(), 1e-5);
            let grads = (out.clone() * Tensor::from_data(weights.to_data(), device)).sum().backward();
            let values = |data: TensorData| data.try_to_vec::<f32>().unwrap();
            [
                values(out.into_data()),
                values(view(leaf.grad(&grads).unwrap()).into_data()),
                values(gamma.grad(&grads).unwrap().into_data()),
                values(beta.grad(&grads).unwrap().into_data()),
            ]
        };
        let on_cpu = gradients(&cpu);
        let on_gpu = gradients(&Device::wgpu(burn::tensor::DeviceKind::DefaultDevice).autodiff());
        let names = ["output", "dx", "dgamma", "dbeta"].map(|n| format!("{n} ({width} wide)"));
        assert_same(&names.each_ref().map(String::as_str), &on_cpu, &on_gpu);
    }
}

/// The AdamW update on wgpu (its two kernels) gives flex's kernel's results, for a gradient of
/// its own, one that starts inside a larger buffer, and a strided one (the slices of stacked
/// weights give both).
#[test]
fn adamw_updates_on_wgpu_match_the_cpu() {
    let _generator = take_the_generator();
    use burn::backend::Dispatch;
    use burn::tensor::Distribution;
    use scenemotion_model::ops::adamw::{AdamWBackend, FusedAdamW};

    let cpu = Device::flex();
    cpu.seed(6);
    let random = |shape: [usize; 2], low: f64| Tensor::<2>::random(shape, Distribution::Uniform(low, 1.0), &cpu);
    let (param, moment_1, moment_2) = (random([33, 70], -1.0), random([33, 70], -0.1), random([33, 70], 0.0));
    let (rows_around, columns_around) = (random([50, 70], -1.0), random([33, 80], -1.0));
    // A large step (learning rate 0.5, the third), so that a wrong update could not hide in
    // the tolerance.
    let step = FusedAdamW::new(0.02).step_scalars(0.5, 3);
    // The gradient on a device: a tensor of its own, or a slice of a larger one there.
    let gradient = |form: &str, device: &Device| match form {
        "own" => Tensor::<2>::from_data(rows_around.clone().slice([0..33, 0..70]).to_data(), device),
        "offset" => Tensor::<2>::from_data(rows_around.to_data(), device).slice([10..43, 0..70]),
        _ => Tensor::<2>::from_data(columns_around.to_data(), device).slice([0..33, 5..75]),
    };
    for form in ["own", "offset", "strided"] {
        let update = |device: &Device| {
            let on = |t: &Tensor<2>| Tensor::<2>::from_data(t.to_data(), device).into_dispatch();
            let grad = gradient(form, device).into_dispatch();
            // A moment something else still holds must come back unchanged there (the kernels
            // update in place only what nothing else holds).
            let held = on(&moment_1);
            let (p, m, v) =
                <Dispatch as AdamWBackend>::adamw_update(on(&param), grad, held.clone(), on(&moment_2), step);
            let held = Tensor::<2>::from_dispatch(held).into_data().try_to_vec::<f32>().unwrap();
            assert_eq!(held, moment_1.to_data().try_to_vec::<f32>().unwrap(), "a held moment was overwritten");
            [p, m, v].map(|t| Tensor::<2>::from_dispatch(t).into_data().try_to_vec::<f32>().unwrap())
        };
        let (on_cpu, on_gpu) = (update(&cpu), update(&Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)));
        let names = ["parameter", "first moment", "second moment"].map(|n| format!("{n} ({form} gradient)"));
        assert_same(&names.each_ref().map(String::as_str), &on_cpu, &on_gpu);
    }
}

/// AdamW over many parameters at once on wgpu (more than one launch holds, of many sizes, their
/// gradients views of one flat buffer as the trainer's are) gives flex's results, and a step
/// the flag on the device skips changes nothing.
#[test]
fn adamw_over_many_parameters_at_once_on_wgpu_matches_the_cpu() {
    let _generator = take_the_generator();
    use burn::tensor::Distribution;
    use scenemotion_model::ops::adamw::{FusedAdamW, update_all};

    let cpu = Device::flex();
    cpu.seed(8);
    let gpu = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice);
    let route = scenemotion_model::gpu::route(&gpu).expect("a wgpu device has a route");
    eprintln!("{} storage buffers a kernel on {}", route.storage_buffers, route.adapter);
    let sizes: Vec<usize> = (0..70).map(|k| 1 + (k * 977) % 3000).collect();
    let random = |n: usize, low: f64| Tensor::<1>::random([n], Distribution::Uniform(low, 1.0), &cpu);
    let state: Vec<[Tensor<1>; 3]> =
        sizes.iter().map(|&n| [random(n, -1.0), random(n, -0.1), random(n, 0.0)]).collect();
    let flat = random(sizes.iter().sum(), -1.0);
    // A large step (learning rate 0.5, the third), so that a wrong update could not hide in
    // the tolerance.
    let step = FusedAdamW::new(0.02).step_scalars(0.5, 3);
    let update = |device: &Device, skip: f32| {
        let on = |t: &Tensor<1>| Tensor::<1>::from_data(t.to_data(), device);
        let flat = on(&flat);
        let mut offset = 0;
        let slots = sizes
            .iter()
            .zip(&state)
            .map(|(&n, [p, m, v])| {
                let grad = flat.clone().slice(offset..offset + n);
                offset += n;
                [on(p), grad, on(m), on(v)]
            })
            .collect();
        let flag = (skip != 0.0).then(|| Tensor::<1>::from_floats([skip], device));
        let updated = update_all(slots, step, flag);
        let mut read: [Vec<f32>; 3] = Default::default();
        for out in updated {
            for (all, t) in read.iter_mut().zip(out) {
                all.extend(t.into_data().iter::<f32>());
            }
        }
        read
    };
    let (on_cpu, on_gpu) = (update(&cpu, 0.0), update(&gpu, 0.0));
    assert_same(&["parameters", "first moments", "second moments"], &on_cpu, &on_gpu);
    // A step the device's flag skips leaves every parameter and moment as it was.
    let mut before: [Vec<f32>; 3] = Default::default();
    for s in &state {
        for (all, t) in before.iter_mut().zip(s) {
            all.extend(t.to_data().iter::<f32>());
        }
    }
    assert!(update(&gpu, 1.0) == before, "a skipped step changed something");
}

/// Each named result of the CPU and of wgpu within 1e-4, relative (absolute below 1).
fn assert_same(names: &[&str], on_cpu: &[Vec<f32>], on_gpu: &[Vec<f32>]) {
    assert_within(names, on_cpu, on_gpu, 1e-4);
}

/// Every value within `tolerance` of the CPU's, relative to it (magnitudes under 1 taken as 1).
fn assert_within(names: &[&str], on_cpu: &[Vec<f32>], on_gpu: &[Vec<f32>], tolerance: f32) {
    for (name, (a, b)) in names.iter().zip(on_cpu.iter().zip(on_gpu)) {
        assert_eq!(a.len(), b.len(), "{name}: lengths");
        let worst = scenemotion_testkit::largest_relative_difference(name, b, a);
        eprintln!("{name}: largest relative difference {worst:.2e}");
        assert!(worst < tolerance, "{name}: largest relative difference {worst}");
    }
}

/// f16-mixed against f32 on wgpu, on the real scenario: the paper's model's trajectories and
/// loss, and the tiny model's parameter gradients (the paper's backward pass takes minutes on
/// the software Vulkan). f16 keeps 11 significant bits (a relative 4.9e-4 a rounding); each
/// product's operands are rounded once and its result once, through 18 layers whose residual
/// sums and normalisation stay f32, so the outputs move by about 1e-3 of their scale. Measured:
/// trajectories 7.6e-4 of their scale, the loss 2.5e-5, the gradient 9.2e-4 of its norm (at
/// loss scale 2^10: 2^11 and up overflow f16 at this untrained model); the bounds are five
/// times that.
#[test]
fn f16_mixed_forward_and_gradients_track_f32_on_the_real_scenario() {
    let _generator = take_the_generator();
    use scenemotion_model::network::loss::{Winner, loss};

    let Some(scenario) = real_scenario("f16_mixed_forward_and_gradients_track_f32_on_the_real_scenario") else {
        return;
    };
    let bytes = batch_bytes(&scenario);
    let batch = BatchRef::parse(bytes.as_slice()).unwrap();
    let gpu = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice).autodiff();
    let relative = |a: &[f32], b: &[f32]| {
        let scale = a.iter().fold(0f32, |m, x| m.max(x.abs()));
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    };

    let config = ModelConfig { dropout: 0.0, ..ModelConfig::default() };
    gpu.seed(6);
    let model = SceneMotion::new(&config, &gpu);
    let forward = |precision: Precision| {
        let model = model.clone().with_compute(Compute::new(precision, GpuTiles::DEFAULT));
        let x = Inputs::from_batch(&batch, &gpu).unwrap();
        let out = model.forward(&x, &config);
        let total = loss(&out, &x.targets, Winner::Joint).total.into_scalar::<f32>();
        (out.trajectories.into_data().try_to_vec::<f32>().unwrap(), total)
    };
    let (trajectories, total) = forward(Precision::F32);
    let (mixed_trajectories, mixed_total) = forward(Precision::F16Mixed);
    let (trajectory_error, loss_error) =
        (relative(&trajectories, &mixed_trajectories), (total - mixed_total).abs() / total.abs());
    eprintln!(
        "paper model, f16-mixed against f32: trajectories {trajectory_error:.2e} of their scale, loss {loss_error:.2e}"
    );

    let tiny = ModelConfig { dropout: 0.0, ..ModelConfig::tiny() };
    let model = SceneMotion::new(&tiny, &gpu);
    // The loss times a scale, so that small gradients survive f16, and the gradients unscaled.
    let gradients = |precision: Precision, scale: f32| {
        let model = model.clone().with_compute(Compute::new(precision, GpuTiles::DEFAULT));
        let x = Inputs::from_batch(&batch, &gpu).unwrap();
        let total = loss(&model.forward(&x, &tiny), &x.targets, Winner::Joint).total.mul_scalar(scale);
        let grads = burn::optim::GradientsParams::from_grads(total.backward(), &model);
        let mut values = parameter_gradients(&model, &grads);
        values.iter_mut().flatten().for_each(|g| *g /= scale);
        values
    };
    let exact = gradients(Precision::F32, 1.0);
    // As the trainer's loss scale: halved from 2^16 while the scaled gradients overflow f16.
    let mut scale = 65_536.0;
    let mixed = loop {
        let mixed = gradients(Precision::F16Mixed, scale);
        if mixed.iter().flatten().all(|g| g.is_finite()) || scale < 1.0 {
            break mixed;
        }
        scale /= 2.0;
    };
    let norm = |g: &[f32]| g.iter().map(|x| x * x).sum::<f32>().sqrt();
    let (all, all_mixed) = (exact.concat(), mixed.concat());
    let difference: Vec<f32> = all.iter().zip(&all_mixed).map(|(a, b)| a - b).collect();
    let gradient_error = norm(&difference) / norm(&all);
    eprintln!(
        "tiny model, f16-mixed at loss scale {scale} against f32: the gradient differs by {gradient_error:.2e} of its norm"
    );

    assert!(trajectory_error < 4e-3, "trajectories differ by {trajectory_error:.2e} of their scale");
    assert!(loss_error < 2e-4, "the loss differs by {loss_error:.2e}");
    assert!(gradient_error < 5e-3, "the gradient differs by {gradient_error:.2e} of its norm");
}
