//! The method end to end in one process: generate tuples (Algorithm 10), fit FQI
//! (Algorithm 11), evaluate step-size rules on held-out contexts (Algorithm 12). (One file
//! past 600 lines on purpose: the one meta-episode loop and the three phases built on it read
//! top to bottom, as the thesis's algorithms do.)
//!
//! Training and evaluation contexts come from different streams of the root seed
//! ([`purpose::DATA`] and [`purpose::EVAL`]), so held-out contexts are never trained on. In an
//! evaluation every rule faces the same contexts, the same initial θ and the same random
//! numbers for its batches (common random numbers), as the thesis's comparisons do (§5.2).

use crate::config::{Config, ValidConfig};
use crate::npg::MetaEpisode;
use crate::rng::{self, purpose, Rng};
use crate::schedule::{self, StepChoice, StepSizeRule, Uniform};
use crate::task::Task;
use crate::tuple::{MetaTuple, Provenance};
use crate::Error;
use rayon::prelude::*;

/// One meta-episode run under a rule.
#[derive(Debug)]
pub struct Trace {
    /// The context of the task.
    pub context: Vec<f64>,
    /// The meta-steps made, in order.
    pub steps: Vec<crate::npg::MetaStep>,
    /// Ĵ(θ₀), Ĵ(θ₁), … from the training batches: one more than the steps.
    pub returns: Vec<f64>,
    /// J(θ₀), J(θ₁), … from independent scoring batches, when the streams have a scoring
    /// stream (evaluation); empty otherwise.
    pub scores: Vec<f64>,
    /// Trajectories the rule drew beyond the training batches, in all after each step.
    pub extra_trajectories: Vec<u64>,
    /// Why the meta-episode stopped early, if it did (a non-finite estimate).
    pub error: Option<Error>,
}

/// The task and random streams of one meta-episode.
pub struct EpisodeStreams {
    /// The context c ~ U(c_min, c_max).
    pub context: Vec<f64>,
    /// Drives θ₀ and every training batch.
    pub env_rng: Rng,
    /// Drives the step-size rule's choices (and its lookahead batches).
    pub rule_rng: Rng,
    /// Drives the independent batches that score J(θ_t), if the meta-episode is scored.
    pub score_rng: Option<Rng>,
}

impl EpisodeStreams {
    /// The streams of training meta-episode `episode` of sampler `sampler_id`: split from the
    /// run's root seed, so that every sampler, and an attached one, draws its own tasks.
    pub fn new(config: &Config, sampler_id: u32, episode: u64) -> Self {
        let mut env_rng = rng::derive(
            config.seed,
            &[purpose::DATA, u64::from(sampler_id), episode],
        );
        let context = config.task().env.context_space().sample(&mut env_rng);
        let rule_rng = rng::derive(
            config.seed,
            &[purpose::EXPLORE, u64::from(sampler_id), episode],
        );
        EpisodeStreams {
            context,
            env_rng,
            rule_rng,
            score_rng: None,
        }
    }

    /// The streams of the `k`-th held-out test context: the same for every rule (common
    /// random numbers), and never those of a training meta-episode.
    pub fn held_out(config: &Config, k: usize) -> Self {
        Self::held_out_in(config, Split::Test, k)
    }

    /// The streams of the `k`-th held-out context of `split`: validation and test contexts
    /// and their batches come from disjoint streams.
    pub fn held_out_in(config: &Config, split: Split, k: usize) -> Self {
        let k64 = k as u64;
        EpisodeStreams {
            context: held_out_context_in(config, split, k),
            env_rng: rng::derive(config.seed, &split.path(&[k64, 1])),
            rule_rng: rng::derive(config.seed, &split.path(&[k64, 2])),
            score_rng: Some(rng::derive(config.seed, &split.path(&[k64, 3]))),
        }
    }
}

