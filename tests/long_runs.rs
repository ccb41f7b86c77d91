//! Long runs as clusters treat them: a trainer stopped by SIGTERM between checkpoints saves the
//! step it was on and, resumed, ends with an undisturbed run's weights; a requeued finished run
//! does no harm; a damaged checkpoint is refused with its file named and the newest good one
//! is used; a full or read-only run folder stops the run naming what it cannot write, with the
//! earlier checkpoints intact; a configuration that gives no step says why before training; a
//! /dev/shm too small for a job's batches is found before anything starts. Through every stop
//! and kill, the run's TensorBoard history holds each step once, with the undisturbed run's
//! values, and TensorBoard's own reader sees the same.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use scenemotion_telemetry::events::read_scalars;

use scenemotion_e2e::{
    TINY_MODEL, assert_same_weights, final_weights, generated_splits, newest_checkpoint, python_module, run, run_ok,
    scenemotion_bin, skip, workspace_root,
};

/// The exit status of a run stopped on request.
const STOPPED: i32 = 75;

/// A tiny model on 2-scene batches, no validation, no metrics endpoint.
fn train_args(out: &Path, train: &str, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        workspace_root().join("configs/smoke.toml").display().to_string(),
        format!("run.out={:?}", out.display().to_string()),
        format!("data.train=[{train:?}]"),
        "data.val=[]".into(),
        "data.batch_scenes=2".into(),
        "metrics.addr=\"\"".into(),
    ];
    args.extend(TINY_MODEL.iter().chain(extra).map(|s| s.to_string()));
    args
}

fn refs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

/// A running `scenemotion` whose log lines arrive on a channel.
struct Running {
    child: Child,
    lines: mpsc::Receiver<String>,
    log: Vec<String>,
}

