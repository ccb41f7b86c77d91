//! The training loop on generated scenes with the tiny model: exact resume, the non-finite
//! guard, gradient clipping and checkpoint retention.

use std::sync::atomic::AtomicBool;

use scenemotion_checkpoint as checkpoint;
use scenemotion_samples::{AlignedBytes, Array, Dims, Layout};
use scenemotion_training::config::GradientPath;
use scenemotion_training::{StepReport, TrainConfig, TrainError, Trainer};
use scenemotion_transport::{BatchSource, InProcess, Position, ReceivedBatch, TransportError};

mod common;
use common::{
    ONE_TRAINER_AT_A_TIME, buckets, config, losses, parameter_tensors, plan, rank_source, scenes, source, two_rank_job,
    weights,
};

#[test]
fn a_run_stopped_and_resumed_continues_bit_for_bit() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(6);
    let device = burn::prelude::Device::flex();
    // 3 batches an epoch, 3 epochs over two stages: 9 steps.
    let whole = tempfile::tempdir().unwrap();
    let config_whole = config(whole.path(), &[]);
    let mut trainer = Trainer::new(config_whole.clone(), &device, None);
    let expected = losses(&mut trainer, &mut source(&config_whole, data, Position::default()));
    assert_eq!(expected.len(), 9);
    let final_whole = weights(&trainer);

    // The same run stopped after 4 steps (mid-epoch, mid-stage), then resumed from disk.
    let split = tempfile::tempdir().unwrap();
    let first_config = config(split.path(), &["schedule.max_steps=4"]);
    let mut first = Trainer::new(first_config.clone(), &device, None);
    let mut seen = losses(&mut first, &mut source(&first_config, data, Position::default()));
    drop(first);
    let saved = checkpoint::latest(&split.path().join("checkpoints")).unwrap().expect("a checkpoint at the stop");
    assert_eq!(saved.state.step, 4);
    assert_eq!(saved.state.next.map(|p| p.to_string()).as_deref(), Some("1:1"));
    let resumed_config = TrainConfig::parse(&saved.config_text().unwrap(), &["schedule.max_steps=0".into()]).unwrap();
    let mut resumed = Trainer::resume(resumed_config.clone(), &device, &saved, None).unwrap();
    let from = resumed.next_position().unwrap();
    seen.extend(losses(&mut resumed, &mut source(&resumed_config, data, from)));
    assert_eq!(seen, expected, "losses (step, f32 bits) of the resumed run differ from the uninterrupted one");
    assert!(final_whole == weights(&resumed), "final weights differ");
}

/// Gives the batches of an in-process source with NaN written into the focal features of
/// the batches at the chosen steps.
struct Poisoned {
    inner: InProcess,
    poison: Vec<u64>,
    taken: u64,
    buffer: AlignedBytes,
}

impl BatchSource for Poisoned {
    fn next_batch(&mut self) -> Result<Option<ReceivedBatch<'_>>, TransportError> {
        let Some(batch) = self.inner.next_batch()? else { return Ok(None) };
        let bytes = batch.bytes().to_vec();
        drop(batch);
        let layout = Layout::new(Dims::WOMD, scenemotion_samples::BatchRef::parse(&bytes).unwrap().scenes);
        self.buffer.as_mut_slice()[..bytes.len()].copy_from_slice(&bytes);
        if self.poison.contains(&self.taken) {
            let (start, _) = layout.span(Array::FocalCont);
            self.buffer.as_mut_slice()[start..start + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        }
        self.taken += 1;
        Ok(Some(ReceivedBatch::local(&self.buffer.as_slice()[..bytes.len()])))
    }

    fn position(&self) -> Option<Position> {
        self.inner.position()
    }
}

#[test]
fn non_finite_steps_are_skipped_counted_and_stop_the_run_when_they_persist() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(6);
    let device = burn::prelude::Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let config = config(dir.path(), &["guard.max_nonfinite_in_row=2"]);
    let poisoned = |steps: Vec<u64>| Poisoned {
        inner: source(&config, data, Position::default()),
        poison: steps,
        taken: 0,
        buffer: AlignedBytes::zeroed(plan(&config, data.len()).max_batch_bytes()),
    };

    // One bad batch: skipped, counted, the run goes on and the weights stay finite, with the
    // gradients on the host or on the device.
    for path in [GradientPath::Host, GradientPath::Device] {
        let mut on_path = config.clone();
        on_path.backend.gradients = path;
        let mut trainer = Trainer::new(on_path, &device, None);
        let mut reports = Vec::new();
        trainer
            .run(&mut poisoned(vec![1]), None, &AtomicBool::new(false), &mut |r: &StepReport| reports.push(r.clone()))
            .unwrap();
        assert_eq!(reports.len(), 9, "{path:?}");
        assert!(reports[1].skipped && !reports[1].loss.is_finite(), "{path:?}");
        assert!(reports.iter().enumerate().all(|(i, r)| i == 1 || (!r.skipped && r.loss.is_finite())), "{path:?}");
        assert_eq!(trainer.state.skipped_steps, 1, "{path:?}");
        assert!(values(&trainer).iter().all(|v| v.is_finite()), "{path:?}");
    }

    // Two in a row: a clear error naming the step and batch.
    let mut trainer = Trainer::new(config.clone(), &device, None);
    let err =
        trainer.run(&mut poisoned(vec![3, 4]), None, &AtomicBool::new(false), &mut |_: &StepReport| {}).unwrap_err();
    assert!(matches!(err, TrainError::NonFinite { count: 2, step: 5, .. }), "{err}");
    assert!(err.to_string().contains("batch 1:1"), "{err}");
}

