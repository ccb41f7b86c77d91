//! The Argoverse 2 motion-forecasting metrics, natively (DATA.md; the `av2` package's
//! `datasets.motion_forecasting.eval.metrics`).
//!
//! Single agent (the focal track), at K = 1 and K = 6: the K most probable predictions, their
//! probabilities renormalised to sum to 1; the one with the least final displacement gives
//! minFDE, minADE is that same prediction's ADE, a miss is minFDE > 2 m, and brier-minFDE is
//! minFDE + (1 - p)^2 with p its renormalised probability. Each is the mean over scenarios.
//!
//! Multi agent (every scored track, the focal one included): each prediction k is a world, one
//! trajectory per track with one probability for the world. The world with the least mean
//! final displacement over the tracks is chosen; average minADE, average minFDE and average
//! brier-minFDE are that world's means over its tracks (per scenario, then the mean over
//! scenarios), and the actor miss rate is the share of all scored tracks, over all scenarios,
//! whose final displacement in the chosen world exceeds 2 m. World probabilities are used as
//! given (the challenge checks that they sum to 1).

use scenemotion_formats::{ObjectState, Scenario};

/// AV2's future: 60 steps at 10 Hz.
pub const FUTURE_STEPS: usize = 60;
pub const MISS_THRESHOLD_M: f64 = 2.0;

/// A track to predict of an AV2 scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct Av2TrackTruth {
    pub id: i64,
    /// The track's AV2 id (its number, or `AV` for the ego).
    pub name: String,
    pub focal: bool,
    pub current: ObjectState,
    /// Its positions at the 60 future steps; None where it has no state.
    pub future: Vec<Option<[f64; 2]>>,
}

/// What the AV2 metrics need of a scenario: its focal and scored tracks.
#[derive(Clone, Debug, PartialEq)]
pub struct Av2Truth {
    pub scenario_id: String,
    pub tracks: Vec<Av2TrackTruth>,
}

impl Av2Truth {
    /// From a scenario read by `scenemotion_formats::av2` (its tracks to predict are the scored
    /// and focal tracks; the object of interest is the focal one).
    pub fn of(s: &Scenario) -> Self {
        let now = s.current_time_index;
        let tracks = s
            .tracks_to_predict
            .iter()
            .map(|r| {
                let t = &s.tracks[r.track_index];
                let future = (0..FUTURE_STEPS)
                    .map(|k| t.states.get(now + 1 + k).filter(|st| st.valid).map(|st| [st.center_x, st.center_y]))
                    .collect();
                let name = if r.track_index == s.sdc_track_index { "AV".to_owned() } else { t.id.to_string() };
                Av2TrackTruth {
                    id: t.id,
                    name,
                    focal: s.objects_of_interest.contains(&t.id),
                    current: t.states.get(now).copied().unwrap_or_default(),
                    future,
                }
            })
            .collect();
        Av2Truth { scenario_id: s.scenario_id.clone(), tracks }
    }

    pub fn focal(&self) -> Option<&Av2TrackTruth> {
        self.tracks.iter().find(|t| t.focal)
    }
}

#[derive(Debug, thiserror::Error)]
#[error("scenario {scenario_id}, track {track}: {message}")]
pub struct Av2Error {
    pub scenario_id: String,
    pub track: String,
    pub message: String,
}

/// A prediction of one track: its probability (or its world's) and its 60 positions.
pub type Prediction<'a> = (f64, &'a [[f64; 2]]);

fn ade(p: &[[f64; 2]], gt: &[[f64; 2]]) -> f64 {
    p.iter().zip(gt).map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1])).sum::<f64>() / gt.len() as f64
}

