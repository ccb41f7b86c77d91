//! The benchmark's own metrics, as a training run's validation reports them beside its loss:
//! Waymo's (mAP, soft mAP, minADE, minFDE, miss and overlap rates, overall and per object type)
//! or Argoverse 2's (K = 6 and K = 1), with constant velocity's overall beside the model's. `Scoring` feeds Waymo's metrics scenario by scenario
//! (and per-scenario results, where asked), for the CLI's `eval` and `metrics` too.

use std::path::Path;

use scenemotion_formats::Dataset;
use scenemotion_metrics::av2::{Av2Accumulator, Av2Truth};
use scenemotion_metrics::{Accumulator, GroupPrediction, REPORTED_TYPES, Report, ScenarioTruth};

use scenemotion_model::network::predict::ScenePrediction;

use crate::EvalError;
use crate::av2_submission::Av2Entry;
use crate::forecast::{TrackModes, constant_velocity, submission_entry, tracks_to_predict};
use crate::per_scenario::PerScenarioWriter;
use crate::source::Truth;
use crate::submission::check_entry;

/// Waymo's metrics and per-object results, fed scenario by scenario.
pub struct Scoring {
    metrics: Accumulator,
    per_scenario: Option<PerScenarioWriter>,
    /// Predictions of tracks that are not to be predicted, left out (the caller counts them).
    pub ignored: usize,
}

impl Scoring {
    /// `per_scenario`: where to write each object's results too.
    pub fn new(per_scenario: Option<&Path>) -> Result<Self, EvalError> {
        let per_scenario = per_scenario.map(PerScenarioWriter::create).transpose()?;
        Ok(Scoring { metrics: Accumulator::new(), per_scenario, ignored: 0 })
    }

    pub fn add(&mut self, truth: &ScenarioTruth, groups: &[GroupPrediction]) -> Result<(), EvalError> {
        let results = self.metrics.add(truth, groups);
        if let Some(w) = &mut self.per_scenario {
            w.add(truth, &results)?;
        }
        Ok(())
    }

    pub fn finish(self) -> Result<Report, EvalError> {
        if self.ignored > 0 {
            tracing::info!(ignored = self.ignored, "predictions of tracks that are not to be predicted were left out");
        }
        if let Some(w) = self.per_scenario {
            w.finish()?;
        }
        Ok(self.metrics.report())
    }
}

/// A WOMD scenario's ground truth (the split's dataset decides which path a caller takes).
pub fn womd(truth: &Truth) -> &ScenarioTruth {
    match truth {
        Truth::Womd(t) => t,
        Truth::Av2(_) => unreachable!("the split's dataset decides the path"),
    }
}

/// An Argoverse 2 scenario's ground truth.
pub fn av2(truth: &Truth) -> &Av2Truth {
    match truth {
        Truth::Av2(t) => t,
        Truth::Womd(_) => unreachable!("the split's dataset decides the path"),
    }
}

/// The official metrics of a training run's validation, fed by the validation's own forward
/// passes, scene by scene, each rank its share of the scenes (`OfficialSums`), and merged
/// across ranks as bytes. Constant velocity's are scored at the first validation only: it
/// does not learn.
pub struct ValidationScoring {
    dataset: Dataset,
    baseline: Option<Vec<(String, f64)>>,
}

/// One rank's accumulators of one validation: the model's and, at the first, constant
/// velocity's.
pub struct OfficialSums {
    model: Sums,
    baseline: Option<Sums>,
}

/// A dataset's accumulator.
enum Sums {
    Womd(Accumulator),
    Av2(Av2Accumulator),
}

impl Sums {
    fn new(dataset: Dataset) -> Self {
        match dataset {
            Dataset::Womd => Sums::Womd(Accumulator::new()),
            Dataset::Av2 => Sums::Av2(Av2Accumulator::new()),
        }
    }

    /// Scores the tracks of scene `index` of the split.
    fn add(&mut self, index: usize, truth: &Truth, tracks: Vec<(i64, TrackModes)>) -> Result<(), EvalError> {
        match self {
            Sums::Womd(acc) => {
                let truth = womd(truth);
                let entry = submission_entry(&truth.scenario_id, tracks, false);
                acc.add(truth, &check_entry(&entry, index, truth)?);
                Ok(())
            }
            Sums::Av2(acc) => {
                let truth = av2(truth);
                Av2Entry::single(truth, &tracks)?.score(truth, acc, false)
            }
        }
    }

    fn to_bytes(&self) -> Vec<u8> {
        match self {
            Sums::Womd(acc) => acc.to_bytes(),
            Sums::Av2(acc) => acc.to_bytes(),
        }
    }

    fn merge_bytes(&mut self, bytes: &[u8]) -> Result<(), EvalError> {
        match self {
            Sums::Womd(acc) => acc.merge_bytes(bytes),
            Sums::Av2(acc) => acc.merge_bytes(bytes),
        }
        .map_err(|e| EvalError::Input(format!("merging another rank's official metrics: {e}")))
    }

