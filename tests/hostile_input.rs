//! What a careless or hostile user gets: each odd flag or damaged file is refused with the
//! exit status of its kind and a message naming what is wrong, and nothing is left behind or
//! written outside the folder given.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use scenemotion_e2e::{TINY_MODEL, run, run_ok, scenemotion_bin, workspace_root};

/// Runs `scenemotion`, asserting that it fails with `code` and says `expected` without
/// panicking; returns standard error.
fn refused(args: &[&str], code: i32, expected: &str) -> String {
    let out = run(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(code), "scenemotion {args:?}: {stderr}");
    assert!(stderr.contains(expected) && !stderr.contains("panicked"), "scenemotion {args:?}: {stderr}");
    stderr
}

fn entries(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

/// `train` on the smoke config with the tiny model into `run_out`, no validation and no metrics
/// endpoint, with `extra` overrides.
fn train_args(run_out: &Path, extra: &[String]) -> Vec<String> {
    let mut args = vec![
        "train".to_string(),
        "--config".into(),
        workspace_root().join("configs/smoke.toml").display().to_string(),
        format!("run.out={:?}", run_out.display().to_string()),
        "data.val=[]".into(),
        "metrics.addr=\"\"".into(),
    ];
    args.extend(TINY_MODEL.iter().map(|s| s.to_string()).chain(extra.iter().cloned()));
    args
}

#[test]
fn a_split_name_cannot_write_outside_the_output_folder() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("inner/out");
    std::fs::create_dir_all(&out).unwrap();
    for split in ["../../escape", "a/b", "..", ""] {
        let args = ["synth", "--out", out.to_str().unwrap(), "--scenarios", "2", "--split", split];
        refused(&args, 1, "must be a plain name");
    }
    assert_eq!(entries(dir.path()), ["inner"]);
    assert!(entries(&out).is_empty());
}

