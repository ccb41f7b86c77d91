//! Batches for trainers. A trainer reads batches through one interface, [`BatchSource`],
//! whether they are built in its own process ([`InProcess`]) or by worker processes that
//! publish them into shared memory with iceoryx2 ([`shm`]). Both follow the same [`Plan`],
//! so they give the same bytes for the same seed and position.
//!
//! Invariant: this is the only crate that knows iceoryx2.

pub mod inputs;
pub mod plan;
pub mod shm;
pub mod source;

pub use plan::{Plan, Position};
pub use source::IndexedSource;

use scenemotion_samples::{AlignedBytes, BatchRef, LayoutError, SampleError, SceneSource};

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error(transparent)]
    Sample(#[from] SampleError),
    #[error("batch from worker {worker}: {source}")]
    Layout { worker: usize, source: LayoutError },
    #[error("iceoryx2 {what}: {message}")]
    Ipc { what: &'static str, message: String },
    #[error("expected batch {expected} from worker {worker}, got {got}: a batch was lost")]
    Gap { worker: usize, expected: Position, got: Position },
    #[error("no batch {expected} from worker {worker} within {seconds} s")]
    Stalled { worker: usize, expected: Position, seconds: u64 },
    #[error("the trainer stopped taking batches: {0}")]
    TrainerGone(String),
    #[error("stopped on request while the trainer's queue was full")]
    Stopped,
    #[error(
        "shared memory at {path} has {free} bytes free, {needed} needed for the workers' batches (raise the size of /dev/shm: docker run --shm-size, or the Kubernetes emptyDir's sizeLimit)"
    )]
    ShmTooSmall { path: String, free: u64, needed: u64 },
}

impl TransportError {
    pub(crate) fn ipc(what: &'static str, e: impl std::fmt::Debug) -> Self {
        TransportError::Ipc { what, message: format!("{e:?}") }
    }
}

/// A batch handed to the trainer; it stays valid (its shared memory held) while borrowed.
pub struct ReceivedBatch<'a> {
    inner: Received<'a>,
}

enum Received<'a> {
    Local(&'a [u8]),
    Shared(shm::SharedSample),
}

impl<'a> ReceivedBatch<'a> {
    /// A batch in memory this process owns.
    pub fn local(bytes: &'a [u8]) -> Self {
        ReceivedBatch { inner: Received::Local(bytes) }
    }
}

impl ReceivedBatch<'_> {
    pub fn bytes(&self) -> &[u8] {
        match &self.inner {
            Received::Local(bytes) => bytes,
            Received::Shared(sample) => sample.payload(),
        }
    }

    pub fn batch(&self) -> Result<BatchRef<'_>, LayoutError> {
        BatchRef::parse(self.bytes())
    }
}

/// Where a trainer gets its batches, in plan order.
pub trait BatchSource {
    /// The next batch, or `None` after the last one of the run.
    fn next_batch(&mut self) -> Result<Option<ReceivedBatch<'_>>, TransportError>;

    /// The next batch the trainer needs: where to resume after a restart.
    fn position(&self) -> Option<Position>;
}

/// Builds batches in the trainer's own process (the single-process smoke run, tests).
pub struct InProcess {
    plan: Plan,
    source: Box<dyn SceneSource + Send>,
    next: Option<Position>,
    order: Option<(u64, Vec<usize>)>,
    buffer: AlignedBytes,
}

impl InProcess {
    pub fn new(plan: Plan, source: Box<dyn SceneSource + Send>, from: Position) -> Self {
        let buffer = AlignedBytes::zeroed(plan.max_batch_bytes());
        let next = Some(from).filter(|p| plan.contains(*p));
        InProcess { plan, source, next, order: None, buffer }
    }
}

impl BatchSource for InProcess {
    fn next_batch(&mut self) -> Result<Option<ReceivedBatch<'_>>, TransportError> {
        let Some(p) = self.next else { return Ok(None) };
        if self.order.as_ref().map(|(e, _)| *e) != Some(p.epoch) {
            self.order = Some((p.epoch, self.plan.order(p.epoch)));
        }
        let order = &self.order.as_ref().expect("set above").1;
        let (bytes, _) = self.plan.build(self.source.as_mut(), order, p, self.buffer.as_mut_slice())?;
        self.next = self.plan.next(p);
        Ok(Some(ReceivedBatch::local(&self.buffer.as_slice()[..bytes])))
    }

    fn position(&self) -> Option<Position> {
        self.next
    }
}
