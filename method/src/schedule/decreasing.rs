//! The thesis's decreasing step size α/t.

use super::{MetaStateRule, StepChoice};
use crate::rng::Rng;

/// The thesis's linearly decreasing step size α/t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decreasing(pub f64);

impl MetaStateRule for Decreasing {
    fn name(&self) -> String {
        format!("{}/t", self.0)
    }
    fn choose(&self, t: usize, _: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice::plain(self.0 / t.max(1) as f64)
    }
    fn deterministic(&self) -> bool {
        true
    }
}
