//! The training step on the GPU backend (Mesa's software Vulkan where there is no GPU): what
//! crosses between host and device in a step, with one rank and with two.
#![cfg(feature = "wgpu")]

use std::sync::atomic::AtomicBool;

use burn::prelude::Device;
use scenemotion_training::transfers::Transfers;
use scenemotion_training::{StepReport, TrainConfig, Trainer};
use scenemotion_transport::Position;

mod common;
use common::{ONE_TRAINER_AT_A_TIME, buckets, config, rank_source, scenes, source, two_rank_job};

fn gpu() -> Device {
    Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)
}

fn gpu_config(out: &std::path::Path) -> TrainConfig {
    config(out, &["backend.name=\"wgpu\"", "data.batch_scenes=1", "schedule.max_steps=2"])
}

/// One rank keeps its gradients on the device (`backend.gradients = "auto"`): a step reads
/// back its loss, the loss's parts and the gradient norm, in one tensor, and uploads nothing.
#[test]
fn a_one_rank_step_on_the_gpu_reads_back_four_values_and_uploads_nothing() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(2);
    let dir = tempfile::tempdir().unwrap();
    let c = gpu_config(dir.path());
    let mut trainer = Trainer::new(c.clone(), &gpu(), None);
    let mut reports = Vec::new();
    trainer
        .run(&mut source(&c, data, Position::default()), None, &AtomicBool::new(false), &mut |r: &StepReport| {
            reports.push(r.clone())
        })
        .unwrap();
    assert_eq!(reports.len(), 2);
    for r in &reports {
        eprintln!("step {}: loss {:.4}, gradient norm {:.4}, {:?}", r.step, r.loss, r.gradient_norm, r.transfers);
        assert!(!r.skipped && r.loss.is_finite() && r.gradient_norm.is_finite());
        assert_eq!(r.transfers, Transfers { readbacks: 1, bytes_to_host: 16, uploads: 0, bytes_to_device: 0 });
    }
}

/// Two ranks pack their gradients on the GPU: the loss parts read back once, then each
/// all-reduce bucket read back once and uploaded once.
#[test]
fn a_two_rank_step_on_the_gpu_moves_each_bucket_once_each_way() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(4);
    let port = scenemotion_collective::free_fixed_port().unwrap();
    let ranks: Vec<_> = (0..2)
        .map(|rank| {
            std::thread::spawn(move || {
                let dir = tempfile::tempdir().unwrap();
                let c = gpu_config(dir.path());
                let dp = two_rank_job(rank, port, "transfers", 0);
                let bucket_elements = dp.bucket_elements;
                let mut trainer = Trainer::new(c.clone(), &gpu(), None).with_data_parallel(dp).unwrap();
                let mut source = rank_source(&c, data, rank, 2);
                let mut seen = Vec::new();
                trainer
                    .run(&mut source, None, &AtomicBool::new(false), &mut |r: &StepReport| seen.push(r.clone()))
                    .unwrap();
                (seen, buckets(&trainer, bucket_elements))
            })
        })
        .collect();
    for rank in ranks {
        let (reports, bucket_count) = rank.join().unwrap();
        assert_eq!(reports.len(), 2);
        for r in &reports {
            eprintln!("step {}: {:?}", r.step, r.transfers);
            assert_eq!((r.transfers.readbacks, r.transfers.uploads), (1 + bucket_count, bucket_count));
        }
    }
}
