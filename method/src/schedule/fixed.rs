//! A constant step size α.

use super::{MetaStateRule, StepChoice};
use crate::rng::Rng;

/// A constant step size α.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fixed(pub f64);

impl MetaStateRule for Fixed {
    fn name(&self) -> String {
        format!("fixed({})", self.0)
    }
    fn choose(&self, _: usize, _: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice::plain(self.0)
    }
    fn deterministic(&self) -> bool {
        true
    }
}
