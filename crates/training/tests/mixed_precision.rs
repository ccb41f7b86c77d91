//! f16-mixed training on the GPU backend (Mesa's software Vulkan where there is no GPU), with
//! the tiny model on generated scenes: its losses track f32's, an overflow of the scaled
//! gradients skips the step alike on two data-parallel ranks and halves the scale, and a run
//! resumed across a skipped step continues bit for bit, loss scale included.
#![cfg(feature = "wgpu")]

use std::sync::atomic::AtomicBool;

use burn::prelude::Device;
use scenemotion_checkpoint as checkpoint;
use scenemotion_training::distributed::params_hash;
use scenemotion_training::{StepReport, TrainConfig, Trainer};
use scenemotion_transport::{InProcess, Position};

mod common;
use common::{ONE_TRAINER_AT_A_TIME, config, rank_source, scenes, source, two_rank_job, weights};

fn gpu() -> Device {
    Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)
}

/// The tiny model on wgpu, a scene a step, `steps` steps, in `precision`.
fn gpu_config(out: &std::path::Path, precision: &str, steps: u64, extra: &[&str]) -> TrainConfig {
    let precision = format!("backend.precision={precision:?}");
    let steps = format!("schedule.max_steps={steps}");
    let mut all = vec!["backend.name=\"wgpu\"", precision.as_str(), "data.batch_scenes=1", steps.as_str()];
    all.extend_from_slice(extra);
    config(out, &all)
}

fn reports(trainer: &mut Trainer, source: &mut InProcess) -> Vec<StepReport> {
    let mut seen = Vec::new();
    trainer.run(source, None, &AtomicBool::new(false), &mut |r: &StepReport| seen.push(r.clone())).unwrap();
    seen
}

#[test]
fn f16_mixed_losses_track_f32() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(6);
    let device = gpu();
    let run = |precision: &str| {
        let dir = tempfile::tempdir().unwrap();
        let c = gpu_config(dir.path(), precision, 6, &[TRACKING_SCALE]);
        let mut trainer = Trainer::new(c.clone(), &device, None);
        reports(&mut trainer, &mut source(&c, data, Position::default()))
    };
    let f32_run = run("f32");
    let mixed = run("f16-mixed");
    assert_eq!(f32_run.len(), mixed.len());
    for (a, b) in f32_run.iter().zip(&mixed) {
        eprintln!(
            "step {}: f32 loss {:.5}, f16-mixed {:.5} (relative {:.2e}), scale {:?}, skipped {}",
            a.step,
            a.loss,
            b.loss,
            (a.loss - b.loss).abs() / a.loss.abs(),
            b.loss_scale,
            b.skipped
        );
    }
    assert!(f32_run.iter().all(|r| !r.skipped && r.loss_scale.is_none()));
    assert!(mixed.iter().all(|r| !r.skipped && r.loss_scale == Some(256.0)), "no overflow at 2^8 here");
    for (a, b) in f32_run.iter().zip(&mixed) {
        let relative = (a.loss - b.loss).abs() / a.loss.abs();
        assert!(relative < LOSS_TOLERANCE, "step {}: f32 {} against f16-mixed {}", a.step, a.loss, b.loss);
    }
}

/// A loss scale that the tiny model's scaled gradients fit in f16 at its first steps. At 2^16
/// (torch's and our default start) they overflow, and stay over down to 2^10: the untrained
/// heads' gradients are large, and the scaler would spend those steps finding the scale.
const TRACKING_SCALE: &str = "backend.loss_scale_start=256.0";

/// Of the f32 run's loss, at every step of the tracking run (measured: 2.5e-4 at worst, over 6 steps).
const LOSS_TOLERANCE: f64 = 2e-3;

/// A start scale at which the tiny model's scaled gradients overflow f16 (its output layer's
/// gradients are 1e-3 and more, times 2^40), so the first steps are skipped until the halved
/// scale fits.
const OVERFLOWING_SCALE: &str = "backend.loss_scale_start=1099511627776.0";

