//! The official Waymo motion metrics, natively (METRICS.md sections 1 to 3): minADE, minFDE,
//! miss rate, overlap rate, mAP and soft mAP, per object type and measurement step, for
//! marginal (one agent a group) and joint (the agents predicted together) predictions.
//!
//! Invariants: pure functions of the ground truth, the predictions and the [`MetricsConfig`]
//! (the challenge's by default); the first `max_predictions` predictions are used in the order
//! given; empty breakdowns report -1. The ground truth
//! is taken one scenario at a time in its compact form (`truth`), so a split is scored in
//! memory that does not grow with its scenarios (`Accumulator`); `evaluate` is the same
//! accumulation over scenarios held in memory.

pub mod ap;
pub mod av2;
pub mod geometry;
pub mod interactions;
pub mod submission;
pub mod truth;
pub mod wire;

use std::collections::BTreeMap;
use std::f64::consts::PI;

use scenemotion_formats::{ObjectState, ObjectType, Scenario, Track};

use crate::ap::{Sample, average_precision};
use crate::geometry::{OrientedBox, intersection_area};
pub use crate::truth::{ScenarioTruth, TrackTruth};

/// Predicted points per trajectory (2 Hz, 0.5 s to 8 s).
pub const PREDICTION_STEPS: usize = 16;
/// At most this many predictions per group count in the challenge.
pub const MAX_MODES: usize = 6;
/// The challenge's measurement steps (2 Hz indices) and their horizons in seconds.
pub const MEASUREMENT_STEPS: [(usize, u32); 3] = [(5, 3), (9, 5), (15, 8)];
/// Track step of the current time.
pub const CURRENT_STEP: usize = 10;

/// The scenario step of prediction point `p`.
pub fn track_step(p: usize) -> usize {
    (p + 1) * 5 + CURRENT_STEP
}

/// One measurement step (a 2 Hz prediction index) and its miss thresholds in metres, before the
/// speed scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepConfig {
    pub measurement_step: usize,
    pub lateral_miss_threshold: f64,
    pub longitudinal_miss_threshold: f64,
}

/// How a ground-truth track is put into an mAP behaviour bucket: Waymo changed the rules in
/// March 2024 (waymo-open-dataset 1.6.2 and later compute the new ones).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Classification {
    /// Stationary within 3 m, straight within 2.5 m sideways, the heading change wrapped to
    /// ±π, right turns by the side alone, U-turns by a backward displacement.
    #[default]
    March2024,
    /// Stationary within 5 m, straight within 5 m sideways, the heading change unwrapped, a
    /// right turn only with a heading change below -π/6, U-turns 5 m backwards.
    Before2024,
}

/// What Waymo's `MotionMetricsConfig` sets that the metrics read, and the classification. The
/// sampling fields of that config (10 Hz tracks, 2 Hz predictions, 10 history and 80 future
/// samples) are fixed: `PREDICTION_STEPS` points from `CURRENT_STEP` on.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsConfig {
    pub speed_lower_bound: f64,
    pub speed_upper_bound: f64,
    pub speed_scale_lower: f64,
    pub speed_scale_upper: f64,
    /// The breakdowns' measurement steps, each below `PREDICTION_STEPS`, in report order.
    pub steps: Vec<StepConfig>,
    /// At most this many predictions per group count, the first ones given.
    pub max_predictions: usize,
    pub classification: Classification,
}

impl Default for MetricsConfig {
    /// The challenge's.
    fn default() -> Self {
        let step = |measurement_step, lateral_miss_threshold, longitudinal_miss_threshold| StepConfig {
            measurement_step,
            lateral_miss_threshold,
            longitudinal_miss_threshold,
        };
        MetricsConfig {
            speed_lower_bound: 1.4,
            speed_upper_bound: 11.0,
            speed_scale_lower: 0.5,
            speed_scale_upper: 1.0,
            steps: vec![step(5, 1.0, 2.0), step(9, 1.8, 3.6), step(15, 3.0, 6.0)],
            max_predictions: MAX_MODES,
            classification: Classification::March2024,
        }
    }
}