/// Which held-out contexts an evaluation runs on. An experiment makes every choice (the FQI
/// variant and iteration, the best fixed α, δ, HOOF's bound) on the validation contexts and
/// reports the test contexts, which no choice looked at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Split {
    /// `eval.validation_contexts` contexts for choosing.
    Validation,
    /// `eval.contexts` contexts for reporting (the held-out contexts of a run).
    Test,
    /// `eval.shift.contexts` contexts drawn outside the training box (`eval.shift`): how far
    /// the choices made on validation carry beyond the tasks trained on.
    Shift,
}

impl Split {
    /// `validation` or `test`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Validation => "validation",
            Split::Test => "test",
            Split::Shift => "shift",
        }
    }

    /// How many contexts `config` evaluates on in this split.
    pub fn contexts(self, config: &Config) -> usize {
        match self {
            Split::Validation => config.eval.validation_contexts,
            Split::Test => config.eval.contexts,
            Split::Shift => config.eval.shift.as_ref().map_or(0, |s| s.contexts),
        }
    }

    /// The stream path of this split with `tail` after its purpose.
    fn path(self, tail: &[u64]) -> Vec<u64> {
        let purpose = match self {
            Split::Validation => purpose::VALIDATION,
            Split::Test => purpose::EVAL,
            Split::Shift => purpose::SHIFT,
        };
        std::iter::once(purpose)
            .chain(tail.iter().copied())
            .collect()
    }
}

impl std::str::FromStr for Split {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "validation" => Ok(Split::Validation),
            "test" => Ok(Split::Test),
            "shift" => Ok(Split::Shift),
            _ => Err(Error::config(
                "split",
                format!("must be `validation`, `test` or `shift`, got `{s}`"),
            )),
        }
    }
}

/// Runs up to `meta_horizon` meta-steps on the task of `streams.context` with step sizes
/// from `rule`.
///
/// A non-finite estimate ends the meta-episode early: the steps made before it are kept and
/// the error is returned with them for the caller to count.
pub fn run_meta_episode(
    config: &ValidConfig,
    streams: EpisodeStreams,
    rule: &dyn StepSizeRule,
    meta_horizon: usize,
) -> Trace {
    run_meta_episode_on(config, config.task(), streams, rule, meta_horizon)
}

/// As [`run_meta_episode`], on a task of the caller's.
pub fn run_meta_episode_on(
    config: &ValidConfig,
    task: Task,
    streams: EpisodeStreams,
    rule: &dyn StepSizeRule,
    meta_horizon: usize,
) -> Trace {
    run_rule(config, task, streams, meta_horizon, (rule, true))
}

/// As [`run_meta_episode`], but the steps of the trace carry no meta states (`x` and
/// `x_next` empty): what an evaluation keeps of a meta-episode. The curve is the same; a
/// rule that never reads the meta state does not pay for its importance-sampling features.
pub fn score_meta_episode(
    config: &ValidConfig,
    streams: EpisodeStreams,
    rule: &dyn StepSizeRule,
    meta_horizon: usize,
) -> Trace {
    run_rule(config, config.task(), streams, meta_horizon, (rule, false))
}

/// The meta-episode loop with `rule` alone, the steps with their meta states or without.
fn run_rule(
    config: &ValidConfig,
    task: Task,
    streams: EpisodeStreams,
    meta_horizon: usize,
    (rule, meta_states): (&dyn StepSizeRule, bool),
) -> Trace {
    let mut hook = RuleOnly { rule, meta_states };
    match run_meta_episode_with(config, task, streams, meta_horizon, &mut hook) {
        Ok(trace) => trace,
        Err(never) => match never {},
    }
}

/// What the caller of a meta-episode sees of it, step by step (the hook of
/// [`run_meta_episode_with`]): the rule is asked for before every step, so that a caller may
/// change it between steps (a sampler's ε-greedy rule takes each new model as it arrives),
/// and each meta-step made is handed over as soon as it is made (a sampler publishes it).
pub trait MetaStepHook {
    /// What the hook can fail with; an error ends the meta-episode and is returned.
    type Error;
    /// The rule that chooses the next step.
    fn rule(&self) -> &dyn StepSizeRule;
    /// Whether the steps handed over carry their meta states x and x′ (a tuple needs them;
    /// [`MetaEpisode::advance`] makes a step without).
    fn meta_states(&self) -> bool {
        true
    }
    /// Meta-step `t` (1-based) was made with `choice`.
    fn on_step(
        &mut self,
        t: usize,
        choice: &StepChoice,
        step: &crate::npg::MetaStep,
    ) -> Result<(), Self::Error>;
}

