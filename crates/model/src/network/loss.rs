//! Winner-takes-all loss (MODEL.md section 3): bivariate Gaussian NLL of the ground truth under
//! the winning mode's Cholesky covariance, plus cross-entropy of the mode logits against it.

use burn::prelude::*;
use burn::tensor::activation::log_softmax;

use super::input::Targets;
use super::scene_motion::Output;

/// Joint: one winning mode per scene (modes are scene-wide); marginal: one per agent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Winner {
    Joint,
    Marginal,
}

#[derive(Clone, Debug)]
pub struct LossParts {
    /// `nll + ce`, the value to minimise.
    pub total: Tensor<1>,
    /// Sum of NLL over valid agent-steps, divided by their count.
    pub nll: Tensor<1>,
    /// Sum of cross-entropy over agents with loss, divided by their count.
    pub ce: Tensor<1>,
}

const LOG_TWO_PI: f32 = 1.837_877_1;

/// Steps that count [N, future]: valid ground truth of an agent with a role.
fn counted_steps(x: &Targets) -> Tensor<2> {
    let [n, _] = x.target_valid.dims();
    x.target_valid.clone().float() * x.has_role.clone().float().reshape([n, 1])
}

/// What the loss is divided by: valid agent-steps with a role (for the NLL) and agents with a
/// role and ground truth (for the cross-entropy). Data-parallel trainers sum these over ranks
/// first, so that the sum of the ranks' losses is the loss of the union of their batches.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossCounts {
    pub steps: f32,
    pub agents: f32,
}

impl LossCounts {
    /// The counts of this batch.
    pub fn of(x: &Targets) -> Self {
        let steps = counted_steps(x);
        let agents = steps.clone().sum_dim(1).greater_elem(0.0).float().sum();
        let read = |t: Tensor<1>| t.into_data().iter::<f32>().next().unwrap_or(0.0);
        LossCounts { steps: read(steps.sum()), agents: read(agents) }
    }
}

/// The winning mode of each view [N, 1]: least displacement summed over valid steps, per
/// agent (marginal) or summed over the scene's agents (joint). No gradient flows through it.
pub fn winners(out: &Output, x: &Targets, winner: Winner) -> Tensor<2, Int> {
    let [n, k, f, _] = out.trajectories.dims();
    let mu = out.trajectories.clone().narrow(3, 0, 2).detach();
    let gt = x.target.clone().reshape([n, 1, f, 2]);
    let distance = (gt - mu).powi_scalar(2).sum_dim(3).sqrt().reshape([n, k, f]);
    let displacement = (distance * counted_steps(x).reshape([n, 1, f])).sum_dim(2).reshape([n, k]);
    match winner {
        Winner::Marginal => displacement.argmin(1),
        Winner::Joint => {
            let a = n / x.scenes;
            let per_scene = displacement.reshape([x.scenes, a, k]).sum_dim(1).reshape([x.scenes, k]);
            per_scene.argmin(1).repeat_dim(1, a).reshape([n, 1])
        }
    }
}

/// The loss of the batch, normalised by its own counts.
pub fn loss(out: &Output, x: &Targets, winner: Winner) -> LossParts {
    loss_normalised(out, x, winner, None)
}

/// The loss with the given denominators (at least 1 each), or the batch's own when `None`.
pub fn loss_normalised(out: &Output, x: &Targets, winner: Winner, counts: Option<LossCounts>) -> LossParts {
    let [n, k, f, _] = out.trajectories.dims();
    let device = out.trajectories.device();
    let steps = counted_steps(x);
    let modes = Tensor::<1, Int>::arange(0..k as i64, &device).reshape([1, k]);
    let chosen = modes.equal(winners(out, x, winner)).float(); // [N, K], one-hot

    let pick = (out.trajectories.clone() * chosen.clone().reshape([n, k, 1, 1])).sum_dim(1).reshape([n, f, 5]);
    let column = |t: &Tensor<3>, i: usize| t.clone().narrow(2, i, 1).reshape([n, f]);
    let (mu_x, mu_y, sigma_x, sigma_y, corr) =
        (column(&pick, 0), column(&pick, 1), column(&pick, 2), column(&pick, 3), column(&pick, 4));
    let (gx, gy) = (column(&x.target, 0), column(&x.target, 1));
    // Steps that do not count get sigma 1: padded views output zeros, and 0/0 there would make
    // the sum NaN (and its gradient too, even when multiplied by a zero weight).
    let uncounted = steps.clone().equal_elem(0.0);
    let (sigma_x, sigma_y) = (sigma_x.mask_fill(uncounted.clone(), 1.0), sigma_y.mask_fill(uncounted, 1.0));
    // L^-1 (gt - mu) with L = [[sigma_x, 0], [c, sigma_y]].
    let z1 = (gx - mu_x) / sigma_x.clone();
    let z2 = (gy - mu_y - corr * z1.clone()) / sigma_y.clone();
    let nll = sigma_x.log() + sigma_y.log() + (z1.powi_scalar(2) + z2.powi_scalar(2)).mul_scalar(0.5) + LOG_TWO_PI;
    let nll = (nll * steps.clone()).sum();
    let nll = match counts {
        Some(c) => nll.div_scalar(c.steps.max(1.0)),
        None => nll / steps.clone().sum().clamp_min(1.0),
    };

    // Agents with loss: a role and at least one valid step.
    let agents = steps.sum_dim(1).reshape([n]).greater_elem(0.0).float();
    let ce = (log_softmax(out.logits.clone(), 1) * chosen).sum_dim(1).reshape([n]).neg();
    let ce = (ce * agents.clone()).sum();
    let ce = match counts {
        Some(c) => ce.div_scalar(c.agents.max(1.0)),
        None => ce / agents.sum().clamp_min(1.0),
    };
    LossParts { total: nll.clone() + ce.clone(), nll, ce }
}
