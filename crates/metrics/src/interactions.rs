//! The waypoint-cluster interaction analysis (METRICS.md section 4, the paper's Table III):
//! per future step, DBSCAN over the agents' predicted waypoints; an agent counts as clustered
//! when one of its waypoints shares a cluster with a waypoint of another agent.

use std::collections::BTreeSet;

use serde::Serialize;

/// DBSCAN parameters of the paper.
pub const EPS: f64 = 2.5;
pub const MIN_SAMPLES: usize = 2;

/// Cluster labels of `points` (None for noise): DBSCAN with the point itself counted among its
/// neighbours, as scikit-learn does.
pub fn dbscan(points: &[[f64; 2]], eps: f64, min_samples: usize) -> Vec<Option<usize>> {
    let n = points.len();
    let neighbours = |i: usize| -> Vec<usize> {
        (0..n).filter(|&j| (points[i][0] - points[j][0]).hypot(points[i][1] - points[j][1]) <= eps).collect()
    };
    let mut labels: Vec<Option<usize>> = vec![None; n];
    let mut visited = vec![false; n];
    let mut cluster = 0;
    for i in 0..n {
        if visited[i] {
            continue;
        }
        visited[i] = true;
        let around = neighbours(i);
        if around.len() < min_samples {
            continue;
        }
        labels[i] = Some(cluster);
        let mut queue = around;
        while let Some(j) = queue.pop() {
            if labels[j].is_none() {
                labels[j] = Some(cluster);
            }
            if !visited[j] {
                visited[j] = true;
                let more = neighbours(j);
                if more.len() >= min_samples {
                    queue.extend(more);
                }
            }
        }
        cluster += 1;
    }
    labels
}

/// One agent's forecast: its modes, each the scene-wide mode index, a score and positions per
/// future step.
#[derive(Clone, Debug)]
pub struct AgentForecast {
    pub track_id: i64,
    pub modes: Vec<(usize, f32, Vec<[f64; 2]>)>,
}

/// Pairs of agents (by index) whose waypoints cluster at some step, among the given
/// (agent, trajectory) points; each point is (agent, positions).
fn clustered_pairs(trajectories: &[(usize, &[[f64; 2]])]) -> BTreeSet<(usize, usize)> {
    let steps = trajectories.iter().map(|(_, p)| p.len()).min().unwrap_or(0);
    let mut pairs = BTreeSet::new();
    for t in 0..steps {
        let points: Vec<[f64; 2]> = trajectories.iter().map(|(_, p)| p[t]).collect();
        let labels = dbscan(&points, EPS, MIN_SAMPLES);
        for (a, la) in labels.iter().enumerate() {
            for (b, lb) in labels.iter().enumerate().skip(a + 1) {
                let (agent_a, agent_b) = (trajectories[a].0, trajectories[b].0);
                if la.is_some() && la == lb && agent_a != agent_b {
                    pairs.insert((agent_a.min(agent_b), agent_a.max(agent_b)));
                }
            }
        }
    }
    pairs
}

fn agents_in(pairs: &BTreeSet<(usize, usize)>) -> BTreeSet<usize> {
    pairs.iter().flat_map(|&(a, b)| [a, b]).collect()
}

/// The scene modes, most likely first (by the sum of the agents' scores).
fn ranked_modes(agents: &[AgentForecast]) -> Vec<usize> {
    let modes: BTreeSet<usize> = agents.iter().flat_map(|a| a.modes.iter().map(|m| m.0)).collect();
    let score =
        |k: usize| -> f32 { agents.iter().flat_map(|a| a.modes.iter().filter(move |m| m.0 == k).map(|m| m.1)).sum() };
    let mut ranked: Vec<usize> = modes.into_iter().collect();
    ranked.sort_by(|&a, &b| score(b).total_cmp(&score(a)).then(a.cmp(&b)));
    ranked
}

/// The pairs that cluster within scene mode `k`, given each agent's trajectory for it.
fn within_mode(agents: &[AgentForecast], assignment: &dyn Fn(usize, usize) -> bool) -> BTreeSet<(usize, usize)> {
    let trajectories: Vec<(usize, &[[f64; 2]])> = agents
        .iter()
        .enumerate()
        .flat_map(|(i, a)| {
            a.modes.iter().enumerate().filter(move |(j, _)| assignment(i, *j)).map(move |(_, m)| (i, m.2.as_slice()))
        })
        .collect();
    clustered_pairs(&trajectories)
}

/// The waypoints that share a cluster with another agent's within one scene mode (for
/// pictures).
pub fn clustered_waypoints(agents: &[AgentForecast]) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    for k in ranked_modes(agents) {
        let trajectories: Vec<(usize, &[[f64; 2]])> = agents
            .iter()
            .enumerate()
            .flat_map(|(i, a)| a.modes.iter().filter(move |m| m.0 == k).map(move |m| (i, m.2.as_slice())))
            .collect();
        let steps = trajectories.iter().map(|(_, p)| p.len()).min().unwrap_or(0);
        for t in 0..steps {
            let points: Vec<[f64; 2]> = trajectories.iter().map(|(_, p)| p[t]).collect();
            let labels = dbscan(&points, EPS, MIN_SAMPLES);
            for (i, label) in labels.iter().enumerate() {
                let shared = label.is_some()
                    && labels
                        .iter()
                        .enumerate()
                        .any(|(j, other)| other == label && trajectories[j].0 != trajectories[i].0);
                if shared {
                    out.push(points[i]);
                }
            }
        }
    }
    out
}

