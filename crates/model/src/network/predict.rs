//! Inference post-processing (MODEL.md section 5): softmax over modes, score suppression of
//! near-duplicate modes by class threshold, and the transform back to the world frame.

use scenemotion_samples::{Array, BatchRef, LayoutError};

use crate::Output;

/// Score given to a suppressed mode before renormalising.
const SUPPRESSED_SCORE: f32 = 1e-3;

/// Mean-displacement thresholds (m) below which a lower-scored mode counts as a duplicate.
pub fn suppression_threshold(type_index: u8) -> f32 {
    match type_index {
        1 => 1.0, // pedestrian
        2 => 2.0, // cyclist
        _ => 2.5, // vehicle (and unknown)
    }
}

/// One mode of one agent, in the world frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Mode {
    /// The scene-wide mode this is (modes are scene-wide: mode k of every agent of a scene
    /// belong together, as a joint prediction).
    pub scene_mode: usize,
    pub score: f32,
    /// (x, y) per future step.
    pub positions: Vec<[f64; 2]>,
    /// Covariance (xx, xy, yy) per future step.
    pub covariances: Vec<[f64; 3]>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct AgentPrediction {
    pub track_id: i64,
    pub type_index: u8,
    /// Modes sorted by score, highest first; empty for an invalid view.
    pub modes: Vec<Mode>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ScenePrediction {
    pub scenario_id: String,
    pub agents: Vec<AgentPrediction>,
}

fn softmax(logits: &[f32]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exp: Vec<f32> = logits.iter().map(|&l| (l - max).exp()).collect();
    let sum: f32 = exp.iter().sum();
    exp.into_iter().map(|e| e / sum).collect()
}

/// Scores after suppression: walking the modes from the highest score down, a mode whose mean
/// displacement to a kept, higher-scored mode is below `threshold` gets `SUPPRESSED_SCORE`; the
/// scores are then renormalised. `means[m]` holds mode m's (x, y) per step.
pub fn suppress(scores: &[f32], means: &[Vec<[f32; 2]>], threshold: f32) -> Vec<f32> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let mut out = scores.to_vec();
    let mut kept: Vec<usize> = Vec::new();
    for &m in &order {
        let duplicate = kept.iter().any(|&k| {
            let d: f32 = means[m].iter().zip(&means[k]).map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1])).sum();
            d / (means[m].len() as f32) < threshold
        });
        if duplicate {
            out[m] = SUPPRESSED_SCORE;
        } else {
            kept.push(m);
        }
    }
    let sum: f32 = out.iter().sum();
    out.iter().map(|s| s / sum).collect()
}

/// Post-processes a batch's outputs into world-frame predictions per scene.
pub fn postprocess(out: &Output, batch: &BatchRef<'_>) -> Result<Vec<ScenePrediction>, LayoutError> {
    let [n, k, f, _] = out.trajectories.dims();
    let trajectories = out.trajectories.clone().into_data().try_to_vec::<f32>().expect("f32 outputs");
    let logits = out.logits.clone().into_data().try_to_vec::<f32>().expect("f32 outputs");
    let poses = batch.f64s(Array::WorldPose)?;
    let ids = batch.i64s(Array::TrackId)?;
    let valid = batch.u8s(Array::ViewValid);
    let types = batch.u8s(Array::FocalType);
    let views = n / batch.scenes;
    let mut scenes = Vec::with_capacity(batch.scenes);
    for s in 0..batch.scenes {
        let mut agents = Vec::with_capacity(views);
        for v in s * views..(s + 1) * views {
            let mut agent = AgentPrediction { track_id: ids[v], type_index: types[v], modes: Vec::new() };
            if valid[v] == 1 {
                let at = |m: usize, t: usize, c: usize| trajectories[((v * k + m) * f + t) * 5 + c];
                let means: Vec<Vec<[f32; 2]>> =
                    (0..k).map(|m| (0..f).map(|t| [at(m, t, 0), at(m, t, 1)]).collect()).collect();
                let scores = suppress(&softmax(&logits[v * k..(v + 1) * k]), &means, suppression_threshold(types[v]));
                let (x, y, yaw) = (poses[3 * v], poses[3 * v + 1], poses[3 * v + 2]);
                let (c, sn) = (yaw.cos(), yaw.sin());
                for (m, &score) in scores.iter().enumerate() {
                    let mut positions = Vec::with_capacity(f);
                    let mut covariances = Vec::with_capacity(f);
                    for t in 0..f {
                        let (lx, ly) = (f64::from(at(m, t, 0)), f64::from(at(m, t, 1)));
                        positions.push([x + c * lx - sn * ly, y + sn * lx + c * ly]);
                        // Sigma = L L^T with L = [[sx, 0], [corr, sy]], then rotated: R Sigma R^T.
                        let (sx, sy, corr) = (f64::from(at(m, t, 2)), f64::from(at(m, t, 3)), f64::from(at(m, t, 4)));
                        let (a, b, d) = (sx * sx, sx * corr, corr * corr + sy * sy);
                        let xx = c * c * a - 2.0 * c * sn * b + sn * sn * d;
                        let xy = c * sn * (a - d) + (c * c - sn * sn) * b;
                        let yy = sn * sn * a + 2.0 * c * sn * b + c * c * d;
                        covariances.push([xx, xy, yy]);
                    }
                    agent.modes.push(Mode { scene_mode: m, score, positions, covariances });
                }
                agent.modes.sort_by(|a, b| b.score.total_cmp(&a.score));
            }
            agents.push(agent);
        }
        scenes.push(ScenePrediction { scenario_id: batch.scenario_id(s).to_owned(), agents });
    }
    Ok(scenes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_duplicate_modes_are_suppressed_and_scores_renormalised() {
        let line = |offset: f32| (0..80).map(|t| [t as f32, offset]).collect::<Vec<_>>();
        // Modes 0 and 1 are 1 m apart (duplicates for a vehicle), mode 2 is 10 m away.
        let means = vec![line(0.0), line(1.0), line(10.0)];
        let scores = suppress(&[0.5, 0.3, 0.2], &means, suppression_threshold(0));
        assert!((scores[1] - 1e-3 / 0.701).abs() < 1e-6, "{scores:?}");
        assert!((scores.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        // A pedestrian's threshold is 1 m: the same modes all stay.
        let scores = suppress(&[0.5, 0.3, 0.2], &means, suppression_threshold(1));
        assert!(scores[1] > 0.29);
    }
}
