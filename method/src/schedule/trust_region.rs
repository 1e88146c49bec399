//! The trust-region step of NPG: the step whose second-order KL equals a bound δ.

use super::{StepChoice, StepSizeRule};
use crate::npg::MetaEpisode;
use crate::rng::Rng;
use crate::Result;

/// The trust-region step of NPG as TRPO runs it: the h whose KL divergence, estimated from
/// the Fisher matrix, equals the bound δ, h = sqrt(2δ / dᵀF d) for the unit natural direction
/// d, clipped to the meta action's range [`h_min`, `h_max`] that every rule acts in.
///
/// [`h_min`]: TrustRegion::h_min
/// [`h_max`]: TrustRegion::h_max
#[derive(Debug, Clone, PartialEq)]
pub struct TrustRegion {
    /// The KL bound δ.
    pub delta: f64,
    /// Smallest step size.
    pub h_min: f64,
    /// Largest step size.
    pub h_max: f64,
}

impl StepSizeRule for TrustRegion {
    fn name(&self) -> String {
        format!("kl({})", self.delta)
    }
    fn choose_at(&self, _: usize, ep: &mut MetaEpisode<'_>, _: &mut Rng) -> Result<StepChoice> {
        // Guarded (no step is taken) or a flat Fisher: the largest step.
        let h = ep.trust_region_step(self.delta).unwrap_or(self.h_max);
        Ok(StepChoice::plain(h.clamp(self.h_min, self.h_max)))
    }
    fn deterministic(&self) -> bool {
        true
    }
}
