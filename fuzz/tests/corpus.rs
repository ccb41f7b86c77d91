//! Every fuzz target's committed inputs, run as ordinary tests on stable Rust: the seeds the
//! fuzzer starts from (`seeds/<target>/`; `cargo fuzz run <target> fuzz/seeds/<target>` grows
//! its own `corpus/` from them, which is not committed) and every input that once failed
//! (`regressions/<target>/`, committed with the fix).

use std::path::{Path, PathBuf};

fn inputs(target: &str) -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for folder in ["seeds", "regressions"] {
        let Ok(entries) = std::fs::read_dir(root.join(folder).join(target)) else { continue };
        files.extend(entries.map(|e| e.expect("a readable folder entry").path()).filter(|p| p.is_file()));
    }
    files.sort();
    files
}

fn run_all(target: &str, check: fn(&[u8])) {
    let files = inputs(target);
    assert!(!files.is_empty(), "no committed inputs for the fuzz target {target}");
    for file in files {
        let data = std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        eprintln!("{target}: {} ({} bytes)", file.display(), data.len());
        check(&data);
    }
}

#[test]
fn the_record_readers_inputs_pass() {
    run_all("record_reader", scenemotion_fuzz::record_reader);
}

#[test]
fn the_scenario_decoders_inputs_pass() {
    run_all("scenario_decoder", scenemotion_fuzz::scenario_decoder);
}
