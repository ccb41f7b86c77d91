//! The benchmark's own metrics of a forecaster on a split, as a training run's validation
//! reports them beside its loss: Waymo's (mAP, soft mAP, minADE, minFDE, miss and overlap
//! rates, overall and per object type) or Argoverse 2's (K = 6 and K = 1), with constant
//! velocity's overall beside the model's. `Scoring` feeds Waymo's metrics scenario by scenario
//! (and per-scenario results, where asked), for the CLI's `eval` and `metrics` too.

use std::path::Path;

use scenemotion_formats::Dataset;
use scenemotion_metrics::av2::{Av2Accumulator, Av2Truth};
use scenemotion_metrics::{Accumulator, GroupPrediction, REPORTED_TYPES, Report, ScenarioTruth};

use crate::av2_submission::Av2Entry;
use crate::forecast::{Forecaster, submission_entry};
use crate::per_scenario::PerScenarioWriter;
use crate::source::{ScenarioFiles, Truth};
use crate::submission::check_entry;
use crate::{EvalError, Options};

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

/// The official metrics of the first scenes of a validation split. Constant velocity's are
/// scored once: it does not learn.
pub struct ValidationScoring {
    files: ScenarioFiles,
    baseline: Option<Vec<(String, f64)>>,
}

impl ValidationScoring {
    /// `scenes`: the first this many of `files`, as the validation takes them.
    pub fn new(mut files: ScenarioFiles, scenes: usize) -> Result<Self, EvalError> {
        let found = files.len();
        files.truncate(scenes);
        if files.len() != scenes {
            return Err(EvalError::Input(format!("the validation takes {scenes} scenes, the split holds {found}")));
        }
        Ok(ValidationScoring { files, baseline: None })
    }

    /// The model's figures, overall and per object type, then constant velocity's overall
    /// (named `constant_velocity/...`).
    pub fn score(&mut self, model: &Forecaster) -> Result<Vec<(String, f64)>, EvalError> {
        let mut figures = self.figures(model, true)?;
        let overall: Vec<String> = figures
            .iter()
            .filter(|(name, _)| name.starts_with("av2/k6/") || name.matches('/').count() == 1)
            .map(|(name, v)| format!("{name} {v:.3}"))
            .collect();
        tracing::info!("official metrics of the validation: {}", overall.join(", "));
        if self.baseline.is_none() {
            let overall = self.figures(&Forecaster::ConstantVelocity, false)?;
            self.baseline =
                Some(overall.into_iter().map(|(name, v)| (format!("constant_velocity/{name}"), v)).collect());
        }
        figures.extend(self.baseline.iter().flatten().cloned());
        Ok(figures)
    }

    /// A forecaster's figures, overall and (`per_type`) per object type.
    fn figures(&self, forecaster: &Forecaster, per_type: bool) -> Result<Vec<(String, f64)>, EvalError> {
        let options = Options { batch_scenes: 8, keep_scenarios: false };
        if self.files.dataset() == Dataset::Av2 {
            let mut single = Av2Accumulator::new();
            crate::run(self.files.clone(), forecaster, options, &mut |s| {
                let truth = av2(&s.truth);
                Av2Entry::single(truth, &s.tracks)?.score(truth, &mut single, false)
            })?;
            let report = single.report();
            let mut figures = Vec::new();
            for (k, m) in [("k6", report.k6), ("k1", report.k1)] {
                figures.extend([
                    (format!("av2/{k}/min_ade"), m.min_ade),
                    (format!("av2/{k}/min_fde"), m.min_fde),
                    (format!("av2/{k}/miss_rate"), m.miss_rate),
                    (format!("av2/{k}/brier_min_fde"), m.brier_min_fde),
                ]);
            }
            return Ok(figures);
        }
        let mut scoring = Scoring::new(None)?;
        crate::run(self.files.clone(), forecaster, options, &mut |s| {
            let truth = womd(&s.truth);
            let entry = submission_entry(&truth.scenario_id, s.tracks, false);
            let groups = check_entry(&entry, s.index, truth)?;
            scoring.add(truth, &groups)
        })?;
        let report = scoring.finish()?;
        let mut figures = Vec::new();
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
        Ok(figures)
    }
}
