//! Argoverse 2 end to end, as a user runs it: generated scenes in AV2's layout and the real
//! sample indexed (corrupt folders named or counted), trained on (in process, from a sample
//! cache, and from worker processes, which give the same checkpoint bytes), evaluated and
//! submitted with AV2's metrics, and compared with the `av2` package where it is installed.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use scenemotion_e2e::{
    TINY_MODEL, python_module, run, run_ok, scenemotion_bin, shared_data, womd_sample, workspace_root,
};

fn synth_av2(out: &Path, split: &str, scenes: u64, seed: u64) -> PathBuf {
    run_ok(&[
        "synth",
        "--dataset",
        "av2",
        "--out",
        out.to_str().unwrap(),
        "--split",
        split,
        "--scenarios",
        &scenes.to_string(),
        "--seed",
        &seed.to_string(),
    ]);
    out.join(split)
}

fn train_args(out: &Path, train: &Path, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        workspace_root().join("configs/smoke.toml").display().to_string(),
        format!("run.out={:?}", out.display().to_string()),
        format!("data.train=[{:?}]", train.display().to_string()),
        "data.dataset=\"av2\"".into(),
        "model.future=60".into(),
        "data.batch_scenes=2".into(),
        "schedule.joint_epochs=1".into(),
        "schedule.marginal_epochs=1".into(),
        "metrics.addr=\"\"".into(),
        "--resume".into(),
        "none".into(),
    ];
    args.extend(TINY_MODEL.iter().chain(extra).map(|s| s.to_string()));
    args
}

fn train(out: &Path, train: &Path, extra: &[&str]) -> String {
    let args = train_args(out, train, extra);
    run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn checkpoint_files(run: &Path) -> Vec<(String, Vec<u8>)> {
    let mut steps: Vec<PathBuf> =
        std::fs::read_dir(run.join("checkpoints")).unwrap().flatten().map(|e| e.path()).collect();
    steps.sort();
    let last = steps.pop().expect("a checkpoint");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&last).unwrap().flatten().map(|e| e.path()).collect();
    files.sort();
    files
        .into_iter()
        // The runs' configs differ (where the data comes from), and with them their digests.
        .filter(|f| !f.ends_with("config.toml") && !f.ends_with("SHA256SUMS"))
        .map(|f| (f.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&f).unwrap()))
        .collect()
}

