//! The data commands as a user runs them: synth, index, inspect, bench.

use scenemotion_e2e::{assert_json_includes, python_module, run, run_ok, shared_data, womd_sample, workspace_root};
use scenemotion_formats::index::{IndexedScenarios, read_index};
use scenemotion_formats::tfrecord::scan_records;
use scenemotion_formats::{ScenarioReader, decode_scenario, encode_scenario};

#[test]
fn synth_writes_deterministic_shards_that_re_encode_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for out in [&a, &b] {
        run_ok(&["synth", "--out", out.to_str().unwrap(), "--scenarios", "7", "--shards", "3", "--seed", "9"]);
    }
    let mut total = 0;
    for shard in 0..3 {
        let name = format!("training.tfrecord-{shard:05}-of-00003");
        let (fa, fb) = (std::fs::read(a.join(&name)).unwrap(), std::fs::read(b.join(&name)).unwrap());
        assert_eq!(fa, fb, "same seed, same bytes");
        let reader = ScenarioReader::open(&a.join(&name)).unwrap();
        let mut records = scenemotion_formats::tfrecord::RecordReader::open(&a.join(&name)).unwrap();
        for item in reader {
            let (_, scenario) = item.unwrap();
            let record = records.next().unwrap().unwrap();
            assert_eq!(encode_scenario(&scenario), record.data, "decode then encode gives the same bytes");
            total += 1;
        }
    }
    assert_eq!(total, 7);
}

#[test]
fn index_lists_every_scenario_and_seeks_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("validation");
    run_ok(&["synth", "--out", data.to_str().unwrap(), "--scenarios", "6", "--shards", "2", "--split", "validation"]);
    let index = dir.path().join("index.arrow");
    let pattern = format!("{}/*.tfrecord-*", data.display());
    run_ok(&["index", &pattern, "--out", index.to_str().unwrap()]);
    let rows = read_index(&index).unwrap();
    assert_eq!(rows.len(), 6);
    let mut scenarios = IndexedScenarios::new(rows.clone());
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row.split.as_deref(), Some("validation"));
        let s = scenarios.read(i).unwrap();
        assert_eq!(s.scenario_id, row.scenario_id);
        assert_eq!(s.tracks.len() as u32, row.num_tracks);
        assert_eq!(s.map_features.len() as u32, row.num_map_features);
        assert_eq!(s.tracks_to_predict.len() as u32, row.num_tracks_to_predict);
        let span = scan_records(std::path::Path::new(&row.file)).unwrap()[row.record as usize];
        assert_eq!((span.offset, span.length), (row.offset, row.length));
    }
    // Random access goes straight to the record.
    let last = scenarios.read_bytes(5).unwrap();
    assert_eq!(decode_scenario(&last).unwrap().scenario_id, rows[5].scenario_id);
}

#[test]
fn index_is_readable_by_pyarrow() {
    if !python_module("index_is_readable_by_pyarrow", "pyarrow", "-r tests/requirements.txt") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    run_ok(&["synth", "--out", dir.path().to_str().unwrap(), "--scenarios", "3"]);
    let index = dir.path().join("index.arrow");
    run_ok(&["index", dir.path().to_str().unwrap(), "--out", index.to_str().unwrap()]);
    let script = format!(
        "import pyarrow.ipc as ipc, json; t = ipc.open_file('{}').read_all(); print(json.dumps(t.to_pylist()))",
        index.display()
    );
    let out = std::process::Command::new("python3").args(["-c", &script]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ours = read_index(&index).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 3);
    for (py, row) in rows.as_array().unwrap().iter().zip(&ours) {
        assert_eq!(py["scenario_id"], row.scenario_id.as_str());
        assert_eq!(py["offset"], row.offset);
        assert_eq!(py["num_tracks"], row.num_tracks);
        assert_eq!(py["split"], "training");
    }
}

#[test]
fn inspect_json_has_the_expected_keys_and_values() {
    let Some(data) = shared_data("inspect_json_has_the_expected_keys_and_values") else { return };
    let out = run_ok(&["inspect", "--json", womd_sample(&data).to_str().unwrap()]);
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 1, "one JSON object per record");
    let actual: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
    let expected: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("womd/motion_data_one_scenario.expected.json")).unwrap())
            .unwrap();
    assert_json_includes(&actual, &expected, "inspect", 1e-12);

    let av2 = data.join("av2/forecasting_scenarios");
    let out = run_ok(&["inspect", "--json", av2.to_str().unwrap()]);
    let actual: serde_json::Value = serde_json::from_str(out.lines().next().unwrap()).unwrap();
    let expected: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("av2/expected.json")).unwrap()).unwrap();
    assert_json_includes(&actual, &expected, "inspect-av2", 1e-7);

    let text = run_ok(&["inspect", womd_sample(&data).to_str().unwrap()]);
    assert!(text.contains("scenario 637f20cafde22ff8") && text.contains("83 tracks"), "{text}");
}

