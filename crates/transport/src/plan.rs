//! The run's batch plan: which scenes make batch `b` of epoch `e` for a trainer rank, and how
//! to build it. Workers and the in-process producer both build from it, so they give the same
//! bytes for the same seed and position.

pub use scenemotion_samples::order::Position;
use scenemotion_samples::order::{Sampling, Share, epoch_order};
use scenemotion_samples::{Augmentation, BuildReport, Dims, Layout, SceneSource, collate};

use crate::TransportError;

#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub seed: u64,
    /// Epochs in the run; positions run from epoch 0 to `epochs - 1`.
    pub epochs: u64,
    pub sampling: Sampling,
    pub share: Share,
    pub dims: Dims,
    pub augmentation: Option<Augmentation>,
    /// Scenes in the split.
    pub scenes: usize,
}

impl Plan {
    pub fn epoch_len(&self) -> usize {
        match self.sampling {
            Sampling::Shuffle => self.scenes,
            Sampling::Draws { fraction } => ((self.scenes as f64) * fraction).round() as usize,
        }
    }

    pub fn batches_per_epoch(&self) -> u64 {
        self.share.batches(self.epoch_len()) as u64
    }

    pub fn order(&self, epoch: u64) -> Vec<usize> {
        epoch_order(self.scenes, self.seed, epoch, self.sampling)
    }

    /// Bytes of the largest batch.
    pub fn max_batch_bytes(&self) -> usize {
        Layout::new(self.dims, self.share.batch_scenes).total_bytes
    }

    /// The position after `p`, or `None` at the end of the run.
    pub fn next(&self, p: Position) -> Option<Position> {
        let next = if p.batch + 1 < self.batches_per_epoch() {
            Position { epoch: p.epoch, batch: p.batch + 1 }
        } else {
            Position { epoch: p.epoch + 1, batch: 0 }
        };
        self.contains(next).then_some(next)
    }

    pub fn contains(&self, p: Position) -> bool {
        p.epoch < self.epochs && p.batch < self.batches_per_epoch()
    }

    /// Which of `workers` workers builds the batch at `p`.
    pub fn worker_of(&self, p: Position, workers: usize) -> usize {
        (p.batch % workers as u64) as usize
    }

    /// The positions worker `worker` of `workers` builds, in order, from `from` on.
    pub fn worker_positions(&self, worker: usize, workers: usize, from: Position) -> Vec<Position> {
        let mut out = Vec::new();
        let mut p = Some(from).filter(|p| self.contains(*p));
        while let Some(position) = p {
            if self.worker_of(position, workers) == worker {
                out.push(position);
            }
            p = self.next(position);
        }
        out
    }

    /// Builds the batch at `p` in place into `out`; `order` is `self.order(p.epoch)`.
    pub fn build(
        &self,
        source: &mut dyn SceneSource,
        order: &[usize],
        p: Position,
        out: &mut [u8],
    ) -> Result<(usize, BuildReport), TransportError> {
        let positions = self.share.batch_positions(order.len(), p.batch as usize);
        let picks: Vec<(u64, usize)> = positions.iter().map(|&pos| (pos as u64, order[pos])).collect();
        let bytes = Layout::new(self.dims, picks.len()).total_bytes;
        let augmentation = self.augmentation.as_ref().map(|a| (a, self.seed));
        let report = collate(&mut out[..bytes], self.dims, source, &picks, augmentation, p.epoch, p.batch)?;
        Ok((bytes, report))
    }
}
