//! The waypoint-cluster analysis on constructed scenes with known answers.

use scenemotion_metrics::interactions::{AgentForecast, analyse_scene, table};

/// A straight path from `from` to `to` over 80 steps.
fn path(from: [f64; 2], to: [f64; 2]) -> Vec<[f64; 2]> {
    (1..=80)
        .map(|t| {
            let a = t as f64 / 80.0;
            [from[0] + a * (to[0] - from[0]), from[1] + a * (to[1] - from[1])]
        })
        .collect()
}

/// An agent whose mode k follows `paths[k]`, with the given scores.
fn agent(id: i64, paths: Vec<Vec<[f64; 2]>>, scores: [f32; 6]) -> AgentForecast {
    AgentForecast { track_id: id, modes: paths.into_iter().enumerate().map(|(k, p)| (k, scores[k], p)).collect() }
}

/// Six modes fanning out from `origin`, far from anything else: mode k heads to `origin + k * 50 m`.
fn fan(origin: [f64; 2]) -> Vec<Vec<[f64; 2]>> {
    (0..6).map(|k| path(origin, [origin[0] + 10.0 * k as f64, origin[1] + 50.0 + 40.0 * k as f64])).collect()
}

const SCORES: [f32; 6] = [0.5, 0.2, 0.1, 0.1, 0.05, 0.05];

fn no_random(_: usize) -> usize {
    5
}

#[test]
fn two_agents_meeting_in_their_most_likely_mode() {
    // Both agents' mode 0 cross at (0, 0) halfway; their other modes stay apart.
    let mut a = fan([-1000.0, 0.0]);
    let mut b = fan([1000.0, 0.0]);
    a[0] = path([-40.0, 0.0], [40.0, 0.0]);
    b[0] = path([0.0, -40.0], [0.0, 40.0]);
    let scene = analyse_scene("s", &[agent(1, a, SCORES), agent(2, b, SCORES)], &mut no_random);
    assert_eq!(scene.pairs, vec![(1, 2)]);
    let t = table(&[scene]);
    assert_eq!((t.all_modes_merged, t.top_1, t.top_3, t.top_6), (100.0, 100.0, 100.0, 100.0));
    assert!((t.avg_within_modes - 100.0 / 6.0).abs() < 1e-9, "{t:?}");
}

#[test]
fn an_agent_clustering_with_itself_does_not_count() {
    // Six identical modes: all its waypoints cluster, but only with its own.
    let same: Vec<Vec<[f64; 2]>> = (0..6).map(|_| path([0.0, 0.0], [50.0, 0.0])).collect();
    let t = table(&[analyse_scene("s", &[agent(1, same, SCORES)], &mut no_random)]);
    assert_eq!((t.agents, t.all_modes_merged, t.top_6), (1, 0.0, 0.0));
}

#[test]
fn clusters_across_different_modes_count_only_when_modes_are_merged() {
    // Agent 1's mode 0 meets agent 2's mode 3; within any one mode they stay apart.
    let mut a = fan([-1000.0, 0.0]);
    let mut b = fan([1000.0, 0.0]);
    a[0] = path([-40.0, 0.0], [40.0, 0.0]);
    b[3] = path([0.0, -40.0], [0.0, 40.0]);
    let scene = analyse_scene("s", &[agent(1, a.clone(), SCORES), agent(2, b.clone(), SCORES)], &mut no_random);
    assert!(scene.pairs.is_empty());
    let t = table(&[scene]);
    assert_eq!((t.all_modes_merged, t.top_6, t.avg_within_modes), (100.0, 0.0, 0.0));
    // A random reassignment that puts both meeting trajectories into one mode finds them:
    // here every trajectory is drawn into mode 0.
    let scene = analyse_scene("s", &[agent(1, a, SCORES), agent(2, b, SCORES)], &mut |_| 0);
    let t = table(&[scene]);
    // Mode 0 holds everything (both agents clustered), modes 1..5 nothing: 100 % / 6.
    assert!((t.avg_random_mode_per_trajectory - 100.0 / 6.0).abs() < 1e-9, "{t:?}");
}

#[test]
fn the_table_averages_over_every_agent_of_every_scene() {
    let mut a = fan([-1000.0, 0.0]);
    let mut b = fan([1000.0, 0.0]);
    a[1] = path([-40.0, 0.0], [40.0, 0.0]);
    b[1] = path([0.0, -40.0], [0.0, 40.0]);
    let meeting = analyse_scene("m", &[agent(1, a, SCORES), agent(2, b, SCORES)], &mut no_random);
    let apart = analyse_scene(
        "q",
        &[agent(3, fan([5000.0, 0.0]), SCORES), agent(4, fan([9000.0, 0.0]), SCORES)],
        &mut no_random,
    );
    let t = table(&[meeting, apart]);
    assert_eq!(t.agents, 4);
    // They meet in scene mode 1, the second most likely: not in the top 1, in the top 3.
    assert_eq!((t.top_1, t.top_3, t.all_modes_merged), (0.0, 50.0, 50.0));
}
