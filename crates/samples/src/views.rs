//! Agent-centric views of a scene (MODEL.md section 1): focal selection, the nearest context
//! agents, map polylines and traffic lights, every feature, masks, targets, roles and the
//! reference pose in the scene frame, written straight into a batch's slots.

use std::collections::{HashMap, HashSet};

use scenemotion_formats::{MapFeatureKind, MapPoint, ObjectType, RoadEdgeType, RoadLineType, Scenario, SignalState};

use crate::layout::{AGENT_FEATURES, Dims, GEO_FEATURES, SceneMut, ViewMut};
use crate::{Result, SampleError};

const DT: f64 = 0.1;
const AGENT_RADIUS_M: f64 = 2000.0;
const MAP_RADIUS_M: f64 = 3000.0;
const LIGHT_RADIUS_M: f64 = 1000.0;
/// Polylines of this many nodes or fewer are dropped.
const MIN_NODES: usize = 4;
/// Crosswalk and speed-bump outlines are resampled at about this spacing.
const OUTLINE_SPACING_M: f64 = 1.0;

/// Which focal ranking to use: training favours any role; evaluation puts the tracks to
/// predict first.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ranking {
    Training,
    Evaluation,
}

/// Map polyline classes, in the one-hot order of MODEL.md.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum MapClass {
    Freeway = 0,
    SurfaceStreet = 1,
    StopSign = 2,
    BikeLane = 3,
    RoadEdgeBoundary = 4,
    RoadEdgeMedian = 5,
    Broken = 6,
    SolidSingle = 7,
    Double = 8,
    SpeedBump = 9,
    Crosswalk = 10,
}

pub fn type_index(t: ObjectType) -> u8 {
    match t {
        ObjectType::Vehicle => 0,
        ObjectType::Pedestrian => 1,
        ObjectType::Cyclist => 2,
        ObjectType::Unset | ObjectType::Other => 3,
    }
}

/// Traffic light states folded to UNKNOWN, STOP, CAUTION, GO, FLASHING.
pub fn light_index(s: SignalState) -> u8 {
    match s {
        SignalState::Unknown => 0,
        SignalState::ArrowStop | SignalState::Stop => 1,
        SignalState::ArrowCaution | SignalState::Caution => 2,
        SignalState::ArrowGo | SignalState::Go => 3,
        SignalState::FlashingStop | SignalState::FlashingCaution => 4,
    }
}

/// One history step of an agent, in the world frame.
#[derive(Clone, Copy)]
struct Step {
    x: f64,
    y: f64,
    heading: f64,
    vx: f64,
    vy: f64,
    speed: f64,
    yaw_rate: f64,
    accel: f64,
}

struct Agent {
    steps: Vec<Option<Step>>,
    size: [f64; 3],
    type_index: u8,
    roles: [u8; 3],
}

/// What every view of a scene shares, computed once per scene.
pub struct ScenePrep<'s> {
    scenario: &'s Scenario,
    dims: Dims,
    history_steps: Vec<usize>,
    future_steps: Vec<usize>,
    agents: Vec<Agent>,
    /// Map nodes (start x, start y, segment x, segment y), polyline by polyline.
    nodes: Vec<[f64; 4]>,
    /// (class, first node, node count) per polyline.
    polylines: Vec<(u8, usize, usize)>,
    /// Per history step: (stop x, stop y, lane direction x, y, state).
    lights: Vec<Vec<([f64; 4], u8)>>,
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let a = a.rem_euclid(t);
    if a > std::f64::consts::PI { a - t } else { a }
}