/// A rule and nothing else: the trace is all the caller wants.
struct RuleOnly<'r> {
    rule: &'r dyn StepSizeRule,
    meta_states: bool,
}

impl MetaStepHook for RuleOnly<'_> {
    type Error = std::convert::Infallible;
    fn rule(&self) -> &dyn StepSizeRule {
        self.rule
    }
    fn meta_states(&self) -> bool {
        self.meta_states
    }
    fn on_step(
        &mut self,
        _: usize,
        _: &StepChoice,
        _: &crate::npg::MetaStep,
    ) -> Result<(), Self::Error> {
        Ok(())
    }
}

/// The meta-episode loop, the one every caller runs (generation, evaluation, the sampler
/// process, experiments): up to `meta_horizon` meta-steps on the task of `streams.context`,
/// the rule and each step through `hook`. A non-finite estimate ends the meta-episode early
/// and is recorded in the trace; an error of the hook ends it and is returned.
pub fn run_meta_episode_with<H: MetaStepHook + ?Sized>(
    config: &ValidConfig,
    task: Task,
    streams: EpisodeStreams,
    meta_horizon: usize,
    hook: &mut H,
) -> Result<Trace, H::Error> {
    let EpisodeStreams {
        context,
        env_rng,
        mut rule_rng,
        mut score_rng,
    } = streams;
    let mut trace = Trace {
        context: context.clone(),
        steps: Vec::with_capacity(meta_horizon),
        returns: Vec::with_capacity(meta_horizon + 1),
        scores: Vec::new(),
        extra_trajectories: Vec::new(),
        error: None,
    };
    let mut ep = match MetaEpisode::with_task(config, task, context, env_rng) {
        Ok(ep) => ep,
        Err(e) => {
            trace.error = Some(e);
            return Ok(trace);
        }
    };
    // Scores J(θ_t) from the scoring stream, if there is one; false on a non-finite score.
    let mut score = |ep: &mut MetaEpisode<'_>, trace: &mut Trace| match &mut score_rng {
        Some(rng) => match ep.score(config.eval.score_batch, rng) {
            Ok(j) => {
                trace.scores.push(j);
                true
            }
            Err(e) => {
                trace.error = Some(e);
                false
            }
        },
        None => true,
    };
    trace.returns.push(ep.estimate().j);
    if !score(&mut ep, &mut trace) {
        return Ok(trace);
    }
    for t in 1..=meta_horizon {
        let made = hook
            .rule()
            .choose_at(t, &mut ep, &mut rule_rng)
            .and_then(|choice| {
                let h = schedule::step_length(hook.rule(), &ep, &choice)?;
                let mut step = if hook.meta_states() {
                    ep.step(h)?
                } else {
                    ep.advance(h)?
                };
                step.action = choice.h;
                Ok((step, choice))
            });
        match made {
            Ok((s, choice)) => {
                hook.on_step(t, &choice, &s)?;
                trace.returns.push(s.j_next);
                trace.steps.push(s);
                trace.extra_trajectories.push(ep.extra_trajectories());
            }
            Err(e) => {
                trace.error = Some(e);
                break;
            }
        }
        if !score(&mut ep, &mut trace) {
            break;
        }
    }
    Ok(trace)
}

/// What Phase 1 produced.
#[derive(Debug, Default)]
pub struct Generated {
    /// The tuples, ordered by meta-episode then step; `seq` numbers them densely from 0.
    pub tuples: Vec<MetaTuple>,
    /// Meta-steps the zero-gradient guard held back.
    pub guarded: usize,
    /// Meta-episodes cut short by a non-finite estimate.
    pub failed_episodes: usize,
}

