//! A seeded procedural traffic world that writes WOMD-format scenarios, so that every stage of
//! the pipeline runs end to end on a fresh machine with no downloads.
//!
//! Each scene is a junction (signalised or stop-controlled cross or tee) or a through road,
//! with multi-lane curved arms, connectors across the junction, markings, edges, crosswalks,
//! speed bumps and stop signs. Vehicles and cyclists follow lanes with car-following, choose
//! turns, stop at red lights and stop signs and yield; pedestrians walk and cross. 91 steps at
//! 10 Hz are recorded after a warm-up, with occlusions, and the roles (SDC, tracks to predict,
//! an interacting pair of objects of interest) are chosen the way WOMD chooses them.
//!
//! Invariant: the output is a pure function of (seed, index); it depends on nothing else.

mod geometry;
mod sim;
mod world;

use std::io::BufWriter;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use scenemotion_formats::tfrecord::RecordWriter;
use scenemotion_formats::whole_file::PartialFile;
use scenemotion_formats::{
    Dataset, Difficulty, DynamicMapState, FormatError, Lane, LaneNeighbor, LaneType, MapFeature, MapFeatureKind,
    MapPoint, ObjectState, ObjectType, RequiredPrediction, RoadEdge, RoadEdgeType, RoadLine, RoadLineType, Scenario,
    SignalState, StopSign, Track, TrafficSignalLaneState, encode_scenario,
};

use geometry::{Vec2, dir, dist, wrap};
use scenemotion_rng::Rng;
use sim::{CURRENT_STEP, Kind, RECORDED_STEPS, Sample};
use world::{Control, LaneRole, Light, World};

const MPS_TO_MPH: f64 = 2.236_936;

/// Generates scenario `index` of the set seeded with `seed`.
pub fn generate(seed: u64, index: u64) -> Scenario {
    let mut rng = Rng::for_item(seed, index);
    let world = World::generate(&mut rng);
    let traffic = sim::simulate(&world, &mut rng);
    let origin = [rng.range(-8000.0, 8000.0), rng.range(-8000.0, 8000.0)];
    let elevation = rng.range(-150.0, 150.0);
    let frame = Frame { origin, elevation };
    let scenario_id = format!("{:016x}", rng.next_u64());

    let mut scenario = Scenario {
        dataset: Dataset::Womd,
        scenario_id,
        timestamps_seconds: (0..RECORDED_STEPS).map(|k| k as f64 / 10.0).collect(),
        current_time_index: CURRENT_STEP,
        ..Scenario::default()
    };
    scenario.map_features = map_features(&world, &frame);
    scenario.dynamic_map_states = signal_states(&world, &frame);
    assign_tracks(&mut scenario, &traffic, &frame, &mut rng);
    scenario
}

/// Where the scene lies in the world: the local frame's origin and the ground's elevation.
struct Frame {
    origin: Vec2,
    elevation: f64,
}

impl Frame {
    fn point(&self, p: Vec2) -> MapPoint {
        MapPoint::new(p[0] + self.origin[0], p[1] + self.origin[1], self.elevation)
    }
}