impl<'s> ScenePrep<'s> {
    pub fn new(scenario: &'s Scenario, dims: Dims) -> Result<Self> {
        let current = scenario.current_time_index;
        if current + 1 < dims.history {
            return Err(SampleError::ShortHistory { current, needed: dims.history - 1 });
        }
        let history_steps: Vec<usize> = (current + 1 - dims.history..=current).collect();
        let future_steps: Vec<usize> = (current + 1..current + 1 + dims.future).collect();
        let ooi = &scenario.objects_of_interest;
        let agents = scenario
            .tracks
            .iter()
            .enumerate()
            .map(|(index, track)| {
                let mut steps: Vec<Option<Step>> = Vec::with_capacity(dims.history);
                let mut size = [0.0; 3];
                let mut valid = 0.0;
                for &k in &history_steps {
                    let s = track.states[k];
                    if !s.valid {
                        steps.push(None);
                        continue;
                    }
                    size[0] += f64::from(s.length);
                    size[1] += f64::from(s.width);
                    size[2] += f64::from(s.height);
                    valid += 1.0;
                    let heading = f64::from(s.heading);
                    let (vx, vy) = (f64::from(s.velocity_x), f64::from(s.velocity_y));
                    let along = vx * heading.cos() + vy * heading.sin();
                    let speed = vx.hypot(vy).copysign(if along < 0.0 { -1.0 } else { 1.0 });
                    let previous = steps.last().copied().flatten();
                    let (yaw_rate, accel) = match previous {
                        Some(p) => (wrap(heading - p.heading) / DT, (speed - p.speed) / DT),
                        None => (0.0, 0.0),
                    };
                    steps.push(Some(Step { x: s.center_x, y: s.center_y, heading, vx, vy, speed, yaw_rate, accel }));
                }
                if valid > 0.0 {
                    size = size.map(|v| v / valid);
                }
                let roles = [
                    u8::from(index == scenario.sdc_track_index),
                    u8::from(ooi.contains(&track.id)),
                    u8::from(scenario.tracks_to_predict.iter().any(|r| r.track_index == index)),
                ];
                Agent { steps, size, type_index: type_index(track.object_type), roles }
            })
            .collect();
        let mut prep = ScenePrep {
            scenario,
            dims,
            history_steps,
            future_steps,
            agents,
            nodes: Vec::new(),
            polylines: Vec::new(),
            lights: Vec::new(),
        };
        prep.build_polylines();
        prep.build_lights();
        Ok(prep)
    }

    fn build_polylines(&mut self) {
        let scenario = self.scenario;
        let stop_lanes: HashSet<i64> = scenario
            .map_features
            .iter()
            .filter_map(|f| match &f.kind {
                MapFeatureKind::StopSign(sign) => Some(sign.lanes.iter().copied()),
                _ => None,
            })
            .flatten()
            .collect();
        let nodes_per_polyline = self.dims.nodes;
        for feature in &scenario.map_features {
            let (class, points): (MapClass, Vec<MapPoint>) = match &feature.kind {
                MapFeatureKind::Lane(lane) => {
                    let class = if stop_lanes.contains(&feature.id) {
                        MapClass::StopSign
                    } else {
                        match lane.lane_type {
                            scenemotion_formats::LaneType::Freeway => MapClass::Freeway,
                            scenemotion_formats::LaneType::BikeLane => MapClass::BikeLane,
                            _ => MapClass::SurfaceStreet,
                        }
                    };
                    (class, every_second(&lane.polyline))
                }
                MapFeatureKind::RoadLine(line) => {
                    let class = match line.line_type {
                        RoadLineType::SolidSingleWhite | RoadLineType::SolidSingleYellow => MapClass::SolidSingle,
                        RoadLineType::SolidDoubleWhite
                        | RoadLineType::SolidDoubleYellow
                        | RoadLineType::PassingDoubleYellow => MapClass::Double,
                        _ => MapClass::Broken,
                    };
                    (class, every_second(&line.polyline))
                }
                MapFeatureKind::RoadEdge(edge) => {
                    let class = if edge.edge_type == RoadEdgeType::Median {
                        MapClass::RoadEdgeMedian
                    } else {
                        MapClass::RoadEdgeBoundary
                    };
                    (class, every_second(&edge.polyline))
                }
                MapFeatureKind::Crosswalk(polygon) => (MapClass::Crosswalk, outline(polygon)),
                MapFeatureKind::SpeedBump(polygon) => (MapClass::SpeedBump, outline(polygon)),
                _ => continue,
            };
            // Each node is a start point and the vector to the next point.
            let segments = points.len().saturating_sub(1);
            for chunk_start in (0..segments).step_by(nodes_per_polyline) {
                let count = (segments - chunk_start).min(nodes_per_polyline);
                if count < MIN_NODES {
                    continue;
                }
                let first = self.nodes.len();
                for i in chunk_start..chunk_start + count {
                    let (p, q) = (points[i], points[i + 1]);
                    self.nodes.push([p.x, p.y, q.x - p.x, q.y - p.y]);
                }
                self.polylines.push((class as u8, first, count));
            }
        }
    }