/// The device path queues the update before it reads the loss back; a step found not finite
/// is skipped by the device's flag and its count taken back: weights and optimizer state as
/// before it, so that the next step makes the update of a trainer that never saw the bad batch.
#[test]
fn a_step_skipped_on_the_device_path_leaves_the_weights_and_the_optimizer_as_they_were() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(4);
    let device = burn::prelude::Device::flex();
    let dir = tempfile::tempdir().unwrap();
    // No dropout: a step's number seeds it, and the trainers' step numbers differ by the skip.
    let mut c = config(dir.path(), &["backend.gradients=\"device\""]);
    c.model.dropout = 0.0;
    let (mut skipping, mut clean) = (Trainer::new(c.clone(), &device, None), Trainer::new(c.clone(), &device, None));
    let started = weights(&skipping);
    let mut bad = Poisoned {
        inner: source(&c, data, Position::default()),
        poison: vec![0],
        taken: 0,
        buffer: AlignedBytes::zeroed(plan(&c, data.len()).max_batch_bytes()),
    };
    let received = bad.next_batch().unwrap().unwrap();
    let report = skipping.step(&[received.batch().unwrap()]).unwrap();
    assert!(report.skipped && !report.loss.is_finite());
    assert_eq!(report.transfers.readbacks, 1);
    drop(received);
    assert!(weights(&skipping) == started, "the weights are those before the skipped step");
    let mut good = source(&c, data, Position::default());
    let received = good.next_batch().unwrap().unwrap();
    let batch = received.batch().unwrap();
    let (a, b) =
        (skipping.step(std::slice::from_ref(&batch)).unwrap(), clean.step(std::slice::from_ref(&batch)).unwrap());
    assert!(!a.skipped && a.loss.to_bits() == b.loss.to_bits());
    assert!(weights(&skipping) == weights(&clean), "the update after the skip is that of a first step");
}

#[test]
fn checkpoints_keep_the_newest_and_ignore_partial_ones() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(6);
    let device = burn::prelude::Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let config = config(dir.path(), &["checkpoint.every_steps=2", "checkpoint.keep_last=2"]);
    let mut trainer = Trainer::new(config.clone(), &device, None);
    losses(&mut trainer, &mut source(&config, data, Position::default()));
    let root = dir.path().join("checkpoints");
    let steps: Vec<u64> = checkpoint::list(&root).unwrap().iter().map(|c| c.state.step).collect();
    assert_eq!(steps, vec![8, 9]);

    // What a crash mid-save leaves: a partial folder, and a step folder missing its files.
    std::fs::create_dir(root.join(".partial-step-00000010")).unwrap();
    std::fs::write(root.join(".partial-step-00000010/model.bpk"), b"half a file").unwrap();
    std::fs::create_dir(root.join("step-00000011")).unwrap();
    let latest = checkpoint::latest(&root).unwrap().unwrap();
    assert_eq!(latest.state.step, 9, "the newest complete checkpoint is found");
    let resumed = Trainer::resume(config.clone(), &device, &latest, None).unwrap();
    assert_eq!(resumed.next_position(), None, "the run was over");
}

/// Every weight, in module order.
fn values(trainer: &Trainer) -> Vec<f32> {
    weights(trainer).into_iter().map(f32::from_bits).collect()
}