#[test]
fn generated_av2_scenes_index_and_corrupt_folders_are_named_or_counted() {
    let dir = tempfile::tempdir().unwrap();
    let val = synth_av2(dir.path(), "val", 6, 3);
    // The same seed writes the same bytes.
    let again = synth_av2(&dir.path().join("again"), "val", 6, 3);
    for entry in std::fs::read_dir(&val).unwrap().flatten() {
        let name = entry.file_name();
        for file in std::fs::read_dir(entry.path()).unwrap().flatten() {
            let other = again.join(&name).join(file.file_name());
            assert_eq!(std::fs::read(file.path()).unwrap(), std::fs::read(&other).unwrap(), "{}", other.display());
        }
    }
    let index = dir.path().join("val.arrow");
    run_ok(&["index", val.to_str().unwrap(), "--out", index.to_str().unwrap()]);
    let inspect = run_ok(&["inspect", val.to_str().unwrap()]);
    assert_eq!(inspect.matches("AV2 scenario").count(), 6, "{inspect}");

    // A folder without its map, and one whose map is not JSON.
    let mut folders: Vec<PathBuf> = std::fs::read_dir(&val).unwrap().flatten().map(|e| e.path()).collect();
    folders.sort();
    let strip = |dir: &Path| dir.join(format!("log_map_archive_{}.json", dir.file_name().unwrap().to_string_lossy()));
    std::fs::remove_file(strip(&folders[1])).unwrap();
    std::fs::write(strip(&folders[2]), b"{ not json").unwrap();
    let out = run(&["index", val.to_str().unwrap(), "--out", index.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a corrupt folder was accepted");
    // Folders are read in parallel: the error names whichever bad one was read first.
    let named = |f: &PathBuf| stderr.contains(&*f.file_name().unwrap().to_string_lossy());
    assert!(named(&folders[1]) || named(&folders[2]), "names the folder: {stderr}");
    let out = run(&["index", val.to_str().unwrap(), "--out", index.to_str().unwrap(), "--skip-corrupt"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("skipped 2"), "{}", String::from_utf8_lossy(&out.stderr));

    // A flipped byte inside a page of a scene we wrote: its digest names the file as damaged.
    let parquet = folders[3].join(format!("scenario_{}.parquet", folders[3].file_name().unwrap().to_string_lossy()));
    let mut bytes = std::fs::read(&parquet).unwrap();
    bytes[200] ^= 0x04;
    std::fs::write(&parquet, &bytes).unwrap();
    let out = run(&["inspect", folders[3].to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a damaged scene was read");
    assert!(stderr.contains(&*parquet.to_string_lossy()) && stderr.contains("do not match the SHA-256"), "{stderr}");
}

#[test]
fn av2_trains_in_process_from_a_cache_and_from_workers_alike_and_refuses_mixed_data() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_av2(dir.path(), "train", 8, 0);

    let a = dir.path().join("in-process");
    let log = train(&a, &data, &[]);
    assert!(log.contains("loss") || !log.is_empty());
    let reference = checkpoint_files(&a);

    // The same run from a sample cache.
    let cache = dir.path().join("cache");
    run_ok(&[
        "preprocess",
        "--data",
        data.to_str().unwrap(),
        "--out",
        cache.to_str().unwrap(),
        "--ranking",
        "training",
    ]);
    let b = dir.path().join("cached");
    let args =
        train_args(&b, &data, &[&format!("data.train_cache={:?}", cache.display().to_string()), "data.train=[]"]);
    run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(checkpoint_files(&b) == reference, "from the cache: other checkpoint bytes");

    // And from a worker process over shared memory, with the trainer's run config.
    let c = dir.path().join("workers");
    let job = format!("av2-e2e-{}", std::process::id());
    let extra = ["data.source=\"workers\"".to_string(), "data.workers=1".to_string(), format!("run.job={job:?}")];
    let mut worker_args = vec![
        "worker".to_string(),
        "--config".into(),
        workspace_root().join("configs/smoke.toml").display().to_string(),
    ];
    worker_args.extend(
        train_args(&c, &data, &extra.iter().map(String::as_str).collect::<Vec<_>>())
            .into_iter()
            .skip(3)
            .filter(|a| a != "--resume" && a != "none"),
    );
    let worker: Child = Command::new(scenemotion_bin())
        .args(&worker_args)
        .env("RUST_LOG", "warn")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    train(&c, &data, &extra.iter().map(String::as_str).collect::<Vec<_>>());
    let out = worker.wait_with_output().unwrap();
    assert!(out.status.success(), "worker: {}", String::from_utf8_lossy(&out.stderr));
    assert!(checkpoint_files(&c) == reference, "from a worker: other checkpoint bytes");

    // Mixed datasets and a horizon that does not fit are refused.
    let womd = dir.path().join("womd");
    run_ok(&["synth", "--out", womd.to_str().unwrap(), "--scenarios", "4"]);
    let args = train_args(&dir.path().join("mixed"), &data, &[&format!("data.val=[{:?}]", womd.display().to_string())]);
    let out = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("data.val holds womd scenarios"), "{stderr}");
    let args = train_args(&dir.path().join("horizon"), &data, &["model.future=80"]);
    let out = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("set model.future = 60"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn av2_submissions_and_metrics_on_the_real_sample() {
    let Some(shared) = shared_data("av2_submissions_and_metrics_on_the_real_sample") else { return };
    let sample = shared.join("av2/forecasting_scenarios");
    let dir = tempfile::tempdir().unwrap();
    let file = |name: &str| dir.path().join(name).display().to_string();
    let sample = sample.to_str().unwrap();

    // A tiny model trained on generated AV2 scenes, and the baseline.
    let data = synth_av2(dir.path(), "train", 6, 0);
    train(&dir.path().join("run"), &data, &[]);
    let mut steps: Vec<PathBuf> =
        std::fs::read_dir(dir.path().join("run/checkpoints")).unwrap().flatten().map(|e| e.path()).collect();
    steps.sort();
    let checkpoint = steps.pop().unwrap().display().to_string();

    for (model, compare) in [(["--checkpoint", checkpoint.as_str()], true), (["--model", "constant-velocity"], false)] {
        let single = file("single.parquet");
        let worlds = file("worlds.parquet");
        run_ok(&[&["submit", "--dataset", "av2", "--data", sample, "--out", &single][..], &model[..]].concat());
        run_ok(
            &[&["submit", "--dataset", "av2", "--data", sample, "--out", &worlds, "--multi-agent"][..], &model[..]]
                .concat(),
        );
        let scored: serde_json::Value = serde_json::from_str(&run_ok(&[
            "metrics",
            "--dataset",
            "av2",
            "--submission",
            &worlds,
            "--data",
            sample,
            "--json",
        ]))
        .unwrap();
        for k in ["k1", "k6"] {
            for m in ["min_ade", "min_fde", "miss_rate", "brier_min_fde"] {
                assert!(scored[k][m].is_number(), "{k}.{m}: {scored}");
            }
        }
        for m in ["avg_min_ade", "avg_min_fde", "actor_miss_rate", "avg_brier_min_fde"] {
            assert!(scored["multi_agent"][m].is_number(), "multi_agent.{m}: {scored}");
        }
        let focal_only: serde_json::Value =
            serde_json::from_str(&run_ok(&["metrics", "--submission", &single, "--data", sample, "--json"])).unwrap();
        assert!(focal_only["multi_agent"].is_null(), "a single-agent submission has no world metrics");
        // eval = submit + metrics, in one pass (its single-agent figures are the focal modes').
        let eval: serde_json::Value =
            serde_json::from_str(&run_ok(&[&["eval", "--data", sample, "--json"][..], &model[..]].concat())).unwrap();
        assert_eq!(eval["k6"], focal_only["k6"]);
        assert_eq!(eval["multi_agent"], scored["multi_agent"]);
        if !compare {
            continue;
        }
        // Compared with the av2 package's functions where it is installed.
        let ours = file("ours.json");
        for sub in [&single, &worlds] {
            std::fs::write(&ours, run_ok(&["metrics", "--submission", sub, "--data", sample, "--json"])).unwrap();
            compare_with_av2(sub, sample, &ours);
        }
    }

    // Generated scenes and predictions too.
    let generated = synth_av2(dir.path(), "val", 8, 5);
    let worlds = file("generated.parquet");
    let generated = generated.to_str().unwrap();
    run_ok(&["submit", "--checkpoint", &checkpoint, "--data", generated, "--out", &worlds, "--multi-agent"]);
    let ours = file("generated.json");
    std::fs::write(&ours, run_ok(&["metrics", "--submission", &worlds, "--data", generated, "--json"])).unwrap();
    compare_with_av2(&worlds, generated, &ours);

    // Wrong submissions are refused, naming the scenario (and track).
    let other = file("other.parquet");
    run_ok(&["submit", "--model", "constant-velocity", "--data", generated, "--out", &other]);
    let mut damaged = std::fs::read(&other).unwrap();
    damaged[200] ^= 0x04;
    let damaged_path = file("damaged.parquet");
    std::fs::write(&damaged_path, &damaged).unwrap();
    let out = run(&["metrics", "--submission", &damaged_path, "--data", generated]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("do not match the SHA-256"), "a damaged submission: {stderr}");
    let out = run(&["metrics", "--submission", &other, "--data", sample]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("0a1e6f0a-1817-4a98-b02e-db8c9327d151") && stderr.contains("not in"),
        "{stderr}"
    );

    // Pictures of AV2 scenes.
    let pictures = dir.path().join("pictures");
    run_ok(&[
        "render",
        "--checkpoint",
        &checkpoint,
        "--data",
        sample,
        "--out",
        pictures.to_str().unwrap(),
        "--size",
        "256",
    ]);
    assert!(pictures.join("0a1e6f0a-1817-4a98-b02e-db8c9327d151.png").is_file());

    // The AV2 model's 60 steps cannot fill WOMD's 8 s challenge: refused before any work, by
    // every command that forecasts (before, an index past the 60 steps panicked).
    let womd = womd_sample(&shared).display().to_string();
    let (submission, drawings) = (file("womd.tar.gz"), file("womd-pictures"));
    let commands: [&[&str]; 4] = [
        &["eval", "--checkpoint", &checkpoint, "--data", &womd],
        &["submit", "--checkpoint", &checkpoint, "--data", &womd, "--out", &submission],
        &["interactions", "--checkpoint", &checkpoint, "--data", &womd],
        &["render", "--checkpoint", &checkpoint, "--data", &womd, "--out", &drawings],
    ];
    for args in commands {
        let out = run(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.code() == Some(1)
                && stderr.contains("the model predicts 60 future steps (model.future) but WOMD's challenge scores 80")
                && !stderr.contains("panicked"),
            "{args:?}: {stderr}"
        );
    }
    assert!(!Path::new(&submission).exists() && !Path::new(&drawings).exists(), "nothing is written");
}

fn compare_with_av2(submission: &str, data: &str, ours: &str) {
    if !python_module(
        "av2_submissions_and_metrics_on_the_real_sample (the av2 package's metrics)",
        "av2.datasets.motion_forecasting.eval.metrics",
        "-r tests/requirements.txt and --no-deps av2==0.3.6",
    ) {
        return;
    }
    let tool = workspace_root().join("tools/compare_av2_metrics.py");
    let out = Command::new("python3")
        .args([tool.to_str().unwrap(), "--submission", submission, "--data", data, "--ours", ours])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    eprintln!("{}", stdout.lines().last().unwrap_or(""));
}