impl MetricsConfig {
    /// The speed scale of the miss thresholds, from the ground-truth speed at the current step.
    pub fn speed_scale(&self, speed: f64) -> f64 {
        if speed < self.speed_lower_bound {
            self.speed_scale_lower
        } else if speed > self.speed_upper_bound {
            self.speed_scale_upper
        } else {
            let fraction = (speed - self.speed_lower_bound) / (self.speed_upper_bound - self.speed_lower_bound);
            self.speed_scale_lower + (self.speed_scale_upper - self.speed_scale_lower) * fraction
        }
    }

    /// The breakdown names in the op's order: each reported type, then each measurement step.
    pub fn breakdown_names(&self) -> Vec<String> {
        REPORTED_TYPES
            .iter()
            .flat_map(|(_, name)| self.steps.iter().map(move |s| format!("TYPE_{name}_{}", s.measurement_step)))
            .collect()
    }
}

/// The challenge's speed scale (see [`MetricsConfig::speed_scale`]).
pub fn speed_scale(speed: f64) -> f64 {
    MetricsConfig::default().speed_scale(speed)
}

/// One of a group's predictions: a trajectory per agent (in the group's agent order) and
/// one confidence.
#[derive(Clone, Debug, PartialEq)]
pub struct JointMode {
    pub confidence: f32,
    pub trajectories: Vec<[[f32; 2]; PREDICTION_STEPS]>,
}

/// The predictions of one group: one agent (marginal) or the agents predicted jointly.
#[derive(Clone, Debug, PartialEq)]
pub struct GroupPrediction {
    /// Index of the scenario in the ground truth (`evaluate`); the accumulator takes a
    /// scenario's groups together and does not read it.
    pub scenario: usize,
    /// Indices of the group's tracks in that scenario.
    pub tracks: Vec<usize>,
    pub modes: Vec<JointMode>,
}

/// The metrics of one breakdown (object type x measurement step); -1 where nothing counted.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Metrics {
    pub min_ade: f64,
    pub min_fde: f64,
    pub miss_rate: f64,
    pub overlap_rate: f64,
    pub mean_average_precision: f64,
    pub soft_mean_average_precision: f64,
}

impl Metrics {
    const EMPTY: Metrics = Metrics {
        min_ade: -1.0,
        min_fde: -1.0,
        miss_rate: -1.0,
        overlap_rate: -1.0,
        mean_average_precision: -1.0,
        soft_mean_average_precision: -1.0,
    };

    /// The mean of each metric over the cells that have it.
    fn average(cells: &[Metrics]) -> Metrics {
        let mean = |f: fn(&Metrics) -> f64| {
            let v: Vec<f64> = cells.iter().map(f).filter(|&x| x >= 0.0).collect();
            if v.is_empty() { -1.0 } else { v.iter().sum::<f64>() / v.len() as f64 }
        };
        Metrics {
            min_ade: mean(|m| m.min_ade),
            min_fde: mean(|m| m.min_fde),
            miss_rate: mean(|m| m.miss_rate),
            overlap_rate: mean(|m| m.overlap_rate),
            mean_average_precision: mean(|m| m.mean_average_precision),
            soft_mean_average_precision: mean(|m| m.soft_mean_average_precision),
        }
    }
}

/// Trajectory types of the mAP buckets, in priority order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum TrajectoryType {
    Stationary,
    Straight,
    StraightRight,
    StraightLeft,
    RightTurn,
    LeftTurn,
    LeftUTurn,
    RightUTurn,
}

impl TrajectoryType {
    /// The mAP bucket: right U-turns count as right turns.
    fn bucket(self) -> usize {
        match self {
            TrajectoryType::RightUTurn => TrajectoryType::RightTurn as usize,
            t => t as usize,
        }
    }
}