/// Phase 1 (thesis Algorithm 10) for sampler `sampler_id`: meta-episodes `episodes`, each on a
/// fresh context `c ~ U(c_min, c_max)` with h ~ U(h_min, h_max), in parallel. The result does
/// not depend on the thread count.
pub fn generate(
    config: &ValidConfig,
    sampler_id: u32,
    episodes: std::ops::Range<u64>,
) -> Generated {
    let _span = tracing::info_span!(
        "generate",
        sampler_id,
        episodes = episodes.end - episodes.start
    )
    .entered();
    let (h_min, h_max) = config.meta.action_range();
    let rule = Uniform { h_min, h_max };
    let traces: Vec<(u64, Trace)> = episodes
        .into_par_iter()
        .map(|e| {
            let streams = EpisodeStreams::new(config, sampler_id, e);
            (
                e,
                run_meta_episode(config, streams, &rule, config.data.meta_horizon),
            )
        })
        .collect();
    let mut out = Generated::default();
    for (e, trace) in traces {
        if let Some(err) = &trace.error {
            tracing::warn!(episode = e, %err, "meta-episode cut short");
            out.failed_episodes += 1;
        }
        for (k, s) in trace.steps.into_iter().enumerate() {
            out.guarded += usize::from(s.guarded);
            let seq = out.tuples.len() as u64;
            out.tuples.push(s.into_tuple(Provenance {
                sampler_id,
                meta_episode: e,
                step: k as u32,
                seq,
                model_version: None,
            }));
        }
    }
    out
}

/// Learning curves of one rule on the held-out contexts.
#[derive(Debug, Clone)]
pub struct Curve {
    /// The rule's name.
    pub method: String,
    /// `returns[k][t]` = J(θ_t) on context k from the independent scoring batch; t = 0 is
    /// before the first step.
    pub returns: Vec<Vec<f64>>,
    /// `step_sizes[k][t]` = h chosen at meta-step t + 1 on context k.
    pub step_sizes: Vec<Vec<f64>>,
    /// `extra_trajectories[k][t]`: trajectories drawn beyond the training batches, in all,
    /// after meta-step t + 1 on context k (the oracle's lookahead).
    pub extra_trajectories: Vec<Vec<u64>>,
    /// `effects[k][t]`: what meta-step t + 1 did to the policy on context k (its exact KL
    /// and ‖Δθ‖).
    pub effects: Vec<Vec<crate::npg::StepEffect>>,
    /// Meta-episodes cut short by a non-finite estimate.
    pub failed: usize,
}

impl Curve {
    /// The rule's one-number score on each context: the mean of J over meta-steps 1..T
    /// ([`mean_after_start`]).
    pub fn scores(&self) -> Vec<f64> {
        self.returns.iter().map(|r| mean_after_start(r)).collect()
    }

    /// Mean Ĵ over the contexts at each meta-step, over the contexts that reached it.
    pub fn mean_returns(&self) -> Vec<f64> {
        let len = self.returns.iter().map(Vec::len).max().unwrap_or(0);
        (0..len)
            .map(|t| {
                let vals: Vec<f64> = self
                    .returns
                    .iter()
                    .filter_map(|r| r.get(t).copied())
                    .collect();
                vals.iter().sum::<f64>() / vals.len() as f64
            })
            .collect()
    }
}

/// The mean of a curve J(θ₀), J(θ₁), … over the meta-steps after the start (t = 1..T): the
/// one-number score of a rule. NaN when no meta-step was made.
pub fn mean_after_start(curve: &[f64]) -> f64 {
    match curve.get(1..) {
        Some(tail) if !tail.is_empty() => tail.iter().sum::<f64>() / tail.len() as f64,
        _ => f64::NAN,
    }
}

/// Every rule's curves on the same held-out contexts.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The held-out contexts.
    pub contexts: Vec<Vec<f64>>,
    /// One curve per rule, in the order given.
    pub curves: Vec<Curve>,
}

/// The `k`-th held-out test context of the run.
pub fn held_out_context(config: &Config, k: usize) -> Vec<f64> {
    held_out_context_in(config, Split::Test, k)
}

