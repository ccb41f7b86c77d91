//! The native half of the Python package `scenemotion`: the official Waymo motion metrics of
//! `scenemotion-metrics` over the arrays of Waymo's op, and the WOMD reader of
//! `scenemotion-formats`. The Python half (`python/scenemotion/`) checks and converts the
//! arguments and names them in its errors; this half checks again what it indexes with, so a
//! bad call is a `ValueError`, never a crash.

use std::path::PathBuf;

use numpy::ndarray::{Array1, Array2, ArrayView2, ArrayView3, ArrayView4, ArrayView6, Ix2, Ix3, Ix4, Ix6};
use numpy::{IntoPyArray, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use scenemotion_formats::womd::ScenarioReader;
use scenemotion_formats::{FormatError, MapFeatureKind, MapPoint, ObjectState, ObjectType, Scenario, Track};
use scenemotion_metrics::{
    Accumulator, Classification, GroupPrediction, JointMode, MetricsConfig, PREDICTION_STEPS, ScenarioTruth,
    StepConfig, TrackTruth,
};

/// Track steps of a WOMD scenario (1.1 s of history, the current step, 8 s of future at 10 Hz).
const TRACK_STEPS: usize = 91;

fn value_error(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}

fn view<'a, D: numpy::ndarray::Dimension, T: numpy::Element>(
    name: &str,
    array: &'a PyReadonlyArrayDyn<'_, T>,
) -> PyResult<numpy::ndarray::ArrayView<'a, T, D>> {
    array
        .as_array()
        .into_dimensionality::<D>()
        .map_err(|_| value_error(format!("{name}: rank {} where {} was expected", array.ndim(), D::NDIM.unwrap_or(0))))
}

fn expect_dims(name: &str, got: &[usize], want: &[usize]) -> PyResult<()> {
    if got == want { Ok(()) } else { Err(value_error(format!("{name}: shape {got:?} where {want:?} was expected"))) }
}

/// The metrics of everything passed to `update`, as Waymo's op computes them over one call
/// with all of it.
#[pyclass(name = "Accumulator", module = "scenemotion._native")]
struct PyAccumulator {
    inner: Accumulator,
}

/// One call's arrays, checked against each other.
struct Batch<'a> {
    trajectories: ArrayView6<'a, f32>,
    scores: ArrayView3<'a, f32>,
    truth: ArrayView4<'a, f32>,
    valid: ArrayView3<'a, bool>,
    indices: ArrayView3<'a, i64>,
    mask: ArrayView3<'a, bool>,
    object_type: ArrayView2<'a, i64>,
    object_id: Option<ArrayView2<'a, i64>>,
}

