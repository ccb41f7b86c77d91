//! The ground truth the metrics read, without the map: per track its id, type and the states
//! the metrics look at. A real WOMD scenario is about 1 MB decoded; its truth is about 1 KB a
//! track, and is kept only while the scenario's predictions are scored.

use scenemotion_formats::{ObjectState, ObjectType, Scenario, Track};

use crate::{CURRENT_STEP, PREDICTION_STEPS, track_step};

/// One track's states at the current step, at the last valid step after it and at the 16
/// prediction steps (invalid where the track has no such step, as in a test split).
#[derive(Clone, Debug, PartialEq)]
pub struct TrackTruth {
    pub id: i64,
    pub object_type: ObjectType,
    pub current: ObjectState,
    /// The last valid state after the current step, which decides the trajectory type.
    pub last_future: Option<ObjectState>,
    pub steps: [ObjectState; PREDICTION_STEPS],
}

impl TrackTruth {
    pub fn of(track: &Track) -> Self {
        let at = |k: usize| track.states.get(k).copied().unwrap_or_default();
        TrackTruth {
            id: track.id,
            object_type: track.object_type,
            current: at(CURRENT_STEP),
            last_future: track.states.iter().skip(CURRENT_STEP + 1).rev().find(|s| s.valid).copied(),
            steps: std::array::from_fn(|p| at(track_step(p))),
        }
    }
}

/// A scenario's ground truth as the metrics and the submission checks need it.
#[derive(Clone, Debug, PartialEq)]
pub struct ScenarioTruth {
    pub scenario_id: String,
    pub tracks: Vec<TrackTruth>,
    /// Indices into `tracks`, in the scenario's order.
    pub tracks_to_predict: Vec<usize>,
}

impl ScenarioTruth {
    pub fn of(s: &Scenario) -> Self {
        ScenarioTruth {
            scenario_id: s.scenario_id.clone(),
            tracks: s.tracks.iter().map(TrackTruth::of).collect(),
            tracks_to_predict: s.tracks_to_predict.iter().map(|r| r.track_index).collect(),
        }
    }

    /// The index of the track with this id.
    pub fn track(&self, id: i64) -> Option<usize> {
        self.tracks.iter().position(|t| t.id == id)
    }
}
