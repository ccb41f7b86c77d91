//! `scenemotion train`: one trainer rank, from a run config with `key=value` overrides.

use std::path::PathBuf;

use anyhow::Context;
use scenemotion_checkpoint as checkpoint;
use scenemotion_training::trainer::RunEnd;

use crate::shared::stop::{self, STOPPED_EXIT_CODE, Signals, StoppedOnRequest};
use scenemotion_training::run::FromCheckpoint;

use crate::shared::training::{history_line, mean, train};

#[derive(clap::Args)]
pub struct Args {
    /// The run config (TOML), for example configs/train-paper.toml.
    #[arg(long)]
    config: PathBuf,
    /// `auto` (the newest complete checkpoint of the run, or a fresh start), `none`, or a
    /// checkpoint folder. A resumed run takes the checkpoint's config and continues exactly:
    /// overrides may change paths, metrics, checkpoint cadence, validation, time limits and
    /// `schedule.max_steps`, and any other is refused, naming it (see --fork).
    #[arg(long, default_value = "auto")]
    resume: String,
    /// With `--resume DIR`: a new run from that checkpoint's weights, its config with the
    /// overrides applied (step 0, a fresh optimizer), written to a `run.out` of its own.
    #[arg(long)]
    fork: bool,
    /// `cpu` or `wgpu` (shorthand for `backend.name=...`).
    #[arg(long)]
    backend: Option<String>,
    /// GPU index for `wgpu` on a machine with several (shorthand for `backend.device_index=...`).
    #[arg(long)]
    device_index: Option<usize>,
    /// Also write the run's figures (steps, scenes, seconds, scenes/s, losses, checkpoint) to
    /// this file as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Overrides of the config: `section.key=value`, e.g. `optim.lr=1e-4 run.out=runs/x`.
    overrides: Vec<String>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.config).with_context(|| format!("reading {}", args.config.display()))?;
    let mut overrides = args.overrides.clone();
    overrides.extend(args.backend.map(|b| format!("backend.name={b:?}")));
    overrides.extend(args.device_index.map(|i| format!("backend.device_index={i}")));
    if let Some(path) = &args.json {
        crate::shared::check_writable(path)?;
    }
    stop::install(Signals::StopAndSave);
    let from_checkpoint = if args.fork { FromCheckpoint::Fork } else { FromCheckpoint::Resume };
    let outcome = train(&text, &overrides, &args.resume, from_checkpoint, stop::flag())?;
    let t = &outcome.trainer;
    let end = match outcome.end {
        _ if outcome.already_complete => "run already complete",
        RunEnd::Finished => "run complete",
        RunEnd::StepLimit => "stopped at schedule.max_steps",
        RunEnd::Stopped => "stopped on request",
    };
    println!(
        "{end}: {} steps ({} scenes) in {:.1} s: {:.2} scenes/s; loss {} -> {}; {} skipped steps in all",
        outcome.steps,
        outcome.scenes,
        outcome.seconds,
        outcome.scenes as f64 / outcome.seconds.max(1e-9),
        outcome.first_loss.map_or("-".into(), |l| format!("{l:.3}")),
        mean(&outcome.last_losses).map_or("-".into(), |l| format!("{l:.3}")),
        t.state.skipped_steps
    );
    if let Some(v) = &t.last_validation {
        println!(
            "validation on {} scenes ({} agents): loss {:.3}, minADE {:.3} m, minFDE {:.3} m (constant velocity: ADE {:.3} m, FDE {:.3} m)",
            v.scenes, v.agents, v.loss, v.min_ade, v.min_fde, v.constant_velocity_ade, v.constant_velocity_fde
        );
    }
    let latest = checkpoint::latest(t.checkpoint_root())?;
    if let Some(c) = &latest {
        println!("checkpoint: {}", c.dir.display());
    }
    if t.rank() == 0 {
        println!("{}", history_line(&t.config.run.out));
    }
    if let Some(path) = &args.json {
        let report = serde_json::json!({
            "end": end,
            "steps": outcome.steps,
            "scenes": outcome.scenes,
            "seconds": outcome.seconds,
            "scenes_per_second": outcome.scenes as f64 / outcome.seconds.max(1e-9),
            "first_loss": outcome.first_loss,
            "last_loss": mean(&outcome.last_losses),
            "skipped_steps": t.state.skipped_steps,
            "checkpoint": latest.as_ref().map(|c| c.dir.display().to_string()),
        });
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if outcome.end == RunEnd::Stopped {
        let signal = stop::requested_by().unwrap_or("a stop request");
        let at = latest.map_or_else(|| "no checkpoint".to_string(), |c| format!("checkpoint {}", c.dir.display()));
        return Err(StoppedOnRequest(format!(
            "stopped on request ({signal}) at step {}, {at}; `--resume auto` continues the run (exit status {STOPPED_EXIT_CODE})",
            t.state.step
        ))
        .into());
    }
    Ok(())
}
