//! HOOF (Paul et al. 2019): the best candidate step by importance sampling on the current batch, within a KL bound.

use super::{StepChoice, StepSizeRule};
use crate::npg::MetaEpisode;
use crate::rng::Rng;
use crate::Result;

/// A HOOF-style rule (Paul et al. 2019): among the candidates of `grid`, the h whose
/// θ + h·ĝ has the highest return by weighted importance sampling on the current batch,
/// among those whose estimated KL(π_θ ‖ π_θ+hĝ) is at most `kl_bound` (where the weights
/// are still informative). No meta-training, no extra samples.
#[derive(Debug, Clone, PartialEq)]
pub struct Hoof {
    /// The candidate step sizes, in increasing order.
    pub grid: Vec<f64>,
    /// The largest KL divergence a candidate may have from the current policy.
    pub kl_bound: f64,
}

impl StepSizeRule for Hoof {
    fn name(&self) -> String {
        format!("hoof({})", self.kl_bound)
    }
    fn choose_at(&self, _: usize, ep: &mut MetaEpisode<'_>, _: &mut Rng) -> Result<StepChoice> {
        let mut best = (self.grid[0], f64::NEG_INFINITY);
        if ep.guarded() {
            return Ok(StepChoice::plain(best.0));
        }
        for &h in &self.grid {
            let est = ep.importance_estimate(h)?;
            if est.kl <= self.kl_bound && est.j > best.1 {
                best = (h, est.j);
            }
        }
        Ok(StepChoice::plain(best.0))
    }
    fn deterministic(&self) -> bool {
        true
    }
}