impl Batch<'_> {
    fn check(&self) -> PyResult<()> {
        let [b, m, k, n, t, c] = self.trajectories.shape().try_into().expect("rank 6");
        expect_dims("prediction_trajectory", &[t, c], &[PREDICTION_STEPS, 2])?;
        expect_dims("prediction_score", self.scores.shape(), &[b, m, k])?;
        let a = self.truth.shape()[1];
        expect_dims("ground_truth_trajectory", self.truth.shape(), &[b, a, TRACK_STEPS, 7])?;
        expect_dims("ground_truth_is_valid", self.valid.shape(), &[b, a, TRACK_STEPS])?;
        expect_dims("prediction_ground_truth_indices", self.indices.shape(), &[b, m, n])?;
        expect_dims("prediction_ground_truth_indices_mask", self.mask.shape(), &[b, m, n])?;
        expect_dims("object_type", self.object_type.shape(), &[b, a])?;
        if let Some(ids) = &self.object_id {
            expect_dims("object_id", ids.shape(), &[b, a])?;
        }
        Ok(())
    }

    /// Batch element `b` as one scenario's ground truth.
    fn truth(&self, b: usize) -> ScenarioTruth {
        let objects = self.truth.shape()[1];
        let tracks = (0..objects)
            .map(|a| {
                let states = (0..TRACK_STEPS)
                    .map(|s| {
                        let v = |f: usize| self.truth[[b, a, s, f]];
                        ObjectState {
                            center_x: f64::from(v(0)),
                            center_y: f64::from(v(1)),
                            center_z: 0.0,
                            length: v(2),
                            width: v(3),
                            height: 0.0,
                            heading: v(4),
                            velocity_x: v(5),
                            velocity_y: v(6),
                            valid: self.valid[[b, a, s]],
                        }
                    })
                    .collect();
                let id = self.object_id.as_ref().map_or(a as i64, |ids| ids[[b, a]]);
                let object_type = ObjectType::from_wire(self.object_type[[b, a]]);
                TrackTruth::of(&Track { id, object_type, states })
            })
            .collect();
        ScenarioTruth { scenario_id: String::new(), tracks, tracks_to_predict: Vec::new() }
    }

    /// The prediction groups of batch element `b`, each with the agents its mask keeps; a group
    /// whose mask is all false is padding.
    fn groups(&self, b: usize) -> PyResult<Vec<GroupPrediction>> {
        let [_, m, k, n, _, _] = self.trajectories.shape().try_into().expect("rank 6");
        let objects = self.truth.shape()[1];
        let mut groups = Vec::with_capacity(m);
        for g in 0..m {
            // The agents the mask keeps, as the op keeps them; none is a padded prediction.
            let agents: Vec<usize> = (0..n).filter(|&j| self.mask[[b, g, j]]).collect();
            if agents.is_empty() {
                continue;
            }
            let tracks = agents
                .iter()
                .map(|&j| {
                    let index = self.indices[[b, g, j]];
                    usize::try_from(index).ok().filter(|&i| i < objects).ok_or_else(|| {
                        value_error(format!(
                            "prediction_ground_truth_indices: {index} at [{b}, {g}, {j}] is outside the {objects} objects of ground_truth_trajectory"
                        ))
                    })
                })
                .collect::<PyResult<Vec<usize>>>()?;
            let modes = (0..k)
                .map(|mode| JointMode {
                    confidence: self.scores[[b, g, mode]],
                    trajectories: agents
                        .iter()
                        .map(|&j| std::array::from_fn(|t| [0, 1].map(|c| self.trajectories[[b, g, mode, j, t, c]])))
                        .collect(),
                })
                .collect();
            groups.push(GroupPrediction { scenario: b, tracks, modes });
        }
        Ok(groups)
    }
}

#[pymethods]
impl PyAccumulator {
    /// Scores by a config already checked by `scenemotion.waymo`: the speed bounds and scales,
    /// (measurement step, lateral, longitudinal threshold) per breakdown step, the predictions
    /// counted, and the behaviour buckets' classification (`2024` or `before-2024`).
    #[new]
    #[allow(clippy::too_many_arguments)]
    fn new(
        speed_lower_bound: f64,
        speed_upper_bound: f64,
        speed_scale_lower: f64,
        speed_scale_upper: f64,
        steps: Vec<(usize, f64, f64)>,
        max_predictions: usize,
        classification: &str,
    ) -> PyResult<Self> {
        let classification = match classification {
            "2024" => Classification::March2024,
            "before-2024" => Classification::Before2024,
            other => {
                return Err(value_error(format!(
                    "classification: {other:?} where \"2024\" (the default) or \"before-2024\" was expected"
                )));
            }
        };
        if let Some(&(m, _, _)) = steps.iter().find(|(m, _, _)| *m >= PREDICTION_STEPS) {
            return Err(value_error(format!(
                "config: measurement_step {m} is past the {PREDICTION_STEPS} predicted points"
            )));
        }
        let steps = steps
            .into_iter()
            .map(|(measurement_step, lateral_miss_threshold, longitudinal_miss_threshold)| StepConfig {
                measurement_step,
                lateral_miss_threshold,
                longitudinal_miss_threshold,
            })
            .collect();
        let config = MetricsConfig {
            speed_lower_bound,
            speed_upper_bound,
            speed_scale_lower,
            speed_scale_upper,
            steps,
            max_predictions,
            classification,
        };
        Ok(PyAccumulator { inner: Accumulator::with_config(config) })
    }