fn spawn(args: &[String]) -> Running {
    let mut child = Command::new(scenemotion_bin())
        .args(args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("scenemotion starts");
    let (tx, lines) = mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    Running { child, lines, log: Vec::new() }
}

impl Running {
    fn wait_for(&mut self, needle: &str, within: Duration) {
        let deadline = Instant::now() + within;
        loop {
            match self.lines.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(line) => {
                    let found = line.contains(needle);
                    self.log.push(line);
                    if found {
                        return;
                    }
                }
                Err(_) => panic!("no `{needle}` in the log:\n{}", self.log.join("\n")),
            }
        }
    }

    fn signal(&self, signal: libc::c_int) {
        // SAFETY: kill(2) on a child this test spawned and has not reaped.
        unsafe { libc::kill(self.child.id() as i32, signal) };
    }

    /// Waits for the exit; returns its status code and the whole log.
    fn finish(mut self, within: Duration) -> (Option<i32>, String) {
        let deadline = Instant::now() + within;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(100));
                self.log.extend(self.lines.try_iter());
                return (status.code(), self.log.join("\n"));
            }
            self.log.extend(self.lines.try_iter());
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("did not finish:\n{}", self.log.join("\n"));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn checkpoint_names(out: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .map(|entries| entries.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    names.sort();
    names
}

type History = std::collections::BTreeMap<String, Vec<(i64, f64)>>;

fn history(run: &Path) -> History {
    read_scalars(&run.join("events")).unwrap()
}

/// The training and validation curves of two runs are the same, step for step and bit for bit,
/// each step once.
fn assert_same_history(want: &History, got: &History, steps: i64) {
    let loss: Vec<i64> = want["train/loss"].iter().map(|p| p.0).collect();
    assert_eq!(loss, (1..=steps).collect::<Vec<_>>(), "every step once in the undisturbed run");
    assert_eq!(want.keys().collect::<Vec<_>>(), got.keys().collect::<Vec<_>>());
    for (tag, points) in want {
        // Timings differ between runs; the model's figures do not.
        if tag.ends_with("_per_second") || tag.ends_with("_share") {
            assert_eq!(points.len(), got[tag].len(), "{tag}");
            continue;
        }
        assert_eq!(points, &got[tag], "{tag}");
    }
}

/// The scalars of a run's history as TensorBoard's `EventAccumulator` reads them (None, with a
/// message, where the Python package is not installed).
fn tensorboard_scalars(events: &Path) -> Option<History> {
    let script = r#"
import json, sys
from tensorboard.backend.event_processing import event_accumulator as ea
acc = ea.EventAccumulator(sys.argv[1], size_guidance={ea.SCALARS: 0})
acc.Reload()
print(json.dumps({t: [[e.step, e.value] for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}))
"#;
    if !python_module(
        "a_trainer_stopped_by_sigterm_saves_its_step_and_resumes_to_an_undisturbed_runs_weights (TensorBoard's reader)",
        "tensorboard",
        "-r tests/requirements.txt",
    ) {
        return None;
    }
    let out = Command::new("python3").args(["-c", script, events.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let tags = json.as_object().unwrap();
    Some(
        tags.iter()
            .map(|(tag, points)| {
                // The values are f32s; JSON's decimal is rounded back to one.
                let value = |p: &serde_json::Value| f64::from(p.as_f64().unwrap() as f32);
                let points = points.as_array().unwrap().iter().map(|p| (p[0].as_i64().unwrap(), value(&p[1])));
                (tag.clone(), points.collect())
            })
            .collect(),
    )
}

#[test]
fn a_trainer_stopped_by_sigterm_saves_its_step_and_resumes_to_an_undisturbed_runs_weights() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = generated_splits(&dir.path().join("data"), 24, 2);
    // 12 steps an epoch, 96 in all; no periodic checkpoint; validation every 4 epochs.
    let data_val = format!("data.val=[{val:?}]");
    let extra = ["schedule.joint_epochs=6", "schedule.marginal_epochs=2", "checkpoint.every_steps=1000", &data_val];

    let calm = dir.path().join("calm");
    let stdout = run_ok(&refs(&train_args(&calm, &train, &extra)));
    assert!(stdout.starts_with("run complete: 96 steps"), "{stdout}");
    let events = calm.join("events");
    assert!(stdout.contains(&format!("open it with `tensorboard --logdir {}`", events.display())), "{stdout}");
    let (_, calm_weights) = final_weights(&calm, dir.path());
    let calm_history = history(&calm);
    for tag in [
        "train/loss",
        "train/nll_joint",
        "train/nll_marginal",
        "train/cross_entropy",
        "train/learning_rate",
        "train/gradient_norm",
        "train/skipped_steps",
        "train/scenes_per_second",
        "train/collective_wait_share",
        "val/loss",
        "val/min_ade",
        "val/min_fde",
        "val/constant_velocity_ade",
        "val/waymo/mAP",
        "val/waymo/soft_mAP",
        "val/waymo/min_ade",
        "val/waymo/miss_rate",
        "val/waymo/overlap_rate",
        "val/waymo/vehicle/mAP",
        "val/constant_velocity/waymo/mAP",
    ] {
        assert!(calm_history.contains_key(tag), "{tag} in {:?}", calm_history.keys());
    }
    assert!(
        calm_history["val/waymo/mAP"].iter().all(|p| (0.0..=1.0).contains(&p.1)),
        "{:?}",
        calm_history["val/waymo/mAP"]
    );
    // The joint stage is epochs 0 to 5 (steps 1 to 72); validations after epochs 4 and 8.
    assert_eq!(calm_history["train/nll_joint"].last().unwrap().0, 72);
    assert_eq!(calm_history["val/min_ade"].iter().map(|p| p.0).collect::<Vec<_>>(), [48, 96]);

    let stopped = dir.path().join("stopped");
    let args = train_args(&stopped, &train, &extra);
    let mut trainer = spawn(&args);
    trainer.wait_for("training on", Duration::from_secs(60));
    std::thread::sleep(Duration::from_millis(700));
    let asked = Instant::now();
    trainer.signal(libc::SIGTERM);
    let (code, log) = trainer.finish(Duration::from_secs(60));
    let took = asked.elapsed();
    assert_eq!(code, Some(STOPPED), "{log}");
    let at = log
        .split("stopped on request (SIGTERM) at step ")
        .nth(1)
        .and_then(|rest| rest.split(',').next())
        .and_then(|step| step.parse::<u64>().ok())
        .unwrap_or_else(|| panic!("no stop message:\n{log}"));
    assert!(at > 0 && at < 96, "stopped at step {at}, not between the first and the last:\n{log}");
    let names = checkpoint_names(&stopped);
    assert_eq!(names.last(), Some(&format!("step-{at:08}")), "the step it was on is saved: {names:?}");
    eprintln!("SIGTERM to exit with the checkpoint of step {at}: {} ms", took.as_millis());
    assert_eq!(history(&stopped)["train/loss"].last().unwrap().0, at as i64, "the history up to the saved step");

    // Resumed, it ends exactly where the undisturbed run ended, with the same history.
    let stdout = run_ok(&refs(&args));
    assert!(stdout.starts_with("run complete:"), "{stdout}");
    let (step, weights) = final_weights(&stopped, dir.path());
    assert_eq!(step, "step-00000096");
    assert_same_weights(&calm_weights, &weights, "stopped and resumed against undisturbed");
    assert_same_history(&calm_history, &history(&stopped), 96);
    if let Some(seen) = tensorboard_scalars(&stopped.join("events")) {
        assert_same_history(&calm_history, &seen, 96);
    }

    // A requeued job of a finished run says so, succeeds and changes nothing.
    let newest = stopped.join("checkpoints").join(&step);
    let before = std::fs::read(newest.join("model.bpk")).unwrap();
    let stdout = run_ok(&refs(&args));
    assert!(stdout.starts_with("run already complete: 0 steps"), "{stdout}");
    assert_eq!(std::fs::read(newest.join("model.bpk")).unwrap(), before);
    assert_same_history(&calm_history, &history(&stopped), 96);
}

/// A trainer killed between checkpoints had written steps its checkpoint does not hold (and
/// maybe half a record); resumed, it writes them again, once.
#[test]
fn a_killed_trainers_history_is_cut_back_to_its_checkpoint_and_continues_once() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    // 8 steps an epoch, 48 in all; a checkpoint every 10 steps.
    let extra = ["schedule.joint_epochs=4", "schedule.marginal_epochs=2", "checkpoint.every_steps=10"];
    let calm = dir.path().join("calm");
    run_ok(&refs(&train_args(&calm, &train, &extra)));

    let killed = dir.path().join("killed");
    let args = train_args(&killed, &train, &extra);
    let mut trainer = spawn(&args);
    trainer.wait_for("checkpoints/step-00000010", Duration::from_secs(60));
    std::thread::sleep(Duration::from_millis(300));
    trainer.signal(libc::SIGKILL);
    let (code, log) = trainer.finish(Duration::from_secs(60));
    assert_eq!(code, None, "killed: {log}");
    let written = history(&killed)["train/loss"].last().map_or(0, |p| p.0);
    let saved: i64 = checkpoint_names(&killed).last().unwrap()["step-".len()..].parse().unwrap();
    eprintln!("killed with steps up to {written} in the history and the checkpoint of step {saved}");

    let mut resumed = spawn(&args);
    let (code, log) = {
        resumed.wait_for("resuming from", Duration::from_secs(60));
        resumed.finish(Duration::from_secs(120))
    };
    assert_eq!(code, Some(0), "{log}");
    if written > saved {
        assert!(log.contains(&format!("history cut back to step {saved}")), "{log}");
    }
    assert_same_history(&history(&calm), &history(&killed), 48);
}

/// Flips one bit in the middle of a file.
fn flip_a_bit(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_damaged_checkpoint_is_refused_by_name_and_the_newest_good_one_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    let out = dir.path().join("run");
    // 8 steps an epoch, 16 in all; checkpoints at 8, 12 and 16 kept.
    let args = train_args(
        &out,
        &train,
        &[
            "schedule.joint_epochs=1",
            "schedule.marginal_epochs=1",
            "checkpoint.every_steps=4",
            "checkpoint.keep_last=3",
        ],
    );
    run_ok(&refs(&args));
    assert_eq!(checkpoint_names(&out), ["step-00000008", "step-00000012", "step-00000016"]);
    let root = out.join("checkpoints");
    let newest = root.join("step-00000016");
    let good_model = std::fs::read(newest.join("model.bpk")).unwrap();

    let verified = run_ok(&["model", "verify", newest.to_str().unwrap()]);
    assert!(verified.contains("ok"), "{verified}");
    flip_a_bit(&newest.join("model.bpk"));
    let verify = run(&["model", "verify", root.to_str().unwrap()]);
    let (stdout, stderr) = (String::from_utf8_lossy(&verify.stdout), String::from_utf8_lossy(&verify.stderr));
    assert!(!verify.status.success(), "a damaged checkpoint fails verification:\n{stdout}\n{stderr}");
    assert!(stdout.contains("step-00000016") && stdout.contains("model.bpk is damaged"), "{stdout}");
    assert!(stdout.contains("step-00000012: ok"), "the others verify: {stdout}");

    // Named explicitly, it is refused; `--resume auto` passes over it to step 12 and trains
    // steps 13 to 16 again, to the very bytes the undamaged checkpoint held.
    let mut explicit = args.clone();
    explicit.extend(["--resume".to_string(), newest.display().to_string()]);
    let refused = run(&refs(&explicit));
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && stderr.contains("model.bpk is damaged"), "{stderr}");
    // A folder that is not there is named as such, not as a checkpoint missing its files.
    let mut mistyped = args.clone();
    mistyped.extend(["--resume".to_string(), root.join("step-0000016").display().to_string()]);
    let refused = run(&refs(&mistyped));
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && stderr.contains("step-0000016: no such folder"), "{stderr}");
    let mut resumed = spawn(&args);
    resumed.wait_for("passing over a damaged checkpoint", Duration::from_secs(60));
    let (code, log) = resumed.finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{log}");
    assert!(log.contains("resuming from") && log.contains("step-00000012"), "{log}");
    assert_eq!(std::fs::read(newest.join("model.bpk")).unwrap(), good_model, "the retrained step 16");
    run_ok(&["model", "verify", root.to_str().unwrap()]);

    // A checkpoint without its digests is incomplete, and is never loaded.
    std::fs::remove_file(root.join("step-00000016/SHA256SUMS")).unwrap();
    let verify = run(&["model", "verify", root.join("step-00000016").to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&verify.stdout);
    assert!(!verify.status.success() && stdout.contains("SHA256SUMS is missing"), "{stdout}");
}

/// A tmpfs of `bytes` mounted at `at` (root only), unmounted when dropped.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, bytes: u64) -> Option<Tmpfs> {
        std::fs::create_dir_all(at).unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(at)
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Tmpfs(at.to_owned()))
    }

    fn read_only(&self) {
        let status = Command::new("mount").args(["-o", "remount,ro"]).arg(&self.0).status().unwrap();
        assert!(status.success(), "remounting {} read-only", self.0.display());
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

fn checkpoint_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir).unwrap().flatten().map(|e| e.metadata().unwrap().len()).sum()
}