fn map_features(world: &World, frame: &Frame) -> Vec<MapFeature> {
    let mut features = Vec::new();
    let ids: Vec<i64> = world.lanes.iter().map(|l| l.id).collect();
    for (index, lane) in world.lanes.iter().enumerate() {
        let neighbours = |offset: isize| -> Vec<LaneNeighbor> {
            let list = match lane.role {
                LaneRole::Incoming { arm } => &world.arms[arm].incoming,
                LaneRole::Outgoing { arm } => &world.arms[arm].outgoing,
                LaneRole::Connector { .. } => return Vec::new(),
            };
            let Some(k) = list.iter().position(|&l| l == index) else { return Vec::new() };
            let Some(&other) = k.checked_add_signed(offset).and_then(|n| list.get(n)) else { return Vec::new() };
            let last = lane.path.points.len() as i64 - 1;
            let other_last = world.lanes[other].path.points.len() as i64 - 1;
            vec![LaneNeighbor {
                feature_id: world.lanes[other].id,
                self_start_index: 0,
                self_end_index: last,
                neighbor_start_index: 0,
                neighbor_end_index: other_last,
                boundaries: Vec::new(),
            }]
        };
        features.push(MapFeature {
            id: lane.id,
            kind: MapFeatureKind::Lane(Lane {
                speed_limit_mph: (lane.speed_limit * MPS_TO_MPH).round(),
                lane_type: if lane.bike { LaneType::BikeLane } else { LaneType::SurfaceStreet },
                interpolating: matches!(lane.role, LaneRole::Connector { .. }),
                polyline: lane.path.points.iter().map(|&p| frame.point(p)).collect(),
                entry_lanes: lane.entry.iter().map(|&l| ids[l]).collect(),
                exit_lanes: lane.exit.iter().map(|&l| ids[l]).collect(),
                // Lanes are numbered from the centre line out: the left neighbour is one nearer.
                left_neighbors: neighbours(-1),
                right_neighbors: neighbours(1),
                left_boundaries: Vec::new(),
                right_boundaries: Vec::new(),
            }),
        });
    }
    let mut next_id = ids.iter().max().copied().unwrap_or(0) + 1;
    let mut push = |kind: MapFeatureKind, features: &mut Vec<MapFeature>| {
        features.push(MapFeature { id: next_id, kind });
        next_id += 1;
    };
    for (line_type, path) in &world.lines {
        let polyline = path.points.iter().map(|&p| frame.point(p)).collect();
        push(
            MapFeatureKind::RoadLine(RoadLine { line_type: RoadLineType::from_wire(*line_type), polyline }),
            &mut features,
        );
    }
    for path in &world.edges {
        let polyline = path.points.iter().map(|&p| frame.point(p)).collect();
        push(MapFeatureKind::RoadEdge(RoadEdge { edge_type: RoadEdgeType::Boundary, polyline }), &mut features);
    }
    for (a, arm) in world.arms.iter().enumerate() {
        if let Some(c) = arm.crosswalk {
            push(MapFeatureKind::Crosswalk(c.iter().map(|&p| frame.point(p)).collect()), &mut features);
        }
        if let Some(b) = arm.speed_bump {
            push(MapFeatureKind::SpeedBump(b.iter().map(|&p| frame.point(p)).collect()), &mut features);
        }
        if matches!(arm.control, Control::Stop { .. }) {
            let lanes = world.incoming_lanes(a).map(|l| ids[l]).collect();
            let position = frame.point(arm.point(world::STOP_S, arm.half_left + 0.6));
            push(MapFeatureKind::StopSign(StopSign { lanes, position }), &mut features);
        }
    }
    features
}

fn signal_states(world: &World, frame: &Frame) -> Vec<DynamicMapState> {
    (0..RECORDED_STEPS)
        .map(|k| {
            let t = (sim::WARMUP_STEPS + k) as f64 * sim::DT;
            let lane_states = world
                .lanes
                .iter()
                .filter_map(|lane| {
                    let LaneRole::Connector { from, .. } = lane.role else { return None };
                    let state = match world.light(from, t)? {
                        Light::Go => SignalState::Go,
                        Light::Caution => SignalState::Caution,
                        Light::Stop => SignalState::Stop,
                    };
                    Some(TrafficSignalLaneState { lane: lane.id, state, stop_point: frame.point(lane.path.points[0]) })
                })
                .collect();
            DynamicMapState { lane_states }
        })
        .collect()
}

fn object_type(kind: Kind) -> ObjectType {
    match kind {
        Kind::Vehicle | Kind::Parked => ObjectType::Vehicle,
        Kind::Cyclist => ObjectType::Cyclist,
        Kind::Pedestrian => ObjectType::Pedestrian,
    }
}

/// How a constant-velocity guess from the current step would miss: final displacement error
/// and whether the agent turns or stops.
struct Motion {
    future_valid: usize,
    displacement: f64,
    cv_error: f64,
    turns: bool,
    stops: bool,
}

fn motion(samples: &[Option<Sample>]) -> Option<Motion> {
    let now = samples[CURRENT_STEP]?;
    let future: Vec<(usize, Sample)> =
        samples.iter().enumerate().skip(CURRENT_STEP + 1).filter_map(|(k, s)| s.map(|s| (k, s))).collect();
    let &(last_k, last) = future.last()?;
    let horizon = (last_k - CURRENT_STEP) as f64 / 10.0;
    let guess = [
        now.position[0] + now.speed * now.heading.cos() * horizon,
        now.position[1] + now.speed * now.heading.sin() * horizon,
    ];
    Some(Motion {
        future_valid: future.len(),
        displacement: dist(now.position, last.position),
        cv_error: dist(guess, last.position),
        turns: future.iter().any(|(_, s)| wrap(s.heading - now.heading).abs() > 0.5 && s.speed > 1.0),
        stops: now.speed > 2.0 && future.iter().any(|(_, s)| s.speed < 0.3),
    })
}

