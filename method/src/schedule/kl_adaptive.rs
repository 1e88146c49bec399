//! The KL-adaptive step of PPO-style training: the last step resized by the KL it made.

use super::{StepChoice, StepSizeRule};
use crate::npg::MetaEpisode;
use crate::rng::Rng;
use crate::Result;

/// The KL-adaptive step of PPO-style training (as in rl_games and skrl): keep the last step
/// size, multiply it by `factor` when the last step's exact KL was below target/2, divide
/// it when above 2·target, within [`h_min`, `h_max`]. The first step is the trust-region
/// step of the target. Its memory is the meta-episode's previous step
/// ([`MetaEpisode::previous_step`]), so one rule still serves many meta-episodes.
///
/// [`h_min`]: KlAdaptive::h_min
/// [`h_max`]: KlAdaptive::h_max
#[derive(Debug, Clone, PartialEq)]
pub struct KlAdaptive {
    /// The KL the schedule steers to.
    pub target: f64,
    /// The factor of one adjustment (1.5 in those libraries).
    pub factor: f64,
    /// Smallest step size.
    pub h_min: f64,
    /// Largest step size.
    pub h_max: f64,
}

impl StepSizeRule for KlAdaptive {
    fn name(&self) -> String {
        format!("kl-adaptive({})", self.target)
    }
    fn choose_at(&self, _: usize, ep: &mut MetaEpisode<'_>, _: &mut Rng) -> Result<StepChoice> {
        let start = || ep.trust_region_step(self.target).unwrap_or(self.h_max);
        let h = match ep.previous_step() {
            // A step size of 0 cannot grow by factors: start again from the target's step.
            Some((h, _)) if h <= 0.0 => start(),
            Some((h, effect)) if effect.kl > 2.0 * self.target => h / self.factor,
            Some((h, effect)) if effect.kl < 0.5 * self.target => h * self.factor,
            Some((h, _)) => h,
            None => start(),
        };
        Ok(StepChoice::plain(h.clamp(self.h_min, self.h_max)))
    }
    fn deterministic(&self) -> bool {
        true
    }
}

/// The factor of one adjustment of the KL-adaptive step, as in rl_games and skrl.
pub const KL_ADAPTIVE_FACTOR: f64 = 1.5;
