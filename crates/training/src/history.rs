//! The run's history as TensorBoard event files in `<run.out>/events`, written by rank 0: per
//! optimizer step the job's loss and its parts, the learning rate, the gradient norm, the
//! skipped steps so far, the job's scenes per second and rank 0's waiting shares (`train/...`);
//! per validation its figures and the benchmark's official metrics, beside the constant-velocity
//! baseline's (`val/...`).
//!
//! A resumed run cuts the history back to its checkpoint's step first, and the history is on
//! disk before every checkpoint: each step is in it exactly once however the run was stopped.

use std::path::{Path, PathBuf};

use scenemotion_model::network::loss::Winner;
use scenemotion_telemetry::events::{self, EventWriter, EventsError};

use crate::report::StepReport;
use crate::validate::ValidationReport;

/// Where a run keeps its event files.
pub fn events_dir(run_out: &str) -> PathBuf {
    Path::new(run_out).join("events")
}

/// Where a run's TensorBoard history is and the command that opens it.
pub fn history_line(run_out: &str) -> String {
    let dir = events_dir(run_out);
    format!(
        "history (TensorBoard event files): {}; open it with `tensorboard --logdir {}`",
        dir.display(),
        dir.display()
    )
}

fn nll_tag(stage: Winner, prefix: &str) -> String {
    match stage {
        Winner::Joint => format!("{prefix}/nll_joint"),
        Winner::Marginal => format!("{prefix}/nll_marginal"),
    }
}

pub struct History {
    writer: EventWriter,
    world_size: usize,
}

impl History {
    /// Continues the history in `dir` at `step` (0 for a new run, which replaces whatever an
    /// earlier run of that folder left).
    pub fn open(dir: &Path, step: u64, world_size: usize) -> Result<Self, EventsError> {
        let cut = events::cut_after(dir, step)?;
        if cut.events > 0 || cut.torn_bytes > 0 {
            tracing::info!(
                events = cut.events,
                torn_bytes = cut.torn_bytes,
                "history cut back to step {step}, where the run resumes"
            );
        }
        let mut writer = EventWriter::create(dir)?;
        writer.start(step + 1)?;
        writer.flush()?;
        Ok(History { writer, world_size })
    }

    pub fn file(&self) -> &Path {
        self.writer.path()
    }

    pub fn step(&mut self, r: &StepReport, skipped_steps: u64) -> Result<(), EventsError> {
        let seconds = r.duration.as_secs_f64().max(1e-9);
        let mut values = vec![
            ("train/learning_rate", r.learning_rate),
            ("train/skipped_steps", skipped_steps as f64),
            // Ranks step together on batches of the plan's size.
            ("train/scenes_per_second", (r.scenes * self.world_size) as f64 / seconds),
            ("train/data_wait_share", r.data_wait.as_secs_f64() / seconds),
            ("train/collective_wait_share", r.collective_wait.as_secs_f64() / seconds),
        ];
        if let Some(scale) = r.loss_scale {
            values.push(("train/loss_scale", f64::from(scale)));
        }
        let nll = nll_tag(r.stage, "train");
        if !r.skipped {
            values.extend([
                ("train/loss", r.loss),
                (nll.as_str(), r.nll),
                ("train/cross_entropy", r.cross_entropy),
                ("train/gradient_norm", r.gradient_norm),
            ]);
        }
        self.writer.scalars(r.step, &values)?;
        self.writer.flush()
    }

    pub fn validation(&mut self, step: u64, stage: Winner, v: &ValidationReport) -> Result<(), EventsError> {
        let nll = nll_tag(stage, "val");
        let official: Vec<(String, f64)> =
            v.official.iter().map(|(name, value)| (format!("val/{name}"), *value)).collect();
        let mut values = vec![
            ("val/loss", v.loss),
            (nll.as_str(), v.nll),
            ("val/cross_entropy", v.cross_entropy),
            ("val/min_ade", v.min_ade),
            ("val/min_fde", v.min_fde),
            ("val/constant_velocity_ade", v.constant_velocity_ade),
            ("val/constant_velocity_fde", v.constant_velocity_fde),
        ];
        values.extend(official.iter().map(|(tag, value)| (tag.as_str(), *value)));
        self.writer.scalars(step, &values)?;
        self.writer.flush()
    }

    /// On disk, before a checkpoint is.
    pub fn sync(&mut self) -> Result<(), EventsError> {
        self.writer.sync()
    }
}
