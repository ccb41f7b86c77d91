//! Views built from small constructed scenes with known answers, and from the real samples.

use std::f64::consts::FRAC_PI_2;

use scenemotion_formats::*;
use scenemotion_samples::layout::{AGENT_FEATURES, GEO_FEATURES};
use scenemotion_samples::*;
use scenemotion_testkit::{av2_sample, shared_data, womd_sample};

const STEPS: usize = 91;

fn state(x: f64, y: f64, heading: f64, speed: f64) -> ObjectState {
    ObjectState {
        center_x: x,
        center_y: y,
        center_z: 0.0,
        length: 4.5,
        width: 2.0,
        height: 1.6,
        heading: heading as f32,
        velocity_x: (speed * heading.cos()) as f32,
        velocity_y: (speed * heading.sin()) as f32,
        valid: true,
    }
}

/// A track moving at constant velocity from (x, y) along `heading`.
fn track(id: i64, x: f64, y: f64, heading: f64, speed: f64) -> Track {
    let states = (0..STEPS)
        .map(|k| {
            let t = (k as f64 - 10.0) * 0.1;
            state(x + speed * t * heading.cos(), y + speed * t * heading.sin(), heading, speed)
        })
        .collect();
    Track { id, object_type: ObjectType::Vehicle, states }
}

fn scene(tracks: Vec<Track>) -> Scenario {
    Scenario {
        scenario_id: "constructed".into(),
        timestamps_seconds: (0..STEPS).map(|k| k as f64 / 10.0).collect(),
        current_time_index: 10,
        sdc_track_index: 0,
        tracks,
        dynamic_map_states: vec![DynamicMapState::default(); STEPS],
        ..Scenario::default()
    }
}

fn build(s: &Scenario, ranking: Ranking) -> AlignedBytes {
    let layout = Layout::new(Dims::WOMD, 1);
    let mut bytes = AlignedBytes::zeroed(layout.total_bytes);
    let scenarios = std::slice::from_ref(s);
    let mut source = MemoryScenes { scenarios, dims: Dims::WOMD, ranking };
    let report = collate(bytes.as_mut_slice(), Dims::WOMD, &mut source, &[(0, 0)], None, 0, 0).unwrap();
    assert_eq!(report, BuildReport { built: 1, skipped: 0 });
    bytes
}

#[test]
fn a_known_agent_at_a_known_pose_gives_known_local_features() {
    // Focal heading north at (100, 50); another 10 m ahead of it, heading east at 5 m/s.
    let mut other = track(2, 100.0, 60.0, 0.0, 5.0);
    other.object_type = ObjectType::Cyclist;
    let s = scene(vec![track(1, 100.0, 50.0, FRAC_PI_2, 0.0), other]);
    let bytes = build(&s, Ranking::Training);
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    let view = 0; // the SDC ranks first
    let focal = &b.f32s(Array::FocalCont).unwrap()[..11 * AGENT_FEATURES];
    let now = &focal[10 * AGENT_FEATURES..];
    assert!(now[0].abs() < 1e-5 && now[1].abs() < 1e-5, "the focal agent is at the origin now");
    assert!((now[2] - 1.0).abs() < 1e-6 && now[3].abs() < 1e-6, "and heads along +x");
    assert_eq!(&now[9..12], &[4.5, 2.0, 1.6]);
    let other_now = &b.f32s(Array::OtherCont).unwrap()[10 * AGENT_FEATURES..11 * AGENT_FEATURES];
    assert!((other_now[0] - 10.0).abs() < 1e-4 && other_now[1].abs() < 1e-4, "10 m ahead: {other_now:?}");
    // East is to the right of north: local heading -90 degrees, velocity (0, -5).
    assert!(other_now[2].abs() < 1e-6 && (other_now[3] + 1.0).abs() < 1e-6);
    assert!(other_now[4].abs() < 1e-4 && (other_now[5] + 5.0).abs() < 1e-4);
    assert!((other_now[6] - 5.0).abs() < 1e-4, "signed speed");
    assert_eq!(b.u8s(Array::OtherType)[0], 2, "cyclist");
    assert_eq!(b.u8s(Array::OtherType)[1], 3, "empty slots have no type");
    assert_eq!(&b.u8s(Array::OtherMask)[..11], &[1; 11]);
    assert_eq!(b.u8s(Array::OtherMask)[11], 0);
    // Scene frame = the SDC's pose: the focal view sits at its origin.
    assert_eq!(&b.f32s(Array::RefPos).unwrap()[..2], &[0.0, 0.0]);
    assert_eq!(&b.f32s(Array::RefRot).unwrap()[..4], &[1.0, -0.0, 0.0, 1.0]);
    assert_eq!(b.u8s(Array::ViewValid)[view], 1);
    assert_eq!(b.u8s(Array::ViewValid)[1], 1);
    assert_eq!(&b.u8s(Array::ViewValid)[2..8], &[0; 6], "two agents, six padded views");
    // Targets: the focal agent moves nowhere; the other agent's view sees its own future along +x.
    let target = &b.f32s(Array::Target).unwrap()[160..320];
    assert!((target[158] - 40.0).abs() < 1e-3 && target[159].abs() < 1e-3, "8 s at 5 m/s: {}", target[158]);
}

