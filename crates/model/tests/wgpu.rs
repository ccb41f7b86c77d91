//! The wgpu path computes what the CPU path computes (run with `--features wgpu`; on a machine
//! without a GPU, Mesa's software Vulkan serves).
#![cfg(feature = "wgpu")]

use burn::prelude::*;
use scenemotion_model::weights::{load_record, save_record};
use scenemotion_model::{Inputs, ModelConfig, SceneMotion};
use scenemotion_samples::{AlignedBytes, BatchRef, Dims, Layout, MemoryScenes, Ranking, collate};

#[test]
fn wgpu_and_cpu_give_the_same_outputs() {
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

    let scenario = scenemotion_synth::generate(4, 0);
    let dims = Dims::WOMD;
    let mut bytes = AlignedBytes::zeroed(Layout::new(dims, 1).total_bytes);
    let mut source = MemoryScenes { scenarios: std::slice::from_ref(&scenario), dims, ranking: Ranking::Evaluation };
    collate(bytes.as_mut_slice(), dims, &mut source, &[(0, 0)], None, 0, 0).unwrap();
    let batch = BatchRef::parse(bytes.as_slice()).unwrap();
    let a = model.forward(&Inputs::from_batch(&batch, &cpu).unwrap(), &config);
    let b = on_gpu.forward(&Inputs::from_batch(&batch, &gpu).unwrap(), &config);
    let a = a.trajectories.into_data().try_to_vec::<f32>().unwrap();
    let b = b.trajectories.into_data().try_to_vec::<f32>().unwrap();
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs() / x.abs().max(1.0)).fold(0.0f32, f32::max);
    assert!(worst < 1e-3, "largest relative difference {worst}");
}

/// Attention's own backward pass on wgpu (tensor operations) gives flex's kernel's gradients.
#[test]
fn attention_gradients_on_wgpu_match_the_cpu() {
    use burn::backend::Dispatch;
    use burn::tensor::Distribution;
    use scenemotion_model::attention::AttentionBackend;

    let (batch, heads, lq, lk, d) = (2, 2, 5, 40, 8);
    let cpu = Device::flex().autodiff();
    cpu.seed(3);
    let random = |shape: [usize; 4]| Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &cpu);
    let (q, k, v) = (random([batch, heads, lq, d]), random([batch, heads, lk, d]), random([batch, heads, lk, d]));
    let weights = random([batch, heads, lq, d]);
    // Batch entry 0 sees no key; entry 1 every third key.
    let hidden: Vec<bool> = (0..batch * lk).map(|i| i < lk || (i - lk) % 3 != 0).collect();
    let hidden = Tensor::<4, Bool>::from_data(TensorData::new(hidden, [batch, 1, 1, lk]), &cpu);

    let gradients = |device: &Device| {
        let on = |t: &Tensor<4>| Tensor::<4>::from_data(t.to_data(), device).require_grad();
        let (q, k, v) = (on(&q), on(&k), on(&v));
        let hidden = Tensor::<4, Bool>::from_data(hidden.to_data(), device);
        let out = Tensor::<4>::from_dispatch(<Dispatch as AttentionBackend>::masked_attention(
            q.clone().into_dispatch(),
            k.clone().into_dispatch(),
            v.clone().into_dispatch(),
            hidden.into_dispatch(),
        ));
        let grads = (out.clone() * Tensor::from_data(weights.to_data(), device)).sum().backward();
        let values = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        [values(out), values(q.grad(&grads).unwrap()), values(k.grad(&grads).unwrap()), values(v.grad(&grads).unwrap())]
    };
    let on_cpu = gradients(&cpu);
    let on_gpu = gradients(&Device::wgpu(burn::tensor::DeviceKind::DefaultDevice).autodiff());
    assert_same(&["output", "dq", "dk", "dv"], &on_cpu, &on_gpu);
}

