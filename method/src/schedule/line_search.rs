//! TRPO's backtracking line search on the natural direction.

use super::{StepChoice, StepSizeRule};
use crate::npg::{MetaEpisode, TRPO_SHRINK, TRPO_TRIES};
use crate::rng::Rng;
use crate::Result;

/// TRPO's backtracking line search (Schulman et al. 2015, appendix C) on the natural
/// direction with a fixed KL bound δ, as [`MetaEpisode::line_search_step`] makes it.
#[derive(Debug, Clone, PartialEq)]
pub struct LineSearch {
    /// The KL bound δ.
    pub delta: f64,
    /// The factor each backtrack multiplies the step by.
    pub shrink: f64,
    /// Steps tried, the full one first.
    pub tries: usize,
    /// Largest step size.
    pub h_max: f64,
}

impl LineSearch {
    /// TRPO's usual settings: shrink by 0.8, ten tries ([`TRPO_SHRINK`], [`TRPO_TRIES`]).
    pub fn trpo(delta: f64, h_max: f64) -> Self {
        LineSearch {
            delta,
            shrink: TRPO_SHRINK,
            tries: TRPO_TRIES,
            h_max,
        }
    }
}

impl StepSizeRule for LineSearch {
    fn name(&self) -> String {
        format!("ls({})", self.delta)
    }
    fn choose_at(&self, _: usize, ep: &mut MetaEpisode<'_>, _: &mut Rng) -> Result<StepChoice> {
        ep.line_search_step(self.delta, self.shrink, self.tries, self.h_max)
            .map(StepChoice::plain)
    }
    fn deterministic(&self) -> bool {
        true
    }
}
