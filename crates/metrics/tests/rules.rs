//! The metric rules case by case, on constructed scenarios with known answers.

use scenemotion_formats::{ObjectState, ObjectType, Scenario, Track};
use scenemotion_metrics::{
    Accumulator, Classification, GroupPrediction, JointMode, MetricsConfig, PREDICTION_STEPS, ScenarioTruth,
    StepConfig, TrackTruth, TrajectoryType, evaluate, speed_scale, track_step, trajectory_type,
};

/// A track driving along +x at `speed` m/s from `(x0, y0)`, valid at every step.
fn straight(id: i64, object_type: ObjectType, x0: f64, y0: f64, speed: f32) -> Track {
    let states = (0..91)
        .map(|t| ObjectState {
            center_x: x0 + f64::from(speed) * (t as f64 - 10.0) * 0.1,
            center_y: y0,
            length: 4.5,
            width: 2.0,
            height: 1.5,
            heading: 0.0,
            velocity_x: speed,
            valid: true,
            ..Default::default()
        })
        .collect();
    Track { id, object_type, states }
}

fn scenario(tracks: Vec<Track>) -> Scenario {
    Scenario { scenario_id: "s".into(), tracks, current_time_index: 10, ..Default::default() }
}

/// The ground truth of track `t` at the 16 prediction points, shifted by (dx, dy).
fn truth_shifted(track: &Track, dx: f32, dy: f32) -> [[f32; 2]; PREDICTION_STEPS] {
    std::array::from_fn(|p| {
        let s = &track.states[track_step(p)];
        [s.center_x as f32 + dx, s.center_y as f32 + dy]
    })
}

fn group(tracks: Vec<usize>, modes: Vec<(f32, Vec<[[f32; 2]; PREDICTION_STEPS]>)>) -> GroupPrediction {
    GroupPrediction {
        scenario: 0,
        tracks,
        modes: modes.into_iter().map(|(confidence, trajectories)| JointMode { confidence, trajectories }).collect(),
    }
}

#[test]
fn a_perfect_prediction_scores_perfectly_and_empty_breakdowns_are_minus_one() {
    let s = scenario(vec![straight(1, ObjectType::Vehicle, 0.0, 0.0, 10.0)]);
    let exact = truth_shifted(&s.tracks[0], 0.0, 0.0);
    let report = evaluate(&[s], &[group(vec![0], vec![(1.0, vec![exact])])]);
    for m in [5, 9, 15] {
        let r = report[&format!("TYPE_VEHICLE_{m}")];
        assert_eq!((r.min_ade, r.min_fde, r.miss_rate, r.overlap_rate), (0.0, 0.0, 0.0, 0.0), "step {m}");
        assert_eq!((r.mean_average_precision, r.soft_mean_average_precision), (1.0, 1.0));
    }
    assert_eq!(report["TYPE_PEDESTRIAN_5"].min_ade, -1.0);
    assert_eq!(report["TYPE_CYCLIST"].mean_average_precision, -1.0);
    assert_eq!(report["ALL"].min_ade, 0.0, "the average skips empty cells");
}

