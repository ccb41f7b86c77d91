//! Raw WOMD scenarios, read through the dataset index, as a scene source.

use scenemotion_formats::Scenario;
use scenemotion_formats::index::IndexedScenarios;
use scenemotion_samples::{Dims, Ranking, SampleError, SceneMut, SceneSource, build_scene};

/// Scenarios read by index and built on the fly. Corrupt records are counted and skipped
/// when `skip_corrupt` is set, and are an error otherwise.
pub struct IndexedSource {
    pub scenarios: IndexedScenarios,
    pub dims: Dims,
    pub ranking: Ranking,
    pub skip_corrupt: bool,
    /// Records that could not be read or decoded.
    pub corrupt: u64,
    /// Scenes with no agent seen at the current step.
    pub unusable: u64,
    /// The scenarios read since `take_kept`, with their indices, where `keep_scenarios` is set
    /// (a validation scores them against the forecasts of the scenes built from them).
    pub keep_scenarios: bool,
    kept: Vec<(usize, Scenario)>,
}

impl IndexedSource {
    pub fn new(scenarios: IndexedScenarios, dims: Dims, ranking: Ranking, skip_corrupt: bool) -> Self {
        IndexedSource {
            scenarios,
            dims,
            ranking,
            skip_corrupt,
            corrupt: 0,
            unusable: 0,
            keep_scenarios: false,
            kept: Vec::new(),
        }
    }

    /// The scenarios read since the last call, in the order read (a corrupt one skipped is
    /// not among them).
    pub fn take_kept(&mut self) -> Vec<(usize, Scenario)> {
        std::mem::take(&mut self.kept)
    }
}

impl SceneSource for IndexedSource {
    fn len(&self) -> usize {
        self.scenarios.len()
    }

    fn dims(&self) -> Dims {
        self.dims
    }

    fn fill(&mut self, index: usize, scene: &mut SceneMut<'_>) -> Result<bool, SampleError> {
        match self.scenarios.read(index) {
            Ok(scenario) => {
                let built = build_scene(&scenario, self.dims, self.ranking, scene);
                self.unusable += u64::from(!built);
                if self.keep_scenarios {
                    self.kept.push((index, scenario));
                }
                Ok(built)
            }
            Err(e) if self.skip_corrupt && e.is_record_error() => {
                tracing::warn!("skipped: {e}");
                self.corrupt += 1;
                scene.set_scenario_id(&self.scenarios.rows()[index].scenario_id);
                for view in scene.views.iter_mut() {
                    view.clear();
                }
                Ok(false)
            }
            Err(e) => Err(e.into()),
        }
    }
}