    /// The breakdown names in the op's order: each object type, then each measurement step.
    fn names(&self) -> Vec<String> {
        self.inner.config().breakdown_names()
    }

    /// Adds one call's predictions and ground truth (the arrays of Waymo's op, already checked
    /// and converted by `scenemotion.waymo`); returns the number of groups scored.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid, prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type, object_id=None))]
    fn update(
        &mut self,
        py: Python<'_>,
        prediction_trajectory: PyReadonlyArrayDyn<'_, f32>,
        prediction_score: PyReadonlyArrayDyn<'_, f32>,
        ground_truth_trajectory: PyReadonlyArrayDyn<'_, f32>,
        ground_truth_is_valid: PyReadonlyArrayDyn<'_, bool>,
        prediction_ground_truth_indices: PyReadonlyArrayDyn<'_, i64>,
        prediction_ground_truth_indices_mask: PyReadonlyArrayDyn<'_, bool>,
        object_type: PyReadonlyArrayDyn<'_, i64>,
        object_id: Option<PyReadonlyArrayDyn<'_, i64>>,
    ) -> PyResult<u64> {
        let batch = Batch {
            trajectories: view::<Ix6, _>("prediction_trajectory", &prediction_trajectory)?,
            scores: view::<Ix3, _>("prediction_score", &prediction_score)?,
            truth: view::<Ix4, _>("ground_truth_trajectory", &ground_truth_trajectory)?,
            valid: view::<Ix3, _>("ground_truth_is_valid", &ground_truth_is_valid)?,
            indices: view::<Ix3, _>("prediction_ground_truth_indices", &prediction_ground_truth_indices)?,
            mask: view::<Ix3, _>("prediction_ground_truth_indices_mask", &prediction_ground_truth_indices_mask)?,
            object_type: view::<Ix2, _>("object_type", &object_type)?,
            object_id: object_id.as_ref().map(|ids| view::<Ix2, _>("object_id", ids)).transpose()?,
        };
        batch.check()?;
        // Every group is checked before any is added: a bad call leaves the metrics as they were.
        let elements = batch.trajectories.shape()[0];
        let scored = (0..elements).map(|b| Ok((batch.truth(b), batch.groups(b)?))).collect::<PyResult<Vec<_>>>()?;
        py.detach(|| {
            let before = self.inner.groups();
            for (truth, groups) in &scored {
                self.inner.add(truth, groups);
            }
            Ok(self.inner.groups() - before)
        })
    }

    /// Adds everything another accumulator has seen; both must score by the same config.
    fn merge(&mut self, other: PyRef<'_, PyAccumulator>) -> PyResult<()> {
        if self.inner.config() != other.inner.config() {
            return Err(value_error("other: scores by another config (or classification) than this one"));
        }
        self.inner.merge(&other.inner);
        Ok(())
    }

    fn reset(&mut self) {
        self.inner = Accumulator::with_config(self.inner.config().clone());
    }

    /// Groups scored so far.
    fn groups(&self) -> u64 {
        self.inner.groups()
    }

    /// Per breakdown, in the op's order (each type, then each measurement step): its name and
    /// minADE, minFDE, miss rate, overlap rate, mAP, soft mAP.
    fn breakdowns(&self) -> Vec<(String, [f64; 6])> {
        let report = self.inner.report();
        self.names()
            .into_iter()
            .map(|name| {
                let r = &report[&name];
                let values = [
                    r.min_ade,
                    r.min_fde,
                    r.miss_rate,
                    r.overlap_rate,
                    r.mean_average_precision,
                    r.soft_mean_average_precision,
                ];
                (name, values)
            })
            .collect()
    }
}

/// The scenarios of one TFRecord shard, in order, one dict of NumPy arrays each. After a
/// damaged record, iteration goes on with the next one.
#[pyclass(name = "ScenarioFile", module = "scenemotion._native", unsendable)]
struct PyScenarioFile {
    reader: ScenarioReader,
}