/// The dense operation's output and gradients on wgpu (burn's linear and ReLU with their own
/// backward passes) equal those of the CPU kernel.
#[test]
fn dense_gradients_on_wgpu_match_the_cpu() {
    use burn::tensor::Distribution;
    use scenemotion_model::dense::with_weights;

    let cpu = Device::flex().autodiff();
    cpu.seed(5);
    let x = Tensor::<3>::random([2, 30, 12], Distribution::Normal(0.0, 1.0), &cpu);
    let w = Tensor::<2>::random([12, 20], Distribution::Normal(0.0, 0.3), &cpu);
    let b = Tensor::<1>::random([20], Distribution::Normal(0.0, 0.5), &cpu);
    let weights = Tensor::<3>::random([2, 30, 20], Distribution::Normal(0.0, 1.0), &cpu);

    let gradients = |device: &Device| {
        let (x, w, b) = (
            Tensor::<3>::from_data(x.to_data(), device).require_grad(),
            Tensor::<2>::from_data(w.to_data(), device).require_grad(),
            Tensor::<1>::from_data(b.to_data(), device).require_grad(),
        );
        let out = with_weights(x.clone(), w.clone(), b.clone(), true);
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
    assert_same(&["output", "dx", "dW", "db"], &on_cpu, &on_gpu);
}

/// Layer normalisation's output and gradients on wgpu (its tensor-operation backward) equal
/// those of the CPU kernel.
#[test]
fn layer_norm_gradients_on_wgpu_match_the_cpu() {
    use burn::tensor::Distribution;
    use scenemotion_model::norm::normalise;

    let cpu = Device::flex().autodiff();
    cpu.seed(9);
    let x = Tensor::<3>::random([2, 30, 16], Distribution::Normal(1.0, 2.0), &cpu);
    let gamma = Tensor::<1>::random([16], Distribution::Normal(1.0, 0.5), &cpu);
    let beta = Tensor::<1>::random([16], Distribution::Normal(0.0, 0.5), &cpu);
    let weights = Tensor::<3>::random([2, 30, 16], Distribution::Normal(0.0, 1.0), &cpu);

    let gradients = |device: &Device| {
        let (x, gamma, beta) = (
            Tensor::<3>::from_data(x.to_data(), device).require_grad(),
            Tensor::<1>::from_data(gamma.to_data(), device).require_grad(),
            Tensor::<1>::from_data(beta.to_data(), device).require_grad(),
        );
        let out = normalise(x.clone(), gamma.clone(), beta.clone(), 1e-5);
        let grads = (out.clone() * Tensor::from_data(weights.to_data(), device)).sum().backward();
        let values = |data: TensorData| data.try_to_vec::<f32>().unwrap();
        [
            values(out.into_data()),
            values(x.grad(&grads).unwrap().into_data()),
            values(gamma.grad(&grads).unwrap().into_data()),
            values(beta.grad(&grads).unwrap().into_data()),
        ]
    };
    let on_cpu = gradients(&cpu);
    let on_gpu = gradients(&Device::wgpu(burn::tensor::DeviceKind::DefaultDevice).autodiff());
    assert_same(&["output", "dx", "dgamma", "dbeta"], &on_cpu, &on_gpu);
}

/// The AdamW update on wgpu (tensor operations) gives flex's kernel's results.
#[test]
fn adamw_updates_on_wgpu_match_the_cpu() {
    use burn::backend::Dispatch;
    use burn::tensor::Distribution;
    use scenemotion_model::adamw::{AdamWBackend, AdamWStep};

    let cpu = Device::flex();
    cpu.seed(6);
    let random = |low: f64| Tensor::<2>::random([33, 70], Distribution::Uniform(low, 1.0), &cpu);
    let (param, grad, moment_1, moment_2) = (random(-1.0), random(-1.0), random(-0.1), random(0.0));
    let step = AdamWStep {
        beta_1: 0.9,
        beta_2: 0.999,
        epsilon: 1e-8,
        // A large step, so that a wrong update could not hide in the tolerance.
        keep: 0.99,
        learning_rate: 0.5,
        correction_1: 1.0 - 0.9f32.powi(3),
        correction_2: 1.0 - 0.999f32.powi(3),
    };
    let update = |device: &Device| {
        let on = |t: &Tensor<2>| Tensor::<2>::from_data(t.to_data(), device).into_dispatch();
        let (p, m, v) =
            <Dispatch as AdamWBackend>::adamw_update(on(&param), on(&grad), on(&moment_1), on(&moment_2), step);
        [p, m, v].map(|t| Tensor::<2>::from_dispatch(t).into_data().try_to_vec::<f32>().unwrap())
    };
    let (on_cpu, on_gpu) = (update(&cpu), update(&Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)));
    assert_same(&["parameter", "first moment", "second moment"], &on_cpu, &on_gpu);
}

/// Each named result of the CPU and of wgpu within 1e-4, relative (absolute below 1).
fn assert_same(names: &[&str], on_cpu: &[Vec<f32>], on_gpu: &[Vec<f32>]) {
    for (name, (a, b)) in names.iter().zip(on_cpu.iter().zip(on_gpu)) {
        let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs() / x.abs().max(1.0)).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "{name}: largest relative difference {worst}");
    }
}
