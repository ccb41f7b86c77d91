//! A rank's whole run driven as a library (`run::train`), as the CLI drives it: from a config
//! text, overrides and a resume choice, on generated shards, with the hooks a caller provides.

mod common;

use std::path::Path;
use std::sync::atomic::AtomicBool;

use burn::prelude::Device;
use scenemotion_training::run::{FromCheckpoint, RunHooks, RunRequest, plan, train};
use scenemotion_training::trainer::RunEnd;
use scenemotion_training::{StepReport, TrainConfig, TrainError};

/// A CPU-only build's hooks, recording what the run showed.
#[derive(Default)]
struct Recorded {
    indexed: std::sync::Mutex<Vec<(u64, u64)>>,
    started: Option<(u64, u64)>,
    steps: Vec<u64>,
}

impl RunHooks for Recorded {
    fn device(&self, name: &str, _index: usize) -> Result<Device, String> {
        match name {
            "cpu" => Ok(Device::flex()),
            other => Err(format!("this build has no {other} backend")),
        }
    }

    fn indexing(&self, done: u64, total: u64) {
        self.indexed.lock().unwrap().push((done, total));
    }

    fn started(&mut self, done: u64, limit: u64) {
        self.started = Some((done, limit));
    }

    fn stepped(&mut self, report: &StepReport) {
        self.steps.push(report.step);
    }
}

fn smoke_text() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/smoke.toml")).unwrap()
}

/// The smoke config with the tiny model on `shard`, writing to `out`, without validation or
/// metrics endpoint.
fn overrides(shard: &Path, out: &Path, extra: &[&str]) -> Vec<String> {
    let mut o: Vec<String> = vec![
        format!("run.out={:?}", out.display().to_string()),
        format!("data.train=[{:?}]", shard.display().to_string()),
        "data.val=[]".into(),
        "metrics.addr=\"\"".into(),
        "model.hidden=32".into(),
        "model.feed_forward=64".into(),
        "model.red_tokens=8".into(),
        "model.motion_layers=1".into(),
        "model.head_hidden=64".into(),
        "checkpoint.every_steps=2".into(),
    ];
    o.extend(extra.iter().map(|s| s.to_string()));
    o
}

fn request<'a>(text: &'a str, overrides: &'a [String], resume: &'a str) -> RunRequest<'a> {
    RunRequest { config_text: text, overrides, resume, from_checkpoint: FromCheckpoint::Resume }
}

#[test]
fn a_run_trains_to_its_step_limit_resumes_exactly_and_refuses_what_would_change_it() {
    let _one = common::ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let shard = dir.path().join("train.tfrecord-00000-of-00001");
    scenemotion_synth::write_shard(&shard, 3, 0..8, None).unwrap();
    let text = smoke_text();
    let stop = AtomicBool::new(false);

    // Four steps in one go.
    let straight = overrides(&shard, &dir.path().join("straight"), &["schedule.max_steps=4"]);
    let mut hooks = Recorded::default();
    let whole = train(&request(&text, &straight, "auto"), &mut hooks, &stop).unwrap();
    assert_eq!((whole.steps, whole.end), (4, RunEnd::StepLimit));
    assert_eq!(hooks.started, Some((0, 4)));
    assert_eq!(hooks.steps, [1, 2, 3, 4]);
    assert_eq!(hooks.indexed.lock().unwrap().last(), Some(&(1, 1)), "one shard indexed");
    assert!(whole.first_loss.is_some_and(f64::is_finite));

    // Two, then two more from the checkpoint: the same weights to the bit.
    let out = dir.path().join("resumed");
    let first = overrides(&shard, &out, &["schedule.max_steps=2"]);
    train(&request(&text, &first, "auto"), &mut Recorded::default(), &stop).unwrap();
    let second = overrides(&shard, &out, &["schedule.max_steps=4"]);
    let mut hooks = Recorded::default();
    let resumed = train(&request(&text, &second, "auto"), &mut hooks, &stop).unwrap();
    assert_eq!(hooks.started, Some((2, 4)));
    assert_eq!(resumed.steps, 2);
    assert_eq!(common::weights(&resumed.trainer), common::weights(&whole.trainer));

    // A resume that would change what the run computes is refused, naming the key.
    let changed = overrides(&shard, &out, &["schedule.max_steps=6", "optim.lr=0.5"]);
    let error = train(&request(&text, &changed, "auto"), &mut Recorded::default(), &stop).err().unwrap();
    assert!(matches!(&error, TrainError::Refused(m) if m.contains("optim.lr")), "{error}");
    // A fork of it is a new run, which needs a run folder of its own.
    let fork = RunRequest { from_checkpoint: FromCheckpoint::Fork, ..request(&text, &changed, "auto") };
    let error = train(&fork, &mut Recorded::default(), &stop).err().unwrap();
    assert!(error.to_string().contains("--resume DIR"), "{error}");
}

#[test]
fn a_device_the_caller_cannot_give_and_data_that_give_no_step_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let shard = dir.path().join("train.tfrecord-00000-of-00001");
    scenemotion_synth::write_shard(&shard, 3, 0..2, None).unwrap();
    let text = smoke_text();
    let stop = AtomicBool::new(false);
    let gpu = overrides(&shard, &dir.path().join("gpu"), &["backend.name=\"wgpu\""]);
    let error = train(&request(&text, &gpu, "none"), &mut Recorded::default(), &stop).err().unwrap();
    assert!(matches!(&error, TrainError::Device(m) if m == "this build has no wgpu backend"), "{error}");
    let missing = overrides(&dir.path().join("nowhere.tfrecord"), &dir.path().join("missing"), &[]);
    let error = train(&request(&text, &missing, "none"), &mut Recorded::default(), &stop).err().unwrap();
    assert!(error.to_string().contains("nowhere.tfrecord") && error.to_string().contains("no such file"), "{error}");
    assert!(!dir.path().join("missing").exists(), "nothing written for a run that cannot start");

    let config = TrainConfig::parse(&text, &overrides(&shard, dir.path(), &[])).unwrap();
    let error = plan(&config, 0, 0, 1).err().unwrap().to_string();
    assert!(error.contains("data.train holds no scenes"), "{error}");
    let error = plan(&config, 2, 0, 4).err().unwrap().to_string();
    assert!(error.contains("2 training scenes cannot feed 4 trainers"), "{error}");
    assert_eq!(plan(&config, 8, 1, 2).unwrap().share.rank, 1);
}
