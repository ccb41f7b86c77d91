//! Training-time augmentation, seeded per (seed, epoch, scene position) so that a batch is the
//! same whoever builds it: history dropout on masks only, and a random shift and rotation of
//! the scene frame.

use scenemotion_rng::Rng;

use crate::layout::{AGENT_FEATURES, SceneMut};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Augmentation {
    /// Probability of dropping a history token (masks only; the current focal step is kept).
    pub dropout: f64,
    /// Largest translation of the scene frame, metres.
    pub max_shift: f64,
    /// Largest rotation of the scene frame, radians.
    pub max_rotation: f64,
}

impl Augmentation {
    /// MODEL.md's settings: p = 0.15, up to 50 m and pi.
    pub const PAPER: Augmentation = Augmentation { dropout: 0.15, max_shift: 50.0, max_rotation: std::f64::consts::PI };

    pub fn apply(&self, scene: &mut SceneMut<'_>, seed: u64, epoch: u64) {
        let position = *scene.position;
        let mut rng = Rng::for_item(seed ^ 0x5eed_a116_0000_0000 ^ epoch.rotate_left(32), position);
        // Which focal steps hold features, before dropout hides some of them.
        let seen: Vec<Vec<u8>> = scene.views.iter().map(|view| view.focal_mask.to_vec()).collect();
        let p = self.dropout;
        let mut drop = |mask: &mut [u8]| {
            for m in mask.iter_mut() {
                if rng.chance(p) {
                    *m = 0;
                }
            }
        };
        for view in scene.views.iter_mut() {
            let history = view.focal_mask.len();
            drop(&mut view.focal_mask[..history - 1]);
            drop(view.other_mask);
            drop(view.light_mask);
            drop(view.map_mask);
            // The reference takes a view as valid when any focal step survives dropout: a view
            // of an agent not seen now whose steps were all dropped becomes padding.
            if *view.view_valid == 1 && view.focal_mask.iter().all(|&m| m == 0) {
                *view.view_valid = 0;
                view.roles.fill(0);
            }
        }
        let angle = rng.range(-self.max_rotation, self.max_rotation);
        let radius = self.max_shift * rng.unit().sqrt();
        let direction = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
        let shift = [radius * direction.cos(), radius * direction.sin()];
        let moved = SceneShift { cos: angle.cos(), sin: angle.sin(), shift };
        for (view, seen) in scene.views.iter_mut().zip(&seen) {
            if *view.view_valid == 0 {
                continue;
            }
            if seen.last() == Some(&1) {
                let p = moved.point(f64::from(view.ref_pos[0]), f64::from(view.ref_pos[1]));
                view.ref_pos.copy_from_slice(&[p[0] as f32, p[1] as f32]);
                let heading = f64::from(view.ref_rot[2]).atan2(f64::from(view.ref_rot[0])) + angle;
                let (hc, hs) = (heading.cos() as f32, heading.sin() as f32);
                view.ref_rot.copy_from_slice(&[hc, -hs, hs, hc]);
            } else {
                // An agent not seen now has the scene frame as its own (see `views`): its pose
                // stays at the origin and its features and targets move with the frame.
                moved.features(view.focal_cont, seen);
                for (target, &valid) in view.target.chunks_exact_mut(2).zip(view.target_mask.iter()) {
                    if valid == 1 {
                        let p = moved.point(f64::from(target[0]), f64::from(target[1]));
                        target.copy_from_slice(&[p[0] as f32, p[1] as f32]);
                    }
                }
            }
        }
    }
}

/// The new scene frame in the old one's coordinates: rotate, then shift.
struct SceneShift {
    cos: f64,
    sin: f64,
    shift: [f64; 2],
}

impl SceneShift {
    fn vector(&self, x: f64, y: f64) -> [f64; 2] {
        [self.cos * x - self.sin * y, self.sin * x + self.cos * y]
    }

    fn point(&self, x: f64, y: f64) -> [f64; 2] {
        let v = self.vector(x, y);
        [v[0] + self.shift[0], v[1] + self.shift[1]]
    }

    /// Moves the agent-step features of the steps in `seen`: position, heading and velocity.
    fn features(&self, focal: &mut [f32], seen: &[u8]) {
        for (step, _) in focal.chunks_exact_mut(AGENT_FEATURES).zip(seen).filter(|(_, s)| **s == 1) {
            let at = |i: usize| f64::from(step[i]);
            let p = self.point(at(0), at(1));
            let heading = self.vector(at(2), at(3));
            let velocity = self.vector(at(4), at(5));
            for (i, value) in [p[0], p[1], heading[0], heading[1], velocity[0], velocity[1]].into_iter().enumerate() {
                step[i] = value as f32;
            }
        }
    }
}