#[test]
fn bench_decode_prints_throughput() {
    let dir = tempfile::tempdir().unwrap();
    run_ok(&["synth", "--out", dir.path().to_str().unwrap(), "--scenarios", "2"]);
    let out = run_ok(&["bench", "decode", dir.path().to_str().unwrap(), "--seconds", "0.2"]);
    assert!(out.contains("scenarios/s") && out.contains("MB/s"), "{out}");
}

#[test]
fn bench_allreduce_checks_every_run_of_every_layout_and_prints_the_spread() {
    let out = run_ok(&[
        "bench",
        "allreduce",
        "--transport",
        "shm,tcp",
        "--ranks",
        "2",
        "--megabytes",
        "2",
        "--bucket-mb",
        "0.5",
        "--runs",
        "2",
        "--iterations",
        "2",
    ]);
    // Each rank checks its sums and a wrong one fails the command, so every line is a checked run.
    for transport in ["Shm", "Tcp"] {
        for layout in ["one buffer", "4 buckets of 0.5 MB"] {
            assert!(out.contains(&format!("{transport}, 2 ranks, {layout}: bound")), "{out}");
        }
    }
    assert_eq!(out.matches("  run ").count(), 8, "{out}");
    assert_eq!(out.matches("the bound, host steal ").count(), 8, "{out}");
    assert_eq!(out.matches("medians over 2 runs").count(), 4, "{out}");
    assert!(out.contains("vector extensions"), "{out}");
}

