//! The uniform draw of h that makes Phase 1's data.

use super::{MetaStateRule, StepChoice};
use crate::rng::Rng;
use rand::Rng as _;

/// h ~ U(h_min, h_max): the exploration of Phase 1 (thesis Algorithm 10, line 9).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uniform {
    /// Smallest h.
    pub h_min: f64,
    /// Largest h.
    pub h_max: f64,
}

impl MetaStateRule for Uniform {
    fn name(&self) -> String {
        format!("uniform[{}, {}]", self.h_min, self.h_max)
    }
    fn choose(&self, _: usize, _: &[f64], rng: &mut Rng) -> StepChoice {
        StepChoice::plain(self.h_min + (self.h_max - self.h_min) * rng.random::<f64>())
    }
    fn chooses_meta_action(&self) -> bool {
        true
    }
}