/// A ground-truth position as the official implementation sees it: rounded to f32 (its
/// tensors are float32), which matters at the 1e-4 level for coordinates in the thousands.
fn f32_position(s: &ObjectState) -> (f64, f64) {
    (f64::from(s.center_x as f32), f64::from(s.center_y as f32))
}

fn wrap_angle(a: f64) -> f64 {
    let mut a = (a + PI) % (2.0 * PI);
    if a < 0.0 {
        a += 2.0 * PI;
    }
    a - PI
}

/// The trajectory type of a track's ground truth, from the current step to its last valid
/// state after it, by the current classification; none when either is missing.
pub fn trajectory_type(track: &Track) -> Option<TrajectoryType> {
    TrackTruth::of(track).trajectory_type(Classification::March2024)
}

impl TrackTruth {
    /// See [`trajectory_type`].
    pub fn trajectory_type(&self, classification: Classification) -> Option<TrajectoryType> {
        let start = Some(&self.current).filter(|s| s.valid)?;
        let end = self.last_future.as_ref()?;
        let ((sx, sy), (ex, ey)) = (f32_position(start), f32_position(end));
        let (dx_world, dy_world) = (ex - sx, ey - sy);
        let h = f64::from(start.heading);
        let (dx, dy) = (dx_world * h.cos() + dy_world * h.sin(), -dx_world * h.sin() + dy_world * h.cos());
        let speed = |s: &ObjectState| f64::from(s.velocity_x).hypot(f64::from(s.velocity_y));
        let max_speed = speed(start).max(speed(end));
        if classification == Classification::Before2024 {
            return Some(before_2024(
                dx,
                dy,
                dx_world.hypot(dy_world),
                f64::from(end.heading - start.heading),
                max_speed,
            ));
        }
        let heading_change = wrap_angle(f64::from(end.heading) - h);
        Some(if max_speed < 2.0 && dx.hypot(dy) < 3.0 {
            TrajectoryType::Stationary
        } else if heading_change.abs() < PI / 6.0 {
            if dy.abs() < 2.5 {
                TrajectoryType::Straight
            } else if dy < 0.0 {
                TrajectoryType::StraightRight
            } else {
                TrajectoryType::StraightLeft
            }
        } else if dy < 0.0 {
            if dx < 0.0 { TrajectoryType::RightUTurn } else { TrajectoryType::RightTurn }
        } else if dx < 0.0 {
            TrajectoryType::LeftUTurn
        } else {
            TrajectoryType::LeftTurn
        })
    }
}

/// The classification of the releases before March 2024, from the displacement in the start
/// frame, its length, the unwrapped heading change (in f32, as the official code takes it) and
/// the larger of the two speeds.
fn before_2024(dx: f64, dy: f64, displacement: f64, heading_change: f64, max_speed: f64) -> TrajectoryType {
    let straight_heading = PI / 6.0;
    if max_speed < 2.0 && displacement < 5.0 {
        TrajectoryType::Stationary
    } else if heading_change.abs() < straight_heading {
        if dy.abs() < 5.0 {
            TrajectoryType::Straight
        } else if dy < 0.0 {
            TrajectoryType::StraightRight
        } else {
            TrajectoryType::StraightLeft
        }
    } else if heading_change < -straight_heading && dy < 0.0 {
        if dx < -5.0 { TrajectoryType::RightUTurn } else { TrajectoryType::RightTurn }
    } else if dx < -5.0 {
        TrajectoryType::LeftUTurn
    } else {
        TrajectoryType::LeftTurn
    }
}

fn type_priority(t: ObjectType) -> u8 {
    match t {
        ObjectType::Unset => 0,
        ObjectType::Other => 1,
        ObjectType::Vehicle => 2,
        ObjectType::Pedestrian => 3,
        ObjectType::Cyclist => 4,
    }
}