#[test]
fn bench_model_times_every_run_and_prints_the_spread_of_their_medians() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let tiny = workspace_root().join("configs/model-tiny.toml");
    let out = run_ok(&[
        "bench",
        "model",
        "--config",
        tiny.to_str().unwrap(),
        "--focal",
        "2",
        "--train-scenes",
        "1",
        "--iterations",
        "2",
        "--runs",
        "3",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(out.contains("vector extensions"), "{out}");
    // The default build takes the AVX-512 kernels wherever the processor has them.
    #[cfg(target_arch = "x86_64")]
    let kernels = match (is_x86_feature_detected!("avx512f"), is_x86_feature_detected!("fma")) {
        (true, _) => "AVX-512",
        (false, true) => "AVX2",
        (false, false) => "scalar",
    };
    #[cfg(target_arch = "x86_64")]
    assert!(out.contains(&format!("; CPU kernels: {kernels}\n")), "{out}");
    for figure in
        ["forward, 1 scene,  2 focal agents", "training step (forward, backward, clipping, AdamW), 1 scene(s)"]
    {
        let line = out.lines().find(|l| l.starts_with(figure)).unwrap_or_else(|| panic!("no {figure:?} in {out}"));
        assert!(line.contains(", 3 run medians ") && line.contains(" ms (spread "), "{line}");
        // Per run, the host's steal ("?" where a run was shorter than a tick) and the cache-line
        // round trip between two CPUs.
        let placement = line.split(", host steal ").nth(1).unwrap_or_else(|| panic!("no host steal in {line}"));
        let (steal, round_trip) = placement.split_once(" %, cache-line round trip ").expect("a round trip");
        assert_eq!(steal.split(" / ").count(), 3, "{line}");
        assert_eq!(round_trip.split(" ns").next().unwrap().split(" / ").count(), 3, "{line}");
        assert!(line.contains(" ms at the least"), "the CPU's matrix products and their least time: {line}");
    }
    assert!(out.contains("CPU matrix products: up to "), "{out}");
    let figures: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(figures["runs"], 3);
    #[cfg(target_arch = "x86_64")]
    assert_eq!(figures["cpu_kernels"], kernels);
    let rate = figures["cpu_product_rate_flops"].as_f64().unwrap();
    let (forward, step) = (&figures["forward"][0], &figures["training_step"][0]);
    let flops = |figure: &serde_json::Value| figure["product_flops"].as_u64().unwrap();
    // The step's gradients take two products of every forward product's size, and its 8
    // views are 4 times the forward's 2.
    assert!(flops(step) > 8 * flops(forward), "{step} against {forward}");
    for figure in [forward, step] {
        let floor = figure["product_floor_ms"].as_f64().unwrap();
        assert!((floor - flops(figure) as f64 / rate * 1e3).abs() < 1e-6 * floor, "{figure}");
    }
    for figure in [&figures["forward"][0], &figures["training_step"][0]] {
        let medians: Vec<f64> =
            figure["run_medians_ms"].as_array().unwrap().iter().map(|m| m.as_f64().unwrap()).collect();
        assert_eq!(medians.len(), 3, "{figure}");
        assert_eq!(figure["run_steal_percent"].as_array().map(Vec::len), Some(3), "{figure}");
        assert_eq!(figure["run_round_trip_ns"].as_array().map(Vec::len), Some(3), "{figure}");
        let median = figure["median_ms"].as_f64().unwrap();
        let (low, high) = medians.iter().fold((f64::INFINITY, 0.0f64), |(l, h), &m| (l.min(m), h.max(m)));
        assert!(low > 0.0 && low <= median && median <= high, "the median of all runs lies among theirs: {figure}");
    }
}

#[test]
fn unusable_arguments_give_a_clear_error() {
    let out = run(&["index", "/nonexistent/*.tfrecord", "--out", "/tmp/x.arrow"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no file matches"));
    let out = run(&["synth", "--out", "/tmp/never", "--scenarios", "1", "--shards", "0"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--shards must be at least 1"));
    // The cause is written once, though the library error both quotes it and gives it as its source.
    let out = run(&["inspect", "/nonexistent/a.tfrecord"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("error: /nonexistent/a.tfrecord: No such file or directory"), "{stderr}");
    assert_eq!(stderr.matches("No such file or directory").count(), 1, "{stderr}");
}

#[test]
fn counts_of_zero_and_sizes_that_are_not_positive_are_refused_before_any_work() {
    let cases: &[(&[&str], &str)] = &[
        (&["bench", "model", "--focal", "2,0", "--train-scenes"], "'0' for '--focal"),
        (&["bench", "model", "--focal", "--train-scenes", "0"], "'0' for '--train-scenes"),
        (&["bench", "latency", "--focal", "0"], "'0' for '--focal"),
        (&["bench", "transport", "--batches", "0"], "'0' for '--batches"),
        (&["bench", "transport", "--batch-scenes", "0"], "'0' for '--batch-scenes"),
        (&["bench", "decode", "--seconds", "0"], "'0' for '--seconds"),
        (&["bench", "allreduce", "--megabytes", "NaN"], "'NaN' for '--megabytes"),
        (&["bench", "allreduce", "--bucket-mb=-1"], "'-1' for '--bucket-mb"),
        (&["bench", "allreduce", "--chunk-kb", "0"], "'0' for '--chunk-kb"),
        (&["launch", "--config", "c.toml", "--threads-per-trainer", "0"], "'0' for '--threads-per-trainer"),
        (&["submit", "--batch-scenes", "0"], "'0' for '--batch-scenes"),
        (&["interactions", "--batch-scenes", "0"], "'0' for '--batch-scenes"),
        (&["render", "--size", "0"], "'0' for '--size"),
        (&["worker", "--stall-timeout-s", "0"], "'0' for '--stall-timeout-s"),
    ];
    for (args, expected) in cases {
        let out = run(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "scenemotion {args:?} is a usage error: {stderr}");
        assert!(stderr.contains(expected) && !stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    // A size above 0 that holds no element is named too.
    let out = run(&["bench", "allreduce", "--megabytes", "0.000001"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("the buffer must hold at least one f32") && !stderr.contains("panicked"), "{stderr}");
}

#[test]
fn run_configs_the_network_or_the_data_cannot_take_are_refused_before_any_work() {
    // Each of these panicked inside burn, or trained on silently: nodes past the model's
    // positional embeddings had none, a NaN weight decay made every weight NaN, a bucket of 0 MB
    // made every gradient value an all-reduce of its own.
    let cases = [
        ("model.hidden=0", "model.hidden is 0: it must be at least 1"),
        ("model.history=0", "model.history is 0: it must be at least 1"),
        ("model.red_tokens=0", "model.red_tokens is 0: it must be at least 1"),
        ("model.dropout=1.5", "model.dropout is 1.5: it must be a probability from 0 up to, not including, 1"),
        ("model.dropout=nan", "model.dropout is NaN"),
        (
            "model.nodes=10",
            "the model's token counts differ from the data's views: model.nodes = 10 where the data has 20",
        ),
        ("model.views_per_scene=3", "has 8 views a scene but model.views_per_scene = 3"),
        ("optim.weight_decay=nan", "optim.weight_decay = NaN: it must be finite and not negative"),
        ("optim.clip_norm=-1", "optim.clip_norm = -1: it must be finite and not negative"),
        ("checkpoint.keep_last=0", "checkpoint.keep_last = 0: at least 1"),
        (
            "backend.device_index=1",
            "backend.device_index = 1 (--device-index) picks a GPU, and the cpu backend has none",
        ),
        ("distributed.bucket_mb=0", "distributed.bucket_mb must be positive and finite"),
        ("distributed.chunk_kb=0", "distributed.chunk_kb at least 1"),
        (
            "distributed.timeout_s=0",
            "distributed.timeout_s, distributed.join_timeout_s and data.stall_timeout_s must be",
        ),
        ("data.stall_timeout_s=0", "data.stall_timeout_s must be at least 1"),
    ];
    let dir = tempfile::tempdir().unwrap();
    let smoke = workspace_root().join("configs/smoke.toml");
    let out = format!("run.out={:?}", dir.path().join("run").display().to_string());
    for (item, expected) in cases {
        let args = ["train", "--config", smoke.to_str().unwrap(), &out, "data.train=[\"unread.tfrecord\"]", item];
        let result = run(&args);
        let stderr = String::from_utf8_lossy(&result.stderr);
        assert!(
            result.status.code() == Some(1) && stderr.contains(expected) && !stderr.contains("panicked"),
            "{item}: {stderr}"
        );
        assert!(!dir.path().join("run").exists(), "{item}: nothing is written");
    }
    // A model config of its own is checked as it is read.
    let config = dir.path().join("model.toml");
    std::fs::write(&config, "feed_forward = 0\n").unwrap();
    let bench = run(&["bench", "model", "--config", config.to_str().unwrap(), "--focal", "2", "--train-scenes"]);
    let stderr = String::from_utf8_lossy(&bench.stderr);
    assert!(!bench.status.success() && stderr.contains("model.feed_forward is 0"), "{stderr}");
}

#[test]
fn f16_mixed_is_refused_on_the_cpu_backend_and_bad_gpu_settings_are_named() {
    let stderr = |args: &[&str]| {
        let out = run(args);
        assert!(!out.status.success(), "scenemotion {args:?} should fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let bench = stderr(&["bench", "model", "--precision", "f16-mixed", "--focal", "2", "--train-scenes"]);
    assert!(bench.contains("f16-mixed needs the wgpu backend"), "{bench}");
    let dir = tempfile::tempdir().unwrap();
    let smoke = workspace_root().join("configs/smoke.toml");
    let out = format!("run.out={:?}", dir.path().display().to_string());
    let train = stderr(&["train", "--config", smoke.to_str().unwrap(), &out, "backend.precision=\"f16-mixed\""]);
    assert!(train.contains("backend.precision = \"f16-mixed\" needs backend.name = \"wgpu\""), "{train}");
    let precision = stderr(&["bench", "model", "--precision", "f16", "--focal", "2"]);
    assert!(precision.contains("expected `f32` or `f16-mixed`"), "{precision}");
    let tiles = stderr(&["bench", "model", "--attention-tiles", "64", "--focal", "2"]);
    assert!(tiles.contains("expected ROWSxCOLS"), "{tiles}");
}

/// `bench model` times the trainer's step: its JSON has the step's host-device crossings, and
/// `--trace` writes the timed steps' timelines as Chrome-trace JSON.
#[test]
fn bench_model_reports_a_steps_crossings_and_writes_its_timeline() {
    let dir = tempfile::tempdir().unwrap();
    let (json, trace) = (dir.path().join("bench.json"), dir.path().join("trace.json"));
    let tiny = workspace_root().join("configs/model-tiny.toml");
    let out = run(&[
        "bench",
        "model",
        "--config",
        tiny.to_str().unwrap(),
        "--focal",
        "--train-scenes",
        "1",
        "--iterations",
        "2",
        "--json",
        json.to_str().unwrap(),
        "--trace",
        trace.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    let figures: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let step = &figures["training_step"][0];
    // The CPU backend takes the host path: every gradient read back (with the loss's three
    // parts), all uploaded again at once.
    assert!(step["readbacks_per_step"].as_u64().unwrap() > 3, "{step}");
    assert_eq!(step["uploads_per_step"], 1, "{step}");
    assert_eq!(step["bytes_to_device_per_step"].as_u64(), step["bytes_to_host_per_step"].as_u64().map(|b| b - 12));
    let timeline: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&trace).unwrap()).unwrap();
    let spans: Vec<_> = timeline["traceEvents"].as_array().unwrap().iter().filter(|e| e["ph"] == "X").collect();
    for name in ["upload inputs", "forward", "backward", "read back gradients", "unscale, norm and clip", "optimizer"] {
        let named: Vec<_> = spans.iter().filter(|e| e["name"] == name).collect();
        assert_eq!(named.len(), 2, "{name}: once in each timed step");
        assert!(named.iter().all(|e| e["dur"].as_f64().unwrap() >= 0.0 && e["ts"].as_f64().is_some()));
    }
    assert!(stdout.contains("timelines of 2 steps written to"), "{stdout}");
}