    fn build_lights(&mut self) {
        let scenario = self.scenario;
        // Each lane's first (subsampled) segment, looked up once rather than per light and step.
        let directions: HashMap<i64, [f64; 2]> = scenario
            .map_features
            .iter()
            .filter_map(|f| match &f.kind {
                MapFeatureKind::Lane(lane) if lane.polyline.len() >= 2 => {
                    let (a, b) = (lane.polyline[0], lane.polyline[2.min(lane.polyline.len() - 1)]);
                    Some((f.id, [b.x - a.x, b.y - a.y]))
                }
                _ => None,
            })
            .collect();
        let lane_direction = |lane_id: i64| directions.get(&lane_id).copied().unwrap_or([0.0, 0.0]);
        self.lights = self
            .history_steps
            .iter()
            .map(|&k| match scenario.dynamic_map_states.get(k) {
                Some(state) => state
                    .lane_states
                    .iter()
                    .map(|l| {
                        let d = lane_direction(l.lane);
                        ([l.stop_point.x, l.stop_point.y, d[0], d[1]], light_index(l.state))
                    })
                    .collect(),
                None => Vec::new(),
            })
            .collect();
    }

    fn valid_now(&self, track: usize) -> bool {
        self.agents[track].steps.last().copied().flatten().is_some()
    }

    /// The focal tracks of the scene, best first, at most `views` of them.
    pub fn focal_tracks(&self, ranking: Ranking) -> Vec<usize> {
        let weight = |t: usize| {
            let a = &self.agents[t];
            let roles: u32 = a.roles.iter().map(|&r| u32::from(r)).sum();
            let valid = u32::from(self.valid_now(t));
            match ranking {
                Ranking::Training => roles + valid,
                Ranking::Evaluation => 10 * u32::from(a.roles[2]) + roles + valid,
            }
        };
        let mut order: Vec<usize> = (0..self.agents.len()).collect();
        order.sort_by_key(|&t| std::cmp::Reverse(weight(t)));
        order.truncate(self.dims.views);
        order
    }

    /// The scene frame: the SDC's pose now (or the first valid focal agent's, if the SDC is not seen).
    fn scene_frame(&self, focal: &[usize]) -> Option<(f64, f64, f64)> {
        let now = |t: usize| self.agents.get(t).and_then(|a| a.steps.last().copied().flatten());
        now(self.scenario.sdc_track_index).or_else(|| focal.iter().find_map(|&t| now(t))).map(|s| (s.x, s.y, s.heading))
    }

    /// Writes all views of the scene. A scene with no focal agent seen now is an error
    /// (`SampleError::EmptyScene`); the caller counts and marks it.
    pub fn write(&self, ranking: Ranking, scene: &mut SceneMut<'_>) -> Result<()> {
        let focal = self.focal_tracks(ranking);
        let Some(frame) = self.scene_frame(&focal) else {
            return Err(SampleError::EmptyScene { scenario_id: self.scenario.scenario_id.clone() });
        };
        scene.set_scenario_id(&self.scenario.scenario_id);
        for (slot, view) in scene.views.iter_mut().enumerate() {
            view.clear();
            if let Some(&track) = focal.get(slot) {
                self.write_view(track, frame, view);
            }
        }
        Ok(())
    }

