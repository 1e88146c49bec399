//! The step a KL bound or TRPO's line search makes along the natural direction: the math
//! of the trust-region baselines, and of the learned rule's meta action when it is a KL
//! bound (`meta.kl_action`) or a multiple of the line search's step
//! (`meta.line_search_scale`), written once for both.

use super::meta_episode::MetaEpisode;
use crate::Result;

/// The factor each backtrack of TRPO's line search multiplies the step by.
pub const TRPO_SHRINK: f64 = 0.8;
/// Steps TRPO's line search tries, the full one first.
pub const TRPO_TRIES: usize = 10;

impl MetaEpisode<'_> {
    /// The step length of the learned rule's meta action `action`: the action itself in step
    /// units (the thesis), or, under `meta.kl_action`, the step of the KL bound δ = `action`
    /// (δ = 10^`action` with `meta.kl_action.log`)
    /// as [`crate::schedule::TrustRegion`] makes it, bit for bit
    /// ([`MetaEpisode::kl_step_length`]), or as TRPO's line search makes it when
    /// `meta.kl_action.line_search` is set ([`MetaEpisode::line_search_step`] with TRPO's
    /// settings), or, under `meta.line_search_scale`, `action` times the step that line
    /// search accepts ([`MetaEpisode::scaled_line_search_step`]); the longest step is
    /// `eval.baseline_h_max`. An error where the line search's estimates are not finite.
    pub fn step_length(&self, action: f64) -> Result<f64> {
        match (
            &self.config.meta.kl_action,
            &self.config.meta.line_search_scale,
        ) {
            (Some(kl), _) if kl.line_search => {
                self.line_search_step(kl.delta(action), TRPO_SHRINK, TRPO_TRIES, self.step_cap())
            }
            (Some(kl), _) => Ok(self.kl_step_length(kl.delta(action))),
            (None, Some(scale)) => self.scaled_line_search_step(action, scale.delta),
            (None, None) => Ok(action),
        }
    }

    /// `m` times the step TRPO's line search of the KL bound `delta` accepts on the current
    /// batch (0 where it accepts none), at most `eval.baseline_h_max`: the step of the meta
    /// action m under `meta.line_search_scale`. An error where the search's estimates are
    /// not finite.
    pub fn scaled_line_search_step(&self, m: f64, delta: f64) -> Result<f64> {
        let unit = self.line_search_step(delta, TRPO_SHRINK, TRPO_TRIES, self.step_cap())?;
        Ok((m * unit).min(self.step_cap()))
    }

    /// The longest step a KL bound may make: the baselines' (`eval.baseline_h_max`).
    fn step_cap(&self) -> f64 {
        self.config.eval.baseline_h_max(self.config.meta.h_max)
    }

    /// The trust-region step of the KL bound δ = `action`, sqrt(2δ / dᵀ(F + δI)d), at most
    /// `eval.baseline_h_max`; a flat F, or the guard (which makes no step whatever the
    /// length), gives that cap. Where the importance features of a KL bound are taken.
    pub fn kl_step_length(&self, action: f64) -> f64 {
        let top = self.step_cap();
        self.trust_region_step(action).map_or(top, |h| h.min(top))
    }

    /// The step whose second-order KL estimate equals δ: sqrt(2δ / dᵀ(F + δI)d) for the unit
    /// natural direction d; `None` when the guard holds the step back or F is flat.
    pub fn trust_region_step(&self, delta: f64) -> Option<f64> {
        match self.fisher_norm_sq() {
            Some(q) if q > 0.0 => Some((2.0 * delta / q).sqrt()),
            _ => None,
        }
    }

    /// TRPO's backtracking line search (Schulman et al. 2015, appendix C) on the natural
    /// direction: from the trust-region step of δ (at most `h_max`), multiply by `shrink`
    /// until the importance-sampled gain on the current batch is positive and the exact KL
    /// on its states is at most δ, trying `tries` steps in all; 0 (no step) when none
    /// passes, as TRPO keeps the old policy, and when the guard holds the step back.
    pub fn line_search_step(
        &self,
        delta: f64,
        shrink: f64,
        tries: usize,
        h_max: f64,
    ) -> Result<f64> {
        let Some(full) = self.trust_region_step(delta) else {
            return Ok(0.0);
        };
        let j = self.estimate().j;
        let mut h = full.min(h_max);
        for _ in 0..tries {
            let gain = self.importance_estimate(h)?.j - j;
            // A NaN gain or KL (a step so long that the estimate broke) fails the test too.
            if gain > 0.0 && self.exact_kl(h)? <= delta {
                return Ok(h);
            }
            h *= shrink;
        }
        Ok(0.0)
    }
}