#[test]
fn two_accumulators_merged_report_what_one_accumulator_of_both_shares_reports() {
    // Four scenarios of a vehicle and a pedestrian, predicted 0.5 to 8 m off, so that every
    // breakdown of both types has misses, hits and mAP candidates.
    let shares: Vec<(ScenarioTruth, Vec<GroupPrediction>)> = (0..4)
        .map(|i| {
            let s = scenario(vec![
                straight(1, ObjectType::Vehicle, 0.0, 0.0, 10.0),
                straight(2, ObjectType::Pedestrian, 0.0, 20.0, 1.5),
            ]);
            let off = 0.5 + 2.5 * i as f32;
            let groups = (0..2)
                .map(|t| {
                    let modes = vec![
                        (0.6, vec![truth_shifted(&s.tracks[t], 0.0, off)]),
                        (0.4, vec![truth_shifted(&s.tracks[t], off, 0.0)]),
                    ];
                    group(vec![t], modes)
                })
                .collect();
            (ScenarioTruth::of(&s), groups)
        })
        .collect();
    let mut one = Accumulator::new();
    let mut ranks = [Accumulator::new(), Accumulator::new()];
    for (i, (truth, groups)) in shares.iter().enumerate() {
        one.add(truth, groups);
        ranks[i % 2].add(truth, groups);
    }
    // Merged in memory, and through the bytes another rank would send.
    let mut sent = Accumulator::new();
    sent.merge_bytes(&ranks[0].to_bytes()).unwrap();
    sent.merge_bytes(&ranks[1].to_bytes()).unwrap();
    let bytes = ranks[1].to_bytes();
    let [mut merged, other] = ranks;
    merged.merge(&other);
    assert_eq!(merged.groups(), one.groups());
    assert_eq!(sent.groups(), one.groups());
    assert_eq!(sent.to_bytes(), merged.to_bytes(), "the same state either way");
    // Bytes cut short, or of another config, are refused and change nothing.
    let before = sent.to_bytes();
    assert!(sent.merge_bytes(&bytes[..bytes.len() - 3]).unwrap_err().to_string().contains("ended at byte"));
    let mut other_steps = Accumulator::with_config(MetricsConfig {
        steps: MetricsConfig::default().steps[..1].to_vec(),
        ..MetricsConfig::default()
    });
    assert!(other_steps.merge_bytes(&bytes).unwrap_err().to_string().contains("another kind or config"));
    assert_eq!(sent.to_bytes(), before);
    let (a, b) = (one.report(), merged.report());
    for (name, x) in &a {
        let y = b[name];
        let pairs = [
            (x.min_ade, y.min_ade),
            (x.min_fde, y.min_fde),
            (x.miss_rate, y.miss_rate),
            (x.overlap_rate, y.overlap_rate),
            (x.mean_average_precision, y.mean_average_precision),
            (x.soft_mean_average_precision, y.soft_mean_average_precision),
        ];
        for (p, q) in pairs {
            assert!((p - q).abs() < 1e-12, "{name}: {x:?} against {y:?}");
        }
    }
    assert!(a["TYPE_VEHICLE_15"].miss_rate > 0.0 && a["TYPE_VEHICLE_15"].miss_rate < 1.0, "{:?}", a["TYPE_VEHICLE_15"]);
}

#[test]
fn min_ade_takes_the_best_of_the_first_six_in_the_order_given() {
    let s = scenario(vec![straight(1, ObjectType::Vehicle, 0.0, 0.0, 10.0)]);
    let t = &s.tracks[0];
    // Modes 1 m, 3 m and (seventh, ignored) 0 m off to the side; confidences do not matter.
    let mut modes: Vec<(f32, Vec<_>)> =
        vec![(0.9, vec![truth_shifted(t, 0.0, 3.0)]), (0.1, vec![truth_shifted(t, 0.0, 1.0)])];
    modes.extend((0..4).map(|_| (0.0, vec![truth_shifted(t, 0.0, 5.0)])));
    modes.push((1.0, vec![truth_shifted(t, 0.0, 0.0)]));
    let report = evaluate(std::slice::from_ref(&s), &[group(vec![0], modes)]);
    let r = report["TYPE_VEHICLE_15"];
    assert!((r.min_ade - 1.0).abs() < 1e-6 && (r.min_fde - 1.0).abs() < 1e-6, "{r:?}");
}