/// What one scene contributes.
#[derive(Clone, Debug, Serialize)]
pub struct SceneInteractions {
    pub scenario_id: String,
    pub agents: usize,
    /// Track-id pairs whose waypoints cluster within one of the scene's modes: likely to interact.
    pub pairs: Vec<(i64, i64)>,
    #[serde(skip)]
    counts: Counts,
}

#[derive(Clone, Debug, Default)]
struct Counts {
    merged: usize,
    top: [usize; 3],
    within: Vec<usize>,
    random: f64,
}

/// Analyses one scene; `random` draws the random mode reassignment (uniform in 0..modes).
pub fn analyse_scene(
    scenario_id: &str,
    agents: &[AgentForecast],
    random: &mut dyn FnMut(usize) -> usize,
) -> SceneInteractions {
    let n = agents.len();
    let all: Vec<(usize, &[[f64; 2]])> =
        agents.iter().enumerate().flat_map(|(i, a)| a.modes.iter().map(move |m| (i, m.2.as_slice()))).collect();
    let merged = agents_in(&clustered_pairs(&all)).len();
    let ranked = ranked_modes(agents);
    let per_mode: Vec<BTreeSet<(usize, usize)>> =
        ranked.iter().map(|&k| within_mode(agents, &|i, j| agents[i].modes[j].0 == k)).collect();
    let top = [1, 3, 6].map(|k| {
        let pairs: BTreeSet<(usize, usize)> = per_mode.iter().take(k).flatten().copied().collect();
        agents_in(&pairs).len()
    });
    let within: Vec<usize> = per_mode.iter().map(|p| agents_in(p).len()).collect();
    // Random assignment: each trajectory gets a mode drawn uniformly; 6 repeats.
    let modes = ranked.len().max(1);
    let mut random_total = 0.0;
    for _ in 0..6 {
        let drawn: Vec<Vec<usize>> = agents.iter().map(|a| a.modes.iter().map(|_| random(modes)).collect()).collect();
        let mut sum = 0.0;
        for k in 0..modes {
            let pairs = within_mode(agents, &|i, j| drawn[i][j] == k);
            sum += agents_in(&pairs).len() as f64;
        }
        random_total += sum / modes as f64;
    }
    let pairs: BTreeSet<(usize, usize)> = per_mode.iter().flatten().copied().collect();
    SceneInteractions {
        scenario_id: scenario_id.to_string(),
        agents: n,
        pairs: pairs.iter().map(|&(a, b)| (agents[a].track_id, agents[b].track_id)).collect(),
        counts: Counts { merged, top, within, random: random_total / 6.0 },
    }
}

/// The rows of Table III: percentages of agents with clustered waypoints.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ClusterTable {
    pub agents: usize,
    pub all_modes_merged: f64,
    pub top_1: f64,
    pub top_3: f64,
    pub top_6: f64,
    pub avg_within_modes: f64,
    pub avg_random_mode_per_trajectory: f64,
}

pub fn table(scenes: &[SceneInteractions]) -> ClusterTable {
    let agents: usize = scenes.iter().map(|s| s.agents).sum();
    let pct = |count: f64| if agents == 0 { 0.0 } else { 100.0 * count / agents as f64 };
    let sum = |f: &dyn Fn(&Counts) -> f64| scenes.iter().map(|s| f(&s.counts)).sum::<f64>();
    let modes = scenes.iter().map(|s| s.counts.within.len()).max().unwrap_or(0);
    let within = if modes == 0 {
        0.0
    } else {
        (0..modes).map(|k| pct(sum(&|c| c.within.get(k).copied().unwrap_or(0) as f64))).sum::<f64>() / modes as f64
    };
    ClusterTable {
        agents,
        all_modes_merged: pct(sum(&|c| c.merged as f64)),
        top_1: pct(sum(&|c| c.top[0] as f64)),
        top_3: pct(sum(&|c| c.top[1] as f64)),
        top_6: pct(sum(&|c| c.top[2] as f64)),
        avg_within_modes: within,
        avg_random_mode_per_trajectory: pct(sum(&|c| c.random)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dbscan_chains_neighbours_and_leaves_noise() {
        let points = [[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [20.0, 0.0], [40.0, 0.0], [41.0, 0.0]];
        let labels = dbscan(&points, 2.5, 2);
        assert_eq!(labels[0], labels[1]);
        assert_eq!(labels[1], labels[2], "chained through the middle point");
        assert_eq!(labels[3], None, "alone: noise");
        assert_eq!(labels[4], labels[5]);
        assert_ne!(labels[0], labels[4]);
        // With min_samples 3 the end points of the chain are border points, still clustered.
        let strict = dbscan(&points, 2.5, 3);
        assert!(strict[0].is_some() && strict[0] == strict[2] && strict[4].is_none());
    }
}