    /// The figures, overall and (`per_type`) per object type.
    fn figures(&self, per_type: bool) -> Vec<(String, f64)> {
        let mut figures = Vec::new();
        match self {
            Sums::Av2(acc) => {
                let report = acc.report();
                for (k, m) in [("k6", report.k6), ("k1", report.k1)] {
                    figures.extend([
                        (format!("av2/{k}/min_ade"), m.min_ade),
                        (format!("av2/{k}/min_fde"), m.min_fde),
                        (format!("av2/{k}/miss_rate"), m.miss_rate),
                        (format!("av2/{k}/brier_min_fde"), m.brier_min_fde),
                    ]);
                }
            }
            Sums::Womd(acc) => {
                let report = acc.report();
                let types = REPORTED_TYPES
                    .iter()
                    .filter(|_| per_type)
                    .map(|(_, name)| (format!("TYPE_{name}"), format!("waymo/{}", name.to_lowercase())));
                for (group, prefix) in std::iter::once(("ALL".to_string(), "waymo".to_string())).chain(types) {
                    // Waymo's -1s of a type the scenes do not have are left out.
                    let Some(m) = report.get(&group).filter(|m| m.min_ade >= 0.0) else { continue };
                    figures.extend([
                        (format!("{prefix}/mAP"), m.mean_average_precision),
                        (format!("{prefix}/soft_mAP"), m.soft_mean_average_precision),
                        (format!("{prefix}/min_ade"), m.min_ade),
                        (format!("{prefix}/min_fde"), m.min_fde),
                        (format!("{prefix}/miss_rate"), m.miss_rate),
                        (format!("{prefix}/overlap_rate"), m.overlap_rate),
                    ]);
                }
            }
        }
        figures
    }
}

impl ValidationScoring {
    pub fn new(dataset: Dataset) -> Self {
        ValidationScoring { dataset, baseline: None }
    }

    /// Empty accumulators for a validation.
    pub fn start(&self) -> OfficialSums {
        OfficialSums {
            model: Sums::new(self.dataset),
            baseline: self.baseline.is_none().then(|| Sums::new(self.dataset)),
        }
    }

    /// The model's figures of `sums` (every rank's merged), overall and per object type, then
    /// constant velocity's overall (named `constant_velocity/...`).
    pub fn finish(&mut self, sums: OfficialSums) -> Vec<(String, f64)> {
        let mut figures = sums.model.figures(true);
        let overall: Vec<String> = figures
            .iter()
            .filter(|(name, _)| name.starts_with("av2/k6/") || name.matches('/').count() == 1)
            .map(|(name, v)| format!("{name} {v:.3}"))
            .collect();
        tracing::info!("official metrics of the validation: {}", overall.join(", "));
        if let Some(baseline) = sums.baseline {
            self.baseline = Some(
                baseline.figures(false).into_iter().map(|(name, v)| (format!("constant_velocity/{name}"), v)).collect(),
            );
        }
        figures.extend(self.baseline.iter().flatten().cloned());
        figures
    }
}

impl OfficialSums {
    /// Scores scene `index` of the split: the model's forecast `scene` of it, and constant
    /// velocity's where this validation scores it.
    pub fn add(&mut self, index: usize, truth: &Truth, scene: &ScenePrediction) -> Result<(), EvalError> {
        self.model.add(index, truth, tracks_to_predict(scene, truth)?)?;
        if let Some(baseline) = &mut self.baseline {
            baseline.add(index, truth, constant_velocity(truth))?;
        }
        Ok(())
    }

    /// Everything scored so far, as bytes another rank's `merge_bytes` takes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let model = self.model.to_bytes();
        let mut bytes = (model.len() as u64).to_le_bytes().to_vec();
        bytes.extend(model);
        bytes.extend(self.baseline.iter().flat_map(Sums::to_bytes));
        bytes
    }

    /// Adds another rank's share, as its `to_bytes` wrote it.
    pub fn merge_bytes(&mut self, bytes: &[u8]) -> Result<(), EvalError> {
        let cut = || EvalError::Input("another rank's official metrics were cut short".into());
        let (length, rest) = bytes.split_first_chunk::<8>().ok_or_else(cut)?;
        let split = usize::try_from(u64::from_le_bytes(*length)).ok().filter(|&n| n <= rest.len()).ok_or_else(cut)?;
        let (model, baseline) = rest.split_at(split);
        match &mut self.baseline {
            Some(ours) => ours.merge_bytes(baseline)?,
            None if baseline.is_empty() => {}
            None => return Err(EvalError::Input("another rank scored constant velocity and this one did not".into())),
        }
        self.model.merge_bytes(model)
    }
}
