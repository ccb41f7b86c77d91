//! `scenemotion train` as a user runs it: a short run on generated scenes that learns and
//! serves its metrics, a trainer killed in the middle of writing a checkpoint, and runs'
//! histories plotted side by side.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use scenemotion_e2e::{
    TINY_MODEL, generated_splits, http_get, parse_exposition, run_ok, scenemotion_bin, workspace_root,
};

/// A tiny model on 2-scene batches, one joint and one marginal epoch.
fn train_args(out: &Path, train: &str, val: &str, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        workspace_root().join("configs/smoke.toml").display().to_string(),
        format!("run.out={:?}", out.display().to_string()),
        format!("data.train=[{train:?}]"),
        format!("data.val=[{val:?}]"),
        "data.batch_scenes=2".into(),
        "schedule.joint_epochs=1".into(),
        "schedule.marginal_epochs=1".into(),
        "validation.every_epochs=1".into(),
    ];
    args.extend(TINY_MODEL.iter().chain(extra).map(|s| s.to_string()));
    args
}

fn spawn(args: &[String]) -> Child {
    Command::new(scenemotion_bin())
        .args(args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("scenemotion starts")
}

const TRAINER_METRICS: &[&str] = &[
    "scenemotion_train_loss",
    "scenemotion_train_nll",
    "scenemotion_train_cross_entropy",
    "scenemotion_train_learning_rate",
    "scenemotion_train_gradient_norm",
    "scenemotion_train_step_seconds_bucket",
    "scenemotion_train_step_seconds_count",
    "scenemotion_train_data_wait_seconds_sum",
    "scenemotion_train_data_wait_ratio",
    "scenemotion_train_steps_total",
    "scenemotion_train_skipped_steps_total",
    "scenemotion_train_overflow_skipped_steps_total",
    "scenemotion_train_loss_scale",
    "scenemotion_train_scenes_total",
    "scenemotion_train_samples_total",
    "scenemotion_train_scenes_per_second",
    "scenemotion_train_epoch",
    "scenemotion_train_stage",
    "scenemotion_train_next_epoch",
    "scenemotion_train_next_batch",
    "scenemotion_checkpoint_write_seconds_count",
    "scenemotion_checkpoint_size_bytes",
    "scenemotion_validation_loss",
    "scenemotion_validation_min_ade_meters",
    "scenemotion_validation_min_fde_meters",
    "scenemotion_process_resident_memory_bytes",
    "scenemotion_train_device_readbacks_total",
    "scenemotion_train_device_to_host_bytes_total",
    "scenemotion_train_device_uploads_total",
    "scenemotion_train_host_to_device_bytes_total",
    "scenemotion_build_info",
];

#[test]
fn a_short_run_on_generated_scenes_learns_and_serves_its_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = generated_splits(&dir.path().join("data"), 24, 8);
    let out = dir.path().join("run");
    let mut child = spawn(&train_args(&out, &train, &val, &["metrics.addr=127.0.0.1:0", "run.job=\"e2e\""]));

    // The trainer logs where its metrics are.
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let logs = std::thread::spawn(move || {
        let mut all = String::new();
        for line in stderr.lines().map_while(Result::ok) {
            if let Some(rest) = line.split("metrics on http://").nth(1) {
                let _ = addr_tx.send(rest.split("/metrics").next().unwrap_or(rest).to_string());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    let addr = addr_rx.recv_timeout(Duration::from_secs(60)).expect("the trainer names its metrics address");

    // Scrape while it trains, until a few steps are counted.
    let started = Instant::now();
    let samples = loop {
        let (status, body) = http_get(&addr, "/metrics").expect("metrics endpoint answers");
        assert!(status.contains("200"), "{status}");
        let samples = parse_exposition(&body);
        let steps = samples.iter().find(|(n, _, _)| n == "scenemotion_train_steps_total").map(|s| s.2);
        if steps.is_some_and(|s| s >= 3.0) {
            break samples;
        }
        assert!(started.elapsed() < Duration::from_secs(120), "no steps counted in 2 minutes");
        std::thread::sleep(Duration::from_millis(100));
    };
    for name in TRAINER_METRICS {
        let (_, labels, _) =
            samples.iter().find(|(n, _, _)| n == name).unwrap_or_else(|| panic!("{name} is not exported"));
        assert!(labels.contains(&("job".into(), "e2e".into())), "{name} has no job label: {labels:?}");
        assert!(labels.contains(&("rank".into(), "0".into())), "{name} has no rank label: {labels:?}");
    }
    let (status, body) = http_get(&addr, "/healthz").unwrap();
    assert!(status.contains("200") && body.trim() == "ok", "{status} {body}");

    let status = child.wait().unwrap();
    let mut stdout = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take().unwrap(), &mut stdout).unwrap();
    let logs = logs.join().unwrap();
    assert!(status.success(), "train failed:\n{logs}");
    // "run complete: 24 steps (48 scenes) in ... s: ... scenes/s; loss A -> B; ..."
    let losses = stdout.split("loss ").nth(1).and_then(|s| s.split(';').next()).expect(&stdout).to_string();
    let (first, last) = losses.split_once(" -> ").expect(&stdout);
    let (first, last): (f64, f64) = (first.parse().unwrap(), last.parse().unwrap());
    assert!(stdout.starts_with("run complete: 24 steps"), "{stdout}");
    assert!(last < 0.5 * first, "the loss did not fall: {first} -> {last}\n{stdout}");
    assert!(stdout.contains("validation on 8 scenes"), "{stdout}");
    let checkpoint = out.join("checkpoints/step-00000024");
    assert!(checkpoint.join("model.bpk").is_file());

    // The weights export as safetensors: a JSON header naming the module paths.
    let file = dir.path().join("weights.safetensors");
    run_ok(&["model", "export", "--checkpoint", checkpoint.to_str().unwrap(), "--out", file.to_str().unwrap()]);
    let bytes = std::fs::read(&file).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
    assert_eq!(header["anchors"]["shape"], serde_json::json!([6, 32]), "{header}");
    assert_eq!(header["pred.fc3.weight"]["dtype"], "F32");

    // The checkpoint predicts a submission that the metrics read (6 modes a track).
    let submission = dir.path().join("model.bin");
    run_ok(&[
        "submit",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--data",
        &val,
        "--out",
        submission.to_str().unwrap(),
    ]);
    let s = scenemotion_formats::submission::decode_submission(&std::fs::read(&submission).unwrap()).unwrap();
    assert_eq!(s.scenarios.len(), 8);
    assert!(s.scenarios.iter().all(|p| p.single.iter().all(|o| o.trajectories.len() == 6)));
    let report: serde_json::Value = serde_json::from_str(&run_ok(&[
        "metrics",
        "--submission",
        submission.to_str().unwrap(),
        "--data",
        &val,
        "--json",
    ]))
    .unwrap();
    assert!(report["ALL"]["min_ade"].as_f64().unwrap() > 0.0, "{report}");

    // The waypoint-cluster analysis of the same checkpoint.
    let clusters: serde_json::Value = serde_json::from_str(&run_ok(&[
        "interactions",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--data",
        &val,
        "--json",
    ]))
    .unwrap();
    let t = &clusters["table"];
    assert!(t["agents"].as_u64().unwrap() > 8, "{clusters}");
    for row in ["all_modes_merged", "top_1", "top_3", "top_6", "avg_within_modes", "avg_random_mode_per_trajectory"] {
        let v = t[row].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&v), "{row} = {v}");
    }
    assert!(t["top_1"].as_f64() <= t["top_6"].as_f64() && t["top_6"].as_f64() <= t["all_modes_merged"].as_f64(), "{t}");
    assert_eq!(clusters["scenes"].as_array().unwrap().len(), 8);

    // Pictures: PNGs of the requested size with a drawing on them.
    let pictures = dir.path().join("pictures");
    run_ok(&[
        "render",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--data",
        &val,
        "--out",
        pictures.to_str().unwrap(),
        "--scenes",
        "2",
        "--size",
        "512",
    ]);
    let files: Vec<_> = std::fs::read_dir(&pictures).unwrap().flatten().map(|e| e.path()).collect();
    assert_eq!(files.len(), 2);
    for file in files {
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&file).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut pixels).unwrap();
        assert_eq!((info.width, info.height, info.color_type), (512, 512, png::ColorType::Rgb));
        let background = [pixels[0], pixels[1], pixels[2]];
        let drawn = pixels.chunks(3).filter(|p| *p != background).count();
        let colours: std::collections::BTreeSet<&[u8]> = pixels.chunks(3).collect();
        assert!(drawn > 512 * 512 / 50, "{}: only {drawn} pixels drawn", file.display());
        assert!(colours.len() > 20, "{}: {} colours", file.display(), colours.len());
    }
}