    /// One focal agent's view. As in the reference, a view is valid when the agent is seen at
    /// any history step, not only now. An agent seen earlier but not now has no current pose:
    /// the reference's zero-filled current state puts its view at the scene frame's origin with
    /// the identity rotation, so its features and targets are in the scene frame and it sees
    /// no context (every context mask is ANDed with "seen now"). An agent never seen in the
    /// history leaves the slot as padding: invalid, no role, no type, the identity rotation.
    fn write_view(&self, track: usize, scene_frame: (f64, f64, f64), v: &mut ViewMut<'_>) {
        let scenario = self.scenario;
        let dims = &self.dims;
        let focal = &self.agents[track];
        if focal.steps.iter().all(Option::is_none) {
            return;
        }
        *v.track_id = scenario.tracks[track].id;
        *v.focal_type = focal.type_index;
        v.roles.copy_from_slice(&focal.roles);
        *v.view_valid = 1;
        let (sx, sy, sh) = scene_frame;
        let now = focal.steps.last().copied().flatten();
        let frame = match now {
            Some(now) => Frame::new(now.x, now.y, now.heading),
            None => Frame::new(sx, sy, sh),
        };
        v.world_pose.copy_from_slice(&[frame.x, frame.y, frame.heading]);
        let scene = Frame::new(sx, sy, sh);
        let p = scene.point(frame.x, frame.y);
        let h = wrap(frame.heading - sh);
        v.ref_pos.copy_from_slice(&[p[0] as f32, p[1] as f32]);
        v.ref_rot.copy_from_slice(&[h.cos() as f32, -h.sin() as f32, h.sin() as f32, h.cos() as f32]);

        for (t, step) in focal.steps.iter().enumerate() {
            if let Some(s) = step {
                write_agent_step(
                    &frame,
                    s,
                    focal.size,
                    &mut v.focal_cont[t * AGENT_FEATURES..(t + 1) * AGENT_FEATURES],
                );
                v.focal_mask[t] = 1;
            }
        }

        let states = &scenario.tracks[track].states;
        for (f, &k) in self.future_steps.iter().enumerate() {
            if let Some(s) = states.get(k).filter(|s| s.valid) {
                let p = frame.point(s.center_x, s.center_y);
                v.target[2 * f] = p[0] as f32;
                v.target[2 * f + 1] = p[1] as f32;
                v.target_mask[f] = 1;
            }
        }
        let Some(now) = now else {
            return;
        };

        // The nearest other agents seen now, within range.
        let mut others: Vec<(f64, usize)> = (0..self.agents.len())
            .filter(|&o| o != track)
            .filter_map(|o| {
                let s = self.agents[o].steps.last().copied().flatten()?;
                let d = (s.x - now.x).hypot(s.y - now.y);
                (d <= AGENT_RADIUS_M).then_some((d, o))
            })
            .collect();
        nearest(&mut others, dims.others);
        for (slot, &(_, o)) in others.iter().enumerate() {
            let agent = &self.agents[o];
            v.other_type[slot] = agent.type_index;
            for (t, step) in agent.steps.iter().enumerate() {
                if let Some(s) = step {
                    let row = (slot * dims.history + t) * AGENT_FEATURES;
                    write_agent_step(&frame, s, agent.size, &mut v.other_cont[row..row + AGENT_FEATURES]);
                    v.other_mask[slot * dims.history + t] = 1;
                }
            }
        }

        for (t, lights) in self.lights.iter().enumerate() {
            let mut near: Vec<(f64, usize)> = lights
                .iter()
                .enumerate()
                .filter_map(|(i, (l, _))| {
                    let d = (l[0] - now.x).hypot(l[1] - now.y);
                    (d <= LIGHT_RADIUS_M).then_some((d, i))
                })
                .collect();
            nearest(&mut near, dims.lights);
            for (slot, &(_, i)) in near.iter().enumerate() {
                let (l, state) = lights[i];
                let cell = t * dims.lights + slot;
                let geo = geometric(frame.point(l[0], l[1]), frame.vector(l[2], l[3]));
                v.light_cont[cell * GEO_FEATURES..(cell + 1) * GEO_FEATURES].copy_from_slice(&geo);
                v.light_state[cell] = state;
                v.light_mask[cell] = 1;
            }
        }

        let mut polylines: Vec<(f64, usize)> = self
            .polylines
            .iter()
            .enumerate()
            .filter_map(|(i, &(_, first, _))| {
                let n = self.nodes[first];
                let d = (n[0] - now.x).hypot(n[1] - now.y);
                (d <= MAP_RADIUS_M).then_some((d, i))
            })
            .collect();
        nearest(&mut polylines, dims.polylines);
        for (slot, &(_, i)) in polylines.iter().enumerate() {
            let (class, first, count) = self.polylines[i];
            v.map_class[slot] = class;
            for (k, n) in self.nodes[first..first + count].iter().enumerate() {
                let cell = slot * dims.nodes + k;
                let geo = geometric(frame.point(n[0], n[1]), frame.vector(n[2], n[3]));
                v.map_cont[cell * GEO_FEATURES..(cell + 1) * GEO_FEATURES].copy_from_slice(&geo);
                v.map_mask[cell] = 1;
            }
        }
    }
}

