//! The generated set is worth learning from: varied maps, all the road furniture WOMD has,
//! signals that cycle, agents that turn and stop, so a constant-velocity guess is clearly wrong.

use std::collections::HashSet;

use scenemotion_formats::womd::validate;
use scenemotion_formats::{MapFeatureKind, ObjectType, Scenario, SignalState};
use scenemotion_synth::generate;

fn scenes() -> Vec<Scenario> {
    (0..40).map(|i| generate(11, i)).collect()
}

#[test]
fn scenes_are_valid_with_womd_shape_and_roles() {
    for s in scenes() {
        validate(&s).expect("valid");
        assert_eq!(s.num_steps(), 91);
        assert_eq!(s.current_time_index, 10);
        assert_eq!(s.dynamic_map_states.len(), 91);
        let sdc = &s.tracks[s.sdc_track_index];
        assert_eq!(sdc.object_type, ObjectType::Vehicle);
        assert!(sdc.states[10].valid, "{}: SDC seen now", s.scenario_id);
        assert!(!s.tracks_to_predict.is_empty() && s.tracks_to_predict.len() <= 8);
        let mut seen = HashSet::new();
        for r in &s.tracks_to_predict {
            assert!(seen.insert(r.track_index), "no track predicted twice");
            assert!(s.tracks[r.track_index].states[10].valid);
        }
        for id in &s.objects_of_interest {
            assert!(s.track_index_by_id(*id).is_some());
        }
        let ids: HashSet<i64> = s.tracks.iter().map(|t| t.id).collect();
        assert_eq!(ids.len(), s.tracks.len(), "track ids are unique");
        let feature_ids: HashSet<i64> = s.map_features.iter().map(|f| f.id).collect();
        assert_eq!(feature_ids.len(), s.map_features.len(), "feature ids are unique");
    }
}

#[test]
fn the_set_has_every_kind_of_map_feature_agent_and_signal_state() {
    let scenes = scenes();
    let mut kinds = HashSet::new();
    let mut signal_states = HashSet::new();
    let mut types = HashSet::new();
    let mut linked_lanes = 0;
    for s in &scenes {
        for f in &s.map_features {
            kinds.insert(f.kind.name());
            if let MapFeatureKind::Lane(lane) = &f.kind
                && !lane.entry_lanes.is_empty()
                && !lane.exit_lanes.is_empty()
            {
                linked_lanes += 1;
            }
        }
        for d in &s.dynamic_map_states {
            signal_states.extend(d.lane_states.iter().map(|l| l.state));
        }
        types.extend(s.tracks.iter().map(|t| t.object_type));
    }
    for kind in ["lane", "road_line", "road_edge", "crosswalk", "speed_bump", "stop_sign"] {
        assert!(kinds.contains(kind), "some scene has a {kind}");
    }
    assert!(linked_lanes > 100, "junction connectors link lanes");
    for state in [SignalState::Go, SignalState::Caution, SignalState::Stop] {
        assert!(signal_states.contains(&state), "signals show {state:?}");
    }
    for t in [ObjectType::Vehicle, ObjectType::Pedestrian, ObjectType::Cyclist] {
        assert!(types.contains(&t), "some scene has a {t:?}");
    }
    let with_pair = scenes.iter().filter(|s| s.objects_of_interest.len() == 2).count();
    assert!(with_pair * 2 >= scenes.len(), "most scenes have an interacting pair ({with_pair} of {})", scenes.len());
}

#[test]
fn constant_velocity_is_clearly_wrong_on_the_agents_to_predict() {
    let (mut errors, mut turning_or_stopping, mut agents) = (Vec::new(), 0, 0);
    for s in scenes() {
        for r in &s.tracks_to_predict {
            let t = &s.tracks[r.track_index];
            let now = t.states[10];
            let last = t.states.iter().rposition(|x| x.valid).expect("valid now");
            let end = t.states[last];
            let h = (last - 10) as f64 / 10.0;
            let gx = now.center_x + f64::from(now.velocity_x) * h;
            let gy = now.center_y + f64::from(now.velocity_y) * h;
            errors.push((gx - end.center_x).hypot(gy - end.center_y));
            let speed_now = f64::from(now.velocity_x).hypot(f64::from(now.velocity_y));
            let turns = t.states[11..]
                .iter()
                .filter(|x| x.valid)
                .any(|x| (f64::from(x.heading - now.heading).sin().abs()) > 0.5);
            let stops = speed_now > 2.0
                && t.states[11..]
                    .iter()
                    .filter(|x| x.valid)
                    .any(|x| f64::from(x.velocity_x).hypot(f64::from(x.velocity_y)) < 0.5);
            turning_or_stopping += usize::from(turns || stops);
            agents += 1;
        }
    }
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    assert!(median > 5.0, "median constant-velocity final error {median:.1} m");
    assert!(turning_or_stopping * 3 >= agents, "{turning_or_stopping} of {agents} turn or stop");
}