#[test]
fn accumulated_micro_batches_make_the_update_of_one_larger_batch() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(8);
    let device = burn::prelude::Device::flex();
    let run = |extra: &[&str]| {
        let dir = tempfile::tempdir().unwrap();
        let mut c = config(dir.path(), extra);
        // Without dropout: a micro-batch's masks are not those of its rows in the larger batch.
        c.model.dropout = 0.0;
        let mut trainer = Trainer::new(c.clone(), &device, None);
        let seen = losses(&mut trainer, &mut source(&c, data, Position::default()));
        (seen.len(), values(&trainer))
    };
    // 8 scenes an epoch: 2 steps of one batch of 4, or 2 steps of two micro-batches of 2.
    let (steps, whole) = run(&["data.batch_scenes=4"]);
    let (micro_steps, accumulated) = run(&["data.batch_scenes=2", "data.accumulate=2"]);
    assert_eq!((steps, micro_steps), (6, 6), "3 epochs of 2 steps either way");
    let scale = whole.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = scenemotion_testkit::largest_difference("accumulated weights", &accumulated, &whole);
    // Summation order only (each micro-batch pads to its own longest view): a few 1e-6.
    assert!(worst / scale < 5e-5, "the accumulated run differs by {:.2e} of the weights' scale", worst / scale);
    eprintln!(
        "2 micro-batches of 2 against batches of 4: largest difference {:.2e} of the weights' scale",
        worst / scale
    );
    // And not by accident: one micro-batch per step is another update.
    let (_, halves) = run(&["data.batch_scenes=2"]);
    let apart = whole.iter().zip(&halves).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(apart / scale > 1e-3, "batches of 2 should train differently: {:.2e}", apart / scale);
}

/// The device gradient path against the host path on the CPU backend, with two micro-batches a
/// step: the host path reads back every parameter's gradient (and three loss values per
/// micro-batch) and uploads each again; the device path reads back four values, together, and
/// uploads nothing. Both train alike: the same first loss to f32's rounding of a sum, then
/// within an f32 norm's rounding (the host sums the squares and the losses in f64).
#[test]
fn the_device_gradient_path_reads_back_four_values_a_step_and_trains_as_the_host_path() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(8);
    let device = burn::prelude::Device::flex();
    let run = |path: &str| {
        let dir = tempfile::tempdir().unwrap();
        let gradients = format!("backend.gradients={path:?}");
        // A clip low enough to scale every step's gradients.
        let c = config(dir.path(), &[&gradients, "data.accumulate=2", "optim.clip_norm=0.05"]);
        let mut trainer = Trainer::new(c.clone(), &device, None);
        let mut reports = Vec::new();
        trainer
            .run(&mut source(&c, data, Position::default()), None, &AtomicBool::new(false), &mut |r: &StepReport| {
                reports.push(r.clone())
            })
            .unwrap();
        (reports, values(&trainer), parameter_tensors(&trainer))
    };
    let (host, host_weights, tensors) = run("host");
    let (device_run, device_weights, _) = run("device");
    assert_eq!(host.len(), 6);
    for r in &host {
        assert_eq!(r.transfers.readbacks, 2 * 3 + 2 * tensors, "step {}: loss parts and gradients", r.step);
        assert_eq!(r.transfers.uploads, 1, "step {}: the gradients at once", r.step);
    }
    let (host_first, device_first) = (host[0].transfers, device_run[0].transfers);
    eprintln!(
        "a step's transfers, host path: {} read back ({} B), {} uploaded ({} B); device path: {} read back ({} B), {} uploaded",
        host_first.readbacks,
        host_first.bytes_to_host,
        host_first.uploads,
        host_first.bytes_to_device,
        device_first.readbacks,
        device_first.bytes_to_host,
        device_first.uploads
    );
    for (h, d) in host.iter().zip(&device_run) {
        assert_eq!(
            d.transfers,
            scenemotion_training::transfers::Transfers {
                readbacks: 1,
                bytes_to_host: 16,
                uploads: 0,
                bytes_to_device: 0
            },
            "step {}",
            d.step
        );
        assert!(!d.skipped && h.gradient_norm > 0.05, "step {}: clipped", d.step);
        let relative = |a: f64, b: f64| (a - b).abs() / a.abs();
        assert!(
            relative(h.gradient_norm, d.gradient_norm) < 1e-4,
            "step {}: norms {} and {}",
            h.step,
            h.gradient_norm,
            d.gradient_norm
        );
        assert!(relative(h.loss, d.loss) < 1e-4, "step {}: losses {} and {}", h.step, h.loss, d.loss);
    }
    // The same forward passes; their two losses added in f32 on the device, in f64 on the host.
    let first = (host[0].loss - device_run[0].loss).abs() / host[0].loss;
    assert!(first < 1e-6, "the first step's losses differ by {first:.2e}");
    let scale = host_weights.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = scenemotion_testkit::largest_difference("device-path weights", &device_weights, &host_weights);
    eprintln!("after 6 steps the paths' weights differ by {:.2e} of their scale", worst / scale);
    assert!(worst / scale < 1e-4, "the paths' weights differ by {:.2e} of their scale", worst / scale);
}

