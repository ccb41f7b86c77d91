//! Flags shared by the commands that read a split and plan batches from it.

use std::path::PathBuf;

use anyhow::bail;
use scenemotion_samples::cache::SampleCache;
use scenemotion_samples::order::{Sampling, Share};
use scenemotion_samples::{Augmentation, Dims, Ranking, SceneSource};
use scenemotion_transport::{IndexedSource, Plan};

use crate::shared::inputs::open_scenarios;

#[derive(clap::Args, Clone, Debug)]
pub struct DataArgs {
    /// Raw scenarios: a dataset index (`.arrow`) or TFRecord shards (files, folders, globs).
    #[arg(long, num_args = 1.., conflicts_with = "cache")]
    pub data: Vec<String>,
    /// A sample cache folder written by `scenemotion preprocess`.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Count and skip corrupt records instead of stopping.
    #[arg(long)]
    pub skip_corrupt: bool,
    /// Focal ranking: `training` or `evaluation` (tracks to predict first).
    #[arg(long, default_value = "training", value_parser = parse_ranking)]
    pub ranking: Ranking,
}

#[derive(clap::Args, Clone, Debug)]
pub struct PlanArgs {
    /// Seed of the sample order and augmentation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Epochs to run.
    #[arg(long, default_value_t = 1)]
    pub epochs: u64,
    /// Scenes per batch (the paper: 28 per GPU).
    #[arg(long, default_value_t = 28)]
    pub batch_scenes: usize,
    /// `shuffle` (a shuffled pass per epoch) or `draws=F` (F of the split drawn with replacement).
    #[arg(long, default_value = "shuffle", value_parser = parse_sampling)]
    pub sampling: Sampling,
    /// Turn off history dropout and the scene-frame shift.
    #[arg(long)]
    pub no_augment: bool,
    /// This trainer's rank and the number of trainers.
    #[arg(long, default_value_t = 0)]
    pub rank: usize,
    #[arg(long, default_value_t = 1)]
    pub world_size: usize,
}

pub fn parse_ranking(s: &str) -> Result<Ranking, String> {
    match s {
        "training" => Ok(Ranking::Training),
        "evaluation" => Ok(Ranking::Evaluation),
        _ => Err(format!("`{s}`: expected `training` or `evaluation`")),
    }
}

pub fn parse_sampling(s: &str) -> Result<Sampling, String> {
    if s == "shuffle" {
        return Ok(Sampling::Shuffle);
    }
    let fraction: f64 = s
        .strip_prefix("draws=")
        .and_then(|f| f.parse().ok())
        .ok_or_else(|| format!("`{s}`: expected `shuffle` or `draws=F`"))?;
    if !(fraction > 0.0 && fraction.is_finite()) {
        return Err(format!("`{s}`: the fraction must be positive"));
    }
    Ok(Sampling::Draws { fraction })
}

impl DataArgs {
    /// The split's scenes as a source for batches.
    pub fn open(&self) -> anyhow::Result<Box<dyn SceneSource + Send>> {
        match (&self.cache, self.data.is_empty()) {
            (Some(dir), _) => {
                let cache = SampleCache::open(dir)?;
                if cache.ranking != self.ranking {
                    bail!("{} was built with the {:?} ranking, not {:?}", dir.display(), cache.ranking, self.ranking);
                }
                Ok(Box::new(cache))
            }
            (None, false) => {
                let scenarios = open_scenarios(&self.data, self.skip_corrupt)?;
                let dims = scenemotion_samples::dims_for(scenarios.dataset().map_err(anyhow::Error::msg)?);
                Ok(Box::new(IndexedSource::new(scenarios, dims, self.ranking, self.skip_corrupt)))
            }
            (None, true) => bail!("give the scenes with --data or --cache"),
        }
    }
}

impl PlanArgs {
    /// The plan over `scenes` scenes with views of `dims`.
    pub fn plan(&self, scenes: usize, dims: Dims) -> anyhow::Result<Plan> {
        anyhow::ensure!(self.world_size > 0 && self.rank < self.world_size, "--rank must be below --world-size");
        anyhow::ensure!(self.batch_scenes > 0, "--batch-scenes must be at least 1");
        anyhow::ensure!(scenes >= self.world_size, "{scenes} scenes cannot feed {} trainers", self.world_size);
        Ok(Plan {
            seed: self.seed,
            epochs: self.epochs,
            sampling: self.sampling,
            share: Share { rank: self.rank, world_size: self.world_size, batch_scenes: self.batch_scenes },
            dims,
            augmentation: (!self.no_augment).then_some(Augmentation::PAPER),
            scenes,
        })
    }
}
