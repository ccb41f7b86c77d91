//! Turning a submission into prediction groups against the ground truth, with a clear error
//! for every inconsistency (naming the entry).

use std::collections::{BTreeSet, HashMap};

use scenemotion_formats::Scenario;
use scenemotion_formats::submission::{Submission, Trajectory};

use crate::{GroupPrediction, JointMode, MAX_MODES, PREDICTION_STEPS};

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

/// The prediction groups of `submission` against `scenarios`: one per object for single
/// predictions, one per scenario for joint ones. Every scenario of `scenarios` must be in the
/// submission, and every track to predict must be predicted; predictions of other (existing)
/// tracks are left out and counted in the second value.
pub fn groups(
    submission: &Submission,
    scenarios: &[Scenario],
) -> Result<(Vec<GroupPrediction>, usize), SubmissionError> {
    let by_id: HashMap<&str, usize> = scenarios.iter().enumerate().map(|(i, s)| (s.scenario_id.as_str(), i)).collect();
    let mut seen = vec![false; scenarios.len()];
    let mut groups = Vec::new();
    let mut ignored = 0;
    for (i, p) in submission.scenarios.iter().enumerate() {
        let here = format!("scenario {} (scenario_predictions[{i}])", p.scenario_id);
        let fail = |message: String| SubmissionError { entry: here.clone(), message };
        let Some(&index) = by_id.get(p.scenario_id.as_str()) else {
            return Err(fail("not in the ground truth".into()));
        };
        if std::mem::replace(&mut seen[index], true) {
            return Err(fail("predicted twice".into()));
        }
        let scenario = &scenarios[index];
        let track_of = |id: i64| scenario.tracks.iter().position(|t| t.id == id);
        let required: BTreeSet<usize> = scenario.tracks_to_predict.iter().map(|r| r.track_index).collect();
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
                    let track = track_of(*id)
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
                        return Err(fail(format!(
                            "joint trajectory {k} predicts other objects than joint trajectory 0"
                        )));
                    }
                    Some(_) => {}
                }
                modes.push(JointMode { confidence: joint.confidence, trajectories });
            }
            let tracks = tracks.expect("at least one joint trajectory");
            if tracks.iter().copied().collect::<BTreeSet<_>>() != required {
                return Err(fail("the joint prediction must cover exactly the tracks to predict".into()));
            }
            groups.push(GroupPrediction { scenario: index, tracks, modes });
            continue;
        }
        let mut predicted = BTreeSet::new();
        for o in &p.single {
            let object = format!("{here}, object {}", o.object_id);
            let track = track_of(o.object_id)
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
            groups.push(GroupPrediction { scenario: index, tracks: vec![track], modes });
        }
        if let Some(missing) = required.difference(&predicted).next() {
            return Err(fail(format!("no prediction for track {} (a track to predict)", scenario.tracks[*missing].id)));
        }
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(SubmissionError {
            entry: format!("scenario {}", scenarios[missing].scenario_id),
            message: "in the ground truth but not in the submission".into(),
        });
    }
    Ok((groups, ignored))
}