#[test]
fn an_overflow_skips_the_step_alike_on_two_ranks_and_halves_the_scale() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(4);
    let port = scenemotion_collective::free_fixed_port().unwrap();
    let ranks: Vec<_> = (0..2)
        .map(|rank| {
            std::thread::spawn(move || {
                let dir = tempfile::tempdir().unwrap();
                let c = gpu_config(dir.path(), "f16-mixed", 4, &[OVERFLOWING_SCALE, "model.dropout=0.0"]);
                let dp = two_rank_job(rank, port, "mixed", 1);
                let mut trainer = Trainer::new(c.clone(), &gpu(), None).with_data_parallel(dp).unwrap();
                let before = params_hash(trainer.model());
                let mut source = rank_source(&c, data, rank, 2);
                let mut seen = Vec::new();
                let mut hashes = vec![before];
                trainer
                    .run(&mut source, None, &AtomicBool::new(false), &mut |r: &StepReport| seen.push(r.clone()))
                    .unwrap();
                hashes.push(params_hash(trainer.model()));
                (seen, hashes)
            })
        })
        .collect();
    let [(first, first_hashes), (second, second_hashes)]: [(Vec<StepReport>, Vec<u64>); 2] =
        ranks.into_iter().map(|r| r.join().unwrap()).collect::<Vec<_>>().try_into().unwrap();
    let decisions =
        |r: &[StepReport]| r.iter().map(|r| (r.step, r.skipped, r.overflow, r.loss_scale)).collect::<Vec<_>>();
    eprintln!("rank 0: {:?}", decisions(&first));
    assert_eq!(decisions(&first), decisions(&second), "the ranks decide alike");
    assert_eq!(first_hashes, second_hashes, "and hold the same weights");
    assert!(first[0].skipped && first[0].overflow && first[0].loss.is_finite(), "2^40 overflows");
    assert_eq!(first[0].loss_scale, Some(2f32.powi(39)), "and halves the scale");
    for pair in first.windows(2) {
        let expected = if pair[1].skipped { pair[0].loss_scale.unwrap() / 2.0 } else { pair[0].loss_scale.unwrap() };
        assert_eq!(pair[1].loss_scale, Some(expected), "each overflow halves the scale, clean steps keep it");
    }
}

#[test]
fn a_run_resumed_across_a_skipped_step_continues_bit_for_bit() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(4);
    let device = gpu();
    let whole = tempfile::tempdir().unwrap();
    let c = gpu_config(whole.path(), "f16-mixed", 4, &[OVERFLOWING_SCALE]);
    let mut trainer = Trainer::new(c.clone(), &device, None);
    let expected = reports(&mut trainer, &mut source(&c, data, Position::default()));
    assert!(expected[0].skipped, "the first step overflows");
    let bits = |r: &[StepReport]| r.iter().map(|r| (r.step, r.loss.to_bits(), r.loss_scale)).collect::<Vec<_>>();

    // Stopped after the skipped step, then resumed from its checkpoint.
    let split = tempfile::tempdir().unwrap();
    let first_config = gpu_config(split.path(), "f16-mixed", 1, &[OVERFLOWING_SCALE]);
    let mut first = Trainer::new(first_config.clone(), &device, None);
    let mut seen = reports(&mut first, &mut source(&first_config, data, Position::default()));
    drop(first);
    let saved = checkpoint::latest(&split.path().join("checkpoints")).unwrap().expect("a checkpoint at the stop");
    let scaler = saved.state.loss_scaler.expect("the loss scale is in the checkpoint");
    assert_eq!((scaler.scale, scaler.clean_steps), (2f32.powi(39), 0));
    let resumed_config = TrainConfig::parse(&saved.config_text().unwrap(), &["schedule.max_steps=4".into()]).unwrap();
    let mut resumed = Trainer::resume(resumed_config.clone(), &device, &saved, None).unwrap();
    let from = resumed.next_position().unwrap();
    seen.extend(reports(&mut resumed, &mut source(&resumed_config, data, from)));
    assert_eq!(bits(&seen), bits(&expected), "losses and scales of the resumed run");
    assert!(weights(&trainer) == weights(&resumed), "final weights differ");
}
