//! Samples for SceneMotion: agent-centric views of scenes (`views`), training-time
//! augmentation (`augment`), the batch byte layout that trainers read in place (`layout`), the
//! Arrow sample cache (`cache`) and the epoch order (`order`).
//!
//! Invariant: everything here is a pure function of (scenario, seed, epoch, position); the
//! only I/O is the sample cache.

pub mod augment;
pub mod cache;
pub mod layout;
pub mod order;
pub mod views;

pub use augment::Augmentation;
pub use layout::{AlignedBytes, Array, BatchMut, BatchRef, Dims, Layout, SceneMut};
pub use views::{Ranking, ScenePrep};

use scenemotion_formats::{Dataset, Scenario};

pub type Result<T, E = SampleError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum SampleError {
    #[error("scenario {scenario_id}: no agent is seen at the current step")]
    EmptyScene { scenario_id: String },
    #[error("current step {current} leaves fewer than {needed} history steps before it")]
    ShortHistory { current: usize, needed: usize },
    #[error(transparent)]
    Layout(#[from] LayoutError),
    #[error("sample cache {path}: {message}")]
    Cache { path: String, message: String },
    #[error(transparent)]
    Scenario(#[from] scenemotion_formats::FormatError),
}

#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    #[error("not a scenemotion batch (bad magic)")]
    BadMagic,
    #[error("batch layout version {found}, this build reads {expected}")]
    Version { found: u32, expected: u32 },
    #[error("batch needs {needed} bytes, the buffer has {found}")]
    Truncated { needed: usize, found: usize },
    #[error("batch array table: {0}")]
    Table(String),
    #[error("batch buffer is not aligned for its arrays")]
    Misaligned,
}

/// The view dimensions for a dataset: the paper's, with its horizon.
pub fn dims_for(dataset: Dataset) -> Dims {
    match dataset {
        Dataset::Womd => Dims::WOMD,
        Dataset::Av2 => Dims::AV2,
    }
}

/// Where the scenes of a split come from: raw scenarios (built on the fly) or the sample
/// cache. Indices are the scenes' indices in the split.
pub trait SceneSource {
    fn len(&self) -> usize;

    /// The dimensions of the views this source builds (the dataset's horizon).
    fn dims(&self) -> Dims;

    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Writes scene `index`, unaugmented, into `scene` (its scenario id included). `Ok(false)`
    /// means the scene is unusable (a corrupt record, no agent seen now): the source counts why.
    fn fill(&mut self, index: usize, scene: &mut SceneMut<'_>) -> Result<bool>;
}

/// Scenarios held in memory, built with one ranking.
pub struct MemoryScenes<'a> {
    pub scenarios: &'a [Scenario],
    pub dims: Dims,
    pub ranking: Ranking,
}

impl SceneSource for MemoryScenes<'_> {
    fn len(&self) -> usize {
        self.scenarios.len()
    }

    fn dims(&self) -> Dims {
        self.dims
    }

    fn fill(&mut self, index: usize, scene: &mut SceneMut<'_>) -> Result<bool> {
        Ok(build_scene(&self.scenarios[index], self.dims, self.ranking, scene))
    }
}

impl SceneSource for cache::SampleCache {
    fn len(&self) -> usize {
        cache::SampleCache::len(self)
    }

    fn dims(&self) -> Dims {
        self.dims
    }

    fn fill(&mut self, index: usize, scene: &mut SceneMut<'_>) -> Result<bool> {
        self.read_into(index, scene)
    }
}

/// Builds one scene's views into `scene`; false (views cleared) if the scene has no agent
/// seen now or too short a history.
pub fn build_scene(scenario: &Scenario, dims: Dims, ranking: Ranking, scene: &mut SceneMut<'_>) -> bool {
    scene.set_scenario_id(&scenario.scenario_id);
    let built = ScenePrep::new(scenario, dims).and_then(|prep| prep.write(ranking, scene)).is_ok();
    if !built {
        for view in scene.views.iter_mut() {
            view.clear();
        }
    }
    built
}

/// What building a batch found.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct BuildReport {
    pub built: usize,
    /// Scenes whose slots were left empty: corrupt records and scenes with no usable view.
    pub skipped: usize,
}

/// Collates a batch in place into `bytes`: scene `k` is split scene `scenes[k].1` at epoch
/// position `scenes[k].0`. Unusable scenes keep their slot, marked skipped with every view
/// invalid, so batch positions never shift.
pub fn collate(
    bytes: &mut [u8],
    dims: Dims,
    source: &mut dyn SceneSource,
    scenes: &[(u64, usize)],
    augmentation: Option<(&Augmentation, u64)>,
    epoch: u64,
    batch_index: u64,
) -> Result<BuildReport> {
    let layout = Layout::new(dims, scenes.len());
    let mut batch = BatchMut::new(bytes, layout, epoch, batch_index)?;
    let mut report = BuildReport::default();
    for (scene, &(position, index)) in batch.scenes().iter_mut().zip(scenes) {
        let built = source.fill(index, scene)?;
        *scene.position = position;
        *scene.status = u8::from(!built);
        if built {
            report.built += 1;
            if let Some((augmentation, seed)) = augmentation {
                augmentation.apply(scene, seed, epoch);
            }
        } else {
            report.skipped += 1;
        }
    }
    Ok(report)
}