/// Everything one group contributes at one measurement step.
#[derive(Clone, Debug, Default)]
pub struct GroupStep {
    pub min_ade: Option<f64>,
    pub min_fde: Option<f64>,
    /// None where no prediction could be matched (the ground truth is invalid there).
    pub miss: Option<bool>,
    pub overlap: bool,
    /// (confidence, match result) of the candidates in confidence order.
    candidates: Vec<(f32, bool)>,
}

fn point(t: &[[f32; 2]; PREDICTION_STEPS], p: usize) -> (f64, f64) {
    (f64::from(t[p][0]), f64::from(t[p][1]))
}

/// ADE and FDE of one trajectory of one track up to step `m`.
fn displacement(track: &TrackTruth, t: &[[f32; 2]; PREDICTION_STEPS], m: usize) -> (Option<f64>, Option<f64>) {
    let error = |p: usize| {
        let s = &track.steps[p];
        s.valid.then(|| {
            let (x, y) = point(t, p);
            let (gx, gy) = f32_position(s);
            (x - gx).hypot(y - gy)
        })
    };
    let errors: Vec<f64> = (0..=m).filter_map(error).collect();
    let ade = (!errors.is_empty()).then(|| errors.iter().sum::<f64>() / errors.len() as f64);
    (ade, error(m))
}

/// Whether one trajectory of one track is within the miss thresholds at `m` (None when the
/// ground truth is invalid there).
fn within(
    config: &MetricsConfig,
    track: &TrackTruth,
    t: &[[f32; 2]; PREDICTION_STEPS],
    step: &StepConfig,
) -> Option<bool> {
    let m = step.measurement_step;
    let s = &track.steps[m];
    if !s.valid {
        return None;
    }
    let now = &track.current;
    let scale = config.speed_scale(f64::from(now.velocity_x).hypot(f64::from(now.velocity_y)));
    let (lat_threshold, lon_threshold) = (step.lateral_miss_threshold, step.longitudinal_miss_threshold);
    let (x, y) = point(t, m);
    let (gx, gy) = f32_position(s);
    let (ex, ey) = (x - gx, y - gy);
    let h = f64::from(s.heading);
    let (lon, lat) = (ex * h.cos() + ey * h.sin(), -ex * h.sin() + ey * h.cos());
    Some(lat.abs() <= lat_threshold * scale && lon.abs() <= lon_threshold * scale)
}

/// Headings along a predicted trajectory: forward difference at the first point, backward at
/// the last, the mean angle of both in between.
fn headings(t: &[[f32; 2]; PREDICTION_STEPS]) -> [f64; PREDICTION_STEPS] {
    let angle = |a: usize, b: usize| {
        let ((x0, y0), (x1, y1)) = (point(t, a), point(t, b));
        (y1 - y0).atan2(x1 - x0)
    };
    std::array::from_fn(|p| match p {
        0 => angle(0, 1),
        p if p == PREDICTION_STEPS - 1 => angle(p - 1, p),
        p => {
            let (a, b) = (angle(p - 1, p), angle(p, p + 1));
            (a.sin() + b.sin()).atan2(a.cos() + b.cos())
        }
    })
}

fn overlaps(scenario: &ScenarioTruth, group: &GroupPrediction, mode: &JointMode, m: usize) -> bool {
    for (agent, &track_index) in group.tracks.iter().enumerate() {
        let t = &mode.trajectories[agent];
        let heading = headings(t);
        let track = &scenario.tracks[track_index];
        for (p, &heading) in heading.iter().enumerate().take(m + 1) {
            // The box takes the agent's dimensions at that step, valid or not, as the official
            // implementation does.
            let own = &track.steps[p];
            let (x, y) = point(t, p);
            let predicted =
                OrientedBox { x, y, heading, length: f64::from(own.length).abs(), width: f64::from(own.width).abs() };
            let hit = scenario.tracks.iter().enumerate().any(|(i, other)| {
                let s = &other.steps[p];
                i != track_index
                    && other.current.valid
                    && s.valid
                    && intersection_area(
                        &predicted,
                        &OrientedBox {
                            x: f32_position(s).0,
                            y: f32_position(s).1,
                            heading: f64::from(s.heading),
                            length: f64::from(s.length).abs(),
                            width: f64::from(s.width).abs(),
                        },
                    ) > 0.0
            });
            if hit {
                return true;
            }
        }
    }
    false
}

