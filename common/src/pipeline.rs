//! The method end to end in one process: generate tuples (Algorithm 10), fit FQI
//! (Algorithm 11), evaluate step-size rules on held-out contexts (Algorithm 12).
//!
//! Training and evaluation contexts come from different streams of the root seed
//! ([`purpose::DATA`] and [`purpose::EVAL`]), so held-out contexts are never trained on. In an
//! evaluation every rule faces the same contexts, the same initial θ and the same random
//! numbers for its batches (common random numbers), as the seed's comparisons do (§5.2).

use crate::config::Config;
use crate::npg::{MetaEpisode, Task};
use crate::rng::{self, purpose, Rng};
use crate::schedule::{StepSizeRule, Uniform};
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
    /// Ĵ(θ₀), Ĵ(θ₁), …: one more than the steps.
    pub returns: Vec<f64>,
    /// Why the meta-episode stopped early, if it did (a non-finite estimate).
    pub error: Option<Error>,
}

/// Runs up to `meta_horizon` meta-steps on the task of `context` with step sizes from `rule`.
///
/// `env_rng` drives θ₀ and every batch; `rule_rng` drives the rule's own choices. A
/// non-finite estimate ends the meta-episode early: the steps made before it are kept and the
/// error is returned with them for the caller to count.
pub fn run_meta_episode(
    config: &Config,
    context: Vec<f64>,
    env_rng: Rng,
    rule: &dyn StepSizeRule,
    rule_rng: &mut Rng,
    meta_horizon: usize,
) -> Trace {
    run_meta_episode_on(
        config,
        Task::new(config),
        context,
        env_rng,
        rule,
        rule_rng,
        meta_horizon,
    )
}

/// As [`run_meta_episode`], on a task of the caller's.
pub fn run_meta_episode_on(
    config: &Config,
    task: Task,
    context: Vec<f64>,
    env_rng: Rng,
    rule: &dyn StepSizeRule,
    rule_rng: &mut Rng,
    meta_horizon: usize,
) -> Trace {
    let mut ep = match MetaEpisode::with_task(config, task, context.clone(), env_rng) {
        Ok(ep) => ep,
        Err(e) => {
            return Trace {
                context,
                steps: Vec::new(),
                returns: Vec::new(),
                error: Some(e),
            }
        }
    };
    let mut trace = Trace {
        context,
        steps: Vec::with_capacity(meta_horizon),
        returns: vec![ep.estimate().j],
        error: None,
    };
    for t in 1..=meta_horizon {
        let h = rule.step_size(t, &ep.meta_state(), rule_rng);
        match ep.step(h) {
            Ok(s) => {
                trace.returns.push(s.j_next);
                trace.steps.push(s);
            }
            Err(e) => {
                trace.error = Some(e);
                break;
            }
        }
    }
    trace
}

/// The task and random streams of meta-episode `episode` of sampler `sampler_id`: split from
/// the run's root seed, so that every sampler, and an attached one, draws its own tasks.
pub struct EpisodeStreams {
    /// The context c ~ U(c_min, c_max).
    pub context: Vec<f64>,
    /// Drives θ₀ and every batch.
    pub env_rng: Rng,
    /// Drives the step-size rule's choices.
    pub rule_rng: Rng,
}

