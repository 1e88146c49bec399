//! Step-size rules: how a meta-episode picks h at each meta-step.
//!
//! Most rules see only the meta state ([`MetaStateRule`]): the schedules, the exploration
//! draws and the learned greedy rule. Two baselines look further, at the meta-episode itself
//! ([`StepSizeRule`]): the lookahead [`Oracle`] tries every h on fresh batches, [`Hoof`]
//! weighs the current batch by importance sampling, and [`TrustRegion`] reads the Fisher
//! matrix.

use crate::fqi::FqiModel;
use crate::npg::MetaEpisode;
use crate::rng::Rng;
use crate::Result;
use rand::Rng as _;
use std::sync::Arc;

/// A rule that picks the step size h at meta-step `t` (1-based) of a meta-episode.
///
/// Rules hold no per-episode state, so one rule serves many meta-episodes at once; a rule
/// that needs randomness draws it from the `rng` it is given.
pub trait StepSizeRule: Send + Sync {
    /// A short name for tables and plots, e.g. `fixed(5)`.
    fn name(&self) -> String;
    /// The step size for meta-step `t` of `ep`, with the model that chose it; an error when
    /// what the rule looked at was not finite.
    fn choose_at(&self, t: usize, ep: &mut MetaEpisode<'_>, rng: &mut Rng) -> Result<StepChoice>;
}

/// A rule that picks h from the meta state x alone (thesis eq. 4.32 for the learned one).
pub trait MetaStateRule: Send + Sync {
    /// A short name for tables and plots, e.g. `fixed(5)`.
    fn name(&self) -> String;
    /// The step size for meta-step `t` in meta state `x`, with the model that chose it.
    fn choose(&self, t: usize, x: &[f64], rng: &mut Rng) -> StepChoice;
    /// The step size alone.
    fn step_size(&self, t: usize, x: &[f64], rng: &mut Rng) -> f64 {
        self.choose(t, x, rng).h
    }
}

impl<R: MetaStateRule> StepSizeRule for R {
    fn name(&self) -> String {
        MetaStateRule::name(self)
    }
    fn choose_at(&self, t: usize, ep: &mut MetaEpisode<'_>, rng: &mut Rng) -> Result<StepChoice> {
        Ok(self.choose(t, &ep.meta_state(), rng))
    }
}

/// `n` evenly spaced step sizes from `lo` to `hi` inclusive (`lo` alone when `n` < 2).
pub fn grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if n < 2 {
        return vec![lo];
    }
    (0..n)
        .map(|k| lo + (hi - lo) * k as f64 / (n - 1) as f64)
        .collect()
}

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
}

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
        let h = match ep.fisher_norm_sq() {
            Some(q) if q > 0.0 => (2.0 * self.delta / q).sqrt(),
            // Guarded (no step is taken) or a flat Fisher: the largest step.
            _ => self.h_max,
        };
        Ok(StepChoice::plain(h.clamp(self.h_min, self.h_max)))
    }
}

/// A step size and where it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepChoice {
    /// The step size h.
    pub h: f64,
    /// The Q-model version that chose h; `None` for schedules and random draws.
    pub model_version: Option<u64>,
}

impl StepChoice {
    /// A choice made without a model.
    pub fn plain(h: f64) -> Self {
        StepChoice {
            h,
            model_version: None,
        }
    }
}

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
}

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
}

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
}

/// The greedy rule h* = argmax_h Q(x, h) of one FQI iteration (thesis eq. 4.32).
#[derive(Debug, Clone)]
pub struct Greedy {
    /// The learned model.
    pub model: Arc<FqiModel>,
    /// Which iteration's Q (0-based); the last by default.
    pub iteration: usize,
    /// The model's version, recorded in tuples.
    pub version: Option<u64>,
}

impl Greedy {
    /// The greedy rule of the model's last iteration.
    pub fn last(model: Arc<FqiModel>) -> Self {
        let iteration = model.iterations().len() - 1;
        Greedy {
            model,
            iteration,
            version: None,
        }
    }
}

impl MetaStateRule for Greedy {
    fn name(&self) -> String {
        format!("fqi(it {})", self.iteration + 1)
    }
    fn choose(&self, _: usize, x: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice {
            h: self.model.greedy(self.iteration, x).h,
            model_version: self.version,
        }
    }
}

/// With probability 1 − ε the greedy rule of the latest model, otherwise h ~ U(h_min, h_max);
/// uniform while there is no model yet.
#[derive(Debug, Clone)]
pub struct EpsilonGreedy {
    /// The exploration probability ε.
    pub epsilon: f64,
    /// The uniform draw.
    pub uniform: Uniform,
    /// The latest model's greedy rule, once one has arrived.
    pub greedy: Option<Greedy>,
}

impl MetaStateRule for EpsilonGreedy {
    fn name(&self) -> String {
        format!("epsilon-greedy({})", self.epsilon)
    }
    fn choose(&self, t: usize, x: &[f64], rng: &mut Rng) -> StepChoice {
        let explore = rng.random::<f64>() < self.epsilon;
        match &self.greedy {
            Some(g) if !explore => g.choose(t, x, rng),
            _ => self.uniform.choose(t, x, rng),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;

    #[test]
    fn fixed_decreasing_and_uniform() {
        let mut rng = derive(0, &[]);
        assert_eq!(Fixed(2.5).step_size(7, &[], &mut rng), 2.5);
        assert_eq!(Decreasing(8.0).step_size(1, &[], &mut rng), 8.0);
        assert_eq!(Decreasing(8.0).step_size(4, &[], &mut rng), 2.0);
        let u = Uniform {
            h_min: 1.0,
            h_max: 3.0,
        };
        let draws: Vec<f64> = (0..2000).map(|_| u.step_size(1, &[], &mut rng)).collect();
        assert!(draws.iter().all(|h| (1.0..3.0).contains(h)));
        let mean = draws.iter().sum::<f64>() / draws.len() as f64;
        assert!((mean - 2.0).abs() < 0.05, "{mean}");
    }
}