fn fde(p: &[[f64; 2]], gt: &[[f64; 2]]) -> f64 {
    let (a, b) = (p[p.len() - 1], gt[gt.len() - 1]);
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// One track's whole future, or an error naming it.
fn full_future(truth: &Av2Truth, track: &Av2TrackTruth) -> Result<Vec<[f64; 2]>, Av2Error> {
    track.future.iter().copied().collect::<Option<Vec<_>>>().ok_or_else(|| Av2Error {
        scenario_id: truth.scenario_id.clone(),
        track: track.name.clone(),
        message: "its ground truth misses future steps: AV2 scores only fully observed tracks".into(),
    })
}

fn check(truth: &Av2Truth, track: &str, predictions: &[Prediction<'_>]) -> Result<(), Av2Error> {
    let fail =
        |message: String| Err(Av2Error { scenario_id: truth.scenario_id.clone(), track: track.to_owned(), message });
    if predictions.is_empty() {
        return fail("no prediction".into());
    }
    for (k, (p, t)) in predictions.iter().enumerate() {
        if t.len() != FUTURE_STEPS {
            return fail(format!("prediction {k} has {} steps, {FUTURE_STEPS} expected", t.len()));
        }
        if !p.is_finite() || *p < 0.0 || t.iter().any(|x| !(x[0].is_finite() && x[1].is_finite())) {
            return fail(format!("prediction {k} is not finite (or its probability is negative)"));
        }
    }
    Ok(())
}

/// One scenario's single-agent result at one K.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SingleResult {
    pub min_ade: f64,
    pub min_fde: f64,
    pub missed: bool,
    pub brier_min_fde: f64,
}

/// The focal track's metrics over its `k` most probable predictions (in the order given when
/// probabilities tie).
pub fn single_agent(truth: &Av2Truth, predictions: &[Prediction<'_>], k: usize) -> Result<SingleResult, Av2Error> {
    let focal = truth.focal().ok_or_else(|| Av2Error {
        scenario_id: truth.scenario_id.clone(),
        track: "-".into(),
        message: "the scenario has no focal track".into(),
    })?;
    check(truth, &focal.name, predictions)?;
    let gt = full_future(truth, focal)?;
    let mut order: Vec<usize> = (0..predictions.len()).collect();
    order.sort_by(|&a, &b| predictions[b].0.total_cmp(&predictions[a].0));
    order.truncate(k);
    let total: f64 = order.iter().map(|&i| predictions[i].0).sum();
    let fdes: Vec<f64> = order.iter().map(|&i| fde(predictions[i].1, &gt)).collect();
    // The first of equal minima, as numpy's argmin.
    let best = (0..fdes.len()).fold(0, |b, i| if fdes[i] < fdes[b] { i } else { b });
    let chosen = order[best];
    let p = if total > 0.0 { predictions[chosen].0 / total } else { 0.0 };
    let min_fde = fdes[best];
    Ok(SingleResult {
        min_ade: ade(predictions[chosen].1, &gt),
        min_fde,
        missed: min_fde > MISS_THRESHOLD_M,
        brier_min_fde: min_fde + (1.0 - p) * (1.0 - p),
    })
}

/// One scenario's multi-agent result: the chosen world's means over the scored tracks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldResult {
    pub avg_min_ade: f64,
    pub avg_min_fde: f64,
    pub avg_brier_min_fde: f64,
    pub missed_actors: usize,
    pub actors: usize,
}

/// The worlds of a scenario: `probabilities[k]` is world k's, and `tracks[i][k]` track i's
/// trajectory in it, tracks in the order of `truth.tracks`.
pub fn multi_agent(
    truth: &Av2Truth,
    probabilities: &[f64],
    tracks: &[Vec<&[[f64; 2]]>],
) -> Result<WorldResult, Av2Error> {
    if tracks.len() != truth.tracks.len() {
        return Err(Av2Error {
            scenario_id: truth.scenario_id.clone(),
            track: "-".into(),
            message: format!("{} tracks predicted, {} scored", tracks.len(), truth.tracks.len()),
        });
    }
    let k = probabilities.len();
    let mut per_track = Vec::with_capacity(tracks.len());
    for (t, worlds) in truth.tracks.iter().zip(tracks) {
        if worlds.len() != k {
            return Err(Av2Error {
                scenario_id: truth.scenario_id.clone(),
                track: t.name.clone(),
                message: format!("{} trajectories for {k} worlds", worlds.len()),
            });
        }
        let predictions: Vec<Prediction<'_>> = probabilities.iter().copied().zip(worlds.iter().copied()).collect();
        check(truth, &t.name, &predictions)?;
        let gt = full_future(truth, t)?;
        per_track.push(worlds.iter().map(|w| (ade(w, &gt), fde(w, &gt))).collect::<Vec<_>>());
    }
    let m = per_track.len() as f64;
    let mean = |world: usize, f: fn(&(f64, f64)) -> f64| per_track.iter().map(|t| f(&t[world])).sum::<f64>() / m;
    let world_fde: Vec<f64> = (0..k).map(|w| mean(w, |x| x.1)).collect();
    let best = (0..k).fold(0, |b, i| if world_fde[i] < world_fde[b] { i } else { b });
    let brier = (1.0 - probabilities[best]).powi(2);
    Ok(WorldResult {
        avg_min_ade: mean(best, |x| x.0),
        avg_min_fde: world_fde[best],
        avg_brier_min_fde: per_track.iter().map(|t| t[best].1 + brier).sum::<f64>() / m,
        missed_actors: per_track.iter().filter(|t| t[best].1 > MISS_THRESHOLD_M).count(),
        actors: per_track.len(),
    })
}

/// Means over the scenarios added.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct SingleMetrics {
    pub min_ade: f64,
    pub min_fde: f64,
    pub miss_rate: f64,
    pub brier_min_fde: f64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct MultiMetrics {
    pub avg_min_ade: f64,
    pub avg_min_fde: f64,
    pub actor_miss_rate: f64,
    pub avg_brier_min_fde: f64,
}

/// The report `scenemotion metrics --dataset av2 --json` prints.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Av2Report {
    pub scenarios: u64,
    pub k1: SingleMetrics,
    pub k6: SingleMetrics,
    /// None when no scenario had world predictions.
    pub multi_agent: Option<MultiMetrics>,
}