fn group_step(
    config: &MetricsConfig,
    scenario: &ScenarioTruth,
    group: &GroupPrediction,
    step: &StepConfig,
) -> GroupStep {
    let m = step.measurement_step;
    let modes = &group.modes[..group.modes.len().min(config.max_predictions)];
    let tracks: Vec<&TrackTruth> = group.tracks.iter().map(|&i| &scenario.tracks[i]).collect();
    let mut out = GroupStep::default();
    let mut matches = Vec::with_capacity(modes.len());
    for mode in modes {
        let per_agent: Vec<(Option<f64>, Option<f64>)> =
            tracks.iter().zip(&mode.trajectories).map(|(track, t)| displacement(track, t, m)).collect();
        let mean = |values: Vec<Option<f64>>| -> Option<f64> {
            let v: Option<Vec<f64>> = values.into_iter().collect();
            v.map(|v| v.iter().sum::<f64>() / v.len() as f64)
        };
        if let Some(ade) = mean(per_agent.iter().map(|d| d.0).collect()) {
            out.min_ade = Some(out.min_ade.map_or(ade, |a: f64| a.min(ade)));
        }
        if let Some(fde) = mean(per_agent.iter().map(|d| d.1).collect()) {
            out.min_fde = Some(out.min_fde.map_or(fde, |a: f64| a.min(fde)));
        }
        let matched: Option<Vec<bool>> =
            tracks.iter().zip(&mode.trajectories).map(|(track, t)| within(config, track, t, step)).collect();
        matches.push(matched.map(|v| v.iter().all(|&w| w)));
    }
    out.miss = if matches.contains(&Some(true)) {
        Some(false)
    } else if matches.iter().any(Option::is_some) {
        Some(true)
    } else {
        None
    };
    // Overlap of the most confident prediction (confidences normalised over all of them).
    let total: f32 = group.modes.iter().map(|p| p.confidence).sum();
    let normalised = |c: f32| if total > 0.0 { c / total } else { 1.0 / group.modes.len() as f32 };
    let best = (0..modes.len()).fold(None::<usize>, |best, i| match best {
        Some(b) if normalised(modes[b].confidence) >= normalised(modes[i].confidence) => Some(b),
        _ => Some(i),
    });
    out.overlap = best.is_some_and(|b| overlaps(scenario, group, &modes[b], m));
    // mAP candidates: by raw confidence, highest first (stable among equals).
    let mut order: Vec<usize> = (0..modes.len()).collect();
    order.sort_by(|&a, &b| modes[b].confidence.total_cmp(&modes[a].confidence));
    out.candidates = order.iter().filter_map(|&i| matches[i].map(|m| (modes[i].confidence, m))).collect();
    out
}

/// A running mean: the sum in the order values arrive, so it equals the mean of the list.
#[derive(Clone, Copy, Debug, Default)]
struct Mean {
    sum: f64,
    count: u64,
}

impl Mean {
    fn add(&mut self, value: f64) {
        self.sum += value;
        self.count += 1;
    }

    fn merge(&mut self, other: &Mean) {
        self.sum += other.sum;
        self.count += other.count;
    }

    /// 0 without values, as the official implementation reports a metric no group gave.
    fn value(&self) -> f64 {
        if self.count == 0 { 0.0 } else { self.sum / self.count as f64 }
    }
}

