//! Every subcommand explains itself. (Also makes `cargo test` build the binary that the
//! end-to-end tests under `tests/` drive.)

use std::process::Command;

#[test]
fn help_lists_the_subcommands() {
    let out = Command::new(env!("CARGO_BIN_EXE_scenemotion")).arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for command in ["synth", "index", "inspect", "bench"] {
        assert!(text.contains(command), "{command} missing from --help:\n{text}");
    }
}