#[test]
fn context_agents_are_the_48_nearest_seen_now() {
    let mut tracks = vec![track(1, 0.0, 0.0, 0.0, 0.0)];
    for i in 0..60 {
        // Distances 3, 4, ... in shuffled order.
        let d = 3.0 + ((i * 37) % 60) as f64;
        tracks.push(track(100 + i as i64, d, 0.0, 0.0, 0.0));
    }
    // One very near agent that is not seen now is not a context agent.
    let mut hidden = track(999, 1.0, 0.0, 0.0, 0.0);
    hidden.states[10].valid = false;
    tracks.push(hidden);
    let s = scene(tracks);
    let bytes = build(&s, Ranking::Training);
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    let others = b.f32s(Array::OtherCont).unwrap();
    let xs: Vec<f32> = (0..48).map(|slot| others[(slot * 11 + 10) * AGENT_FEATURES]).collect();
    let expected: Vec<f32> = (0..48).map(|k| 3.0 + k as f32).collect();
    assert_eq!(xs, expected);
}

#[test]
fn masks_follow_validity_and_the_focal_agent_being_seen_now() {
    let mut focal = track(1, 0.0, 0.0, 0.0, 10.0);
    focal.states[3].valid = false;
    let mut other = track(2, 5.0, 5.0, 0.0, 0.0);
    other.states[7].valid = false;
    let mut unseen = track(3, 8.0, 0.0, 0.0, 0.0);
    unseen.states[10].valid = false;
    let s = scene(vec![focal, other, unseen]);
    let bytes = build(&s, Ranking::Training);
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    let fm = &b.u8s(Array::FocalMask)[..11];
    assert_eq!(fm[3], 0);
    assert_eq!(fm.iter().map(|&m| m as usize).sum::<usize>(), 10);
    assert_eq!(b.u8s(Array::OtherMask)[7], 0);
    // Track 3 fills a slot but is not seen now. As in the reference, it has a valid view
    // (its history is seen) whose focal steps are not ANDed with "seen now", but it sees no
    // context.
    let view = 2;
    assert_eq!(b.u8s(Array::ViewValid)[view], 1);
    assert_eq!(&b.u8s(Array::FocalMask)[view * 11..(view + 1) * 11], &[1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0]);
    assert!(b.u8s(Array::OtherMask)[view * 48 * 11..(view + 1) * 48 * 11].iter().all(|&m| m == 0));
    assert!(b.u8s(Array::LightMask)[view * 11 * 24..(view + 1) * 11 * 24].iter().all(|&m| m == 0));
    assert!(b.u8s(Array::MapMask)[view * 128 * 20..(view + 1) * 128 * 20].iter().all(|&m| m == 0));
}