/// The mAP candidates of one trajectory-type bucket: each candidate's confidence and flags,
/// 5 bytes each; the rest of a cell is running means.
#[derive(Default)]
struct Bucket {
    confidences: Vec<f32>,
    /// `TRUE_POSITIVE` and `SOFT` bits.
    flags: Vec<u8>,
    ground_truths: usize,
}

const TRUE_POSITIVE: u8 = 1;
/// The candidate counts in soft mAP too (a true positive, or a miss; not a later match).
const SOFT: u8 = 2;

impl Bucket {
    fn samples(&self, soft: bool) -> Vec<Sample> {
        self.confidences
            .iter()
            .zip(&self.flags)
            .filter(|(_, f)| !soft || **f & SOFT != 0)
            .map(|(&confidence, f)| Sample { confidence, true_positive: f & TRUE_POSITIVE != 0 })
            .collect()
    }
}

/// Accumulates one breakdown.
#[derive(Default)]
struct Cell {
    ade: Mean,
    fde: Mean,
    misses: Mean,
    overlaps: Mean,
    /// Per trajectory-type bucket, for mAP and soft mAP.
    buckets: BTreeMap<usize, Bucket>,
}

impl Cell {
    fn merge(&mut self, other: &Cell) {
        self.ade.merge(&other.ade);
        self.fde.merge(&other.fde);
        self.misses.merge(&other.misses);
        self.overlaps.merge(&other.overlaps);
        for (key, theirs) in &other.buckets {
            let ours = self.buckets.entry(*key).or_default();
            ours.confidences.extend_from_slice(&theirs.confidences);
            ours.flags.extend_from_slice(&theirs.flags);
            ours.ground_truths += theirs.ground_truths;
        }
    }

    /// Adds a group; one without a trajectory type (no valid ground truth after the current
    /// step) takes no part in mAP.
    fn add(&mut self, s: &GroupStep, bucket: Option<usize>) {
        if let Some(v) = s.min_ade {
            self.ade.add(v);
        }
        if let Some(v) = s.min_fde {
            self.fde.add(v);
        }
        if let Some(miss) = s.miss {
            self.misses.add(f64::from(u8::from(miss)));
        }
        self.overlaps.add(f64::from(u8::from(s.overlap)));
        let Some(bucket) = bucket.filter(|_| !s.candidates.is_empty()) else { return };
        let b = self.buckets.entry(bucket).or_default();
        b.ground_truths += 1;
        let mut found = false;
        for &(confidence, matched) in &s.candidates {
            let first = matched && !found;
            found |= matched;
            b.confidences.push(confidence);
            b.flags.push(if first {
                TRUE_POSITIVE | SOFT
            } else if matched {
                0
            } else {
                SOFT
            });
        }
    }

    /// The breakdown's metrics: -1 without any group; a metric no group gave a value for is 0,
    /// as in the official implementation.
    fn metrics(&self) -> Metrics {
        if self.overlaps.count == 0 {
            return Metrics::EMPTY;
        }
        let map = |soft: bool| {
            let mut aps = Mean::default();
            for b in self.buckets.values() {
                aps.add(average_precision(&b.samples(soft), b.ground_truths));
            }
            aps.value()
        };
        Metrics {
            min_ade: self.ade.value(),
            min_fde: self.fde.value(),
            miss_rate: self.misses.value(),
            overlap_rate: self.overlaps.value(),
            mean_average_precision: map(false),
            soft_mean_average_precision: map(true),
        }
    }
}

/// Breakdowns named like `TYPE_VEHICLE_5`, the per-type averages over the measurement steps
/// (`TYPE_VEHICLE`: the challenge's three horizons) and the average over all cells (`ALL`).
pub type Report = BTreeMap<String, Metrics>;

pub const REPORTED_TYPES: [(ObjectType, &str); 3] =
    [(ObjectType::Vehicle, "VEHICLE"), (ObjectType::Pedestrian, "PEDESTRIAN"), (ObjectType::Cyclist, "CYCLIST")];

