//! Helpers for the end-to-end tests: where the sample data and the built binary are.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub use scenemotion_testkit::{
    av2_sample, program, python_module, root, shared_data, skip, womd_sample, workspace_root,
};

/// The `scenemotion` binary of the same build profile as the running test.
pub fn scenemotion_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>/scenemotion
    let profile_dir = exe.parent().and_then(Path::parent).expect("target/<profile>");
    let bin = profile_dir.join(format!("scenemotion{}", std::env::consts::EXE_SUFFIX));
    assert!(bin.is_file(), "{} is missing: run the tests through `cargo test` so the binary is built", bin.display());
    bin
}

/// Runs `scenemotion` with arguments and returns its output.
pub fn run(args: &[&str]) -> Output {
    Command::new(scenemotion_bin()).args(args).env("RUST_LOG", "warn").output().expect("scenemotion starts")
}

/// Runs `scenemotion`, asserting success, and returns standard output.
pub fn run_ok(args: &[&str]) -> String {
    let out = run(args);
    assert!(
        out.status.success(),
        "scenemotion {args:?} failed with {}:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 output")
}

/// Asserts that every key of `expected` is in `actual` with an equal value (numbers to a
/// relative `tolerance`), recursing into objects and arrays. Extra keys in `actual` are allowed.
pub fn assert_json_includes(actual: &serde_json::Value, expected: &serde_json::Value, path: &str, tolerance: f64) {
    use serde_json::Value;
    match (actual, expected) {
        (Value::Object(a), Value::Object(e)) => {
            for (key, ev) in e {
                let av = a.get(key).unwrap_or_else(|| panic!("{path}.{key} is missing"));
                assert_json_includes(av, ev, &format!("{path}.{key}"), tolerance);
            }
        }
        (Value::Array(a), Value::Array(e)) => {
            assert_eq!(a.len(), e.len(), "{path}: array length");
            for (i, (av, ev)) in a.iter().zip(e).enumerate() {
                assert_json_includes(av, ev, &format!("{path}[{i}]"), tolerance);
            }
        }
        (Value::Number(a), Value::Number(e)) => {
            let (a, e) = (a.as_f64().expect("number"), e.as_f64().expect("number"));
            assert!((a - e).abs() <= tolerance * e.abs().max(1.0), "{path}: {a} != {e}");
        }
        (a, e) => assert_eq!(a, e, "{path}"),
    }
}

/// A plain HTTP/1.1 GET of `path` on `addr`; returns the status line and the body.
pub fn http_get(addr: &str, path: &str) -> std::io::Result<(String, String)> {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr)?;
    stream.set_read_timeout(Some(std::time::Duration::from_secs(10)))?;
    stream.write_all(format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes())?;
    let mut response = String::new();
    stream.read_to_string(&mut response)?;
    let (head, body) = response.split_once("\r\n\r\n").unwrap_or((&response, ""));
    Ok((head.lines().next().unwrap_or("").to_string(), body.to_string()))
}

/// One sample of the Prometheus text format: name, labels, value.
pub type Sample = (String, Vec<(String, String)>, f64);

/// Parses the Prometheus text exposition format into samples.
pub fn parse_exposition(text: &str) -> Vec<Sample> {
    let mut samples = Vec::new();
    for line in text.lines().filter(|l| !l.is_empty() && !l.starts_with('#')) {
        let (series, value) = line.rsplit_once(' ').unwrap_or_else(|| panic!("bad sample line `{line}`"));
        let value: f64 = match value {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            v => v.parse().unwrap_or_else(|_| panic!("bad value in `{line}`")),
        };
        let (name, labels) = match series.split_once('{') {
            Some((name, rest)) => {
                let inner = rest.strip_suffix('}').unwrap_or_else(|| panic!("bad labels in `{line}`"));
                let labels = inner
                    .split("\",")
                    .filter(|p| !p.is_empty())
                    .map(|pair| {
                        let (k, v) = pair.split_once('=').unwrap_or_else(|| panic!("bad label in `{line}`"));
                        (k.to_string(), v.trim_matches('"').to_string())
                    })
                    .collect();
                (name.to_string(), labels)
            }
            None => (series.to_string(), Vec::new()),
        };
        samples.push((name, labels, value));
    }
    samples
}

