//! Dynamic loss scaling for f16-mixed training, as torch.amp's GradScaler does it: the loss is
//! multiplied by the scale before the backward pass so that small gradients survive f16, and
//! the gradients are divided by it before clipping. A step whose gradients are not finite
//! (after the all-reduce, so every rank decides the same) is skipped and halves the scale;
//! `growth_steps` clean steps in a row double it. Scales stay powers of two when they start as
//! one, so scaling and unscaling are exact.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossScaler {
    pub scale: f32,
    /// Clean steps since the scale last changed.
    pub clean_steps: u64,
}

impl LossScaler {
    pub fn new(start: f32) -> Self {
        LossScaler { scale: start, clean_steps: 0 }
    }

    /// Below 1 after overflows: the gradients overflow f16 even unscaled, which is divergence
    /// (the non-finite guard counts such steps), not a scale still to be found.
    pub fn diverging(&self) -> bool {
        self.scale < 1.0
    }

    /// Takes in whether this step's unscaled gradients were finite.
    pub fn update(&mut self, finite: bool, growth_steps: u64) {
        if finite {
            self.clean_steps += 1;
            if self.clean_steps >= growth_steps {
                self.scale *= 2.0;
                self.clean_steps = 0;
            }
        } else {
            self.scale *= 0.5;
            self.clean_steps = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_overflow_halves_the_scale_and_clean_steps_double_it() {
        let mut s = LossScaler::new(65_536.0);
        s.update(true, 3);
        s.update(true, 3);
        assert_eq!(s, LossScaler { scale: 65_536.0, clean_steps: 2 });
        s.update(false, 3);
        assert_eq!(s, LossScaler { scale: 32_768.0, clean_steps: 0 }, "an overflow restarts the count");
        for _ in 0..3 {
            s.update(true, 3);
        }
        assert_eq!(s, LossScaler { scale: 65_536.0, clean_steps: 0 });
        assert!(!s.diverging());
        let mut low = LossScaler::new(1.0);
        assert!(!low.diverging());
        low.update(false, 3);
        assert!(low.diverging(), "overflowing at scale 1 is divergence");
    }
}