/// What one group scored at the three measurement steps, for per-scenario results.
#[derive(Clone, Debug)]
pub struct GroupResult {
    /// The group's tracks, as indices into its scenario's tracks.
    pub tracks: Vec<usize>,
    /// The type the group is reported under (the highest-priority type of its tracks).
    pub object_type: ObjectType,
    /// One entry per measurement step of the config.
    pub steps: Vec<GroupStep>,
}

/// The metrics of a split, fed one scenario at a time: the memory it keeps is a running mean
/// per breakdown and 5 bytes per mAP candidate (at most `max_predictions` per group and
/// measurement step).
#[derive(Default)]
pub struct Accumulator {
    config: MetricsConfig,
    cells: BTreeMap<(u8, usize), Cell>,
    groups: u64,
}

impl Accumulator {
    /// Scores by the challenge's config.
    pub fn new() -> Self {
        Self::default()
    }

    /// Scores by `config`; its measurement steps must be below `PREDICTION_STEPS` and
    /// `max_predictions` at least 1 (the bindings check a user's config first).
    pub fn with_config(config: MetricsConfig) -> Self {
        Accumulator { config, ..Self::default() }
    }

    pub fn config(&self) -> &MetricsConfig {
        &self.config
    }

    /// Groups scored so far.
    pub fn groups(&self) -> u64 {
        self.groups
    }

    /// Scores the groups of one scenario. Groups must be valid against `truth` (see
    /// [`submission::scenario_groups`]): track indices in range, `PREDICTION_STEPS` points.
    pub fn add(&mut self, truth: &ScenarioTruth, groups: &[GroupPrediction]) -> Vec<GroupResult> {
        let mut results = Vec::with_capacity(groups.len());
        for group in groups {
            let tracks: Vec<&TrackTruth> = group.tracks.iter().map(|&i| &truth.tracks[i]).collect();
            let object_type = tracks.iter().map(|t| t.object_type).max_by_key(|&t| type_priority(t));
            let object_type = object_type.unwrap_or(ObjectType::Unset);
            let classification = self.config.classification;
            let types: Option<Vec<TrajectoryType>> = tracks.iter().map(|t| t.trajectory_type(classification)).collect();
            let bucket = types.and_then(|t| t.into_iter().max()).map(TrajectoryType::bucket);
            let steps: Vec<GroupStep> =
                self.config.steps.iter().map(|step| group_step(&self.config, truth, group, step)).collect();
            for (config, step) in self.config.steps.iter().zip(&steps) {
                self.cells.entry((type_priority(object_type), config.measurement_step)).or_default().add(step, bucket);
            }
            self.groups += 1;
            results.push(GroupResult { tracks: group.tracks.clone(), object_type, steps });
        }
        results
    }

    /// Adds everything `other` has seen (another rank's share of a split, say): the report is
    /// that of both shares added to one accumulator, up to the order of the running sums. Both
    /// must score by the same config.
    pub fn merge(&mut self, other: &Accumulator) {
        for (key, cell) in &other.cells {
            self.cells.entry(*key).or_default().merge(cell);
        }
        self.groups += other.groups;
    }