/// Two ranks, two micro-batches a step: the host path reads back every micro-batch's loss
/// parts and every gradient; the device path reads back the loss parts once and each
/// all-reduce bucket once. Both upload each bucket once, and train to the same bit.
#[test]
fn two_ranks_pack_their_gradients_into_buckets_and_train_as_the_host_path() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let data = scenes(8);
    let run = |path: &str| {
        let port = scenemotion_collective::free_fixed_port().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let gradients = format!("backend.gradients={path:?}");
        let mut c = config(dir.path(), &[&gradients, "data.accumulate=2", "optim.clip_norm=0.05"]);
        // No dropout: the ranks share burn's process-wide generator here.
        c.model.dropout = 0.0;
        let trainers: Vec<_> = (0..2).map(|_| Trainer::new(c.clone(), &burn::prelude::Device::flex(), None)).collect();
        let ranks: Vec<_> = trainers
            .into_iter()
            .enumerate()
            .map(|(rank, trainer)| {
                let c = c.clone();
                std::thread::spawn(move || {
                    let dp = two_rank_job(rank, port, "packed", 1);
                    let bucket_elements = dp.bucket_elements;
                    let mut trainer = trainer.with_data_parallel(dp).unwrap();
                    let mut reports = Vec::new();
                    trainer
                        .run(
                            &mut rank_source(&c, data, rank, 2),
                            None,
                            &AtomicBool::new(false),
                            &mut |r: &StepReport| reports.push(r.clone()),
                        )
                        .unwrap();
                    let shape = (parameter_tensors(&trainer), buckets(&trainer, bucket_elements));
                    (reports, weights(&trainer), shape)
                })
            })
            .collect();
        let mut joined: Vec<_> = ranks.into_iter().map(|r| r.join().unwrap()).collect();
        joined.swap_remove(0)
    };
    let (host, host_weights, (tensors, bucket_count)) = run("host");
    let (device_run, device_weights, _) = run("device");
    assert!(bucket_count > 1, "the tiny model fills {bucket_count} bucket");
    assert_eq!(host.len(), 3);
    eprintln!(
        "a two-rank step's transfers, {tensors} parameters in {bucket_count} buckets: host path {:?}; device path {:?}",
        host[0].transfers, device_run[0].transfers
    );
    for (h, d) in host.iter().zip(&device_run) {
        assert_eq!(
            (h.transfers.readbacks, h.transfers.uploads),
            (2 * 3 + 2 * tensors, bucket_count),
            "host step {}",
            h.step
        );
        assert_eq!(
            (d.transfers.readbacks, d.transfers.uploads),
            (1 + bucket_count, bucket_count),
            "device step {}",
            d.step
        );
        assert_eq!(d.transfers.bytes_to_device, h.transfers.bytes_to_device);
        assert!(!d.skipped && d.gradient_norm > 0.05, "step {}: clipped", d.step);
        assert_eq!(h.gradient_norm, d.gradient_norm, "step {}", h.step);
    }
    assert!(host_weights == device_weights, "the two paths' weights differ");
}

/// `metrics.trace_steps` writes the window's timelines as Chrome-trace JSON, each step's spans
/// in the order the step ran them; a window that is not [FIRST, LAST] from step 1 is refused.
#[test]
fn a_window_of_steps_writes_its_timelines() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let c = config(dir.path(), &["metrics.trace_steps=[2, 3]"]);
    let mut trainer = Trainer::new(c.clone(), &burn::prelude::Device::flex(), None);
    let mut steps = Vec::new();
    trainer
        .run(&mut source(&c, scenes(8), Position::default()), None, &AtomicBool::new(false), &mut |r: &StepReport| {
            steps.push((r.step, r.timeline.len()))
        })
        .unwrap();
    assert!(
        steps.len() > 3 && steps.iter().all(|&(_, spans)| spans == 0),
        "{steps:?}: the window's spans go to the file"
    );
    let trace: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("trace/rank-0.json")).unwrap()).unwrap();
    let events = trace["traceEvents"].as_array().unwrap();
    for step in [2, 3] {
        let names: Vec<_> = events
            .iter()
            .filter(|e| e["ph"] == "X" && e["args"]["step"] == step)
            .map(|e| e["name"].as_str().unwrap())
            .collect();
        assert_eq!(
            names,
            [
                "wait for data",
                "upload inputs",
                "forward",
                "read back loss (waits for the device)",
                "backward",
                "read back gradients",
                "unscale, norm and clip",
                "upload gradients",
                "optimizer"
            ],
            "step {step}"
        );
    }
    assert!(events.iter().all(|e| e["ph"] != "X" || [2, 3].contains(&e["args"]["step"].as_u64().unwrap())));
    for window in ["[0, 2]", "[3, 2]", "[4]"] {
        let refused = TrainConfig::parse("", &[format!("metrics.trace_steps={window}")]).unwrap_err();
        assert!(refused.to_string().contains("give [FIRST, LAST]"), "{window}: {refused}");
    }
}