#[test]
fn a_trainer_killed_while_writing_a_checkpoint_resumes_from_the_previous_one() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = generated_splits(&dir.path().join("data"), 24, 4);
    let out = dir.path().join("run");
    let checkpoints = out.join("checkpoints");
    let args =
        train_args(&out, &train, &val, &["checkpoint.every_steps=1", "checkpoint.keep_last=3", "metrics.addr=\"\""]);

    // Kill the trainer the moment a partial checkpoint folder appears (after a complete one).
    let mut child = spawn(&args);
    let caught = loop {
        let names: Vec<String> = std::fs::read_dir(&checkpoints)
            .map(|entries| entries.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
            .unwrap_or_default();
        let complete = names.iter().any(|n| n.starts_with("step-"));
        if complete && names.iter().any(|n| n.starts_with(".partial-")) {
            child.kill().unwrap();
            child.wait().unwrap();
            break true;
        }
        if child.try_wait().unwrap().is_some() {
            break false;
        }
        std::thread::sleep(Duration::from_micros(200));
    };
    assert!(caught, "the run ended before a save could be interrupted");
    let steps: Vec<String> = std::fs::read_dir(&checkpoints)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step-"))
        .collect();
    assert!(!steps.is_empty(), "no complete checkpoint before the interrupted one");

    // Resuming picks the newest complete checkpoint, ignores the partial one and finishes.
    let mut resumed = args.clone();
    resumed.extend(["--resume".to_string(), "auto".to_string()]);
    let refs: Vec<&str> = resumed.iter().map(String::as_str).collect();
    let stdout = run_ok(&refs);
    assert!(stdout.starts_with("run complete:"), "{stdout}");
    let left: Vec<String> = std::fs::read_dir(&checkpoints)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(left.iter().all(|n| !n.starts_with(".partial-")), "a partial checkpoint was left: {left:?}");
    assert!(left.contains(&"step-00000024".to_string()), "{left:?}");
    assert_eq!(left.len(), 3, "keep_last = 3: {left:?}");
}