/// Keeps the `k` nearest (distance, index) pairs, sorted nearest first (ties by index).
fn nearest(items: &mut Vec<(f64, usize)>, k: usize) {
    let by_distance = |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
    if items.len() > k {
        items.select_nth_unstable_by(k, by_distance);
        items.truncate(k);
    }
    items.sort_by(by_distance);
}

/// Translation and rotation into a local frame.
struct Frame {
    x: f64,
    y: f64,
    cos: f64,
    sin: f64,
    heading: f64,
}

impl Frame {
    fn new(x: f64, y: f64, heading: f64) -> Self {
        Frame { x, y, cos: heading.cos(), sin: heading.sin(), heading }
    }

    fn vector(&self, vx: f64, vy: f64) -> [f64; 2] {
        [self.cos * vx + self.sin * vy, -self.sin * vx + self.cos * vy]
    }

    fn point(&self, x: f64, y: f64) -> [f64; 2] {
        self.vector(x - self.x, y - self.y)
    }
}

fn write_agent_step(frame: &Frame, s: &Step, size: [f64; 3], out: &mut [f32]) {
    let p = frame.point(s.x, s.y);
    let v = frame.vector(s.vx, s.vy);
    let h = s.heading - frame.heading;
    let values = [p[0], p[1], h.cos(), h.sin(), v[0], v[1], s.speed, s.yaw_rate, s.accel, size[0], size[1], size[2]];
    for (o, value) in out.iter_mut().zip(values) {
        *o = value as f32;
    }
}

/// The 7 geometric features of a segment from `p` along `v`, both in the local frame: with `c`
/// the point of the segment closest to the origin, `|c|`, `c/|c|`, `v/|v|`, `|v|`, `|p + v - c|`.
pub fn geometric(p: [f64; 2], v: [f64; 2]) -> [f32; GEO_FEATURES] {
    let vv = v[0] * v[0] + v[1] * v[1];
    let t = if vv > 0.0 { (-(p[0] * v[0] + p[1] * v[1]) / vv).clamp(0.0, 1.0) } else { 0.0 };
    let c = [p[0] + t * v[0], p[1] + t * v[1]];
    let c_norm = c[0].hypot(c[1]);
    let v_norm = vv.sqrt();
    let unit = |a: [f64; 2], n: f64| if n > 0.0 { [a[0] / n, a[1] / n] } else { [0.0, 0.0] };
    let (cu, vu) = (unit(c, c_norm), unit(v, v_norm));
    let rest = (p[0] + v[0] - c[0]).hypot(p[1] + v[1] - c[1]);
    [c_norm, cu[0], cu[1], vu[0], vu[1], v_norm, rest].map(|x| x as f32)
}

fn every_second(points: &[MapPoint]) -> Vec<MapPoint> {
    let mut out: Vec<MapPoint> = points.iter().step_by(2).copied().collect();
    // Keep the end of the polyline even when the point count is even.
    if points.len() > 1 && points.len().is_multiple_of(2) {
        out.push(points[points.len() - 1]);
    }
    out
}

/// A polygon's closed outline resampled at about 1 m.
fn outline(polygon: &[MapPoint]) -> Vec<MapPoint> {
    if polygon.len() < 2 {
        return Vec::new();
    }
    let mut closed = polygon.to_vec();
    closed.push(polygon[0]);
    let mut out = vec![closed[0]];
    for w in closed.windows(2) {
        let (a, b) = (w[0], w[1]);
        let steps = ((b.x - a.x).hypot(b.y - a.y) / OUTLINE_SPACING_M).ceil().max(1.0) as usize;
        for k in 1..=steps {
            let t = k as f64 / steps as f64;
            out.push(MapPoint::new(a.x + t * (b.x - a.x), a.y + t * (b.y - a.y), a.z + t * (b.z - a.z)));
        }
    }
    out
}
