//! `scenemotion`: the one user-facing binary. Each subcommand wires library crates together;
//! no domain logic lives here.

mod commands;
mod shared;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// The model allocates and frees tensors of megabytes in every layer. By default glibc maps
/// each block over its threshold fresh and unmaps it on free, so every layer page-faults its
/// memory in again (a quarter of a CPU forward pass); serving every block from the heap, and
/// never trimming it, reuses them.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it runs before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

#[derive(Parser)]
#[command(
    name = "scenemotion",
    version,
    about = "Train and evaluate SceneMotion motion forecasting on WOMD and Argoverse 2"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a generated scenario set in WOMD format (TFRecord shards of Scenario protobufs).
    Synth(commands::synth::Args),
    /// Scan TFRecord shards once and write an Arrow IPC index with one row per scenario.
    Index(commands::index::Args),
    /// Summarise each scenario of a WOMD TFRecord file or an AV2 scenario folder.
    Inspect(commands::inspect::Args),
    /// Build the samples of a split into a sample cache (Arrow IPC shards).
    Preprocess(commands::preprocess::Args),
    /// A preprocessing worker: builds batches and publishes them to its trainer over shared memory.
    Worker(commands::worker::Args),
    /// Train one trainer rank from a run config (TOML) with `key=value` overrides.
    Train(commands::train::Args),
    /// Start and supervise a data-parallel job on this machine: trainers and their workers.
    Launch(commands::launch::Args),
    /// The whole pipeline in one process on the CPU: generated data, training, validation, a report.
    Smoke(commands::smoke::Args),
    /// The challenge metrics of a submission against the ground-truth scenarios: Waymo's motion
    /// metrics for WOMD, Argoverse 2's for AV2.
    Metrics(commands::metrics::Args),
    /// Write a challenge submission (WOMD's or AV2's format) from a checkpoint or the
    /// constant-velocity baseline.
    Submit(commands::submit::Args),
    /// Submit then metrics in one go.
    Eval(commands::eval::Args),
    /// The waypoint-cluster interaction analysis (the paper's Table III) of a checkpoint.
    Interactions(commands::interactions::Args),
    /// PNG pictures of scenes with a checkpoint's forecasts and the waypoint clusters.
    Render(commands::render::Args),
    /// Runs' curves side by side (PNG) from their TensorBoard event files: one panel a metric.
    Plot(commands::plot::Args),
    /// The SceneMotion model: parameter summary, safetensors export (our names or the authors'
    /// PyTorch model's), import of the authors' weights, checkpoint verification.
    #[command(subcommand)]
    Model(commands::model::Model),
    /// The compute devices this build can use: CPU threads, and the adapters wgpu finds.
    Devices(commands::devices::Args),
    /// Measure throughput and latency.
    #[command(subcommand)]
    Bench(commands::bench::Bench),
}

/// The error and its causes, as anyhow's `{:#}` writes them, less each cause whose text the
/// message already holds: the library errors write their cause into their own message (so a
/// log line of one is whole) and also give it as their source.
fn error_text(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let cause = cause.to_string();
        if text.contains(&cause) {
            continue;
        }
        if !text.is_empty() {
            text.push_str(": ");
        }
        text.push_str(&cause);
    }
    text
}

/// clap says only "invalid UTF-8 was detected in one or more arguments": name them, as the
/// user sees them, and say why they must be text.
fn name_the_non_utf8_arguments(error: clap::Error) -> clap::Error {
    if error.kind() != clap::error::ErrorKind::InvalidUtf8 {
        return error;
    }
    let named: Vec<String> = std::env::args_os()
        .skip(1)
        .filter(|a| a.to_str().is_none())
        .map(|a| format!("`{}`", a.to_string_lossy()))
        .collect();
    clap::Error::raw(
        clap::error::ErrorKind::InvalidUtf8,
        format!(
            "{} not UTF-8 (shown with \u{FFFD} for what is not); this option reads text (a glob, a key=value override or a name): rename the file, or give its folder",
            if named.len() == 1 {
                format!("the argument {} is", named[0])
            } else {
                format!("the arguments {} are", named.join(", "))
            }
        ),
    )
}

fn main() -> ExitCode {
    keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,iceoryx2_bb_loggers=error".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::try_parse().unwrap_or_else(|e| name_the_non_utf8_arguments(e).exit());
    let result = match cli.command {
        Command::Synth(args) => commands::synth::run(args),
        Command::Index(args) => commands::index::run(args),
        Command::Inspect(args) => commands::inspect::run(args),
        Command::Preprocess(args) => commands::preprocess::run(args),
        Command::Worker(args) => commands::worker::run(args),
        Command::Train(args) => commands::train::run(args),
        Command::Smoke(args) => commands::smoke::run(args),
        Command::Launch(args) => commands::launch::run(args),
        Command::Metrics(args) => commands::metrics::run(args),
        Command::Submit(args) => commands::submit::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Interactions(args) => commands::interactions::run(args),
        Command::Render(args) => commands::render::run(args),
        Command::Plot(args) => commands::plot::run(args),
        Command::Model(command) => commands::model::run(command),
        Command::Devices(args) => commands::devices::run(args),
        Command::Bench(bench) => commands::bench::run(bench),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.is::<shared::stop::StoppedOnRequest>() => {
            eprintln!("{e}");
            ExitCode::from(shared::stop::STOPPED_EXIT_CODE)
        }
        Err(e) => {
            eprintln!("error: {}", error_text(&e));
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::error_text;

    #[test]
    fn a_cause_the_message_already_holds_is_written_once() {
        let missing = std::io::Error::from(std::io::ErrorKind::NotFound);
        let io = scenemotion_formats::FormatError::Io { path: "a.tfrecord".into(), source: missing };
        let e = anyhow::Error::new(io).context("reading the index");
        assert_eq!(error_text(&e), "reading the index: a.tfrecord: entity not found");
        // Causes of their own are all kept, in order.
        let e = anyhow::anyhow!("inner").context("middle").context("outer");
        assert_eq!(error_text(&e), "outer: middle: inner");
    }
}