#[test]
fn invalid_ground_truth_steps_are_left_out_and_give_null_results() {
    let mut t = straight(1, ObjectType::Vehicle, 0.0, 0.0, 10.0);
    let shifted = {
        let mut p = truth_shifted(&t, 0.0, 0.0);
        p[0][1] += 2.0; // 2 m off at the first point only
        p
    };
    t.states[track_step(0)].valid = false; // ... where the ground truth is invalid
    t.states[track_step(5)].valid = false; // and the 3 s point is invalid
    // A second vehicle far away, predicted 1 m to the side everywhere.
    let other = straight(2, ObjectType::Vehicle, 0.0, 500.0, 10.0);
    let off = truth_shifted(&other, 0.0, 1.0);
    let s = scenario(vec![t, other]);
    let report = evaluate(&[s], &[group(vec![0], vec![(1.0, vec![shifted])]), group(vec![1], vec![(1.0, vec![off])])]);
    let at3 = report["TYPE_VEHICLE_5"];
    assert!((at3.min_ade - 0.5).abs() < 1e-6, "the invalid first point does not count: {at3:?}");
    assert!((at3.min_fde - 1.0).abs() < 1e-6, "no FDE for the first group: {at3:?}");
    // 1 m lateral at 3 s misses at 10 m/s (threshold 1.0 x 0.948); the first group gives no result.
    assert_eq!(at3.miss_rate, 1.0);
    assert_eq!(at3.overlap_rate, 0.0, "the overlap is always counted");

    // A breakdown whose groups all lack ground truth at the step reports 0 (as the official
    // implementation), an empty one -1.
    let mut lone = straight(1, ObjectType::Vehicle, 0.0, 0.0, 10.0);
    lone.states[track_step(5)].valid = false;
    let exact = truth_shifted(&lone, 0.0, 0.0);
    let report = evaluate(&[scenario(vec![lone])], &[group(vec![0], vec![(1.0, vec![exact])])]);
    let at3 = report["TYPE_VEHICLE_5"];
    assert_eq!((at3.min_fde, at3.miss_rate, at3.mean_average_precision), (0.0, 0.0, 0.0));
    assert_eq!(report["TYPE_VEHICLE_9"].miss_rate, 0.0);
    assert_eq!(report["TYPE_CYCLIST_5"].miss_rate, -1.0);
}

#[test]
fn misses_use_speed_scaled_lateral_and_longitudinal_thresholds() {
    assert_eq!(speed_scale(1.0), 0.5);
    assert_eq!(speed_scale(20.0), 1.0);
    assert!((speed_scale(6.2) - 0.75).abs() < 1e-12);
    // At 20 m/s the scale is 1: lateral 3.0 m and longitudinal 6.0 m at 8 s.
    let s = scenario(vec![straight(1, ObjectType::Vehicle, 0.0, 0.0, 20.0)]);
    let t = &s.tracks[0];
    let rate = |dx: f32, dy: f32| {
        evaluate(std::slice::from_ref(&s), &[group(vec![0], vec![(1.0, vec![truth_shifted(t, dx, dy)])])])["TYPE_VEHICLE_15"].miss_rate
    };
    assert_eq!(rate(0.0, 2.9), 0.0);
    assert_eq!(rate(0.0, 3.1), 1.0);
    assert_eq!(rate(5.9, 0.0), 0.0);
    assert_eq!(rate(6.1, 0.0), 1.0);
    // At 1 m/s the scale is 0.5: lateral 1.5 m.
    let slow = scenario(vec![straight(1, ObjectType::Vehicle, 0.0, 0.0, 1.0)]);
    let t = &slow.tracks[0];
    let r = evaluate(std::slice::from_ref(&slow), &[group(vec![0], vec![(1.0, vec![truth_shifted(t, 0.0, 1.6)])])]);
    assert_eq!(r["TYPE_VEHICLE_15"].miss_rate, 1.0);
}

#[test]
fn map_counts_only_the_first_match_soft_map_drops_later_ones() {
    let s = scenario(vec![straight(1, ObjectType::Vehicle, 0.0, 0.0, 20.0)]);
    let t = &s.tracks[0];
    // By confidence: a miss (0.5), a match (0.3), a second match (0.2).
    let modes = vec![
        (0.3, vec![truth_shifted(t, 0.0, 0.0)]),
        (0.5, vec![truth_shifted(t, 0.0, 10.0)]),
        (0.2, vec![truth_shifted(t, 0.0, 0.5)]),
    ];
    let r = evaluate(std::slice::from_ref(&s), &[group(vec![0], modes)])["TYPE_VEHICLE_15"];
    // Samples (0.5 F, 0.3 T, 0.2 F), one ground truth: precision 1/2 at full recall.
    assert!((r.mean_average_precision - 0.5).abs() < 1e-9, "{r:?}");
    // Soft: (0.5 F, 0.3 T): also 1/2 here; the later match is not a false positive.
    assert!((r.soft_mean_average_precision - 0.5).abs() < 1e-9, "{r:?}");
    assert_eq!(r.miss_rate, 0.0);
}