#[test]
fn a_full_or_read_only_run_folder_stops_the_run_and_keeps_the_earlier_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    let extra = ["checkpoint.every_steps=2", "checkpoint.keep_last=1"];
    // How much one checkpoint takes, measured on an ordinary folder.
    let probe = dir.path().join("probe");
    let mut args = train_args(&probe, &train, &extra);
    args.push("schedule.max_steps=2".into());
    run_ok(&refs(&args));
    let one = checkpoint_bytes(&newest_checkpoint(&probe).unwrap());

    // Room for one checkpoint and a half: the second cannot be written beside the first.
    let test = "a_full_or_read_only_run_folder_stops_the_run_and_keeps_the_earlier_checkpoints";
    let Some(disk) = Tmpfs::mount(&dir.path().join("disk"), one * 3 / 2) else {
        skip(test, "a tmpfs could not be mounted", "run the tests as root, as CI does");
        return;
    };
    let out = disk.0.join("run");
    let args = train_args(&out, &train, &extra);
    let failed = run(&refs(&args));
    let stderr = String::from_utf8_lossy(&failed.stderr);
    let folder = out.join("checkpoints").display().to_string();
    assert!(!failed.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("no checkpoint could be written to {folder}")), "{stderr}");
    assert!(stderr.contains("No space left on device"), "{stderr}");
    assert_eq!(checkpoint_names(&out), ["step-00000002"], "the first kept, no partial left");
    run_ok(&["model", "verify", &folder]);

    // The same folder read-only: the resumed run stops before its first step, naming the history
    // it cannot continue; step 2 intact.
    disk.read_only();
    let failed = run(&refs(&args));
    let stderr = String::from_utf8_lossy(&failed.stderr);
    assert!(!failed.status.success(), "{stderr}");
    assert!(stderr.contains(&out.join("events").display().to_string()), "{stderr}");
    assert!(stderr.contains("Read-only file system"), "{stderr}");
    assert_eq!(checkpoint_names(&out), ["step-00000002"]);
    run_ok(&["model", "verify", &folder]);
}