    /// Everything this accumulator has seen, as bytes that `merge_bytes` of an accumulator of
    /// the same config takes (another rank's, say).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = wire::Writer::default();
        self.write_config(&mut w);
        w.u64(self.groups);
        w.u64(self.cells.len() as u64);
        for (&(priority, step), cell) in &self.cells {
            w.u64(u64::from(priority));
            w.u64(step as u64);
            for mean in [&cell.ade, &cell.fde, &cell.misses, &cell.overlaps] {
                w.f64(mean.sum);
                w.u64(mean.count);
            }
            w.u64(cell.buckets.len() as u64);
            for (&key, bucket) in &cell.buckets {
                w.u64(key as u64);
                w.u64(bucket.ground_truths as u64);
                w.f32s(&bucket.confidences);
                w.bytes(&bucket.flags);
            }
        }
        w.0
    }

    /// Adds what `to_bytes` wrote, as [`Accumulator::merge`] would add the accumulator itself.
    /// Refuses bytes of another config, or cut short, leaving this accumulator as it was.
    pub fn merge_bytes(&mut self, bytes: &[u8]) -> Result<(), wire::WireError> {
        let mut ours = wire::Writer::default();
        self.write_config(&mut ours);
        let mut r = wire::Reader::new(bytes);
        for expected in ours.0.chunks_exact(8) {
            if r.u64()?.to_le_bytes() != expected {
                return Err(wire::WireError::Mismatch("not the same measurement steps or candidate limit".into()));
            }
        }
        let mut theirs = Accumulator::with_config(self.config.clone());
        theirs.groups = r.u64()?;
        for _ in 0..r.len(8)? {
            let priority = u8::try_from(r.u64()?).map_err(|_| wire::WireError::Mismatch("a type priority".into()))?;
            let step = r.u64()? as usize;
            let mut cell = Cell::default();
            for mean in [&mut cell.ade, &mut cell.fde, &mut cell.misses, &mut cell.overlaps] {
                *mean = Mean { sum: r.f64()?, count: r.u64()? };
            }
            for _ in 0..r.len(8)? {
                let key = r.u64()? as usize;
                let ground_truths = r.u64()? as usize;
                let confidences = r.f32s()?;
                let flags = r.bytes()?.to_vec();
                if flags.len() != confidences.len() {
                    return Err(wire::WireError::Mismatch("a bucket's flags do not match its candidates".into()));
                }
                cell.buckets.insert(key, Bucket { confidences, flags, ground_truths });
            }
            theirs.cells.insert((priority, step), cell);
        }
        r.finish()?;
        self.merge(&theirs);
        Ok(())
    }

    /// What two accumulators must share to merge: the measurement steps, the candidate limit
    /// and the classification, as words.
    fn write_config(&self, w: &mut wire::Writer) {
        w.u64(self.config.steps.len() as u64);
        self.config.steps.iter().for_each(|s| w.u64(s.measurement_step as u64));
        w.u64(self.config.max_predictions as u64);
        w.u64(self.config.classification as u64);
    }

    /// The report of everything added so far.
    pub fn report(&self) -> Report {
        let mut report = Report::new();
        let mut all = Vec::new();
        for (object_type, name) in REPORTED_TYPES {
            let mut per_type = Vec::new();
            for m in self.config.steps.iter().map(|s| s.measurement_step) {
                let metrics = self.cells.get(&(type_priority(object_type), m)).map_or(Metrics::EMPTY, Cell::metrics);
                report.insert(format!("TYPE_{name}_{m}"), metrics);
                per_type.push(metrics);
            }
            report.insert(format!("TYPE_{name}"), Metrics::average(&per_type));
            all.extend(per_type);
        }
        report.insert("ALL".into(), Metrics::average(&all));
        report
    }
}

/// Evaluates `groups` against `scenarios` held in memory: the accumulator fed scenario by
/// scenario, in the scenarios' order (so the streaming path gives the same numbers). Groups
/// must be valid (see `check` in the submission reader).
pub fn evaluate(scenarios: &[Scenario], groups: &[GroupPrediction]) -> Report {
    let mut by_scenario: Vec<Vec<GroupPrediction>> = vec![Vec::new(); scenarios.len()];
    for g in groups {
        by_scenario[g.scenario].push(g.clone());
    }
    let mut acc = Accumulator::new();
    for (scenario, groups) in scenarios.iter().zip(&by_scenario) {
        if !groups.is_empty() {
            acc.add(&ScenarioTruth::of(scenario), groups);
        }
    }
    acc.report()
}