#[test]
fn an_agent_not_seen_now_has_the_scene_frame_as_its_own() {
    // The SDC at (100, 50) heading north; track 2 was seen until step 9 at x = 120, moving east.
    let mut gone = track(2, 120.0, 50.0, 0.0, 2.0);
    gone.states[10].valid = false;
    let s = scene(vec![track(1, 100.0, 50.0, FRAC_PI_2, 0.0), gone]);
    let bytes = build(&s, Ranking::Training);
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    let view = 1;
    assert_eq!(b.i64s(Array::TrackId).unwrap()[view], 2);
    // The reference's zero-filled current state: position 0, the identity rotation.
    assert_eq!(&b.f32s(Array::RefPos).unwrap()[2 * view..2 * view + 2], &[0.0, 0.0]);
    assert_eq!(&b.f32s(Array::RefRot).unwrap()[4 * view..4 * view + 4], &[1.0, -0.0, 0.0, 1.0]);
    assert_eq!(&b.f64s(Array::WorldPose).unwrap()[3 * view..3 * view + 3], &[100.0, 50.0, f64::from(FRAC_PI_2 as f32)]);
    // Its features are in the scene frame: at step 9, 20 - 0.2 m east of the SDC is -y there.
    let step9 = &b.f32s(Array::FocalCont).unwrap()[(view * 11 + 9) * AGENT_FEATURES..(view * 11 + 10) * AGENT_FEATURES];
    assert!(step9[0].abs() < 1e-4 && (step9[1] + 19.8).abs() < 1e-4, "{step9:?}");
    assert!(step9[2].abs() < 1e-6 && (step9[3] + 1.0).abs() < 1e-6, "heading east is -90 degrees there");
    let target = &b.f32s(Array::Target).unwrap()[view * 160..view * 160 + 2];
    assert!(target[0].abs() < 1e-4 && (target[1] + 20.2).abs() < 1e-4, "{target:?}");
}

#[test]
fn padding_views_are_zero_filled_agents_without_roles() {
    // Track 2 is a track to predict that is never seen in the history: no view of it.
    let mut future_only = track(2, 10.0, 0.0, 0.0, 1.0);
    for state in &mut future_only.states[..11] {
        state.valid = false;
    }
    let mut s = scene(vec![track(1, 0.0, 0.0, 0.0, 1.0), future_only]);
    s.tracks_to_predict = vec![RequiredPrediction { track_index: 1, difficulty: Difficulty::None }];
    s.objects_of_interest = vec![2];
    let bytes = build(&s, Ranking::Evaluation);
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    let roles = b.u8s(Array::Roles);
    let rot = b.f32s(Array::RefRot).unwrap();
    // The track to predict ranks first, the SDC second; neither role reaches the padding.
    assert_eq!(&b.u8s(Array::ViewValid)[..2], &[0, 1]);
    assert_eq!(&roles[3..6], &[1, 0, 0]);
    for view in (0..8).filter(|&v| v != 1) {
        assert_eq!(b.u8s(Array::ViewValid)[view], 0);
        assert_eq!(&roles[3 * view..3 * view + 3], &[0, 0, 0], "view {view}: padding has no role");
        assert_eq!(&rot[4 * view..4 * view + 4], &[1.0, 0.0, 0.0, 1.0], "view {view}: the identity rotation");
        assert_eq!(b.u8s(Array::FocalType)[view], 3);
    }
}

