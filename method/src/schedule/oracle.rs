//! The lookahead oracle: the ceiling of one-step greedy step-size choice.

use super::{StepChoice, StepSizeRule};
use crate::npg::MetaEpisode;
use crate::rng::Rng;
use crate::Result;

/// The lookahead oracle: at every meta-step, tries each h of `grid` on a fresh batch and
/// keeps the best. It is the ceiling of one-step greedy step-size choice (with the same
/// batch size as training), bought with `grid.len()` extra batches per meta-step, which
/// the meta-episode counts.
#[derive(Debug, Clone, PartialEq)]
pub struct Oracle {
    /// The candidate step sizes, in increasing order.
    pub grid: Vec<f64>,
}

impl StepSizeRule for Oracle {
    fn name(&self) -> String {
        "oracle".into()
    }
    fn choose_at(&self, _: usize, ep: &mut MetaEpisode<'_>, rng: &mut Rng) -> Result<StepChoice> {
        if ep.guarded() {
            // No step is taken whatever h is: nothing to look at.
            return Ok(StepChoice::plain(self.grid[0]));
        }
        let mut best = (self.grid[0], f64::NEG_INFINITY);
        for &h in &self.grid {
            let j = ep.lookahead(h, rng)?;
            // Strictly better only: ties go to the smaller, more cautious step.
            if j > best.1 {
                best = (h, j);
            }
        }
        Ok(StepChoice::plain(best.0))
    }
}