fn format_error(e: FormatError) -> PyErr {
    match e {
        FormatError::Io { .. } | FormatError::EmptyFile { .. } | FormatError::NotRegular { .. } => {
            PyOSError::new_err(e.to_string())
        }
        e => value_error(e.to_string()),
    }
}

#[pymethods]
impl PyScenarioFile {
    #[new]
    fn open(path: PathBuf) -> PyResult<Self> {
        Ok(PyScenarioFile { reader: ScenarioReader::open(&path).map_err(format_error)? })
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    /// The next scenario as a dict, or a `ValueError` naming the file, the record and its
    /// offset for a damaged one.
    fn __next__<'py>(&mut self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        match py.detach(|| self.reader.next()) {
            None => Ok(None),
            Some(Err(e)) => Err(format_error(e)),
            Some(Ok((location, scenario))) => {
                let dict = scenario_dict(py, &scenario)?;
                dict.set_item("record", location.record)?;
                dict.set_item("offset", location.offset)?;
                Ok(Some(dict))
            }
        }
    }
}

fn points(points: &[MapPoint]) -> Array2<f64> {
    let flat: Vec<f64> = points.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
    Array2::from_shape_vec((points.len(), 3), flat).expect("three coordinates a point")
}

/// The tracks' states as [tracks, steps] arrays, one per field of `ObjectState`.
fn track_arrays<'py>(py: Python<'py>, tracks: &[Track], steps: usize) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let field64 = |f: fn(&ObjectState) -> f64| {
        Array2::from_shape_fn((tracks.len(), steps), |(a, s)| tracks[a].states.get(s).map_or(0.0, f))
    };
    let field32 = |f: fn(&ObjectState) -> f32| {
        Array2::from_shape_fn((tracks.len(), steps), |(a, s)| tracks[a].states.get(s).map_or(0.0, f))
    };
    d.set_item("id", Array1::from_iter(tracks.iter().map(|t| t.id)).into_pyarray(py))?;
    d.set_item("object_type", Array1::from_iter(tracks.iter().map(|t| t.object_type as i64)).into_pyarray(py))?;
    d.set_item("center_x", field64(|s| s.center_x).into_pyarray(py))?;
    d.set_item("center_y", field64(|s| s.center_y).into_pyarray(py))?;
    d.set_item("center_z", field64(|s| s.center_z).into_pyarray(py))?;
    d.set_item("length", field32(|s| s.length).into_pyarray(py))?;
    d.set_item("width", field32(|s| s.width).into_pyarray(py))?;
    d.set_item("height", field32(|s| s.height).into_pyarray(py))?;
    d.set_item("heading", field32(|s| s.heading).into_pyarray(py))?;
    d.set_item("velocity_x", field32(|s| s.velocity_x).into_pyarray(py))?;
    d.set_item("velocity_y", field32(|s| s.velocity_y).into_pyarray(py))?;
    let valid = Array2::from_shape_fn((tracks.len(), steps), |(a, s)| tracks[a].states.get(s).is_some_and(|s| s.valid));
    d.set_item("valid", valid.into_pyarray(py))?;
    Ok(d)
}