impl EpisodeStreams {
    /// The streams of one training meta-episode.
    pub fn new(config: &Config, sampler_id: u32, episode: u64) -> Self {
        let mut env_rng = rng::derive(
            config.seed,
            &[purpose::DATA, u64::from(sampler_id), episode],
        );
        let context = Task::new(config).env.context_space().sample(&mut env_rng);
        let rule_rng = rng::derive(
            config.seed,
            &[purpose::EXPLORE, u64::from(sampler_id), episode],
        );
        EpisodeStreams {
            context,
            env_rng,
            rule_rng,
        }
    }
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

/// Phase 1 (seed Algorithm 10) for sampler `sampler_id`: meta-episodes `episodes`, each on a
/// fresh context `c ~ U(c_min, c_max)` with h ~ U(h_min, h_max), in parallel. The result does
/// not depend on the thread count.
pub fn generate(config: &Config, sampler_id: u32, episodes: std::ops::Range<u64>) -> Generated {
    let _span = tracing::info_span!(
        "generate",
        sampler_id,
        episodes = episodes.end - episodes.start
    )
    .entered();
    let rule = Uniform {
        h_min: config.meta.h_min,
        h_max: config.meta.h_max,
    };
    let space = Task::new(config).env.context_space();
    let traces: Vec<(u64, Trace)> = episodes
        .into_par_iter()
        .map(|e| {
            let path = [purpose::DATA, u64::from(sampler_id), e];
            let mut env_rng = rng::derive(config.seed, &path);
            let context = space.sample(&mut env_rng);
            let mut rule_rng =
                rng::derive(config.seed, &[purpose::EXPLORE, u64::from(sampler_id), e]);
            (
                e,
                run_meta_episode(
                    config,
                    context,
                    env_rng,
                    &rule,
                    &mut rule_rng,
                    config.data.meta_horizon,
                ),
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
            out.tuples.push(MetaTuple {
                x: s.x,
                h: s.h,
                x_next: s.x_next,
                reward: s.reward,
                guarded: s.guarded,
                provenance: Provenance {
                    sampler_id,
                    meta_episode: e,
                    step: k as u32,
                    seq,
                    model_version: None,
                },
            });
        }
    }
    out
}

/// Learning curves of one rule on the held-out contexts.
#[derive(Debug, Clone)]
pub struct Curve {
    /// The rule's name.
    pub method: String,
    /// `returns[k][t]` = Ĵ(θ_t) on context k; t = 0 is before the first step.
    pub returns: Vec<Vec<f64>>,
    /// `step_sizes[k][t]` = h chosen at meta-step t + 1 on context k.
    pub step_sizes: Vec<Vec<f64>>,
    /// Meta-episodes cut short by a non-finite estimate.
    pub failed: usize,
}

impl Curve {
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

/// Every rule's curves on the same held-out contexts.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The held-out contexts.
    pub contexts: Vec<Vec<f64>>,
    /// One curve per rule, in the order given.
    pub curves: Vec<Curve>,
}

/// The `k`-th held-out context of the run.
pub fn held_out_context(config: &Config, k: usize) -> Vec<f64> {
    let space = Task::new(config).env.context_space();
    space.sample(&mut rng::derive(config.seed, &[purpose::EVAL, k as u64]))
}

/// Phase 3 (seed Algorithm 12): every rule on `config.eval.contexts` held-out contexts for
/// `config.eval.meta_horizon` meta-steps, with common random numbers across rules.
pub fn evaluate(config: &Config, rules: &[&dyn StepSizeRule]) -> Evaluation {
    let _span = tracing::info_span!(
        "evaluate",
        rules = rules.len(),
        contexts = config.eval.contexts
    )
    .entered();
    let n = config.eval.contexts;
    let contexts: Vec<Vec<f64>> = (0..n).map(|k| held_out_context(config, k)).collect();
    let jobs: Vec<(usize, usize)> = (0..rules.len())
        .flat_map(|m| (0..n).map(move |k| (m, k)))
        .collect();
    let traces: Vec<Trace> = jobs
        .par_iter()
        .map(|&(m, k)| {
            let env_rng = rng::derive(config.seed, &[purpose::EVAL, k as u64, 1]);
            let mut rule_rng = rng::derive(config.seed, &[purpose::EVAL, k as u64, 2]);
            run_meta_episode(
                config,
                contexts[k].clone(),
                env_rng,
                rules[m],
                &mut rule_rng,
                config.eval.meta_horizon,
            )
        })
        .collect();
    let mut curves: Vec<Curve> = rules
        .iter()
        .map(|r| Curve {
            method: r.name(),
            returns: Vec::with_capacity(n),
            step_sizes: Vec::with_capacity(n),
            failed: 0,
        })
        .collect();
    for (&(m, _), trace) in jobs.iter().zip(traces) {
        let c = &mut curves[m];
        c.failed += usize::from(trace.error.is_some());
        c.step_sizes.push(trace.steps.iter().map(|s| s.h).collect());
        c.returns.push(trace.returns);
    }
    Evaluation { contexts, curves }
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
            let tail = &m[1.min(m.len())..];
            out += &format!(
                "{:>12.3}{:>8}\n",
                tail.iter().sum::<f64>() / tail.len().max(1) as f64,
                c.failed
            );
        }
        out
    }
}
