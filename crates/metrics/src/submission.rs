//! Turning a submission into prediction groups against the ground truth, with a clear error
//! for every inconsistency (naming the entry).

use std::collections::{BTreeSet, HashMap};

use scenemotion_formats::Scenario;
use scenemotion_formats::submission::{ScenarioPredictions, Submission, Trajectory};

use crate::{GroupPrediction, JointMode, MAX_MODES, PREDICTION_STEPS, ScenarioTruth};

#[derive(Debug, thiserror::Error)]
#[error("{entry}: {message}")]
pub struct SubmissionError {
    /// Which entry, like `scenario 1a2b (scenario_predictions[3]), object 17, trajectory 2`.
    pub entry: String,
    pub message: String,
}

fn points(t: &Trajectory, entry: &dyn Fn() -> String) -> Result<[[f32; 2]; PREDICTION_STEPS], SubmissionError> {
    let err = |message: String| SubmissionError { entry: entry(), message };
    if t.center_x.len() != PREDICTION_STEPS || t.center_y.len() != PREDICTION_STEPS {
        return Err(err(format!(
            "{} x and {} y points, {PREDICTION_STEPS} expected (scenario steps 15, 20, ..., 90)",
            t.center_x.len(),
            t.center_y.len()
        )));
    }
    if let Some(i) = (0..PREDICTION_STEPS).find(|&i| !(t.center_x[i].is_finite() && t.center_y[i].is_finite())) {
        return Err(err(format!("point {i} is not finite ({}, {})", t.center_x[i], t.center_y[i])));
    }
    Ok(std::array::from_fn(|i| [t.center_x[i], t.center_y[i]]))
}

/// The prediction groups of one scenario's predictions (entry `entry` of its submission)
/// against its ground truth: one per object for single predictions, one for a joint
/// prediction. Every track to predict must be predicted; predictions of other (existing)
/// tracks are left out and counted in the second value. `GroupPrediction::scenario` is
/// `scenario`.
pub fn scenario_groups(
    p: &ScenarioPredictions,
    entry: usize,
    truth: &ScenarioTruth,
    scenario: usize,
) -> Result<(Vec<GroupPrediction>, usize), SubmissionError> {
    let here = format!("scenario {} (scenario_predictions[{entry}])", p.scenario_id);
    let fail = |message: String| SubmissionError { entry: here.clone(), message };
    let required: BTreeSet<usize> = truth.tracks_to_predict.iter().copied().collect();
    let mut groups = Vec::new();
    let mut ignored = 0;
    if !p.joint.is_empty() {
        let mut tracks: Option<Vec<usize>> = None;
        let mut modes = Vec::new();
        if p.joint.len() > MAX_MODES {
            return Err(fail(format!("{} joint trajectories, at most {MAX_MODES}", p.joint.len())));
        }
        for (k, joint) in p.joint.iter().enumerate() {
            let mut mode_tracks = Vec::new();
            let mut trajectories = Vec::new();
            for (id, t) in &joint.objects {
                let entry = || format!("{here}, joint trajectory {k}, object {id}");
                let track = truth
                    .track(*id)
                    .ok_or_else(|| SubmissionError { entry: entry(), message: "no such track".into() })?;
                mode_tracks.push(track);
                trajectories.push(points(t, &entry)?);
            }
            if !joint.confidence.is_finite() {
                return Err(fail(format!("joint trajectory {k}: confidence {} is not finite", joint.confidence)));
            }
            match &tracks {
                None => tracks = Some(mode_tracks),
                Some(t) if *t != mode_tracks => {
                    return Err(fail(format!("joint trajectory {k} predicts other objects than joint trajectory 0")));
                }
                Some(_) => {}
            }
            modes.push(JointMode { confidence: joint.confidence, trajectories });
        }
        let tracks = tracks.expect("at least one joint trajectory");
        if tracks.iter().copied().collect::<BTreeSet<_>>() != required {
            return Err(fail("the joint prediction must cover exactly the tracks to predict".into()));
        }
        groups.push(GroupPrediction { scenario, tracks, modes });
        return Ok((groups, ignored));
    }
    let mut predicted = BTreeSet::new();
    for o in &p.single {
        let object = format!("{here}, object {}", o.object_id);
        let track = truth
            .track(o.object_id)
            .ok_or_else(|| SubmissionError { entry: object.clone(), message: "no such track".into() })?;
        if !required.contains(&track) {
            ignored += 1;
            continue;
        }
        if !predicted.insert(track) {
            return Err(SubmissionError { entry: object, message: "predicted twice".into() });
        }
        if o.trajectories.len() > MAX_MODES {
            return Err(SubmissionError {
                entry: object,
                message: format!("{} trajectories, at most {MAX_MODES}", o.trajectories.len()),
            });
        }
        let mut modes = Vec::new();
        for (k, t) in o.trajectories.iter().enumerate() {
            let entry = || format!("{object}, trajectory {k}");
            if !t.confidence.is_finite() {
                return Err(SubmissionError {
                    entry: entry(),
                    message: format!("confidence {} is not finite", t.confidence),
                });
            }
            modes.push(JointMode { confidence: t.confidence, trajectories: vec![points(&t.trajectory, &entry)?] });
        }
        groups.push(GroupPrediction { scenario, tracks: vec![track], modes });
    }
    if let Some(missing) = required.difference(&predicted).next() {
        return Err(fail(format!("no prediction for track {} (a track to predict)", truth.tracks[*missing].id)));
    }
    Ok((groups, ignored))
}

/// The error for a scenario of the ground truth that the submission does not predict.
pub fn missing_scenario(scenario_id: &str) -> SubmissionError {
    SubmissionError {
        entry: format!("scenario {scenario_id}"),
        message: "in the ground truth but not in the submission".into(),
    }
}

/// The error for a submission entry whose scenario is not in the ground truth.
pub fn unknown_scenario(scenario_id: &str, entry: usize) -> SubmissionError {
    SubmissionError {
        entry: format!("scenario {scenario_id} (scenario_predictions[{entry}])"),
        message: "not in the ground truth".into(),
    }
}

/// The error for a scenario that a submission predicts twice.
pub fn duplicate_scenario(scenario_id: &str, entry: usize) -> SubmissionError {
    SubmissionError {
        entry: format!("scenario {scenario_id} (scenario_predictions[{entry}])"),
        message: "predicted twice".into(),
    }
}

/// The prediction groups of `submission` against `scenarios` held in memory: every scenario
/// of `scenarios` must be in the submission once (see [`scenario_groups`] for the rest).
pub fn groups(
    submission: &Submission,
    scenarios: &[Scenario],
) -> Result<(Vec<GroupPrediction>, usize), SubmissionError> {
    let by_id: HashMap<&str, usize> = scenarios.iter().enumerate().map(|(i, s)| (s.scenario_id.as_str(), i)).collect();
    let mut seen = vec![false; scenarios.len()];
    let mut groups = Vec::new();
    let mut ignored = 0;
    for (i, p) in submission.scenarios.iter().enumerate() {
        let Some(&index) = by_id.get(p.scenario_id.as_str()) else {
            return Err(unknown_scenario(&p.scenario_id, i));
        };
        if std::mem::replace(&mut seen[index], true) {
            return Err(duplicate_scenario(&p.scenario_id, i));
        }
        let (found, left_out) = scenario_groups(p, i, &ScenarioTruth::of(&scenarios[index]), index)?;
        groups.extend(found);
        ignored += left_out;
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(missing_scenario(&scenarios[missing].scenario_id));
    }
    Ok((groups, ignored))
}
