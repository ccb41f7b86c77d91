//! Every `scenemotion` command that README.md and docs/ show in a code block parses as written:
//! each is run with `--help` appended, which clap reaches only after every argument before it
//! has been read, so a flag that does not exist, a value that does not parse or a subcommand
//! that is gone fails here. Then the README's commands run as written, in order, in a scratch
//! folder: its smoke run, then what the tour does with it, with the shared samples standing for
//! `/data/womd/...`; the few that cannot run in a test (the paper-sized runs, the authors'
//! checkpoint) are named with the reason.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use scenemotion_e2e::{scenemotion_bin, shared_data, womd_sample, workspace_root};

/// A command of a document: where it is, and its arguments after `scenemotion`.
struct Shown {
    place: String,
    args: Vec<String>,
}

/// Splits a shell line into words as sh would (quotes, backslashes; a `#` word starts a
/// comment), with `$NAME` and `${NAME}` the value of a variable the block set before, or else
/// the name: a placeholder parses like a value.
fn words(line: &str, vars: &HashMap<String, String>) -> Vec<String> {
    let (mut words, mut word, mut in_word) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\'' => {
                in_word = true;
                word.extend(chars.by_ref().take_while(|&c| c != '\''));
            }
            '"' => {
                in_word = true;
                while let Some(c) = chars.next() {
                    match c {
                        '"' => break,
                        '\\' => word.extend(chars.next()),
                        c => word.push(c),
                    }
                }
            }
            '\\' => {
                in_word = true;
                word.extend(chars.next());
            }
            '$' => {
                in_word = true;
                let braced = chars.next_if_eq(&'{').is_some();
                let mut name = String::new();
                while let Some(c) = chars.next_if(|c| c.is_ascii_alphanumeric() || *c == '_') {
                    name.push(c);
                }
                if braced {
                    chars.next_if_eq(&'}');
                }
                word.push_str(vars.get(&name).unwrap_or(&name));
            }
            '#' if !in_word => break,
            c if c.is_whitespace() => {
                if in_word {
                    words.push(std::mem::take(&mut word));
                    in_word = false;
                }
            }
            c => {
                in_word = true;
                word.push(c);
            }
        }
    }
    if in_word {
        words.push(word);
    }
    words
}

/// The `scenemotion` commands of a Markdown file's code blocks (continued lines joined), and
/// the `cargo run ... -- ARGS` ones, as the arguments after the program.
fn shown_in(path: &Path) -> Vec<Shown> {
    let text = std::fs::read_to_string(path).unwrap();
    let name = path.strip_prefix(workspace_root()).unwrap_or(path).display().to_string();
    let (mut shown, mut in_block, mut pending, mut start) = (Vec::new(), false, String::new(), 0);
    let mut vars = HashMap::new();
    for (number, line) in text.lines().enumerate() {
        if line.trim_start().starts_with("```") {
            in_block = !in_block;
            continue;
        }
        if !in_block {
            continue;
        }
        if pending.is_empty() {
            start = number + 1;
        }
        match line.strip_suffix('\\') {
            Some(head) => {
                pending.push_str(head);
                continue;
            }
            None => pending.push_str(line),
        }
        let all = words(&std::mem::take(&mut pending), &vars);
        // A line of assignments alone sets the shell's variables for the lines after it.
        if !all.is_empty() && all.iter().all(|w| w.contains('=') && !w.starts_with('-')) {
            for w in &all {
                let (name, value) = w.split_once('=').unwrap();
                vars.insert(name.to_string(), value.to_string());
            }
            continue;
        }
        // Environment assignments before the program are the shell's.
        let mut rest = all.iter().skip_while(|w| w.contains('=') && !w.starts_with('-'));
        let args: Option<Vec<String>> = match rest.next().map(String::as_str) {
            Some("scenemotion") => Some(rest.cloned().collect()),
            Some("cargo") if all.iter().any(|w| w == "scenemotion") => {
                all.iter().position(|w| w == "--").map(|at| all[at + 1..].to_vec())
            }
            _ => None,
        };
        if let Some(args) = args {
            shown.push(Shown { place: format!("{name}:{start}"), args });
        }
    }
    shown
}