/// The `k`-th held-out context of `split`: uniform in the training box, or for
/// [`Split::Shift`] uniform in `eval.shift`'s box outside the training box (by rejection;
/// the configuration's validation makes sure that region is not empty).
pub fn held_out_context_in(config: &Config, split: Split, k: usize) -> Vec<f64> {
    let space = config.task().env.context_space();
    let seed = config.eval.context_seed.unwrap_or(config.seed);
    let mut rng = rng::derive(seed, &split.path(&[k as u64]));
    match (split, &config.eval.shift) {
        (Split::Shift, Some(shift)) => {
            let wide = crate::env::ContextSpace {
                low: shift.low.clone(),
                high: shift.high.clone(),
            };
            loop {
                let c = wide.sample(&mut rng);
                if !space.contains(&c) {
                    break c;
                }
            }
        }
        _ => space.sample(&mut rng),
    }
}

/// Phase 3 (thesis Algorithm 12): every rule on `config.eval.contexts` held-out contexts for
/// `config.eval.meta_horizon` meta-steps, with common random numbers across rules. J(θ_t)
/// is scored on an independent batch at every meta-step, not on the training batch whose
/// gradient chose the step (that one is optimistic for the rule that picked h on it).
pub fn evaluate(config: &ValidConfig, rules: &[&dyn StepSizeRule]) -> Evaluation {
    evaluate_in(config, Split::Test, rules)
}

/// [`evaluate`] on the held-out contexts of `split`.
///
/// The rules whose choice is a function of the meta-episode alone
/// ([`StepSizeRule::deterministic`]) run together on each context, as a tree: under common
/// random numbers a meta-episode is a function of the step sizes chosen so far, so the rules
/// that chose alike share one meta-episode (the first batch at θ₀ is every rule's, two trust
/// regions clamped to the same largest step are one, and what a step size would do is
/// estimated once for every rule that tries it). Each rule's trace is bit for bit the one it
/// makes alone. The other rules (the oracle's lookahead draws from its own stream) run alone.
pub fn evaluate_in(config: &ValidConfig, split: Split, rules: &[&dyn StepSizeRule]) -> Evaluation {
    let n = split.contexts(config);
    let _span = tracing::info_span!(
        "evaluate",
        split = split.name(),
        rules = rules.len(),
        contexts = n
    )
    .entered();
    let contexts: Vec<Vec<f64>> = (0..n)
        .map(|k| held_out_context_in(config, split, k))
        .collect();
    let (together, alone): (Vec<usize>, Vec<usize>) =
        (0..rules.len()).partition(|&m| rules[m].deterministic());
    let shared: Vec<&dyn StepSizeRule> = together.iter().map(|&m| rules[m]).collect();
    // One job per context for the rules that run together, one per rule and context for
    // the others.
    let jobs: Vec<(Option<usize>, usize)> = (0..n)
        .filter(|_| !shared.is_empty())
        .map(|k| (None, k))
        .chain(
            alone
                .iter()
                .flat_map(|&m| (0..n).map(move |k| (Some(m), k))),
        )
        .collect();
    let done: Vec<Vec<(usize, usize, Trace)>> = jobs
        .par_iter()
        .map(|&(rule, k)| {
            let streams = EpisodeStreams::held_out_in(config, split, k);
            let horizon = config.eval.meta_horizon;
            match rule {
                Some(m) => vec![(m, k, score_meta_episode(config, streams, rules[m], horizon))],
                None => run_together(config, streams, &shared, horizon)
                    .into_iter()
                    .zip(&together)
                    .map(|(trace, &m)| (m, k, trace))
                    .collect(),
            }
        })
        .collect();
    let mut traces: Vec<Vec<Option<Trace>>> = (0..rules.len())
        .map(|_| (0..n).map(|_| None).collect())
        .collect();
    for (m, k, trace) in done.into_iter().flatten() {
        traces[m][k] = Some(trace);
    }
    let curves = rules
        .iter()
        .zip(traces)
        .map(|(rule, of_rule)| {
            let traces = of_rule
                .into_iter()
                .map(|t| t.expect("every rule ran on every context"));
            curve_of(rule.name(), traces)
        })
        .collect();
    Evaluation { contexts, curves }
}