#[derive(Default)]
struct SingleSums {
    ade: f64,
    fde: f64,
    misses: u64,
    brier: f64,
}

impl SingleSums {
    fn add(&mut self, r: SingleResult) {
        self.ade += r.min_ade;
        self.fde += r.min_fde;
        self.misses += u64::from(r.missed);
        self.brier += r.brier_min_fde;
    }

    fn mean(&self, n: u64) -> SingleMetrics {
        let n = n.max(1) as f64;
        SingleMetrics {
            min_ade: self.ade / n,
            min_fde: self.fde / n,
            miss_rate: self.misses as f64 / n,
            brier_min_fde: self.brier / n,
        }
    }
}

/// The first word of an Argoverse 2 accumulator's bytes.
const AV2_STATE: u64 = u64::from_le_bytes(*b"av2-sums");

/// Scenario by scenario; keeps sums only.
#[derive(Default)]
pub struct Av2Accumulator {
    single: u64,
    k1: SingleSums,
    k6: SingleSums,
    worlds: u64,
    world_ade: f64,
    world_fde: f64,
    world_brier: f64,
    missed_actors: u64,
    actors: u64,
}

impl Av2Accumulator {
    pub fn new() -> Self {
        Self::default()
    }

    /// The focal track's predictions of a scenario.
    pub fn add_single(&mut self, truth: &Av2Truth, predictions: &[Prediction<'_>]) -> Result<(), Av2Error> {
        let (k1, k6) = (single_agent(truth, predictions, 1)?, single_agent(truth, predictions, 6)?);
        self.single += 1;
        self.k1.add(k1);
        self.k6.add(k6);
        Ok(())
    }

    /// A scenario's worlds (see [`multi_agent`]).
    pub fn add_worlds(
        &mut self,
        truth: &Av2Truth,
        probabilities: &[f64],
        tracks: &[Vec<&[[f64; 2]]>],
    ) -> Result<(), Av2Error> {
        let r = multi_agent(truth, probabilities, tracks)?;
        self.worlds += 1;
        self.world_ade += r.avg_min_ade;
        self.world_fde += r.avg_min_fde;
        self.world_brier += r.avg_brier_min_fde;
        self.missed_actors += r.missed_actors as u64;
        self.actors += r.actors as u64;
        Ok(())
    }

    /// Everything this accumulator has summed, as bytes that `merge_bytes` takes (another
    /// rank's share of a split, say).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = crate::wire::Writer::default();
        w.u64(AV2_STATE);
        w.u64(self.single);
        for sums in [&self.k1, &self.k6] {
            [sums.ade, sums.fde, sums.brier].into_iter().for_each(|v| w.f64(v));
            w.u64(sums.misses);
        }
        w.u64(self.worlds);
        [self.world_ade, self.world_fde, self.world_brier].into_iter().for_each(|v| w.f64(v));
        w.u64(self.missed_actors);
        w.u64(self.actors);
        w.0
    }

