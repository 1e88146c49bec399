//! Step-size rules: how a meta-episode picks h at each meta-step.
//!
//! Most rules see only the meta state ([`MetaStateRule`]): the schedules, the exploration
//! draws and the learned greedy rule. Two baselines look further, at the meta-episode itself
//! ([`StepSizeRule`]): the lookahead [`Oracle`] tries every h on fresh batches, [`Hoof`]
//! weighs the current batch by importance sampling, and [`TrustRegion`] reads the Fisher
//! matrix; TRPO's [`LineSearch`] backtracks on the current batch; [`KlAdaptive`] adapts
//! the last step to the KL it made.
//!
//! Each rule is a file of this folder; [`baselines`] is the registry of those the
//! experiment and the Python package score, so that adding a rule touches its own file and
//! one line there. The math the trust-region rules share with the learned rule's KL meta
//! action (the step of a KL bound, TRPO's line search) lives with the meta-episode
//! ([`crate::npg`]), which both call.

mod cautious;
mod decreasing;
mod epsilon_greedy;
mod fixed;
mod greedy;
mod hoof;
mod kl_adaptive;
mod line_search;
mod oracle;
mod trust_region;
mod uniform;

pub use cautious::Cautious;
pub use decreasing::Decreasing;
pub use epsilon_greedy::EpsilonGreedy;
pub use fixed::Fixed;
pub use greedy::Greedy;
pub use hoof::Hoof;
pub use kl_adaptive::{KlAdaptive, KL_ADAPTIVE_FACTOR};
pub use line_search::LineSearch;
pub use oracle::Oracle;
pub use trust_region::TrustRegion;
pub use uniform::Uniform;

use crate::config::Config;
use crate::npg::MetaEpisode;
use crate::rng::Rng;
use crate::Result;

/// A rule that picks the step size h at meta-step `t` (1-based) of a meta-episode.
///
/// Rules hold no per-episode state, so one rule serves many meta-episodes at once: a rule
/// that needs randomness draws it from the `rng` it is given, one that remembers the last
/// step reads it from the meta-episode ([`MetaEpisode::previous_step`]).
pub trait StepSizeRule: Send + Sync {
    /// A short name for tables and plots, e.g. `fixed(5)`.
    fn name(&self) -> String;
    /// The step size for meta-step `t` of `ep`, with the model that chose it; an error when
    /// what the rule looked at was not finite.
    fn choose_at(&self, t: usize, ep: &mut MetaEpisode<'_>, rng: &mut Rng) -> Result<StepChoice>;
    /// Whether the rule's choice is a function of the meta-episode alone: it draws no random
    /// numbers and changes nothing of the meta-episode (no lookahead batches). Under common
    /// random numbers a meta-episode is then a function of the step sizes chosen so far, so
    /// an evaluation runs such rules together and lets those that chose alike share one
    /// meta-episode ([`crate::pipeline::evaluate_in`]). A rule that is not says false (the
    /// default), and runs alone.
    fn deterministic(&self) -> bool {
        false
    }
    /// Whether the rule's h is the learned rule's meta action — true for the learned rule
    /// and the exploration that makes its data — which under `meta.kl_action` is a KL bound
    /// and under `meta.line_search_scale` a multiple of the line search's step, each of which
    /// the meta-episode turns into a step ([`step_length`]); false (the default) for a rule
    /// that sets the step length itself, as every baseline does.
    fn chooses_meta_action(&self) -> bool {
        false
    }
}

/// The step length a meta-episode makes for `choice` of `rule`: its meta action's step
/// ([`MetaEpisode::step_length`]) for the learned rule and its exploration, h itself for
/// every other rule.
pub fn step_length<R: StepSizeRule + ?Sized>(
    rule: &R,
    ep: &MetaEpisode<'_>,
    choice: &StepChoice,
) -> Result<f64> {
    if rule.chooses_meta_action() {
        ep.step_length(choice.h)
    } else {
        Ok(choice.h)
    }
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
    /// Whether the choice is a function of `t` and x alone, drawing no random numbers
    /// ([`StepSizeRule::deterministic`]).
    fn deterministic(&self) -> bool {
        false
    }
    /// Whether h is the learned rule's meta action ([`StepSizeRule::chooses_meta_action`]).
    fn chooses_meta_action(&self) -> bool {
        false
    }
}

impl<R: MetaStateRule> StepSizeRule for R {
    fn name(&self) -> String {
        MetaStateRule::name(self)
    }
    fn choose_at(&self, t: usize, ep: &mut MetaEpisode<'_>, rng: &mut Rng) -> Result<StepChoice> {
        Ok(self.choose(t, ep.meta_state(), rng))
    }
    fn deterministic(&self) -> bool {
        MetaStateRule::deterministic(self)
    }
    fn chooses_meta_action(&self) -> bool {
        MetaStateRule::chooses_meta_action(self)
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

/// `n` evenly spaced step sizes from `lo` to `hi` inclusive (`lo` alone when `n` < 2).
pub fn grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if n < 2 {
        return vec![lo];
    }
    (0..n)
        .map(|k| lo + (hi - lo) * k as f64 / (n - 1) as f64)
        .collect()
}

/// The baselines `config` asks for, in the order the tables list them: every fixed α, α/t,
/// every trust-region δ, every line-search δ, every KL-adaptive target and every HOOF bound.
/// Those that set h themselves reach up to `eval.baseline_h_max`. Not the lookahead oracle:
/// its extra batches are a ceiling's cost, which a caller adds when it wants the row.
pub fn baselines(config: &Config) -> Vec<Box<dyn StepSizeRule>> {
    let mut rules: Vec<Box<dyn StepSizeRule>> = Vec::new();
    for &a in &config.eval.fixed_alphas {
        rules.push(Box::new(Fixed(a)));
    }
    rules.push(Box::new(Decreasing(config.eval.decreasing_alpha)));
    let (h_min, h_max) = (config.meta.h_min, config.meta.h_max);
    let top = config.eval.baseline_h_max(h_max);
    for &delta in &config.eval.trust_region_deltas {
        rules.push(Box::new(TrustRegion {
            delta,
            h_min,
            h_max: top,
        }));
    }
    for &delta in &config.eval.line_search_deltas {
        rules.push(Box::new(LineSearch::trpo(delta, top)));
    }
    for &target in &config.eval.kl_targets {
        rules.push(Box::new(KlAdaptive {
            target,
            factor: KL_ADAPTIVE_FACTOR,
            h_min,
            h_max: top,
        }));
    }
    let grid = hoof_grid(config, top);
    for kl_bound in config.eval.hoof_bounds() {
        rules.push(Box::new(Hoof {
            grid: grid.clone(),
            kl_bound,
        }));
    }
    rules
}

/// HOOF's candidate step sizes: the oracle's spacing over [h_min, h_max], continued up to
/// the baselines' longest step `top` (at least `eval.candidates` of them).
fn hoof_grid(config: &Config, top: f64) -> Vec<f64> {
    let (h_min, h_max) = (config.meta.h_min, config.meta.h_max);
    let spacing = (h_max - h_min) / (config.eval.candidates - 1) as f64;
    let n = ((top - h_min) / spacing).round() as usize + 1;
    grid(h_min, top, n.max(config.eval.candidates))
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
