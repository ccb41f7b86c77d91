//! What one optimizer step did, as the trainer reports it to the run's history, its metrics
//! and its caller.

use std::time::Duration;

use scenemotion_model::network::loss::Winner;
use scenemotion_transport::Position;

use crate::timeline::Span;
use crate::transfers::Transfers;

/// What one step did.
#[derive(Clone, Debug)]
pub struct StepReport {
    pub step: u64,
    pub position: Position,
    pub stage: Winner,
    pub loss: f64,
    pub nll: f64,
    pub cross_entropy: f64,
    pub learning_rate: f64,
    /// Before clipping.
    pub gradient_norm: f64,
    /// The loss or the gradient was not finite: no update was made.
    pub skipped: bool,
    /// Of those, skipped because f16-mixed's scaled gradients overflowed.
    pub overflow: bool,
    /// f16-mixed's loss scale after the step.
    pub loss_scale: Option<f32>,
    pub scenes: usize,
    pub data_wait: Duration,
    /// Time in collectives (loss counts, the loss, the gradient all-reduce).
    pub communication: Duration,
    /// Of that, the time blocked on them: gradient buckets are summed while later ones are
    /// copied out, so only what the copying did not hide. (burn's backward pass returns the
    /// gradients all at once, so no bucket can start before it ends.)
    pub collective_wait: Duration,
    pub bytes_sent: u64,
    /// Its tensors read back and uploaded, besides the input batch.
    pub transfers: Transfers,
    pub duration: Duration,
    /// What the step did when, while the trainer traces (`Trainer::trace`); empty otherwise.
    pub timeline: Vec<Span>,
}