/// The curve of one rule from its trace on every context, in context order.
fn curve_of(method: String, traces: impl ExactSizeIterator<Item = Trace>) -> Curve {
    let n = traces.len();
    let mut c = Curve {
        method,
        returns: Vec::with_capacity(n),
        step_sizes: Vec::with_capacity(n),
        extra_trajectories: Vec::with_capacity(n),
        effects: Vec::with_capacity(n),
        failed: 0,
    };
    for trace in traces {
        c.failed += usize::from(trace.error.is_some());
        c.step_sizes.push(trace.steps.iter().map(|s| s.h).collect());
        c.effects
            .push(trace.steps.iter().map(|s| s.effect).collect());
        c.returns.push(trace.scores);
        c.extra_trajectories.push(trace.extra_trajectories);
    }
    c
}

/// One meta-episode of the tree of [`run_together`]: the rules whose steps were alike so
/// far, the meta-episode they share and its scoring stream.
struct Shared<'c> {
    ep: MetaEpisode<'c>,
    score_rng: Option<Rng>,
    rules: Vec<usize>,
}

/// Per step size chosen on a branch: its rules, what became of them, and their meta-episode
/// if they go on.
type Grown<'c> = Vec<(Vec<usize>, Outcome, Option<Shared<'c>>)>;

/// What became of the rules of one branch at a meta-step.
enum Outcome {
    /// The step was made (and J(θ′) scored, if scored).
    Stepped {
        step: crate::npg::MetaStep,
        extra_trajectories: u64,
        score: Option<Result<f64, Error>>,
    },
    /// The rules' choice, the step or its estimates were not finite.
    Failed(Error),
}

/// Deterministic `rules` on the task of `streams`, every rule's trace as it would be alone
/// (the scores without meta states, as [`score_meta_episode`] gives them), with one
/// meta-episode for the rules that chose alike.
fn run_together(
    config: &ValidConfig,
    streams: EpisodeStreams,
    rules: &[&dyn StepSizeRule],
    meta_horizon: usize,
) -> Vec<Trace> {
    let EpisodeStreams {
        context,
        env_rng,
        rule_rng,
        mut score_rng,
    } = streams;
    let mut traces: Vec<Trace> = rules
        .iter()
        .map(|_| Trace {
            context: context.clone(),
            steps: Vec::with_capacity(meta_horizon),
            returns: Vec::with_capacity(meta_horizon + 1),
            scores: Vec::new(),
            extra_trajectories: Vec::new(),
            error: None,
        })
        .collect();
    let everyone: Vec<usize> = (0..rules.len()).collect();
    let mut ep = match MetaEpisode::with_task(config, config.task(), context, env_rng) {
        Ok(ep) => ep,
        Err(e) => {
            fail(&mut traces, &everyone, &e);
            return traces;
        }
    };
    let j0 = ep.estimate().j;
    traces.iter_mut().for_each(|t| t.returns.push(j0));
    if let Some(rng) = &mut score_rng {
        match ep.score(config.eval.score_batch, rng) {
            Ok(j) => traces.iter_mut().for_each(|t| t.scores.push(j)),
            Err(e) => {
                fail(&mut traces, &everyone, &e);
                return traces;
            }
        }
    }
    let mut branches = vec![Shared {
        ep,
        score_rng,
        rules: everyone,
    }];
    for t in 1..=meta_horizon {
        let grown: Vec<Grown<'_>> = branches
            .into_par_iter()
            .map(|b| grow(config, b, t, rules, &rule_rng))
            .collect();
        branches = Vec::new();
        for (members, outcome, next) in grown.into_iter().flatten() {
            match outcome {
                Outcome::Failed(e) => fail(&mut traces, &members, &e),
                Outcome::Stepped {
                    step,
                    extra_trajectories,
                    score,
                } => {
                    for &m in &members {
                        let trace = &mut traces[m];
                        trace.returns.push(step.j_next);
                        trace.steps.push(step.clone());
                        trace.extra_trajectories.push(extra_trajectories);
                        match &score {
                            Some(Ok(j)) => trace.scores.push(*j),
                            Some(Err(e)) => trace.error = Some(e.clone()),
                            None => {}
                        }
                    }
                }
            }
            branches.extend(next);
        }
    }
    traces
}