fn assign_tracks(scenario: &mut Scenario, traffic: &sim::Traffic, frame: &Frame, rng: &mut Rng) {
    let mut next_id = rng.int(1, 3000) as i64;
    let mut agent_of_track = Vec::new();
    for (a, agent) in traffic.agents.iter().enumerate() {
        if agent.samples.iter().all(Option::is_none) {
            continue;
        }
        let [length, width, height] = agent.size.map(|v| v as f32);
        // Perception noise: a few centimetres of position and a little heading jitter.
        let states = agent
            .samples
            .iter()
            .map(|sample| match sample {
                Some(s) => {
                    let heading = s.heading + rng.normal() * 0.005;
                    let velocity = dir(s.heading);
                    ObjectState {
                        center_x: s.position[0] + frame.origin[0] + rng.normal() * 0.02,
                        center_y: s.position[1] + frame.origin[1] + rng.normal() * 0.02,
                        center_z: frame.elevation + f64::from(height) / 2.0,
                        length,
                        width,
                        height,
                        heading: wrap(heading) as f32,
                        velocity_x: (velocity[0] * s.speed + rng.normal() * 0.03) as f32,
                        velocity_y: (velocity[1] * s.speed + rng.normal() * 0.03) as f32,
                        valid: true,
                    }
                }
                None => ObjectState {
                    center_x: -1.0,
                    center_y: -1.0,
                    center_z: -1.0,
                    length: -1.0,
                    width: -1.0,
                    height: -1.0,
                    heading: -1.0,
                    velocity_x: -1.0,
                    velocity_y: -1.0,
                    valid: false,
                },
            })
            .collect();
        scenario.tracks.push(Track { id: next_id, object_type: object_type(agent.kind), states });
        next_id += rng.int(1, 40) as i64;
        agent_of_track.push(a);
    }
    // The SDC: a moving vehicle seen at every step (the longest-seen vehicle if none is).
    let seen = |t: &Track| t.states.iter().filter(|s| s.valid).count();
    let sdc = (0..scenario.tracks.len())
        .filter(|&t| traffic.agents[agent_of_track[t]].kind == Kind::Vehicle)
        .max_by_key(|&t| {
            let moving = motion(&traffic.agents[agent_of_track[t]].samples).is_some_and(|m| m.displacement > 5.0);
            (seen(&scenario.tracks[t]), moving, rng.next_u64() % 1000)
        })
        .unwrap_or(0);
    scenario.sdc_track_index = sdc;
    // Occlusion: some other tracks drop out for a while.
    for (t, track) in scenario.tracks.iter_mut().enumerate() {
        if t != sdc && rng.chance(0.2) {
            let len = rng.int(2, 12);
            let start = rng.int(0, RECORDED_STEPS - len);
            for state in &mut track.states[start..start + len] {
                *state = ObjectState { valid: false, ..ObjectState::default() };
            }
        }
    }
    choose_tracks_to_predict(scenario, traffic, &agent_of_track, rng);
    choose_objects_of_interest(scenario, traffic, &agent_of_track);
}

/// Up to 8 tracks seen now and for most of the future, favouring the ones whose motion is
/// hard to guess, with pedestrians and cyclists included where there are any.
fn choose_tracks_to_predict(scenario: &mut Scenario, traffic: &sim::Traffic, agent_of_track: &[usize], rng: &mut Rng) {
    let mut candidates: Vec<(usize, f64, bool)> = Vec::new();
    for (t, track) in scenario.tracks.iter().enumerate() {
        let agent = &traffic.agents[agent_of_track[t]];
        if agent.kind == Kind::Parked || !track.states[CURRENT_STEP].valid {
            continue;
        }
        let Some(m) = motion(&agent.samples) else { continue };
        if m.future_valid < 60 {
            continue;
        }
        let hard = m.turns || m.stops || m.cv_error > 3.0;
        let vulnerable = agent.kind != Kind::Vehicle;
        let interest = m.cv_error + 0.2 * m.displacement + if vulnerable { 15.0 } else { 0.0 } + rng.range(0.0, 4.0);
        candidates.push((t, interest, hard));
    }
    candidates.sort_by(|a, b| b.1.total_cmp(&a.1));
    let count = candidates.len().min(rng.int(4, 8));
    scenario.tracks_to_predict = candidates[..count]
        .iter()
        .map(|&(track_index, _, hard)| RequiredPrediction {
            track_index,
            difficulty: if hard { Difficulty::Level2 } else { Difficulty::Level1 },
        })
        .collect();
}

