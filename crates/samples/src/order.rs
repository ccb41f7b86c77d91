//! The deterministic sample order of an epoch and how it is shared out: every scene of the
//! epoch goes to exactly one trainer rank, once; each rank's batches are dealt round-robin to
//! its workers, so the order a trainer sees does not depend on how many workers it has. A
//! batch's place in the run is a `Position` (epoch, batch), which checkpoints save.

use scenemotion_rng::Rng;

/// A point in the run: the next batch to build or consume.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Position {
    pub epoch: u64,
    pub batch: u64,
}

impl std::fmt::Display for Position {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.epoch, self.batch)
    }
}

impl std::str::FromStr for Position {
    type Err = String;

    /// `EPOCH:BATCH`, as `Display` writes it.
    fn from_str(s: &str) -> Result<Self, String> {
        let (e, b) = s.split_once(':').ok_or_else(|| format!("`{s}` is not EPOCH:BATCH"))?;
        Ok(Position {
            epoch: e.parse().map_err(|_| format!("bad epoch in `{s}`"))?,
            batch: b.parse().map_err(|_| format!("bad batch in `{s}`"))?,
        })
    }
}

/// How an epoch draws scenes from the split.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sampling {
    /// A shuffled pass over the whole split.
    Shuffle,
    /// The reference's scheme: random draws with replacement of this fraction of the split.
    Draws { fraction: f64 },
}

/// The global order of one epoch: positions 0.. map to scene indices of the split.
pub fn epoch_order(scenes: usize, seed: u64, epoch: u64, sampling: Sampling) -> Vec<usize> {
    let mut rng = Rng::for_item(seed ^ 0x0de5_0000_0000_0000, epoch);
    match sampling {
        Sampling::Shuffle => {
            let mut order: Vec<usize> = (0..scenes).collect();
            for i in (1..scenes).rev() {
                order.swap(i, rng.int(0, i));
            }
            order
        }
        Sampling::Draws { fraction } => {
            let draws = ((scenes as f64) * fraction).round() as usize;
            (0..draws).map(|_| rng.int(0, scenes - 1)).collect()
        }
    }
}

/// One trainer's share of an epoch and how it is cut into batches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Share {
    pub rank: usize,
    pub world_size: usize,
    pub batch_scenes: usize,
}

impl Share {
    /// Scenes per rank: the epoch's length divided evenly, so all ranks take the same number of
    /// steps. The fewer than `world_size` scenes left over sit this epoch out.
    pub fn scenes_per_rank(&self, epoch_len: usize) -> usize {
        epoch_len / self.world_size
    }

    pub fn batches(&self, epoch_len: usize) -> usize {
        self.scenes_per_rank(epoch_len).div_ceil(self.batch_scenes)
    }

    /// Epoch positions of batch `b` of this rank: rank r takes positions r, r + R, r + 2R, ...
    pub fn batch_positions(&self, epoch_len: usize, b: usize) -> Vec<usize> {
        let per_rank = self.scenes_per_rank(epoch_len);
        let start = b * self.batch_scenes;
        let end = ((b + 1) * self.batch_scenes).min(per_rank);
        (start..end).map(|i| self.rank + i * self.world_size).collect()
    }
}

/// The batches worker `worker` of `workers` builds for its rank, from batch `from` on.
pub fn worker_batches(batches: usize, worker: usize, workers: usize, from: usize) -> impl Iterator<Item = usize> {
    let first = from + (worker + workers - from % workers) % workers;
    (first..batches).step_by(workers)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_scene_of_an_epoch_goes_to_one_rank_once() {
        let order = epoch_order(103, 1, 0, Sampling::Shuffle);
        let mut seen = vec![0; 103];
        for rank in 0..4 {
            let share = Share { rank, world_size: 4, batch_scenes: 7 };
            for b in 0..share.batches(order.len()) {
                for p in share.batch_positions(order.len(), b) {
                    seen[order[p]] += 1;
                }
            }
        }
        assert_eq!(seen.iter().filter(|&&n| n == 1).count(), 100);
        assert_eq!(seen.iter().filter(|&&n| n == 0).count(), 3, "103 mod 4 sit out");
        assert_ne!(epoch_order(103, 1, 0, Sampling::Shuffle), epoch_order(103, 1, 1, Sampling::Shuffle));
    }

    #[test]
    fn workers_deal_batches_round_robin_from_any_position() {
        let all: Vec<usize> = (0..3).flat_map(|w| worker_batches(10, w, 3, 4)).collect();
        let mut sorted = all.clone();
        sorted.sort();
        assert_eq!(sorted, (4..10).collect::<Vec<_>>());
        assert_eq!(worker_batches(10, 1, 3, 4).collect::<Vec<_>>(), vec![4, 7]);
    }

    #[test]
    fn draws_with_replacement_take_a_fraction() {
        let order = epoch_order(1000, 3, 2, Sampling::Draws { fraction: 0.25 });
        assert_eq!(order.len(), 250);
        assert!(order.iter().all(|&i| i < 1000));
    }
}