fn scenario_dict<'py>(py: Python<'py>, s: &Scenario) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("scenario_id", &s.scenario_id)?;
    d.set_item("timestamps_seconds", Array1::from_vec(s.timestamps_seconds.clone()).into_pyarray(py))?;
    d.set_item("current_time_index", s.current_time_index)?;
    d.set_item("sdc_track_index", s.sdc_track_index)?;
    let steps = s.tracks.iter().map(|t| t.states.len()).max().unwrap_or(0).max(s.timestamps_seconds.len());
    d.set_item("tracks", track_arrays(py, &s.tracks, steps)?)?;
    d.set_item("objects_of_interest", Array1::from_vec(s.objects_of_interest.clone()).into_pyarray(py))?;
    let required = &s.tracks_to_predict;
    d.set_item("tracks_to_predict", Array1::from_iter(required.iter().map(|r| r.track_index as i64)).into_pyarray(py))?;
    d.set_item(
        "tracks_to_predict_difficulty",
        Array1::from_iter(required.iter().map(|r| r.difficulty.to_wire())).into_pyarray(py),
    )?;

    let dynamic = PyList::empty(py);
    for state in &s.dynamic_map_states {
        let lanes = &state.lane_states;
        let step = PyDict::new(py);
        step.set_item("lane", Array1::from_iter(lanes.iter().map(|l| l.lane)).into_pyarray(py))?;
        step.set_item("state", Array1::from_iter(lanes.iter().map(|l| l.state as i64)).into_pyarray(py))?;
        let stops: Vec<MapPoint> = lanes.iter().map(|l| l.stop_point).collect();
        step.set_item("stop_point", points(&stops).into_pyarray(py))?;
        dynamic.append(step)?;
    }
    d.set_item("dynamic_map_states", dynamic)?;

    let features = PyList::empty(py);
    for feature in &s.map_features {
        let f = PyDict::new(py);
        f.set_item("id", feature.id)?;
        f.set_item("kind", feature.kind.name())?;
        match &feature.kind {
            MapFeatureKind::Unset => {}
            MapFeatureKind::Lane(lane) => {
                f.set_item("type", lane.lane_type.to_wire())?;
                f.set_item("speed_limit_mph", lane.speed_limit_mph)?;
                f.set_item("interpolating", lane.interpolating)?;
                f.set_item("polyline", points(&lane.polyline).into_pyarray(py))?;
                f.set_item("entry_lanes", Array1::from_vec(lane.entry_lanes.clone()).into_pyarray(py))?;
                f.set_item("exit_lanes", Array1::from_vec(lane.exit_lanes.clone()).into_pyarray(py))?;
                let neighbors = |n: &[scenemotion_formats::LaneNeighbor]| {
                    Array2::from_shape_fn((n.len(), 5), |(i, c)| {
                        let x = &n[i];
                        [
                            x.feature_id,
                            x.self_start_index,
                            x.self_end_index,
                            x.neighbor_start_index,
                            x.neighbor_end_index,
                        ][c]
                    })
                };
                let boundaries = |b: &[scenemotion_formats::BoundarySegment]| {
                    Array2::from_shape_fn((b.len(), 4), |(i, c)| {
                        let x = &b[i];
                        [x.lane_start_index, x.lane_end_index, x.boundary_feature_id, x.boundary_type as i64][c]
                    })
                };
                // Columns as in scenario.proto's LaneNeighbor and BoundarySegment, in field order.
                f.set_item("left_neighbors", neighbors(&lane.left_neighbors).into_pyarray(py))?;
                f.set_item("right_neighbors", neighbors(&lane.right_neighbors).into_pyarray(py))?;
                f.set_item("left_boundaries", boundaries(&lane.left_boundaries).into_pyarray(py))?;
                f.set_item("right_boundaries", boundaries(&lane.right_boundaries).into_pyarray(py))?;
            }
            MapFeatureKind::RoadLine(line) => {
                f.set_item("type", line.line_type as i64)?;
                f.set_item("polyline", points(&line.polyline).into_pyarray(py))?;
            }
            MapFeatureKind::RoadEdge(edge) => {
                f.set_item("type", edge.edge_type.to_wire())?;
                f.set_item("polyline", points(&edge.polyline).into_pyarray(py))?;
            }
            MapFeatureKind::StopSign(sign) => {
                f.set_item("lane", Array1::from_vec(sign.lanes.clone()).into_pyarray(py))?;
                f.set_item("position", points(std::slice::from_ref(&sign.position)).into_pyarray(py))?;
            }
            MapFeatureKind::Crosswalk(p) | MapFeatureKind::SpeedBump(p) | MapFeatureKind::Driveway(p) => {
                f.set_item("polygon", points(p).into_pyarray(py))?;
            }
        }
        features.append(f)?;
    }
    d.set_item("map_features", features)?;
    Ok(d)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyAccumulator>()?;
    m.add_class::<PyScenarioFile>()?;
    m.add("PREDICTION_STEPS", PREDICTION_STEPS)?;
    m.add("TRACK_STEPS", TRACK_STEPS)?;
    Ok(())
}