#[test]
fn the_splitter_reads_quotes_continuations_variables_and_comments() {
    assert_eq!(
        words(r#"eval --checkpoint $C --data 'a/*' "x=\"y\"" ${OUT}/f  # a comment"#, &HashMap::new()),
        ["eval", "--checkpoint", "C", "--data", "a/*", "x=\"y\"", "OUT/f"]
    );
    let vars = HashMap::from([("C".to_string(), "runs/c".to_string())]);
    assert_eq!(words("eval --checkpoint $C/x ${C}", &vars), ["eval", "--checkpoint", "runs/c/x", "runs/c"]);
}

#[test]
fn every_command_in_the_readme_and_docs_parses_as_written() {
    let root = workspace_root();
    let mut documents = vec![root.join("README.md")];
    let mut docs: Vec<_> = std::fs::read_dir(root.join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    documents.extend(docs);
    let shown: Vec<Shown> = documents.iter().flat_map(|d| shown_in(d)).collect();
    assert!(shown.len() >= 10, "the README's tour alone shows more commands than {}", shown.len());
    let mut failures = Vec::new();
    for command in &shown {
        let out = Command::new(scenemotion_bin()).args(&command.args).arg("--help").output().unwrap();
        if !out.status.success() {
            failures.push(format!(
                "{}: scenemotion {}\n{}",
                command.place,
                command.args.join(" "),
                String::from_utf8_lossy(&out.stderr)
            ));
        }
    }
    assert!(failures.is_empty(), "commands that do not parse as written:\n{}", failures.join("\n"));
}

/// Why a command of the README cannot run in a test, if it cannot.
fn not_in_a_test(args: &[String]) -> Option<&'static str> {
    if args.iter().any(|a| a.contains("configs/train-paper.toml")) {
        Some("the paper's run: days on GPUs")
    } else if args.iter().any(|a| a == "epoch=49.ckpt" || a == "imported") {
        Some(
            "the authors' paper-sized Lightning checkpoint, which is not shipped (tests/reference_weights.rs imports a small one)",
        )
    } else {
        None
    }
}

#[test]
fn the_readmes_commands_run_as_written_after_its_smoke_run() {
    let Some(data) = shared_data("the_readmes_commands_run_as_written_after_its_smoke_run") else { return };
    let sample = womd_sample(&data).display().to_string();
    let scratch = tempfile::tempdir().unwrap();
    let shown = shown_in(&workspace_root().join("README.md"));
    let (mut ran, mut left) = (Vec::new(), Vec::new());
    for command in &shown {
        if let Some(why) = not_in_a_test(&command.args) {
            left.push(format!("{}: {why}", command.place));
            continue;
        }
        // The shared sample stands for every WOMD file, folder or glob the README names.
        let args: Vec<String> = command
            .args
            .iter()
            .map(|a| if a.starts_with("/data/womd/") { sample.clone() } else { a.clone() })
            .collect();
        let out = Command::new(scenemotion_bin()).args(&args).current_dir(scratch.path()).output().unwrap();
        assert!(
            out.status.success(),
            "{}: scenemotion {} failed with {}:\n{}",
            command.place,
            args.join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        ran.push(command.place.clone());
    }
    println!("ran as written: {}", ran.join(", "));
    println!("not run: {}", left.join("; "));
    // The smoke run, its evaluation, submission, metrics, pictures and export, and the sample's
    // inspect, index and test-split submission.
    assert!(ran.len() >= 9, "ran {ran:?}");
    assert!(scratch.path().join("pictures").is_dir() && scratch.path().join("scene_motion.safetensors").is_file());
}
