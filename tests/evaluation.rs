//! `scenemotion submit`, `metrics` and `eval` as a user runs them: on the real WOMD sample a
//! submission written and read back, the JSON breakdowns, the challenge's metadata and
//! `.tar.gz` shards, per-object results and clear errors for inconsistent submissions; on
//! generated splits, memory that does not grow with the split and artifacts that are the same
//! bytes for the same inputs.

use std::path::Path;

use scenemotion_e2e::{av2_sample, run, run_ok, shared_data, womd_sample};
use scenemotion_formats::submission::{Submission, decode_submission, encode_submission};

/// A change that makes a submission inconsistent.
type Corruption = Box<dyn Fn(&mut Submission)>;

fn write(path: &Path, s: &Submission) {
    std::fs::write(path, encode_submission(s)).unwrap();
}

#[test]
fn a_constant_velocity_submission_reads_back_and_scores() {
    let Some(data) = shared_data("a_constant_velocity_submission_reads_back_and_scores") else { return };
    let sample = womd_sample(&data);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("cv.bin");
    let (sample, file_str) = (sample.to_str().unwrap(), file.to_str().unwrap());
    run_ok(&["submit", "--model", "constant-velocity", "--data", sample, "--out", file_str]);
    let s = decode_submission(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(s.submission_type, 1);
    assert_eq!(s.scenarios.len(), 1);
    let p = &s.scenarios[0];
    assert!(!p.single.is_empty() && p.joint.is_empty());
    for o in &p.single {
        assert_eq!(o.trajectories.len(), 1);
        assert_eq!(o.trajectories[0].trajectory.center_x.len(), 16);
    }
    assert_eq!(encode_submission(&s), std::fs::read(&file).unwrap(), "re-encodes byte for byte");

    let json: serde_json::Value =
        serde_json::from_str(&run_ok(&["metrics", "--submission", file_str, "--data", sample, "--json"])).unwrap();
    for key in ["TYPE_VEHICLE_5", "TYPE_VEHICLE_9", "TYPE_VEHICLE_15", "TYPE_PEDESTRIAN_5", "TYPE_CYCLIST_15", "ALL"] {
        for field in
            ["min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision", "soft_mean_average_precision"]
        {
            assert!(json[key][field].is_number(), "{key}.{field} in {json}");
        }
    }
    // minFDE grows with the horizon for a constant-velocity guess.
    let fde = |k: &str| json[k]["min_fde"].as_f64().unwrap();
    assert!(fde("TYPE_VEHICLE_5") < fde("TYPE_VEHICLE_9") && fde("TYPE_VEHICLE_9") < fde("TYPE_VEHICLE_15"), "{json}");
    // eval = submit + metrics.
    let eval: serde_json::Value =
        serde_json::from_str(&run_ok(&["eval", "--model", "constant-velocity", "--data", sample, "--json"])).unwrap();
    assert_eq!(eval, json);

    // Joint: one joint prediction of the tracks to predict.
    let joint = dir.path().join("joint.bin");
    run_ok(&["submit", "--model", "constant-velocity", "--data", sample, "--out", joint.to_str().unwrap(), "--joint"]);
    let j = decode_submission(&std::fs::read(&joint).unwrap()).unwrap();
    assert_eq!(j.submission_type, 2);
    assert_eq!(j.scenarios[0].joint.len(), 1);
    assert_eq!(j.scenarios[0].joint[0].objects.len(), p.single.len());
    run_ok(&["metrics", "--submission", joint.to_str().unwrap(), "--data", sample, "--json"]);
}

#[test]
fn inconsistent_submissions_are_refused_naming_the_entry() {
    let Some(data) = shared_data("inconsistent_submissions_are_refused_naming_the_entry") else { return };
    let sample = womd_sample(&data);
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.bin");
    run_ok(&[
        "submit",
        "--model",
        "constant-velocity",
        "--data",
        sample.to_str().unwrap(),
        "--out",
        good.to_str().unwrap(),
    ]);
    let base = decode_submission(&std::fs::read(&good).unwrap()).unwrap();
    let object = base.scenarios[0].single[0].object_id;
    let cases: Vec<(&str, Corruption, &str)> = vec![
        ("unknown scenario", Box::new(|s| s.scenarios[0].scenario_id = "nope".into()), "scenario nope"),
        ("unknown object", Box::new(|s| s.scenarios[0].single[0].object_id = 987_654_321), "object 987654321"),
        (
            "short trajectory",
            Box::new(|s| s.scenarios[0].single[0].trajectories[0].trajectory.center_x.pop().map(drop).unwrap_or(())),
            "15 x and 16 y points",
        ),
        (
            "seven modes",
            Box::new(|s| {
                let t = s.scenarios[0].single[0].trajectories[0].clone();
                s.scenarios[0].single[0].trajectories = vec![t; 7];
            }),
            "7 trajectories, at most 6",
        ),
        (
            "NaN",
            Box::new(|s| s.scenarios[0].single[0].trajectories[0].trajectory.center_y[3] = f32::NAN),
            "point 3 is not finite",
        ),
        (
            "missing track",
            Box::new(|s| {
                s.scenarios[0].single.remove(0);
            }),
            "no prediction for track",
        ),
    ];
    for (what, corrupt, expected) in cases {
        let mut s = base.clone();
        corrupt(&mut s);
        let file = dir.path().join("bad.bin");
        write(&file, &s);
        let out = run(&["metrics", "--submission", file.to_str().unwrap(), "--data", sample.to_str().unwrap()]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{what}: accepted");
        assert!(stderr.contains(expected), "{what}: expected `{expected}` in:\n{stderr}");
        if what != "unknown scenario" && what != "missing track" {
            assert!(
                stderr.contains(&format!("object {}", if what == "unknown object" { 987_654_321 } else { object })),
                "{what}: {stderr}"
            );
        }
    }
    // Not a submission at all.
    let junk = dir.path().join("junk.bin");
    std::fs::write(&junk, b"\xff\xff\xff").unwrap();
    let out = run(&["metrics", "--submission", junk.to_str().unwrap(), "--data", sample.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("not a valid submission"));
}

/// The peak resident memory an evaluation command reports on standard error, in MB.
fn peak_megabytes(stderr: &str) -> f64 {
    let at = stderr.find("peak resident memory ").unwrap_or_else(|| panic!("no memory figure in:\n{stderr}"));
    let rest = &stderr[at + "peak resident memory ".len()..];
    rest.split(' ').next().and_then(|n| n.parse().ok()).unwrap_or_else(|| panic!("bad memory figure in:\n{stderr}"))
}

#[test]
fn evaluation_memory_does_not_grow_with_the_split() {
    let dir = tempfile::tempdir().unwrap();
    let mut peaks = Vec::new();
    for scenes in [150, 1500] {
        let out = dir.path().join(format!("s{scenes}"));
        let out = out.to_str().unwrap();
        run_ok(&["synth", "--out", out, "--scenarios", &scenes.to_string(), "--shards", "2", "--split", "validation"]);
        let result = run(&["eval", "--model", "constant-velocity", "--data", out, "--json"]);
        assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
        let stderr = String::from_utf8_lossy(&result.stderr);
        assert!(stderr.contains(&format!("{scenes} scenes in")), "{stderr}");
        peaks.push(peak_megabytes(&stderr));
        std::fs::remove_dir_all(out).unwrap();
    }
    // Held in memory, 1,500 generated scenes are about 500 MB more than 150.
    assert!(
        peaks[1] <= 1.3 * peaks[0],
        "peak memory {:.0} MB for 1,500 scenes against {:.0} MB for 150",
        peaks[1],
        peaks[0]
    );
}

#[test]
fn submissions_carry_their_metadata_and_tar_gz_shards_score_as_the_bin() {
    let Some(data) = shared_data("submissions_carry_their_metadata_and_tar_gz_shards_score_as_the_bin") else { return };
    let sample = womd_sample(&data);
    let sample = sample.to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let tar = dir.path().join("cv.tar.gz");
    let results = dir.path().join("results.arrow");
    let eval = run_ok(&[
        "eval",
        "--model",
        "constant-velocity",
        "--data",
        sample,
        "--json",
        "--out",
        tar.to_str().unwrap(),
        "--per-scenario",
        results.to_str().unwrap(),
        "--account-name",
        "someone@example.org",
        "--method-name",
        "CV",
        "--authors",
        "A. Author",
        "--authors",
        "B. Author",
        "--affiliation",
        "A lab",
        "--description",
        "constant velocity",
        "--method-link",
        "https://example.org/cv",
        "--uses-public-model-pretraining",
        "--public-model-names",
        "none",
    ]);
    let scored = run_ok(&["metrics", "--submission", tar.to_str().unwrap(), "--data", sample, "--json"]);
    assert_eq!(eval, scored, "the tar.gz scores as the in-process predictions");

    // The archive holds one shard, a MotionChallengeSubmission with the metadata.
    let gz = std::process::Command::new("tar").arg("-xzf").arg(&tar).arg("-C").arg(dir.path()).status().unwrap();
    assert!(gz.success());
    let shard = dir.path().join("cv.bin-00000-of-00001");
    let s = decode_submission(&std::fs::read(&shard).unwrap()).unwrap();
    assert_eq!(s.account_name, "someone@example.org");
    assert_eq!(s.unique_method_name, "CV");
    assert_eq!(s.authors, ["A. Author", "B. Author"]);
    assert_eq!((s.affiliation.as_str(), s.description.as_str()), ("A lab", "constant velocity"));
    assert_eq!(s.method_link, "https://example.org/cv");
    assert!(!s.uses_lidar_data && !s.uses_camera_data && s.uses_public_model_pretraining);
    assert_eq!(s.public_model_names, ["none"]);
    assert_eq!((s.submission_type, s.num_model_parameters.as_str()), (1, "0"));

    // Per-object results: one row per track to predict (three in the sample).
    let reader =
        arrow_ipc::reader::FileReader::try_new(std::fs::File::open(&results).unwrap(), None).expect("an Arrow file");
    let names: Vec<String> = reader.schema().fields().iter().map(|f| f.name().clone()).collect();
    for column in ["scenario_id", "object_id", "object_type", "min_ade_3s", "min_fde_8s", "miss_5s"] {
        assert!(names.iter().any(|n| n == column), "{column} in {names:?}");
    }
    let rows: usize = reader.map(|b| b.unwrap().num_rows()).sum();
    assert_eq!(rows, s.scenarios[0].single.len());
}

#[test]
fn the_same_inputs_give_the_same_artifact_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = scenemotion_e2e::generated_splits(&dir.path().join("data"), 6, 3);
    let read = |p: &Path| std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let mut artifacts: Vec<Vec<(String, Vec<u8>)>> = Vec::new();
    for attempt in ["a", "b"] {
        let root = dir.path().join(attempt);
        std::fs::create_dir(&root).unwrap();
        let path = |name: &str| root.join(name).display().to_string();
        run_ok(&["index", &train, "--out", &path("index.arrow")]);
        run_ok(&["preprocess", "--data", &train, "--out", &path("cache")]);
        let mut args: Vec<String> = vec![
            "train".into(),
            "--config".into(),
            scenemotion_e2e::workspace_root().join("configs/smoke.toml").display().to_string(),
            // The run folder is part of the config a checkpoint keeps: the same for both.
            format!("run.out={:?}", dir.path().join("run").display().to_string()),
            format!("data.train=[{train:?}]"),
            format!("data.val=[{val:?}]"),
            "data.batch_scenes=2".into(),
            "schedule.max_steps=3".into(),
            "metrics.addr=\"\"".into(),
            "--resume".into(),
            "none".into(),
        ];
        args.extend(scenemotion_e2e::TINY_MODEL.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        run_ok(&args);
        let checkpoint = dir.path().join("run/checkpoints/step-00000003");
        run_ok(&["model", "export", "--checkpoint", checkpoint.to_str().unwrap(), "--out", &path("model.safetensors")]);
        let sub = root.join("sub");
        std::fs::create_dir(&sub).unwrap();
        for out in ["cv.bin", "cv.tar.gz"] {
            run_ok(&[
                "submit",
                "--model",
                "constant-velocity",
                "--data",
                &val,
                "--out",
                sub.join(out).to_str().unwrap(),
            ]);
        }
        run_ok(&[
            "submit",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--data",
            &val,
            "--out",
            sub.join("model.bin").to_str().unwrap(),
        ]);
        let parameters = decode_submission(&read(&sub.join("model.bin"))).unwrap().num_model_parameters;
        assert!(parameters.parse::<u64>().is_ok_and(|n| n > 1000), "num_model_parameters {parameters:?}");
        let mut files: Vec<(String, Vec<u8>)> = Vec::new();
        for name in ["index.arrow", "model.safetensors", "sub/cv.bin", "sub/cv.tar.gz", "sub/model.bin"] {
            files.push((name.into(), read(&root.join(name))));
        }
        let mut cache: Vec<_> = std::fs::read_dir(root.join("cache")).unwrap().map(|e| e.unwrap().path()).collect();
        cache.sort();
        for f in cache {
            files.push((format!("cache/{}", f.file_name().unwrap().to_string_lossy()), read(&f)));
        }
        let mut saved: Vec<_> = std::fs::read_dir(&checkpoint).unwrap().map(|e| e.unwrap().path()).collect();
        saved.sort();
        for f in saved {
            files.push((format!("checkpoint/{}", f.file_name().unwrap().to_string_lossy()), read(&f)));
        }
        std::fs::remove_dir_all(dir.path().join("run")).unwrap();
        artifacts.push(files);
    }
    let (a, b) = (&artifacts[0], &artifacts[1]);
    assert_eq!(a.len(), b.len());
    for ((name, x), (_, y)) in a.iter().zip(b) {
        assert!(x == y, "{name} differs between two runs on the same inputs");
    }
    assert!(a.iter().any(|(n, _)| n == "checkpoint/optimizer.bpk") && a.iter().any(|(n, _)| n.starts_with("cache/")));
}

#[test]
fn a_smoke_run_cut_short_still_validates_and_reports() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("smoke");
    let result = run(&[
        "smoke",
        "--out",
        out.to_str().unwrap(),
        "--train-scenarios",
        "16",
        "--val-scenarios",
        "4",
        "schedule.max_steps=20",
    ]);
    let (stdout, stderr) = (String::from_utf8_lossy(&result.stdout), String::from_utf8_lossy(&result.stderr));
    assert!(!stderr.contains("without a validation"), "{stderr}");
    assert!(stdout.contains("smoke run: 20 steps"), "{stdout}\n{stderr}");
    assert!(stdout.contains("validation (4 held-out scenes") && stdout.contains("Waymo metrics"), "{stdout}");
    assert!(stdout.contains("lead over constant velocity: mAP"), "{stdout}");
}

/// What one dataset's submission takes and the other's would ignore, an output file the
/// challenge does not take, and odd values are refused before any work, naming the flag.
#[test]
fn submit_and_eval_refuse_flags_their_dataset_would_ignore() {
    let Some(data) = shared_data("submit_and_eval_refuse_flags_their_dataset_would_ignore") else { return };
    let dir = tempfile::tempdir().unwrap();
    let (womd, av2) = (womd_sample(&data).display().to_string(), av2_sample(&data).display().to_string());
    let file = |name: &str| dir.path().join(name).display().to_string();
    let (parquet, tar, txt) = (file("s.parquet"), file("s.tar.gz"), file("s.txt"));
    let submit = |data: &str, out: &str, extra: &[&str]| -> Vec<String> {
        let mut args = vec!["submit", "--model", "constant-velocity", "--data", data, "--out", out];
        args.extend(extra);
        args.into_iter().map(String::from).collect()
    };
    let cases: Vec<(Vec<String>, &str)> = vec![
        (submit(&av2, &parquet, &["--joint"]), "--joint is WOMD's interaction challenge"),
        (submit(&av2, &parquet, &["--account-name", "me@example.org"]), "--account-name is WOMD submission metadata"),
        (submit(&av2, &tar, &[]), "an AV2 submission is a parquet file"),
        (submit(&womd, &txt, &[]), "a WOMD submission is F.tar.gz"),
        (submit(&womd, &tar, &["--multi-agent"]), "--multi-agent is AV2's challenge"),
        (submit(&womd, &tar, &["--shard-megabytes", "0"]), "must be at least 1"),
        (
            ["submit", "--model", "transformer", "--data", &womd, "--out", &tar].map(String::from).to_vec(),
            "unknown model `transformer`",
        ),
        (
            ["eval", "--model", "constant-velocity", "--data", &womd, "--method-name", "x"].map(String::from).to_vec(),
            "--method-name describe the kept submission",
        ),
    ];
    for (args, message) in cases {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = run(&refs);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(message), "{args:?}: {stderr}");
        assert!(!stderr.contains("Some("), "{args:?}: {stderr}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "{args:?} left a file");
    }
}