/// Every rule of `b` chooses its step on the shared meta-episode; the rules that chose the
/// same step size go on together. Returns, per step size chosen, its rules, what became of
/// them, and their meta-episode if they go on.
fn grow<'c>(
    config: &'c ValidConfig,
    mut b: Shared<'c>,
    t: usize,
    rules: &[&dyn StepSizeRule],
    rule_rng: &Rng,
) -> Grown<'c> {
    let mut out = Vec::new();
    let mut chose: Vec<(f64, Vec<usize>)> = Vec::new();
    for &m in &b.rules {
        // A deterministic rule draws nothing: its stream is the one it would have alone.
        // Rules share a meta-episode by the step they make, whatever units they chose it in.
        let chosen = rules[m]
            .choose_at(t, &mut b.ep, &mut rule_rng.clone())
            .and_then(|c| schedule::step_length(rules[m], &b.ep, &c));
        match chosen {
            Ok(step) => match chose
                .iter_mut()
                .find(|(h, _)| h.to_bits() == step.to_bits())
            {
                Some((_, members)) => members.push(m),
                None => chose.push((step, vec![m])),
            },
            Err(e) => out.push((vec![m], Outcome::Failed(e), None)),
        }
    }
    let Some(last) = chose.len().checked_sub(1) else {
        return out;
    };
    let mut eps: Vec<MetaEpisode<'c>> = (0..last).map(|_| b.ep.fork(config.task())).collect();
    eps.push(b.ep);
    for ((h, members), mut ep) in chose.into_iter().zip(eps) {
        let step = match ep.advance(h) {
            Ok(step) => step,
            Err(e) => {
                out.push((members, Outcome::Failed(e), None));
                continue;
            }
        };
        let mut score_rng = b.score_rng.clone();
        let score = score_rng
            .as_mut()
            .map(|rng| ep.score(config.eval.score_batch, rng));
        let goes_on = !matches!(score, Some(Err(_)));
        let outcome = Outcome::Stepped {
            step,
            extra_trajectories: ep.extra_trajectories(),
            score,
        };
        let next = goes_on.then(|| Shared {
            ep,
            score_rng,
            rules: members.clone(),
        });
        out.push((members, outcome, next));
    }
    out
}

/// Ends the traces of `members` with `error`.
fn fail(traces: &mut [Trace], members: &[usize], error: &Error) {
    for &m in members {
        traces[m].error = Some(error.clone());
    }
}

impl Evaluation {
    /// A plain-text table: mean Ĵ over the contexts at selected meta-steps, and the mean over
    /// all meta-steps after the first, one row per rule.
    pub fn table(&self) -> String {
        let len = self
            .curves
            .iter()
            .map(|c| c.mean_returns().len())
            .max()
            .unwrap_or(0);
        let mut cols: Vec<usize> = [0, 1, 2, 5, 10, 20, 50]
            .into_iter()
            .filter(|&t| t < len)
            .collect();
        if len > 0 && !cols.contains(&(len - 1)) {
            cols.push(len - 1);
        }
        let mut out = format!("{:<16}", "method");
        for t in &cols {
            out += &format!("{:>10}", format!("J@{t}"));
        }
        out += &format!("{:>12}{:>8}\n", "mean J@1..", "failed");
        for c in &self.curves {
            let m = c.mean_returns();
            out += &format!("{:<16}", c.method);
            for &t in &cols {
                out += &format!("{:>10.3}", m.get(t).copied().unwrap_or(f64::NAN));
            }
            out += &format!("{:>12.3}{:>8}\n", mean_after_start(&m), c.failed);
        }
        out
    }
}
