//! Everything the report shows of one method, over seeds: curves, regrets, step sizes,
//! drops, with 95% intervals, and paired differences between methods.

use super::read::{Episode, Evaluations};
use super::stats::Estimate;
use metastep_method::pipeline::mean_after_start;
use std::collections::BTreeMap;

/// Mean over the contexts that reached each t.
pub(super) fn mean_by_t(rows: impl Iterator<Item = Vec<f64>>) -> Vec<f64> {
    let rows: Vec<Vec<f64>> = rows.collect();
    let len = rows.iter().map(Vec::len).max().unwrap_or(0);
    (0..len)
        .map(|t| {
            let v: Vec<f64> = rows.iter().filter_map(|r| r.get(t).copied()).collect();
            v.iter().sum::<f64>() / v.len() as f64
        })
        .collect()
}

/// Everything the report shows of one method.
#[derive(Debug, Clone)]
pub(super) struct MethodStats {
    pub(super) name: String,
    /// J by t over seeds.
    pub(super) curve: Vec<Estimate>,
    /// Regret by t over seeds.
    pub(super) regret: Vec<Estimate>,
    /// Mean h by meta-step t = 1..T.
    pub(super) step_size: Vec<Estimate>,
    /// Mean exact KL of the step by meta-step t = 1..T (empty for files without it).
    pub(super) kl: Vec<Estimate>,
    /// Mean ‖Δθ‖ by meta-step t = 1..T (likewise).
    pub(super) step_norm: Vec<Estimate>,
    /// Mean J over t = 1..T.
    pub(super) mean_j: Estimate,
    /// Mean regret over t = 1..T.
    pub(super) mean_regret: Estimate,
    /// Mean regret to the per-context optimum over t = 1..T (NaN without `optimum.csv`).
    pub(super) optimum_regret: Estimate,
    /// Drops per meta-episode.
    pub(super) drops: Estimate,
    /// Extra trajectories per meta-episode.
    pub(super) extra: Estimate,
    /// Each seed's curve (mean J over contexts by t).
    pub(super) seed_curves: BTreeMap<usize, Vec<f64>>,
}

impl MethodStats {
    /// The difference `self − other` of a per-seed statistic, paired by seed: both
    /// methods faced the same contexts and random numbers within a seed, so the paired
    /// interval is the sharper test.
    pub(super) fn paired(&self, other: &MethodStats, stat: impl Fn(&[f64]) -> f64) -> Estimate {
        let d: Vec<f64> = self
            .seed_curves
            .iter()
            .filter_map(|(s, c)| other.seed_curves.get(s).map(|o| stat(c) - stat(o)))
            .collect();
        Estimate::of(&d)
    }
}

pub(super) fn at(v: &[Estimate], t: usize) -> Estimate {
    v.get(t).copied().unwrap_or(Estimate {
        mean: f64::NAN,
        half: f64::NAN,
    })
}

/// One seed's statistics of one method, before they are summarized over seeds.
#[derive(Default)]
pub(super) struct PerSeed {
    pub(super) curves: Vec<Vec<f64>>,
    pub(super) regrets: Vec<Vec<f64>>,
    pub(super) step_sizes: Vec<Vec<f64>>,
    pub(super) kls: Vec<Vec<f64>>,
    pub(super) step_norms: Vec<Vec<f64>>,
    pub(super) drops: Vec<f64>,
    pub(super) extra: Vec<f64>,
    pub(super) to_optimum: Vec<f64>,
    pub(super) seed_curves: BTreeMap<usize, Vec<f64>>,
}

impl PerSeed {
    /// Adds seed `seed`'s episodes by context; `best` is the best J seen per (seed, context),
    /// `optimum` the per-context optimum's J (empty if not searched).
    pub(super) fn add(
        &mut self,
        seed: usize,
        contexts: &BTreeMap<usize, Episode>,
        best: &BTreeMap<(usize, usize), f64>,
        (drop, optimum): (f64, &BTreeMap<usize, f64>),
    ) {
        let curve = mean_by_t(contexts.values().map(|e| e.j.clone()));
        self.seed_curves.insert(seed, curve.clone());
        self.curves.push(curve);
        self.regrets.push(mean_by_t(contexts.iter().map(|(k, e)| {
            let b = best[&(seed, *k)];
            e.j.iter().map(|j| b - j).collect()
        })));
        self.step_sizes
            .push(mean_by_t(contexts.values().map(|e| e.h.clone())));
        self.kls
            .push(mean_by_t(contexts.values().map(|e| e.kl.clone())));
        self.step_norms
            .push(mean_by_t(contexts.values().map(|e| e.step_norm.clone())));
        let n = contexts.len() as f64;
        let mean = |f: &dyn Fn(usize, &Episode) -> f64| {
            contexts.iter().map(|(k, e)| f(*k, e)).sum::<f64>() / n
        };
        self.drops.push(mean(&|_, e| {
            e.j.windows(2).filter(|w| w[0] - w[1] > drop).count() as f64
        }));
        self.extra.push(mean(&|_, e| e.extra as f64));
        if !optimum.is_empty() {
            self.to_optimum.push(mean(&|k, e| {
                optimum.get(&k).copied().unwrap_or(f64::NAN) - mean_after_start(&e.j)
            }));
        }
    }

    pub(super) fn summarize(self, name: &str) -> MethodStats {
        let by_t = |per_seed: &[Vec<f64>]| -> Vec<Estimate> {
            let len = per_seed.iter().map(Vec::len).max().unwrap_or(0);
            (0..len)
                .map(|t| {
                    let v: Vec<f64> = per_seed.iter().filter_map(|c| c.get(t).copied()).collect();
                    Estimate::of(&v)
                })
                .collect()
        };
        let after_start = |c: &[Vec<f64>]| {
            Estimate::of(&c.iter().map(|c| mean_after_start(c)).collect::<Vec<_>>())
        };
        MethodStats {
            name: name.to_string(),
            curve: by_t(&self.curves),
            regret: by_t(&self.regrets),
            step_size: by_t(&self.step_sizes),
            kl: by_t(&self.kls),
            step_norm: by_t(&self.step_norms),
            mean_j: after_start(&self.curves),
            mean_regret: after_start(&self.regrets),
            drops: Estimate::of(&self.drops),
            extra: Estimate::of(&self.extra),
            optimum_regret: Estimate::of(&self.to_optimum),
            seed_curves: self.seed_curves,
        }
    }
}

pub(super) fn method_stats(
    ev: &Evaluations,
    drop: f64,
    optimum: &BTreeMap<usize, f64>,
) -> Vec<MethodStats> {
    // The best J seen on each (seed, context), over every method and step.
    let mut best: BTreeMap<(usize, usize), f64> = BTreeMap::new();
    for (&(_, seed), contexts) in &ev.episodes {
        for (&k, e) in contexts {
            let b = best.entry((seed, k)).or_insert(f64::NEG_INFINITY);
            *b = e.j.iter().copied().fold(*b, f64::max);
        }
    }
    ev.methods
        .iter()
        .enumerate()
        .map(|(m, name)| {
            let mut per_seed = PerSeed::default();
            for &seed in &ev.seeds {
                if let Some(contexts) = ev.episodes.get(&(m, seed)) {
                    per_seed.add(seed, contexts, &best, (drop, optimum));
                }
            }
            per_seed.summarize(name)
        })
        .collect()
}
