//! Evaluation at dataset scale. A split's scenarios stream through (`source`): read in order,
//! decoded and turned into views on every thread a chunk at a time, then dropped, keeping
//! only their compact ground truth; the model (or the constant-velocity baseline) forecasts
//! a chunk while the next is prepared (`pipeline`); each scenario's predictions then feed
//! Waymo's metrics (`scenemotion_metrics::Accumulator`), a challenge submission
//! (`submission`) and per-scenario results (`per_scenario`); `official` names the benchmark's
//! figures of a split, as a training run's validation reports them.
//!
//! Invariants: memory is bounded by the chunks in flight and the metrics' compact state,
//! never by the split; scenarios reach the consumer in the split's order, so results are the
//! same whatever the thread count, and equal those of the in-memory `evaluate`.

pub mod av2_submission;
pub mod forecast;
pub mod official;
pub mod per_scenario;
pub mod pipeline;
pub mod source;
pub mod submission;

pub use forecast::{Forecaster, Model};
pub use pipeline::{Options, Scored, Timing, run};
pub use source::ScenarioFiles;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Format(#[from] scenemotion_formats::FormatError),
    #[error(transparent)]
    Submission(#[from] scenemotion_metrics::submission::SubmissionError),
    #[error(transparent)]
    Layout(#[from] scenemotion_samples::LayoutError),
    #[error(transparent)]
    Model(#[from] scenemotion_model::ModelError),
    #[error(transparent)]
    Weights(#[from] scenemotion_model::weights::WeightsError),
    #[error(transparent)]
    Checkpoint(#[from] scenemotion_checkpoint::CheckpointError),
    #[error(transparent)]
    Av2(#[from] scenemotion_metrics::av2::Av2Error),
    #[error("scenario {scenario_id}: track {track_id} is to be predicted but has no view (not seen in the history)")]
    Unpredicted { scenario_id: String, track_id: i64 },
    #[error("{}: {message}", path.display())]
    Arrow { path: std::path::PathBuf, message: String },
    #[error("{0}")]
    Input(String),
}