#[test]
fn a_configuration_that_gives_no_step_says_why_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    run_ok(&["synth", "--out", data.to_str().unwrap(), "--scenarios", "1", "--shards", "1", "--split", "training"]);
    let train = format!("{}/training.tfrecord-*", data.display());
    // The paper's run on one scenario: a quarter of it drawn per epoch is no scene at all.
    let args = [
        "train",
        "--config",
        &workspace_root().join("configs/train-paper.toml").display().to_string(),
        &format!("run.out={:?}", dir.path().join("run").display().to_string()),
        &format!("data.train=[{train:?}]"),
        "data.batch_scenes=1",
        "backend.name=\"cpu\"",
        "metrics.addr=\"\"",
    ]
    .map(str::to_owned);
    let out: Output = run(&refs(&args));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("an epoch gives no batch") && stderr.contains("data.sampling"), "{stderr}");
    assert!(!stderr.contains("run complete"), "{stderr}");

    // A split whose every record is corrupt, skipped: nothing to train on.
    let corrupt = dir.path().join("corrupt.tfrecord");
    std::fs::write(&corrupt, vec![0x5a; 4096]).unwrap();
    let mut args = train_args(&dir.path().join("run2"), &corrupt.display().to_string(), &[]);
    args.push("data.skip_corrupt=true".into());
    let out = run(&refs(&args));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("no scenarios in") && stderr.contains("corrupt records skipped"), "{stderr}");
}