#[test]
fn a_trainer_fed_by_worker_processes_trains_exactly_as_in_process() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = generated_splits(&dir.path().join("data"), 12, 4);
    let in_process = run_ok(
        &train_args(&dir.path().join("a"), &train, &val, &["metrics.addr=\"\""])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );

    // The same run, its batches built by two `scenemotion worker` processes (same seed, epochs,
    // batch size and sampling as the run config) and read from shared memory.
    let job = format!("e2e-train-{}", std::process::id());
    let workers: Vec<Child> = (0..2)
        .map(|w| {
            Command::new(scenemotion_bin())
                .args([
                    "worker",
                    "--data",
                    &train,
                    "--job",
                    &job,
                    "--worker",
                    &w.to_string(),
                    "--workers",
                    "2",
                    "--seed",
                    "0",
                    "--epochs",
                    "2",
                    "--batch-scenes",
                    "2",
                    "--sampling",
                    "shuffle",
                    "--stall-timeout-s",
                    "120",
                ])
                .env("RUST_LOG", "warn")
                .stderr(Stdio::piped())
                .spawn()
                .expect("worker starts")
        })
        .collect();
    let args = train_args(
        &dir.path().join("b"),
        &train,
        &val,
        &["metrics.addr=\"\"", "data.source=\"workers\"", "data.workers=2", &format!("run.job={job:?}")],
    );
    let from_workers = run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    for worker in workers {
        let out = worker.wait_with_output().unwrap();
        assert!(out.status.success(), "worker failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let losses = |s: &str| s.split("loss ").nth(1).and_then(|l| l.split(';').next()).map(str::to_string);
    assert!(losses(&in_process).is_some(), "{in_process}");
    assert_eq!(losses(&in_process), losses(&from_workers), "in process:\n{in_process}\nfrom workers:\n{from_workers}");
    let validation = |s: &str| s.lines().find(|l| l.starts_with("validation")).map(str::to_string);
    assert_eq!(validation(&in_process), validation(&from_workers));
}

/// `scenemotion plot` of two runs: one panel a metric, each run's curve in its colour in every
/// panel it has data for, read from the runs' event files.
#[test]
fn plot_draws_each_runs_curves_from_its_history() {
    use scenemotion_render::plot::run_color;

    let dir = tempfile::tempdir().unwrap();
    let (train, val) = generated_splits(&dir.path().join("data"), 8, 2);
    let (slow, fast) = (dir.path().join("slow"), dir.path().join("fast"));
    for (out, lr) in [(&slow, "optim.lr=1e-4"), (&fast, "optim.lr=3e-3")] {
        let args = train_args(out, &train, &val, &["metrics.addr=\"\"", lr]);
        run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    }
    let picture = dir.path().join("runs.png");
    let (slow_arg, fast_arg, out) =
        (slow.to_str().unwrap(), fast.join("events").display().to_string(), picture.display().to_string());
    let stdout = run_ok(&["plot", slow_arg, &fast_arg, "--out", &out, "--metrics", "train/loss,val/min_ade"]);
    assert!(stdout.contains("train/loss, val/min_ade of 2 runs (slow, fast)"), "{stdout}");

    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&picture).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut pixels).unwrap();
    // Two panels side by side under the legend.
    assert_eq!((info.width, info.height), (1280, 440));
    let count = |color: [u8; 3], columns: std::ops::Range<usize>| {
        let rows = 40..440;
        rows.flat_map(|y| columns.clone().map(move |x| (y * 1280 + x) * 3))
            .filter(|&i| pixels[i..i + 3] == color)
            .count()
    };
    for (run, name) in [(0, "slow"), (1, "fast")] {
        let (loss, ade) = (count(run_color(run), 0..640), count(run_color(run), 640..1280));
        // 8 steps of loss; 2 validations make a line too.
        assert!(loss > 100 && ade > 20, "{name}: {loss} loss pixels, {ade} minADE pixels");
    }

    let unknown = scenemotion_e2e::run(&["plot", slow_arg, "--out", &out, "--metrics", "val/mAP"]);
    let stderr = String::from_utf8_lossy(&unknown.stderr);
    assert!(!unknown.status.success() && stderr.contains("no run has `val/mAP`; the runs hold: train/"), "{stderr}");
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let nothing = scenemotion_e2e::run(&["plot", empty.to_str().unwrap(), "--out", &out]);
    let stderr = String::from_utf8_lossy(&nothing.stderr);
    assert!(stderr.contains("no TensorBoard event files with scalars"), "{stderr}");
}