/// Writes a small generated WOMD set: `<dir>/training.*` (seed 0) and `<dir>/validation.*`
/// (seed 1); returns their globs.
pub fn generated_splits(dir: &Path, train: u64, val: u64) -> (String, String) {
    let out = dir.display().to_string();
    for (split, scenarios, seed) in [("training", train, 0), ("validation", val, 1)] {
        run_ok(&[
            "synth",
            "--out",
            &out,
            "--scenarios",
            &scenarios.to_string(),
            "--shards",
            "2",
            "--seed",
            &seed.to_string(),
            "--split",
            split,
        ]);
    }
    (format!("{out}/training.tfrecord-*"), format!("{out}/validation.tfrecord-*"))
}

/// The tensors of a safetensors file (F32 only), by name.
pub fn read_safetensors(path: &Path) -> Weights {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).expect("JSON header");
    let data = &bytes[8 + header_len..];
    header
        .as_object()
        .expect("an object")
        .iter()
        .filter(|(name, _)| *name != "__metadata__")
        .map(|(name, t)| {
            assert_eq!(t["dtype"], "F32", "{name}");
            let (start, end) =
                (t["data_offsets"][0].as_u64().unwrap() as usize, t["data_offsets"][1].as_u64().unwrap() as usize);
            let values = data[start..end].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
            (name.clone(), values)
        })
        .collect()
}

/// Named tensors, as `read_safetensors` gives them.
pub type Weights = std::collections::BTreeMap<String, Vec<f32>>;

/// The largest difference of a data-parallel job's weights from one process trained on the
/// union of its batches, per tensor relative to its norm (||x - y|| / ||y||), with that
/// tensor's name. The two differ by summation order: a rank's rows and the union's fall into
/// different blocks of the gradient sums. AdamW divides each element's step by the size of its
/// gradient, so an element whose gradient nearly cancels turns that rounding into a step of its
/// own; element by element that reaches 4e-4 of a tensor's largest value with AVX2's products
/// (2e-5 with AVX-512's), while each tensor's norm moves by at most 3e-5. A lost or doubled
/// rank's gradient moves every element of a tensor. Left out: biases whose gradient is zero by
/// construction, so only rounding noise, which AdamW scales up to full steps (attention key
/// biases move every key's score by the same q.b, and the confidence head's output bias every
/// logit of its softmax).
pub fn largest_difference_from_the_union(job: &Weights, union: &Weights) -> (f64, String) {
    assert_eq!(job.len(), union.len(), "the same tensors");
    let norm = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x * x).sum::<f64>().sqrt();
    job.iter()
        .filter(|(name, _)| *name != "conf.fc3.bias" && !name.ends_with(".key.bias"))
        .map(|(name, x)| {
            let y = &union[name];
            let apart = norm(&mut x.iter().zip(y).map(|(a, b)| f64::from(a - b)));
            (apart / norm(&mut y.iter().map(|&b| f64::from(b))).max(1e-12), name.clone())
        })
        .fold((0.0, String::new()), |worst, this| if this.0 > worst.0 { this } else { worst })
}

/// The newest checkpoint (`checkpoints/step-*`) of a run folder, if it has one.
pub fn newest_checkpoint(run: &Path) -> Option<PathBuf> {
    let mut steps: Vec<PathBuf> = std::fs::read_dir(run.join("checkpoints"))
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("step-")))
        .collect();
    steps.sort();
    steps.pop()
}

/// The weights of a run folder's newest checkpoint, exported to safetensors in `scratch`: the
/// checkpoint's folder name and its tensors.
pub fn final_weights(run: &Path, scratch: &Path) -> (String, Weights) {
    let newest = newest_checkpoint(run).expect("a checkpoint");
    let file = scratch.join("weights.safetensors");
    run_ok(&["model", "export", "--checkpoint", newest.to_str().unwrap(), "--out", file.to_str().unwrap()]);
    (newest.file_name().unwrap().to_string_lossy().into_owned(), read_safetensors(&file))
}

/// Two sets of weights equal to the bit; a difference names the tensor.
pub fn assert_same_weights(a: &Weights, b: &Weights, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: the same tensors");
    for (name, x) in a {
        let same = x.iter().zip(&b[name]).all(|(p, q)| p.to_bits() == q.to_bits());
        assert!(same, "{what}: {name} differs");
    }
}

/// A free port for a listener a process under test binds later, outside the kernel's range of
/// ephemeral ports so that no other test's sockets take it first.
pub fn free_port() -> u16 {
    scenemotion_collective::free_fixed_port().expect("a free port")
}

/// Overrides of `configs/smoke.toml` that make its model tiny, for quick runs in tests.
pub const TINY_MODEL: &[&str] = &[
    "model.hidden=32",
    "model.feed_forward=64",
    "model.red_tokens=8",
    "model.motion_layers=1",
    "model.head_hidden=64",
];