#[test]
fn augmentation_moves_a_view_in_the_scene_frame_with_the_frame() {
    let mut gone = track(2, 30.0, 5.0, 0.3, 4.0);
    gone.states[10].valid = false;
    let s = scene(vec![track(1, 0.0, 0.0, 0.0, 1.0), gone]);
    let plain = build(&s, Ranking::Training);
    let dims = Dims::WOMD;
    let mut moved = AlignedBytes::zeroed(Layout::new(dims, 1).total_bytes);
    let mut source = MemoryScenes { scenarios: std::slice::from_ref(&s), dims, ranking: Ranking::Training };
    let no_dropout = Augmentation { dropout: 0.0, ..Augmentation::PAPER };
    collate(moved.as_mut_slice(), dims, &mut source, &[(3, 0)], Some((&no_dropout, 11)), 2, 0).unwrap();
    let (plain, moved) = (BatchRef::parse(plain.as_slice()).unwrap(), BatchRef::parse(moved.as_slice()).unwrap());
    // The SDC's view gives the new frame: its old origin now sits at p0 with heading a.
    let pos = moved.f32s(Array::RefPos).unwrap();
    let rot = moved.f32s(Array::RefRot).unwrap();
    let (p0, a) = ([f64::from(pos[0]), f64::from(pos[1])], f64::from(rot[2]).atan2(f64::from(rot[0])));
    assert!(p0[0].hypot(p0[1]) > 1e-3, "the frame moved");
    let to_new = |x: f32, y: f32| {
        let (x, y) = (f64::from(x), f64::from(y));
        [a.cos() * x - a.sin() * y + p0[0], a.sin() * x + a.cos() * y + p0[1]]
    };
    let view = 1;
    assert_eq!(&pos[2 * view..2 * view + 2], &[0.0, 0.0], "the view stays at the frame's origin");
    let (before, after) = (plain.f32s(Array::FocalCont).unwrap(), moved.f32s(Array::FocalCont).unwrap());
    for step in 0..10 {
        let row = (view * 11 + step) * AGENT_FEATURES;
        let expected = to_new(before[row], before[row + 1]);
        assert!(
            (f64::from(after[row]) - expected[0]).abs() < 1e-3
                && (f64::from(after[row + 1]) - expected[1]).abs() < 1e-3
        );
        let heading = f64::from(after[row + 3]).atan2(f64::from(after[row + 2]));
        let old = f64::from(before[row + 3]).atan2(f64::from(before[row + 2]));
        assert!(
            ((heading - old - a + 3.0 * std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI)
                .abs()
                < 1e-5
        );
        assert_eq!(after[row + 6], before[row + 6], "speed does not change");
    }
    let (t0, t1) = (plain.f32s(Array::Target).unwrap(), moved.f32s(Array::Target).unwrap());
    let expected = to_new(t0[view * 160], t0[view * 160 + 1]);
    assert!((f64::from(t1[view * 160]) - expected[0]).abs() < 1e-3);
}

#[test]
fn a_view_whose_history_is_all_dropped_becomes_padding() {
    // Track 2 is seen only at step 0 and not now: certain dropout leaves it nothing.
    let mut brief = track(2, 30.0, 5.0, 0.3, 4.0);
    for state in &mut brief.states[1..11] {
        state.valid = false;
    }
    let s = scene(vec![track(1, 0.0, 0.0, 0.0, 1.0), brief]);
    let dims = Dims::WOMD;
    let mut bytes = AlignedBytes::zeroed(Layout::new(dims, 1).total_bytes);
    let mut source = MemoryScenes { scenarios: std::slice::from_ref(&s), dims, ranking: Ranking::Training };
    let all_dropped = Augmentation { dropout: 1.0, ..Augmentation::PAPER };
    collate(bytes.as_mut_slice(), dims, &mut source, &[(0, 0)], Some((&all_dropped, 1)), 0, 0).unwrap();
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    assert_eq!(&b.u8s(Array::ViewValid)[..2], &[1, 0], "the SDC keeps its current step");
}

#[test]
fn dropout_drops_about_p_of_history_tokens_and_never_the_current_focal_step() {
    let tracks: Vec<Track> = (0..49).map(|i| track(i, (i * 3) as f64, 0.0, 0.0, 1.0)).collect();
    let s = scene(tracks);
    let dims = Dims::WOMD;
    let scenes = 8;
    let layout = Layout::new(dims, scenes);
    let mut bytes = AlignedBytes::zeroed(layout.total_bytes);
    let scenarios = vec![s; scenes];
    let mut source = MemoryScenes { scenarios: &scenarios, dims, ranking: Ranking::Training };
    let picks: Vec<(u64, usize)> = (0..scenes).map(|k| (k as u64, k)).collect();
    collate(bytes.as_mut_slice(), dims, &mut source, &picks, Some((&Augmentation::PAPER, 7)), 3, 0).unwrap();
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    let other = b.u8s(Array::OtherMask);
    let kept = other.iter().filter(|&&m| m == 1).count() as f64;
    let rate = 1.0 - kept / other.len() as f64;
    assert!((rate - 0.15).abs() < 0.01, "drop rate {rate}");
    let focal = b.u8s(Array::FocalMask);
    for view in 0..scenes * dims.views {
        assert_eq!(focal[view * 11 + 10], 1, "the current focal step stays");
    }
    // The scene frame moves by at most 50 m and the rotation stays a rotation.
    let pos = b.f32s(Array::RefPos).unwrap();
    let rot = b.f32s(Array::RefRot).unwrap();
    for scene in 0..scenes {
        let sdc = scene * dims.views;
        assert!(pos[2 * sdc].hypot(pos[2 * sdc + 1]) <= 50.0 + 1e-3);
        let r = &rot[4 * sdc..4 * sdc + 4];
        assert!((r[0] * r[0] + r[2] * r[2] - 1.0).abs() < 1e-5 && r[0] == r[3] && r[1] == -r[2]);
    }
    // Same seed, epoch and position: the same batch.
    let mut again = AlignedBytes::zeroed(layout.total_bytes);
    collate(again.as_mut_slice(), dims, &mut source, &picks, Some((&Augmentation::PAPER, 7)), 3, 0).unwrap();
    assert_eq!(again, bytes);
}

#[test]
fn geometric_features_of_a_segment_passing_beside_the_agent() {
    // From (-1, 2) to (1, 2): the closest point is (0, 2).
    let f = views::geometric([-1.0, 2.0], [2.0, 0.0]);
    assert_eq!(f, [2.0, 0.0, 1.0, 1.0, 0.0, 2.0, 1.0]);
    assert_eq!(f.len(), GEO_FEATURES);
}

#[test]
fn the_real_womd_scenario_gives_views_whose_targets_match_its_tracks() {
    let Some(data) = shared_data("the_real_womd_scenario_gives_views_whose_targets_match_its_tracks") else { return };
    let path = womd_sample(&data);
    let (_, s) = ScenarioReader::open(&path).unwrap().next().unwrap().unwrap();
    let bytes = build(&s, Ranking::Evaluation);
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    assert_eq!(b.scenario_id(0), "637f20cafde22ff8");
    let ids = b.i64s(Array::TrackId).unwrap();
    // Evaluation ranking puts the three tracks to predict first.
    let mut first: Vec<i64> = ids[..3].to_vec();
    first.sort();
    assert_eq!(first, vec![1675, 1676, 2320]);
    assert!(b.u8s(Array::ViewValid).iter().all(|&v| v == 1), "83 tracks fill all 8 views");
    let roles = b.u8s(Array::Roles);
    assert!((0..3).all(|v| roles[3 * v + 2] == 1));
    let poses = b.f64s(Array::WorldPose).unwrap();
    let targets = b.f32s(Array::Target).unwrap();
    let target_mask = b.u8s(Array::TargetMask);
    for view in 0..8 {
        let track = s.tracks.iter().find(|t| t.id == ids[view]).unwrap();
        let (x, y, yaw) = (poses[3 * view], poses[3 * view + 1], poses[3 * view + 2]);
        assert_eq!((x, y), (track.states[10].center_x, track.states[10].center_y));
        for f in 0..80 {
            let state = track.states[11 + f];
            assert_eq!(target_mask[view * 80 + f], u8::from(state.valid));
            if state.valid {
                let (lx, ly) = (f64::from(targets[(view * 80 + f) * 2]), f64::from(targets[(view * 80 + f) * 2 + 1]));
                let wx = x + lx * yaw.cos() - ly * yaw.sin();
                let wy = y + lx * yaw.sin() + ly * yaw.cos();
                assert!((wx - state.center_x).abs() < 2e-3 && (wy - state.center_y).abs() < 2e-3);
            }
        }
    }
    // Map: all 128 polylines are used, each with at most 20 nodes and more than 3.
    let mask = b.u8s(Array::MapMask);
    for p in 0..128 {
        let n: usize = mask[p * 20..(p + 1) * 20].iter().map(|&m| m as usize).sum();
        assert!((4..=20).contains(&n), "polyline {p} has {n} nodes");
    }
    let classes = b.u8s(Array::MapClass);
    assert!(classes.contains(&2), "stop-sign lanes are classed as such");
    assert!(classes.contains(&10), "crosswalks");
    let light_mask = b.u8s(Array::LightMask);
    assert!(light_mask[..11 * 24].contains(&1), "traffic lights near the first agent");
    let node_geo = &b.f32s(Array::MapCont).unwrap()[..GEO_FEATURES];
    assert!((node_geo[5] - 1.0).abs() < 0.3, "nodes are about 1 m apart: {}", node_geo[5]);
}

#[test]
fn the_real_av2_scenario_gives_views_with_a_60_step_horizon() {
    let Some(data) = shared_data("the_real_av2_scenario_gives_views_with_a_60_step_horizon") else { return };
    let dir = av2_sample(&data);
    let a = av2::read_scenario_dir(&dir).unwrap();
    let dims = dims_for(a.scenario.dataset);
    assert_eq!(dims.future, 60);
    let layout = Layout::new(dims, 1);
    let mut bytes = AlignedBytes::zeroed(layout.total_bytes);
    let mut source = MemoryScenes { scenarios: std::slice::from_ref(&a.scenario), dims, ranking: Ranking::Evaluation };
    collate(bytes.as_mut_slice(), dims, &mut source, &[(0, 0)], None, 0, 0).unwrap();
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    let focal = a.scenario.tracks[a.track_names.iter().position(|n| *n == a.focal_track_id).unwrap()].id;
    assert!(b.i64s(Array::TrackId).unwrap()[..2].contains(&focal));
    let mask = b.u8s(Array::TargetMask);
    let view = b.i64s(Array::TrackId).unwrap().iter().position(|&id| id == focal).unwrap();
    assert!(mask[view * 60..(view + 1) * 60].iter().all(|&m| m == 1), "the focal track is seen for all 60 steps");
}

#[test]
fn a_batch_header_round_trips_and_rejects_damage() {
    let mut empty = scene(vec![track(2, 0.0, 0.0, 0.0, 1.0)]);
    empty.scenario_id = "broken".into();
    empty.tracks[0].states[10].valid = false;
    let scenarios = [scene(vec![track(1, 0.0, 0.0, 0.0, 1.0)]), empty];
    let layout = Layout::new(Dims::WOMD, 2);
    let mut bytes = AlignedBytes::zeroed(layout.total_bytes);
    let mut source = MemoryScenes { scenarios: &scenarios, dims: Dims::WOMD, ranking: Ranking::Training };
    let report = collate(bytes.as_mut_slice(), Dims::WOMD, &mut source, &[(40, 0), (41, 1)], None, 5, 9).unwrap();
    assert_eq!(report, BuildReport { built: 1, skipped: 1 });
    let b = BatchRef::parse(bytes.as_slice()).unwrap();
    assert_eq!((b.epoch, b.batch_index, b.scenes), (5, 9, 2));
    assert_eq!(b.u64s(Array::ScenePosition).unwrap(), &[40, 41]);
    assert_eq!(b.u8s(Array::SceneStatus), &[0, 1]);
    assert_eq!(b.scenario_id(1), "broken");
    let mut bad = bytes.clone();
    bad.as_mut_slice()[0] = b'X';
    assert!(matches!(BatchRef::parse(bad.as_slice()), Err(LayoutError::BadMagic)));
    assert!(matches!(BatchRef::parse(&bytes.as_slice()[..1000]), Err(LayoutError::Truncated { .. })));
    // A header of no scenes, or of scenes without views, whatever the rest says.
    for field in [16, 20] {
        let mut empty = bytes.clone();
        empty.as_mut_slice()[field..field + 4].copy_from_slice(&0u32.to_le_bytes());
        let error = BatchRef::parse(empty.as_slice()).err().map(|e| e.to_string());
        assert!(error.as_deref().is_some_and(|e| e.contains("0 scenes") || e.contains("0 views")), "{error:?}");
    }
}

#[test]
fn scenes_read_back_from_the_cache_give_the_same_batch() {
    let scenarios: Vec<Scenario> = (0..5).map(|i| scenemotion_synth::generate(3, i)).collect();
    let dims = Dims::WOMD;
    let picks: Vec<(u64, usize)> = (0..5).map(|k| (k as u64, k)).collect();
    let layout = Layout::new(dims, 5);
    let mut built = AlignedBytes::zeroed(layout.total_bytes);
    let mut memory = MemoryScenes { scenarios: &scenarios, dims, ranking: Ranking::Training };
    collate(built.as_mut_slice(), dims, &mut memory, &picks, None, 0, 0).unwrap();

    let dir = tempfile::tempdir().unwrap();
    cache::write_shard(&dir.path().join("samples-00000.arrow"), &BatchRef::parse(built.as_slice()).unwrap()).unwrap();
    let shards = [cache::ShardInfo { file: "samples-00000.arrow".into(), scenes: 5 }];
    cache::write_manifest(dir.path(), &dims, Ranking::Training, &shards).unwrap();
    let mut cache = cache::SampleCache::open(dir.path()).unwrap();
    assert_eq!((cache.len(), cache.dims, cache.ranking), (5, dims, Ranking::Training));

    // Training batches from either source, augmented, in a shuffled order: identical bytes.
    let order = [(10, 3), (11, 0), (12, 4)];
    let small = Layout::new(dims, 3);
    let (mut a, mut b) = (AlignedBytes::zeroed(small.total_bytes), AlignedBytes::zeroed(small.total_bytes));
    collate(a.as_mut_slice(), dims, &mut memory, &order, Some((&Augmentation::PAPER, 1)), 2, 7).unwrap();
    collate(b.as_mut_slice(), dims, &mut cache, &order, Some((&Augmentation::PAPER, 1)), 2, 7).unwrap();
    assert!(a == b, "cache and raw scenarios give the same batch");
}