#[test]
fn synth_refuses_counts_past_its_limit_and_a_stopped_run_leaves_no_shard_under_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    refused(&["synth", "--out", out, "--scenarios", "18446744073709551615"], 2, "not in 1..=2000000");
    assert!(entries(dir.path()).is_empty());
    // Four times WOMD's training split is within the limit, but not within the free space of
    // a file system in memory.
    let in_memory = Path::new("/dev/shm").join(format!("scenemotion-synth-{}", std::process::id()));
    let mut child = Command::new(scenemotion_bin())
        .args(["synth", "--out", in_memory.to_str().unwrap(), "--scenarios", "2000000"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Were the check missing, this would fill the machine's memory: it is stopped instead.
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while child.try_wait().unwrap().is_none() && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let finished = child.try_wait().unwrap().is_some();
    if !finished {
        child.kill().unwrap();
    }
    let result = child.wait_with_output().unwrap();
    let _ = std::fs::remove_dir_all(&in_memory);
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(finished && result.status.code() == Some(1), "refused at once: {stderr}");
    assert!(stderr.contains("needs about") && stderr.contains("GB free"), "{stderr}");
    let mut child = Command::new(scenemotion_bin())
        .args(["synth", "--out", out, "--scenarios", "20000"])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(3));
    child.kill().unwrap();
    child.wait().unwrap();
    let names = entries(dir.path());
    assert!(!names.iter().any(|n| n.starts_with("training")), "a cut shard under its final name: {names:?}");

    // Ctrl-C: the shards in progress are removed, partial files included, and the run exits as
    // stopped on request.
    let interrupted = dir.path().join("interrupted");
    let child = Command::new(scenemotion_bin())
        .args(["synth", "--out", interrupted.to_str().unwrap(), "--scenarios", "20000", "--shards", "4"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(3));
    // SAFETY: signalling the child this test started.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let result = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert_eq!(result.status.code(), Some(75), "{stderr}");
    assert!(stderr.contains("stopped on request (SIGINT): 0 of 4 shards written whole"), "{stderr}");
    let names = entries(&interrupted);
    assert!(names.is_empty(), "left behind: {names:?}");
}

#[test]
fn a_stopped_or_killed_av2_synth_leaves_only_whole_scenes() {
    let dir = tempfile::tempdir().unwrap();
    let start = |out: &Path| {
        Command::new(scenemotion_bin())
            .args(["synth", "--dataset", "av2", "--out", out.to_str().unwrap(), "--scenarios", "20000"])
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let whole_scenes = |split: &Path| {
        for name in entries(split) {
            assert!(!name.starts_with(".partial-"), "left behind: {name}");
            let files = entries(&split.join(&name));
            assert_eq!(files, [format!("log_map_archive_{name}.json"), format!("scenario_{name}.parquet")]);
        }
        entries(split).len()
    };

    // Ctrl-C: the scene in progress is given up; the run exits as stopped on request.
    let interrupted = dir.path().join("interrupted");
    let child = start(&interrupted);
    std::thread::sleep(Duration::from_secs(4));
    // SAFETY: signalling the child this test started.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let result = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert_eq!(result.status.code(), Some(75), "{stderr}");
    let written = whole_scenes(&interrupted.join("training"));
    assert!(written > 0, "nothing written in 4 s: {stderr}");
    assert!(
        stderr.contains(&format!("stopped on request (SIGINT): {written} of 20000 scenes written whole")),
        "{stderr}"
    );

    // Killed: at most the hidden folder of the scene in progress is left, and readers skip it.
    let killed = dir.path().join("killed");
    let mut child = start(&killed);
    std::thread::sleep(Duration::from_secs(4));
    child.kill().unwrap();
    child.wait().unwrap();
    let split = killed.join("training");
    let visible: Vec<String> = entries(&split).into_iter().filter(|n| !n.starts_with(".partial-")).collect();
    assert!(!visible.is_empty());
    for name in &visible {
        assert_eq!(entries(&split.join(name)).len(), 2, "{name} is not whole");
    }
    let index = dir.path().join("killed.arrow");
    run_ok(&["index", split.to_str().unwrap(), "--out", index.to_str().unwrap()]);
    let inspect = run_ok(&["inspect", split.to_str().unwrap()]);
    assert_eq!(inspect.matches("AV2 scenario").count(), visible.len(), "{inspect}");
}

#[test]
fn render_refuses_a_size_it_cannot_draw_before_making_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let pictures = dir.path().join("pictures");
    let args = ["render", "--checkpoint", "checkpoint", "--data", "x.tfrecord", "--size", "100000"];
    let mut args = args.to_vec();
    args.extend(["--out", pictures.to_str().unwrap()]);
    refused(&args, 2, "100000 is not in 16..=8192");
    assert!(!pictures.exists());
}

#[test]
fn train_refuses_a_cut_cache_shard_before_writing_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    run_ok(&["synth", "--out", data.to_str().unwrap(), "--scenarios", "4"]);
    let cache = dir.path().join("cache");
    let shards = format!("{}/training.tfrecord-*", data.display());
    run_ok(&["preprocess", "--data", &shards, "--out", cache.to_str().unwrap()]);
    let shard = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "arrow"))
        .expect("a cache shard");
    let length = std::fs::metadata(&shard).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&shard).unwrap().set_len(length / 2).unwrap();

    let run_out = dir.path().join("run");
    let args = train_args(&run_out, &[format!("data.train_cache={:?}", cache.display().to_string())]);
    let stderr = refused(&args.iter().map(String::as_str).collect::<Vec<_>>(), 1, "not a whole shard");
    assert!(stderr.contains(shard.to_str().unwrap()), "{stderr}");
    assert!(!run_out.exists(), "a refused run leaves no run folder");
}

#[test]
fn train_checks_its_report_path_before_the_work() {
    let dir = tempfile::tempdir().unwrap();
    let smoke = workspace_root().join("configs/smoke.toml");
    let run_out = format!("run.out={:?}", dir.path().join("run").display().to_string());
    let args = ["train", "--config", smoke.to_str().unwrap(), "--json", "/proc/self/x.json", &run_out];
    refused(&args, 1, "/proc/self/x.json cannot be written (it is checked before the work)");
    assert!(entries(dir.path()).is_empty());
}

#[test]
fn a_gpu_index_on_the_cpu_backend_is_refused() {
    refused(&["bench", "model", "--device-index", "1", "--focal", "2"], 1, "the cpu backend has none");
}