    /// Adds the sums `to_bytes` wrote; refuses other bytes, leaving this accumulator as it was.
    pub fn merge_bytes(&mut self, bytes: &[u8]) -> Result<(), crate::wire::WireError> {
        let mut r = crate::wire::Reader::new(bytes);
        if r.u64()? != AV2_STATE {
            return Err(crate::wire::WireError::Mismatch("not an Argoverse 2 accumulator".into()));
        }
        let single = r.u64()?;
        let mut sums = [SingleSums::default(), SingleSums::default()];
        for s in &mut sums {
            *s = SingleSums { ade: r.f64()?, fde: r.f64()?, brier: r.f64()?, misses: r.u64()? };
        }
        let worlds = r.u64()?;
        let (world_ade, world_fde, world_brier) = (r.f64()?, r.f64()?, r.f64()?);
        let (missed_actors, actors) = (r.u64()?, r.u64()?);
        r.finish()?;
        self.single += single;
        for (ours, theirs) in [&mut self.k1, &mut self.k6].into_iter().zip(sums) {
            ours.ade += theirs.ade;
            ours.fde += theirs.fde;
            ours.brier += theirs.brier;
            ours.misses += theirs.misses;
        }
        self.worlds += worlds;
        self.world_ade += world_ade;
        self.world_fde += world_fde;
        self.world_brier += world_brier;
        self.missed_actors += missed_actors;
        self.actors += actors;
        Ok(())
    }

