//! Every command explains itself: `--help` of the program and of each command and subcommand
//! succeeds, says what the command does and describes every option it lists. (Also makes
//! `cargo test` build the binary that the end-to-end tests under `tests/` drive.)

use std::process::Command;

fn help(path: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_scenemotion")).args(path).arg("--help").output().unwrap();
    assert!(
        out.status.success(),
        "scenemotion {} --help failed:\n{}",
        path.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The names under the `Commands:` heading of a help text (clap's own `help` left out).
fn subcommands(text: &str) -> Vec<String> {
    text.lines()
        .skip_while(|l| *l != "Commands:")
        .skip(1)
        .take_while(|l| !l.is_empty())
        .filter(|l| l.starts_with("  ") && !l.starts_with("   "))
        .filter_map(|l| l.split_whitespace().next())
        .filter(|name| *name != "help")
        .map(str::to_owned)
        .collect()
}

/// Checks the help of `path` and of everything below it; returns how many commands it saw.
fn check(path: &mut Vec<String>) -> usize {
    let args: Vec<&str> = path.iter().map(String::as_str).collect();
    let text = help(&args);
    let shown = format!("scenemotion {} --help", args.join(" "));
    let about = text.lines().next().unwrap_or("");
    assert!(about.split_whitespace().count() >= 3, "{shown} starts with no sentence on what it does:\n{text}");
    assert!(text.contains("Usage: scenemotion"), "{shown} has no usage line:\n{text}");
    // Every argument and option line (`  <INPUTS>...`, `  -x, --name <V>`, `      --name`: clap
    // indents them 2 to 6 columns, descriptions further) carries a description on its line or
    // the next.
    let lines: Vec<&str> = text.lines().collect();
    let indent = |line: &str| line.len() - line.trim_start().len();
    for (i, line) in lines.iter().enumerate() {
        let trimmed = line.trim_start();
        if !(trimmed.starts_with('-') || trimmed.starts_with('<')) || !(2..=6).contains(&indent(line)) {
            continue;
        }
        let described = trimmed.split("  ").filter(|s| !s.trim().is_empty()).count() > 1
            || lines.get(i + 1).is_some_and(|next| indent(next) >= 8 && !next.trim().is_empty());
        assert!(described, "{shown}: `{trimmed}` has no description:\n{text}");
    }
    let mut seen = 1;
    for name in subcommands(&text) {
        path.push(name);
        seen += check(path);
        path.pop();
    }
    seen
}

#[test]
fn every_command_and_subcommand_explains_itself() {
    let top = help(&[]);
    let commands = subcommands(&top);
    for command in [
        "synth",
        "index",
        "inspect",
        "preprocess",
        "worker",
        "train",
        "launch",
        "smoke",
        "metrics",
        "submit",
        "eval",
        "interactions",
        "render",
        "plot",
        "model",
        "devices",
        "bench",
    ] {
        assert!(commands.iter().any(|c| c == command), "{command} missing from --help:\n{top}");
    }
    let seen = check(&mut Vec::new());
    assert!(seen > commands.len(), "the model and bench subcommands were walked too ({seen} helps)");
}
