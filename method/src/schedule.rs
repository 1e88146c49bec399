//! Step-size rules: how a meta-episode picks h at each meta-step.
//!
//! Most rules see only the meta state ([`MetaStateRule`]): the schedules, the exploration
//! draws and the learned greedy rule. Two baselines look further, at the meta-episode itself
//! ([`StepSizeRule`]): the lookahead [`Oracle`] tries every h on fresh batches, [`Hoof`]
//! weighs the current batch by importance sampling, and [`TrustRegion`] reads the Fisher
//! matrix; TRPO's [`LineSearch`] backtracks on the current batch; [`KlAdaptive`] adapts
//! the last step to the KL it made.

use crate::config::Config;
use crate::fqi::FqiModel;
use crate::npg::{MetaEpisode, TRPO_SHRINK, TRPO_TRIES};
use crate::rng::Rng;
use crate::Result;
use rand::Rng as _;
use std::sync::Arc;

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
    fn deterministic(&self) -> bool {
        true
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
        // Guarded (no step is taken) or a flat Fisher: the largest step.
        let h = ep.trust_region_step(self.delta).unwrap_or(self.h_max);
        Ok(StepChoice::plain(h.clamp(self.h_min, self.h_max)))
    }
    fn deterministic(&self) -> bool {
        true
    }
}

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
    fn deterministic(&self) -> bool {
        true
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
    fn deterministic(&self) -> bool {
        true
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
    fn chooses_meta_action(&self) -> bool {
        true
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
    fn deterministic(&self) -> bool {
        true
    }
    fn chooses_meta_action(&self) -> bool {
        true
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
    fn chooses_meta_action(&self) -> bool {
        true
    }
}

/// The factor of one adjustment of the KL-adaptive step, as in rl_games and skrl.
pub const KL_ADAPTIVE_FACTOR: f64 = 1.5;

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