    pub fn report(&self) -> Av2Report {
        let w = self.worlds.max(1) as f64;
        Av2Report {
            scenarios: self.single,
            k1: self.k1.mean(self.single),
            k6: self.k6.mean(self.single),
            multi_agent: (self.worlds > 0).then(|| MultiMetrics {
                avg_min_ade: self.world_ade / w,
                avg_min_fde: self.world_fde / w,
                actor_miss_rate: self.missed_actors as f64 / self.actors.max(1) as f64,
                avg_brier_min_fde: self.world_brier / w,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth(futures: &[Vec<[f64; 2]>]) -> Av2Truth {
        Av2Truth {
            scenario_id: "s".into(),
            tracks: futures
                .iter()
                .enumerate()
                .map(|(i, f)| Av2TrackTruth {
                    id: i as i64,
                    name: i.to_string(),
                    focal: i == 0,
                    current: ObjectState::default(),
                    future: f.iter().map(|&p| Some(p)).collect(),
                })
                .collect(),
        }
    }

    fn line(dx: f64, dy: f64) -> Vec<[f64; 2]> {
        (1..=FUTURE_STEPS).map(|t| [t as f64 + dx, dy]).collect()
    }

    #[test]
    fn the_mode_with_the_least_final_error_decides_and_its_ade_goes_with_it() {
        let t = truth(&[line(0.0, 0.0)]);
        // Mode a: 1 m off everywhere (FDE 1); mode b: exact at the end, 3 m off elsewhere.
        let a = line(0.0, 1.0);
        let mut b = line(0.0, 3.0);
        b[FUTURE_STEPS - 1] = [FUTURE_STEPS as f64, 0.0];
        let predictions = [(0.75, a.as_slice()), (0.25, b.as_slice())];
        let k6 = single_agent(&t, &predictions, 6).unwrap();
        assert_eq!(k6.min_fde, 0.0);
        assert!((k6.min_ade - 3.0 * 59.0 / 60.0).abs() < 1e-12, "the chosen mode's ADE, not the least ADE");
        assert!((k6.brier_min_fde - 0.75 * 0.75).abs() < 1e-12);
        assert!(!k6.missed);
        // K = 1 keeps the most probable mode only, with probability 1 after renormalising.
        let k1 = single_agent(&t, &predictions, 1).unwrap();
        assert_eq!((k1.min_fde, k1.brier_min_fde, k1.missed), (1.0, 1.0, false));
        let far = line(0.0, 2.5);
        assert!(single_agent(&t, &[(1.0, far.as_slice())], 1).unwrap().missed, "2.5 m is a miss");
    }

    #[test]
    fn worlds_are_chosen_jointly() {
        let t = truth(&[line(0.0, 0.0), line(0.0, 10.0)]);
        // World 0 is perfect for track 0 and 6 m off for track 1; world 1 is 1 m off for both.
        let (a0, a1) = (line(0.0, 0.0), line(0.0, 1.0));
        let (b0, b1) = (line(0.0, 16.0), line(0.0, 11.0));
        let tracks = vec![vec![a0.as_slice(), a1.as_slice()], vec![b0.as_slice(), b1.as_slice()]];
        let r = multi_agent(&t, &[0.6, 0.4], &tracks).unwrap();
        assert_eq!(r.avg_min_fde, 1.0, "world 1: mean FDE 1 against 3");
        assert_eq!((r.missed_actors, r.actors), (0, 2));
        assert!((r.avg_brier_min_fde - (1.0 + 0.36)).abs() < 1e-12);
        let mut acc = Av2Accumulator::new();
        acc.add_worlds(&t, &[0.6, 0.4], &tracks).unwrap();
        assert_eq!(acc.report().multi_agent.unwrap().actor_miss_rate, 0.0);
    }

    #[test]
    fn bad_predictions_name_the_scenario_and_track() {
        let t = truth(&[line(0.0, 0.0)]);
        let short: Vec<[f64; 2]> = line(0.0, 0.0)[..59].to_vec();
        let e = single_agent(&t, &[(1.0, short.as_slice())], 6).unwrap_err().to_string();
        assert!(e.contains("scenario s, track 0") && e.contains("59 steps"), "{e}");
        let mut nan = line(0.0, 0.0);
        nan[3][1] = f64::NAN;
        assert!(single_agent(&t, &[(1.0, nan.as_slice())], 6).unwrap_err().to_string().contains("not finite"));
    }

    #[test]
    fn two_shares_merged_through_bytes_report_what_one_accumulator_of_both_reports() {
        let t = truth(&[line(0.0, 0.0), line(0.0, 10.0)]);
        let (a, b) = (line(0.0, 1.0), line(0.0, 12.0));
        let worlds = vec![vec![a.as_slice()], vec![b.as_slice()]];
        let (mut one, mut shares) = (Av2Accumulator::new(), [Av2Accumulator::new(), Av2Accumulator::new()]);
        for (i, off) in [0.5, 3.0, 1.0].into_iter().enumerate() {
            let p = line(0.0, off);
            for acc in [&mut one, &mut shares[i % 2]] {
                acc.add_single(&t, &[(1.0, p.as_slice())]).unwrap();
                acc.add_worlds(&t, &[1.0], &worlds).unwrap();
            }
        }
        let mut merged = Av2Accumulator::new();
        for share in &shares {
            merged.merge_bytes(&share.to_bytes()).unwrap();
        }
        assert_eq!(merged.report(), one.report());
        let bytes = shares[0].to_bytes();
        assert!(merged.merge_bytes(&bytes[..20]).is_err() && merged.merge_bytes(&[0; 8]).is_err());
        assert_eq!(merged.report(), one.report(), "refused bytes change nothing");
    }
}