#[test]
fn plot_says_where_a_damaged_history_stops() {
    let dir = tempfile::tempdir().unwrap();
    let events = dir.path().join("run/events");
    let mut writer = scenemotion_telemetry::events::EventWriter::create(&events).unwrap();
    for step in 1..=5 {
        writer.scalars(step, &[("train/loss", 1.0 / step as f64)]).unwrap();
    }
    writer.flush().unwrap();
    let file = writer.path().to_owned();
    drop(writer);
    let length = std::fs::metadata(&file).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&file).unwrap().set_len(length - 3).unwrap();
    let picture = dir.path().join("curves.png");
    let out = run(&["plot", dir.path().join("run").to_str().unwrap(), "--out", picture.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("the history stops early, after step 4"), "{stderr}");
    assert!(picture.is_file());
}

#[test]
fn inspect_names_a_pipe_and_a_file_without_a_length() {
    refused(&["inspect", "/proc/self/status"], 1, "/proc/self/status: a file whose length reads 0");
    let mut child = Command::new(scenemotion_bin())
        .args(["inspect", "/dev/stdin"])
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The command may refuse the pipe before reading it: a write that finds it closed is fine.
    let _ = child.stdin.take().unwrap().write_all(b"not a shard");
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("a pipe, not a regular file"), "{stderr}");
}

#[test]
fn a_file_of_the_wrong_kind_is_named_as_such() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    run_ok(&["synth", "--out", data.to_str().unwrap(), "--scenarios", "2"]);
    let shard = format!("{}/training.tfrecord-00000-of-00001", data.display());
    let parquet = dir.path().join("submission.parquet");
    std::fs::write(&parquet, b"PAR1 and not much else").unwrap();
    let args = ["metrics", "--data", &shard, "--submission", parquet.to_str().unwrap()];
    refused(&args, 1, "is a parquet file, an AV2 submission, but --data holds WOMD scenarios");

    for (name, bytes) in [("empty.arrow", &b""[..]), ("text.arrow", &b"file,record\nx,1\n"[..])] {
        let index = dir.path().join(name);
        std::fs::write(&index, bytes).unwrap();
        let args = ["metrics", "--data", index.to_str().unwrap(), "--submission", parquet.to_str().unwrap()];
        refused(&args, 1, &format!("{}: not a scenario index", index.display()));
    }
}

#[test]
fn an_argument_that_is_not_utf8_is_named() {
    use std::os::unix::ffi::OsStrExt;
    let name = std::ffi::OsStr::from_bytes(b"/nowhere/a\xff.tfrecord");
    let out = Command::new(scenemotion_bin()).arg("index").arg(name).args(["--out", "i.arrow"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("the argument `/nowhere/a\u{FFFD}.tfrecord` is not UTF-8"), "{stderr}");
}

#[test]
fn a_womd_model_on_argoverse_2_says_which_steps_are_scored() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("womd");
    run_ok(&["synth", "--out", data.to_str().unwrap(), "--scenarios", "2"]);
    let run_out = dir.path().join("run");
    let train = format!("data.train=[{:?}]", format!("{}/training.tfrecord-*", data.display()));
    let args = train_args(&run_out, &[train, "data.batch_scenes=2".into(), "schedule.max_steps=1".into()]);
    run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let checkpoint = std::fs::read_dir(run_out.join("checkpoints")).unwrap().next().unwrap().unwrap().path();
    let av2 = dir.path().join("av2");
    run_ok(&["synth", "--dataset", "av2", "--out", av2.to_str().unwrap(), "--split", "val", "--scenarios", "2"]);
    let out = run(&["eval", "--checkpoint", checkpoint.to_str().unwrap(), "--data", av2.join("val").to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("the model predicts 80 future steps (model.future) and Argoverse 2's challenge scores 60: the first 60 are scored"), "{stderr}");
}

#[test]
fn model_import_names_the_tensor_a_lying_header_describes() {
    let dir = tempfile::tempdir().unwrap();
    let header = r#"{"model.a":{"dtype":"F32","shape":[4],"data_offsets":[0,12]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header.as_bytes());
    bytes.extend([0u8; 12]);
    let weights = dir.path().join("lying.safetensors");
    std::fs::write(&weights, bytes).unwrap();
    let out = dir.path().join("imported");
    let args = ["model", "import", "--from", weights.to_str().unwrap(), "--out", out.to_str().unwrap()];
    refused(&args, 1, "tensor `model.a`: shape [4] of F32 takes 16 bytes, and the header gives it 12");
    assert!(!out.exists());
}