/// The pair of tracks that interacted most after the current step (one yielded to the other).
fn choose_objects_of_interest(scenario: &mut Scenario, traffic: &sim::Traffic, agent_of_track: &[usize]) {
    let track_of = |agent: usize| agent_of_track.iter().position(|&a| a == agent);
    let best = traffic
        .interactions
        .iter()
        .filter_map(|&(a, b, steps)| Some((track_of(a)?, track_of(b)?, steps)))
        .filter(|&(a, b, _)| {
            scenario.tracks[a].states[CURRENT_STEP].valid && scenario.tracks[b].states[CURRENT_STEP].valid
        })
        .max_by_key(|&(a, b, steps)| (steps, std::cmp::Reverse((a, b))));
    if let Some((a, b, _)) = best {
        scenario.objects_of_interest = vec![scenario.tracks[a].id, scenario.tracks[b].id];
    }
}

/// `<dir>/<split>.tfrecord-<k>-of-<n>`, the way WOMD names its shards.
pub fn shard_path(dir: &Path, split: &str, shard: usize, shards: usize) -> PathBuf {
    dir.join(format!("{split}.tfrecord-{shard:05}-of-{shards:05}"))
}

/// The scenario indices shard `shard` of `shards` holds, for `scenarios` in all.
pub fn shard_range(scenarios: u64, shard: usize, shards: usize) -> Range<u64> {
    let per = scenarios / shards as u64;
    let extra = scenarios % shards as u64;
    let k = shard as u64;
    let start = k * per + k.min(extra);
    start..start + per + u64::from(k < extra)
}

/// Writes the scenarios `indices` of the set seeded with `seed` to one shard; returns bytes
/// written, or `None` when `stop` was set before the shard was complete. A file under the
/// shard's name is always whole (`whole_file`): a failed or stopped write leaves nothing.
pub fn write_shard(
    path: &Path,
    seed: u64,
    indices: Range<u64>,
    stop: Option<&AtomicBool>,
) -> Result<Option<u64>, FormatError> {
    let mut writer = RecordWriter::new(BufWriter::with_capacity(1 << 20, PartialFile::create(path)?), path);
    let mut bytes = 0;
    for index in indices {
        if stop.is_some_and(|s| s.load(Ordering::Relaxed)) {
            return Ok(None);
        }
        let record = encode_scenario(&generate(seed, index));
        bytes += record.len() as u64 + 16;
        writer.write(&record)?;
    }
    let file = writer.finish()?.into_inner().map_err(|e| FormatError::io(path, e.into_error()))?;
    file.commit()?;
    Ok(Some(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;
    use scenemotion_formats::{decode_scenario, womd::validate};

    #[test]
    fn same_seed_same_scenario_and_valid() {
        for index in 0..6 {
            let a = generate(7, index);
            validate(&a).expect("a valid scenario");
            assert_eq!(a, generate(7, index));
            assert_eq!(decode_scenario(&encode_scenario(&a)).unwrap(), a);
        }
        assert_ne!(generate(7, 0).scenario_id, generate(8, 0).scenario_id);
    }

    #[test]
    fn a_shard_appears_under_its_name_only_whole() {
        let dir = tempfile::tempdir().unwrap();
        let path = shard_path(dir.path(), "training", 0, 1);
        assert!(write_shard(&path, 3, 0..2, None).unwrap().is_some());
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, [path.file_name().unwrap()], "no partial file is left");
        let mut reader = scenemotion_formats::tfrecord::RecordReader::open(&path).unwrap();
        let mut records = Vec::new();
        while let Some(record) = reader.next() {
            records.push(record.unwrap().data.to_vec());
        }
        assert_eq!(records, [encode_scenario(&generate(3, 0)), encode_scenario(&generate(3, 1))]);

        let into_nothing = dir.path().join("missing-folder").join("x.tfrecord-00000-of-00001");
        assert!(write_shard(&into_nothing, 3, 0..1, None).is_err());
    }

    #[test]
    fn a_stopped_shard_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = shard_path(dir.path(), "training", 0, 1);
        assert_eq!(write_shard(&path, 3, 0..2, Some(&AtomicBool::new(true))).unwrap(), None);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "neither the shard nor its partial file");
    }

    #[test]
    fn shard_ranges_cover_every_index_once() {
        let ranges: Vec<_> = (0..3).map(|k| shard_range(10, k, 3)).collect();
        assert_eq!(ranges, vec![0..4, 4..7, 7..10]);
    }
}
