//! Training-time augmentation, seeded per (seed, epoch, scene position) so that a batch is the
//! same whoever builds it: history dropout on masks only, and a random shift and rotation of
//! the scene frame.

use scenemotion_rng::Rng;

use crate::layout::SceneMut;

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
        }
        let angle = rng.range(-self.max_rotation, self.max_rotation);
        let radius = self.max_shift * rng.unit().sqrt();
        let direction = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
        let shift = [radius * direction.cos(), radius * direction.sin()];
        let (c, s) = (angle.cos(), angle.sin());
        for view in scene.views.iter_mut() {
            if *view.view_valid == 0 {
                continue;
            }
            let (x, y) = (f64::from(view.ref_pos[0]), f64::from(view.ref_pos[1]));
            view.ref_pos[0] = (c * x - s * y + shift[0]) as f32;
            view.ref_pos[1] = (s * x + c * y + shift[1]) as f32;
            let heading = f64::from(view.ref_rot[2]).atan2(f64::from(view.ref_rot[0])) + angle;
            let (hc, hs) = (heading.cos() as f32, heading.sin() as f32);
            view.ref_rot.copy_from_slice(&[hc, -hs, hs, hc]);
        }
    }
}