#[test]
fn trajectory_types_including_u_turns() {
    let mut stopped = straight(1, ObjectType::Vehicle, 0.0, 0.0, 0.0);
    assert_eq!(trajectory_type(&stopped), Some(TrajectoryType::Stationary));
    assert_eq!(trajectory_type(&straight(1, ObjectType::Vehicle, 0.0, 0.0, 10.0)), Some(TrajectoryType::Straight));
    // A U-turn to the left: ends 10 m to the left, facing back, behind the start.
    let last = stopped.states.len() - 1;
    stopped.states[last] = ObjectState {
        center_x: -5.0,
        center_y: 10.0,
        heading: std::f32::consts::PI,
        velocity_x: -5.0,
        valid: true,
        ..stopped.states[10]
    };
    assert_eq!(trajectory_type(&stopped), Some(TrajectoryType::LeftUTurn));
    stopped.states[last] = ObjectState {
        center_x: 20.0,
        center_y: -15.0,
        heading: -1.4,
        velocity_x: 5.0,
        valid: true,
        ..stopped.states[10]
    };
    assert_eq!(trajectory_type(&stopped), Some(TrajectoryType::RightTurn));
    stopped.states[last] =
        ObjectState { center_x: 60.0, center_y: 4.0, heading: 0.1, velocity_x: 8.0, valid: true, ..stopped.states[10] };
    assert_eq!(trajectory_type(&stopped), Some(TrajectoryType::StraightLeft));
    // No valid state after the current one: no type.
    for st in &mut stopped.states[11..] {
        st.valid = false;
    }
    assert_eq!(trajectory_type(&stopped), None);
}

#[test]
fn the_classification_before_2024_differs_where_waymo_changed_it() {
    let classify = |last: ObjectState| {
        let mut track = straight(1, ObjectType::Vehicle, 0.0, 0.0, 0.0);
        let end = track.states.len() - 1;
        track.states[end] = ObjectState { valid: true, ..last };
        let truth = TrackTruth::of(&track);
        (truth.trajectory_type(Classification::March2024), truth.trajectory_type(Classification::Before2024))
    };
    let at = |center_x: f64, center_y: f64, heading: f32, velocity_x: f32| ObjectState {
        center_x,
        center_y,
        heading,
        velocity_x,
        length: 4.5,
        width: 2.0,
        ..Default::default()
    };
    use TrajectoryType::*;
    // Slow, 4 m away: stationary within 5 m before, not within 3 m now.
    assert_eq!(classify(at(4.0, 0.0, 0.0, 1.0)), (Some(Straight), Some(Stationary)));
    // 4 m sideways at 30 m: straight within 5 m before, straight-left now.
    assert_eq!(classify(at(30.0, 4.0, 0.0, 8.0)), (Some(StraightLeft), Some(Straight)));
    // Ending on the right facing left (a heading change of +1.4): a right turn by the side
    // now, a left turn before (which needed a change below -π/6 for a right turn).
    assert_eq!(classify(at(20.0, -15.0, 1.4, 5.0)), (Some(RightTurn), Some(LeftTurn)));
    // A left turn ending 3 m behind the start: a U-turn now (any backward displacement), a turn
    // before (5 m backwards needed).
    assert_eq!(classify(at(-3.0, 12.0, 2.0, 5.0)), (Some(LeftUTurn), Some(LeftTurn)));
    // A heading change past π: wrapped now (a small change, straight), not before (a turn).
    assert_eq!(classify(at(30.0, 0.5, 6.2, 8.0)), (Some(Straight), Some(LeftTurn)));
}