#[test]
fn a_dev_shm_too_small_for_the_jobs_batches_is_found_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 8, 2);
    // A mount namespace of its own with a 16 MB /dev/shm: 2 trainers x 2 workers of 28-scene
    // batches need about 0.5 GB.
    let out = Command::new("unshare")
        .args(["-m", "sh", "-c", "mount -t tmpfs -o size=16m tmpfs /dev/shm && exec \"$0\" \"$@\""])
        .arg(scenemotion_bin())
        .args(["launch", "--config"])
        .arg(workspace_root().join("configs/smoke.toml"))
        .args(["--trainers", "2", "--workers", "2"])
        .arg(format!("run.out={:?}", dir.path().join("run").display().to_string()))
        .arg(format!("data.train=[{train:?}]"))
        .arg("data.batch_scenes=28")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if stderr.contains("unshare failed") || stderr.contains("mount: ") {
        let test = "a_dev_shm_too_small_for_the_jobs_batches_is_found_before_anything_starts";
        skip(
            test,
            &format!("no mount namespace with a small /dev/shm: {}", stderr.trim()),
            "run the tests as root, as CI does",
        );
        return;
    }
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("shared memory at /dev/shm has") && stderr.contains("--shm-size"), "{stderr}");
    assert!(!stderr.contains("started trainer"), "nothing starts: {stderr}");
}

/// A requeue that changes what the run computes (here the learning rate) is refused, naming the
/// key, and trains nothing; paths, cadence and the step limit may change; `--fork` makes a new
/// run from the weights, in a folder of its own.
#[test]
fn a_resume_that_would_change_the_computation_is_refused_and_a_fork_is_a_new_run() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 8, 2);
    let out = dir.path().join("run");
    run_ok(&refs(&train_args(&out, &train, &["schedule.max_steps=2"])));
    let second = out.join("checkpoints/step-00000002");
    assert!(second.is_dir());

    let changed = run(&refs(&train_args(&out, &train, &["schedule.max_steps=4", "optim.lr=5e-4"])));
    let stderr = String::from_utf8_lossy(&changed.stderr);
    assert_eq!(changed.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("would change what the run computes: optim.lr (0.001 in the checkpoint, 0.0005 given)"),
        "{stderr}"
    );
    assert!(stderr.contains("--fork"), "{stderr}");
    assert_eq!(newest_checkpoint(&out).unwrap(), second, "nothing was trained");

    run_ok(&refs(&train_args(&out, &train, &["schedule.max_steps=3", "checkpoint.every_steps=1"])));
    assert_eq!(newest_checkpoint(&out).unwrap(), out.join("checkpoints/step-00000003"));

    let mut into_itself = train_args(&out, &train, &["optim.lr=5e-4"]);
    into_itself.extend(["--resume".into(), second.display().to_string(), "--fork".into()]);
    let refused = run(&refs(&into_itself));
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("give it a run.out of its own"), "{stderr}");

    let fork = dir.path().join("fork");
    let mut forked = train_args(&fork, &train, &["optim.lr=5e-4", "schedule.max_steps=1"]);
    forked.extend(["--resume".into(), second.display().to_string(), "--fork".into()]);
    run_ok(&refs(&forked));
    assert_eq!(newest_checkpoint(&fork).unwrap(), fork.join("checkpoints/step-00000001"), "a new run counts from 0");
    let config = std::fs::read_to_string(fork.join("checkpoints/step-00000001/config.toml")).unwrap();
    assert!(config.contains("lr = 0.0005"), "{config}");
}
