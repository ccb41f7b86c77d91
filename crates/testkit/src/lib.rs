//! What every test binary of the workspace shares about its surroundings.
//!
//! A test that needs something the machine may lack (the WOMD and AV2 samples, root, a
//! Prometheus server, a Python package) asks for it here. Where it is absent the test is
//! skipped: it says so on standard error and, where `SCENEMOTION_SKIP_LOG` names a file, adds
//! a line there, so a run's closing line can count skips apart from passes. Under
//! `SCENEMOTION_REQUIRE_ALL=1` (which `.ci/run` sets) a skip is a failure that names what is
//! missing and how to get it.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// The variable under which every skip fails.
pub const REQUIRE_ALL: &str = "SCENEMOTION_REQUIRE_ALL";
/// The variable naming a file that collects one line per skipped test.
pub const SKIP_LOG: &str = "SCENEMOTION_SKIP_LOG";
/// The variable that points at the sample data elsewhere than `../shared/data`.
pub const SHARED_DATA: &str = "SCENEMOTION_SHARED_DATA";

/// The workspace root (the folder holding the workspace `Cargo.toml`), found from the running
/// test's package (`cargo test` sets `CARGO_MANIFEST_DIR`): a path compiled in would go stale
/// when the same build folder serves a checkout elsewhere, which cargo does not rebuild for.
pub fn workspace_root() -> PathBuf {
    let package =
        std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from);
    package
        .ancestors()
        .find(|dir| std::fs::read_to_string(dir.join("Cargo.toml")).is_ok_and(|toml| toml.contains("[workspace]")))
        .unwrap_or_else(|| panic!("no workspace Cargo.toml above {}", package.display()))
        .to_owned()
}

/// Whether skips are failures in this run.
pub fn skips_fail() -> bool {
    std::env::var(REQUIRE_ALL).is_ok_and(|v| !v.is_empty() && v != "0")
}

/// Skips `test` for want of `missing`; `remedy` says how to provide it. Panics instead under
/// `SCENEMOTION_REQUIRE_ALL`.
pub fn skip(test: &str, missing: &str, remedy: &str) {
    let line = format!("{test}: {missing} ({remedy})");
    if skips_fail() {
        panic!("{line}; {REQUIRE_ALL} is set, so a test may not skip");
    }
    eprintln!("SKIPPED {line}");
    if let Some(log) = std::env::var_os(SKIP_LOG) {
        // Tests run on several threads: one write per line keeps the lines whole.
        let written = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .and_then(|mut f| f.write_all(format!("{line}\n").as_bytes()));
        if let Err(e) = written {
            panic!("{test}: recording the skip in {}: {e}", Path::new(&log).display());
        }
    }
}

/// Where the sample data is, by one rule: `SCENEMOTION_SHARED_DATA`, else `../shared/data`
/// beside the repository; it is there when it holds both the WOMD and the AV2 samples.
pub fn shared_data_dir() -> PathBuf {
    std::env::var_os(SHARED_DATA).map(PathBuf::from).unwrap_or_else(|| workspace_root().join("../shared/data"))
}

/// The sample data for `test`, or `None` after recording the skip.
pub fn shared_data(test: &str) -> Option<PathBuf> {
    let dir = shared_data_dir();
    if womd_sample(&dir).is_file() && av2_sample(&dir).is_dir() {
        Some(dir)
    } else {
        skip(
            test,
            &format!("the WOMD and AV2 samples are not in {}", dir.display()),
            &format!("set {SHARED_DATA} to the folder holding womd/ and av2/"),
        );
        None
    }
}

/// The one-scenario WOMD shard of the sample data.
pub fn womd_sample(data: &Path) -> PathBuf {
    data.join("womd/motion_data_one_scenario.tfrecord")
}

/// The AV2 scenario folder of the sample data.
pub fn av2_sample(data: &Path) -> PathBuf {
    data.join("av2/forecasting_scenarios/0a1e6f0a-1817-4a98-b02e-db8c9327d151")
}

/// Whether `python3` imports `module`; records the skip of `test` when it does not.
pub fn python_module(test: &str, module: &str, package: &str) -> bool {
    let imports = Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !imports {
        skip(test, &format!("python3 cannot import {module}"), &format!("python3 -m pip install {package}"));
    }
    imports
}

/// The path of `program` on `PATH`; records the skip of `test` when it is not there.
pub fn program(test: &str, program: &str, package: &str) -> Option<PathBuf> {
    let found = std::env::var_os("PATH")
        .into_iter()
        .flat_map(|paths| std::env::split_paths(&paths).collect::<Vec<_>>())
        .map(|dir| dir.join(program))
        .find(|p| p.is_file());
    if found.is_none() {
        skip(test, &format!("no `{program}` on PATH"), &format!("install Debian's {package}"));
    }
    found
}

/// Whether the test runs as root; records the skip of `test` when it does not.
pub fn root(test: &str, why: &str) -> bool {
    // Read from /proc rather than through libc: this crate has no dependencies.
    let uid = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find_map(|l| l.strip_prefix("Uid:").map(|v| v.split_whitespace().next() == Some("0"))));
    let is_root = uid == Some(true);
    if !is_root {
        skip(test, &format!("not root ({why})"), "run the tests as root, as CI does");
    }
    is_root
}

/// The largest `|got - want|`; panics, naming `what` and the index, on a value of either side
/// that is not finite (a fold with `f32::max` alone would drop a NaN and pass).
pub fn largest_difference(what: &str, got: &[f32], want: &[f32]) -> f32 {
    differences(what, got, want).fold(0.0, |worst, (_, d)| worst.max(d))
}

/// As [`largest_difference`], each difference relative to the expected magnitude, magnitudes
/// below 1 taken as 1.
pub fn largest_relative_difference(what: &str, got: &[f32], want: &[f32]) -> f32 {
    differences(what, got, want).fold(0.0, |worst, (w, d)| worst.max(d / w.abs().max(1.0)))
}

fn differences<'a>(what: &'a str, got: &'a [f32], want: &'a [f32]) -> impl Iterator<Item = (f32, f32)> + 'a {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    got.iter().zip(want).enumerate().map(move |(i, (&g, &w))| {
        assert!(w.is_finite(), "{what}: expected value {i} is {w}");
        assert!(g.is_finite(), "{what}: value {i} is {g} where {w} was expected");
        (w, (g - w).abs())
    })
}