#[test]
fn a_config_sets_the_measurement_steps_thresholds_speed_scale_and_predictions_counted() {
    let s = scenario(vec![straight(1, ObjectType::Vehicle, 0.0, 0.0, 20.0)]);
    let t = &s.tracks[0];
    let config = MetricsConfig {
        steps: vec![StepConfig { measurement_step: 3, lateral_miss_threshold: 0.5, longitudinal_miss_threshold: 1.0 }],
        speed_upper_bound: 30.0,
        speed_scale_upper: 2.0,
        max_predictions: 1,
        ..MetricsConfig::default()
    };
    // At 20 m/s between the bounds 1.4 and 30: a scale of 0.5 + 1.5 * 18.6 / 28.6.
    let scale = 0.5 + 1.5 * (20.0 - 1.4) / 28.6;
    assert!((config.speed_scale(20.0) - scale).abs() < 1e-12);
    assert_eq!(config.breakdown_names()[..2], ["TYPE_VEHICLE_3", "TYPE_PEDESTRIAN_3"]);
    let rate = |modes: Vec<(f32, Vec<[[f32; 2]; PREDICTION_STEPS]>)>| {
        let mut acc = Accumulator::with_config(config.clone());
        acc.add(&ScenarioTruth::of(&s), &[group(vec![0], modes)]);
        let report = acc.report();
        assert!(!report.contains_key("TYPE_VEHICLE_5"), "only the config's steps are reported");
        report["TYPE_VEHICLE_3"].miss_rate
    };
    let off = |dy: f32| truth_shifted(t, 0.0, dy);
    assert_eq!(rate(vec![(1.0, vec![off(0.5 * scale as f32 - 0.01)])]), 0.0);
    assert_eq!(rate(vec![(1.0, vec![off(0.5 * scale as f32 + 0.01)])]), 1.0);
    // Only the first prediction counts: a hit in second place does not.
    assert_eq!(rate(vec![(0.9, vec![off(5.0)]), (0.1, vec![off(0.0)])]), 1.0);
}

#[test]
fn overlap_with_another_track_is_counted_for_the_most_confident_prediction() {
    // A parked car 30 m ahead in the lane of a car doing 10 m/s.
    let s = scenario(vec![
        straight(1, ObjectType::Vehicle, 0.0, 0.0, 10.0),
        straight(2, ObjectType::Vehicle, 30.0, 0.0, 0.0),
    ]);
    let t = &s.tracks[0];
    // Driving on at 10 m/s reaches the parked car at 3 s; swerving 5 m to the left does not.
    let through = truth_shifted(t, 0.0, 0.0);
    let around = truth_shifted(t, 0.0, 5.0);
    let rate = |modes| evaluate(std::slice::from_ref(&s), &[group(vec![0], modes)])["TYPE_VEHICLE_15"].overlap_rate;
    assert_eq!(rate(vec![(0.9, vec![through]), (0.1, vec![around])]), 1.0);
    assert_eq!(rate(vec![(0.1, vec![through]), (0.9, vec![around])]), 0.0);
}

#[test]
fn a_joint_prediction_misses_when_either_agent_misses() {
    let s = scenario(vec![
        straight(1, ObjectType::Vehicle, 0.0, 0.0, 20.0),
        straight(2, ObjectType::Cyclist, 0.0, 10.0, 20.0),
    ]);
    let (a, b) = (&s.tracks[0], &s.tracks[1]);
    let joint =
        |dy_b: f32| group(vec![0, 1], vec![(1.0, vec![truth_shifted(a, 0.0, 0.0), truth_shifted(b, 0.0, dy_b)])]);
    let hit = evaluate(std::slice::from_ref(&s), &[joint(0.0)]);
    // The group's type is its highest: the cyclist.
    assert_eq!(hit["TYPE_CYCLIST_15"].miss_rate, 0.0);
    assert_eq!(hit["TYPE_VEHICLE_15"].min_ade, -1.0);
    let missed = evaluate(std::slice::from_ref(&s), &[joint(4.0)])["TYPE_CYCLIST_15"];
    assert_eq!(missed.miss_rate, 1.0);
    // ADE is averaged over both agents: 0 m and 4 m.
    assert!((missed.min_ade - 2.0).abs() < 1e-6, "{missed:?}");
}
