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
