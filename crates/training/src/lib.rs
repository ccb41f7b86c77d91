//! Training SceneMotion: the run configuration (`config`), gradients as a flat host buffer for
//! clipping and averaging (`grads`) or kept on the device (`device_grads`), the step's count of
//! its host-device crossings (`transfers`), validation (`validate`), the run's TensorBoard history
//! (`history`), what a step did (`report`), the training loop (`trainer`), which saves and
//! resumes its state through the checkpoint format of `scenemotion-checkpoint`, and a rank's
//! whole run from its config and environment (`run`).
//!
//! Invariants: a run is a pure function of its config and its data: batches come in plan
//! order, dropout is seeded per step from (seed, step), so a run stopped and resumed from a
//! checkpoint continues bit for bit. Only complete checkpoints are ever loaded.

pub mod config;
pub mod device_grads;
pub mod distributed;
pub mod grads;
pub mod history;
pub mod report;
pub mod run;
pub mod timeline;
pub mod trainer;
pub mod transfers;
pub mod validate;

pub use config::TrainConfig;
pub use report::StepReport;
pub use trainer::Trainer;
pub use validate::{ValidationReport, ValidationSet};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("run config: {0}")]
    Config(String),
    #[error(transparent)]
    Checkpoint(#[from] scenemotion_checkpoint::CheckpointError),
    #[error("{0}; the run stops rather than train on unsaved")]
    NotSaved(scenemotion_checkpoint::CheckpointError),
    #[error(transparent)]
    Weights(#[from] scenemotion_model::weights::WeightsError),
    #[error(transparent)]
    Model(#[from] scenemotion_model::ModelError),
    #[error(transparent)]
    Layout(#[from] scenemotion_samples::LayoutError),
    #[error(transparent)]
    Sample(#[from] scenemotion_samples::SampleError),
    #[error(transparent)]
    Transport(#[from] scenemotion_transport::TransportError),
    #[error("the step timeline (metrics.trace_steps): {0}")]
    Trace(String),
    #[error("reading a tensor: {0}")]
    Tensor(String),
    #[error("expected batch {expected}, the data source gave {got}")]
    OutOfOrder { expected: String, got: String },
    #[error(transparent)]
    Collective(#[from] scenemotion_collective::CollectiveError),
    #[error("data-parallel ranks diverged: {0}")]
    Diverged(String),
    #[error(
        "{count} steps in a row had a non-finite loss or gradient (the last at step {step}, batch {batch}); stopping (guard.max_nonfinite_in_row)"
    )]
    NonFinite { count: u64, step: u64, batch: String },
    #[error("the official metrics of the validation: {0}")]
    Official(scenemotion_evaluation::EvalError),
    #[error(transparent)]
    History(#[from] scenemotion_telemetry::events::EventsError),
    /// A run that cannot start as asked, and why.
    #[error("{0}")]
    Refused(String),
    #[error("{0}")]
    Device(String),
    #[error(transparent)]
    Format(#[from] scenemotion_formats::FormatError),
    #[error(transparent)]
    Telemetry(#[from] scenemotion_telemetry::TelemetryError),
}
