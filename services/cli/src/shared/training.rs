//! The CLI's side of a trainer rank's run (`scenemotion_training::run`), shared by `train` and
//! `smoke`: the devices this build has, and a progress bar while indexing and training.

use std::sync::atomic::AtomicBool;

use burn::prelude::Device;
use indicatif::ProgressBar;
use scenemotion_training::StepReport;
pub use scenemotion_training::history::history_line;
use scenemotion_training::run::{FromCheckpoint, Outcome, RunHooks, RunRequest};

use super::progress;

pub fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The devices of this build and the bars of a run.
struct Bars {
    indexing: ProgressBar,
    training: Option<ProgressBar>,
}

impl RunHooks for Bars {
    fn device(&self, name: &str, index: usize) -> Result<Device, String> {
        super::device::device_for(name, index).map_err(|e| format!("{e:#}"))
    }

    fn runtime(&self, device: &Device) -> String {
        super::device::runtime_name(device).into()
    }

    fn indexing(&self, done: u64, total: u64) {
        self.indexing.set_length(total);
        self.indexing.set_position(done);
        if done == total {
            self.indexing.finish_and_clear();
        }
    }

    fn started(&mut self, done: u64, limit: u64) {
        self.indexing.finish_and_clear();
        let bar = progress(limit, "training");
        bar.set_position(done);
        self.training = Some(bar);
    }

    fn stepped(&mut self, r: &StepReport) {
        if let Some(bar) = &self.training {
            bar.set_position(r.step);
            bar.set_message(format!("training, loss {:.3}", r.loss));
        }
    }
}

/// Runs (or resumes) a training run (`scenemotion_training::run::train`), drawing its progress.
pub fn train(
    text: &str,
    overrides: &[String],
    resume: &str,
    from_checkpoint: FromCheckpoint,
    stop: &AtomicBool,
) -> anyhow::Result<Outcome> {
    let request = RunRequest { config_text: text, overrides, resume, from_checkpoint };
    let mut bars = Bars { indexing: progress(0, "indexing"), training: None };
    let outcome = scenemotion_training::run::train(&request, &mut bars, stop);
    bars.indexing.finish_and_clear();
    if let Some(bar) = &bars.training {
        bar.finish_and_clear();
    }
    Ok(outcome?)
}
