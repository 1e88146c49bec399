//! Fitted Q Iteration with double clipping (thesis Algorithm 11, §4.4.2).
//!
//! Two ExtraTrees ensembles Q₁, Q₂ are fit, each on its own half of the meta-episodes (split
//! by episode, so that the two halves are independent samples of the meta-MDP). Iteration 1
//! fits L; iteration n fits
//!
//! `L + γ̃ · max_h [λ·min(Q₁, Q₂)(x′, h) + (1 − λ)·max(Q₁, Q₂)(x′, h)]`
//!
//! with the previous iteration's pair. The greedy rule takes the argmax of the same
//! combination. The max over h is exact over `[h_min, h_max]`: with x fixed each tree is a
//! piecewise-constant function of h, so the combination is too, and its maximum is found on
//! the merged breakpoints of all trees of both ensembles (see [`ExactMax`]).

mod exact;

pub use exact::{ExactMax, PieceScratch};

use crate::config::{FqiConfig, FqiTarget};
use crate::matrix::Matrix;
use crate::rng::{self, purpose};
use crate::trees::ExtraTrees;
use crate::tuple::Dataset;
use crate::{Error, Result};
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::sync::OnceLock;

/// The two ensembles of one FQI iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DoubleQ {
    /// Fit on the first half of the meta-episodes.
    pub q1: ExtraTrees,
    /// Fit on the second half.
    pub q2: ExtraTrees,
}

/// The greedy choice at one meta state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GreedyChoice {
    /// h* = argmax_h Q(x, h).
    pub h: f64,
    /// max_h Q(x, h).
    pub value: f64,
}

/// `λ·min(a, b) + (1 − λ)·max(a, b)`.
#[inline]
fn clip(lambda: f64, a: f64, b: f64) -> f64 {
    lambda * a.min(b) + (1.0 - lambda) * a.max(b)
}

/// V_{n−1} at every tuple's next state and (for the residual target) at its state.
struct Values<'a> {
    v_next: &'a mut Vec<f64>,
    v_here: &'a mut Vec<f64>,
}

/// What one FQI iteration saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterationStats {
    /// The empirical Bellman residual of the previous iterate,
    /// √mean((L + γ̃·V_{n−1}(x′) − Q_{n−1}(x, h))²) over the tuples (Q₀ = V₀ = 0): how much
    /// this iteration's backup still moved Q; it shrinks as the iterations converge.
    pub bellman_residual: f64,
    /// Mean of the target the iteration fit.
    pub target_mean: f64,
    /// Its standard deviation.
    pub target_std: f64,
    /// Its smallest value.
    pub target_min: f64,
    /// Its largest value.
    pub target_max: f64,
    /// Seconds spent on the target: the previous iteration's exact max over h at every
    /// next state (and state, for the residual target), 0 in the first iteration.
    pub backup_seconds: f64,
    /// Seconds spent fitting the two ensembles.
    pub fit_seconds: f64,
}

impl IterationStats {
    fn of(target: &[f64], reward: &[f64], gamma: f64, v_next: &[f64], q_prev: &[f64]) -> Self {
        let n = target.len().max(1) as f64;
        let mean = target.iter().sum::<f64>() / n;
        let var = target.iter().map(|t| (t - mean).powi(2)).sum::<f64>() / n;
        let sq: f64 = reward
            .iter()
            .zip(v_next.iter().zip(q_prev))
            .map(|(l, (vn, q))| (l + gamma * vn - q).powi(2))
            .sum();
        IterationStats {
            bellman_residual: (sq / n).sqrt(),
            target_mean: mean,
            target_std: var.sqrt(),
            target_min: target.iter().copied().fold(f64::INFINITY, f64::min),
            target_max: target.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            backup_seconds: 0.0,
            fit_seconds: 0.0,
        }
    }
}

impl DoubleQ {
    /// Q(x, h) at every row `[x, h]` of `inputs`.
    fn q_many(&self, lambda: f64, inputs: &Matrix) -> Vec<f64> {
        let (a, b) = rayon::join(
            || self.q1.predict_many(inputs),
            || self.q2.predict_many(inputs),
        );
        a.iter()
            .zip(&b)
            .map(|(a, b)| clip(lambda, *a, *b))
            .collect()
    }

    /// Q(x, h) = λ·min(Q₁, Q₂) + (1 − λ)·max(Q₁, Q₂) at one h, by the trees' own predict.
    pub fn q(&self, lambda: f64, x: &[f64], h: f64) -> f64 {
        let mut row = Vec::with_capacity(x.len() + 1);
        row.extend_from_slice(x);
        row.push(h);
        clip(lambda, self.q1.predict(&row), self.q2.predict(&row))
    }

    /// Q at `row` = `[x, h]` (as [`DoubleQ::q`]) and the standard deviation of the two
    /// ensembles' trees' predictions there, pooled: how much the trees disagree, which is
    /// large where few tuples lie near `row` and their targets differ.
    pub fn q_and_spread(&self, lambda: f64, row: &[f64]) -> (f64, f64) {
        let (mut sums, mut squares, mut n) = ([0.0; 2], 0.0, 0.0);
        for (k, e) in [&self.q1, &self.q2].into_iter().enumerate() {
            for t in e.trees() {
                let p = t.predict(row);
                sums[k] += p;
                squares += p * p;
                n += 1.0;
            }
        }
        let (n1, n2) = (self.q1.trees().len() as f64, self.q2.trees().len() as f64);
        let mean = (sums[0] + sums[1]) / n;
        let var = (squares / n - mean * mean).max(0.0);
        (clip(lambda, sums[0] / n1, sums[1] / n2), var.sqrt())
    }

    /// This pair compiled for exact maxima of Q(x, ·) over `[lo, hi]`.
    pub fn exact_max(&self, lambda: f64, lo: f64, hi: f64) -> ExactMax {
        ExactMax::new(self, lambda, lo, hi)
    }
}

/// Every iteration's pair of ensembles, with what the greedy rule needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FqiModel {
    iterations: Vec<DoubleQ>,
    /// What the iterations fit: Q itself, or its residual over γ̃·V_{n−1}(x).
    target: FqiTarget,
    /// γ̃, which a residual model needs to add its iterations up into V.
    gamma: f64,
    lambda: f64,
    h_min: f64,
    h_max: f64,
    meta_state_dim: usize,
    /// Each iteration compiled for the max over h, built on first use: derived from the
    /// fields above, so neither stored nor compared.
    #[serde(skip)]
    exact: OnceLock<Vec<ExactMax>>,
}

impl PartialEq for FqiModel {
    fn eq(&self, other: &Self) -> bool {
        self.iterations == other.iterations
            && self.target == other.target
            && self.gamma == other.gamma
            && self.lambda == other.lambda
            && self.h_min == other.h_min
            && self.h_max == other.h_max
            && self.meta_state_dim == other.meta_state_dim
    }
}

impl FqiModel {
    /// Runs `config.iterations` iterations of double-clipped FQI on `data`, keeping each
    /// iteration's model. Needs at least two meta-episodes (one per ensemble).
    pub fn fit(data: &Dataset, config: &FqiConfig, h_range: (f64, f64), seed: u64) -> Result<Self> {
        Self::fit_with(data, config, h_range, seed, false, None).map(|(model, _)| model)
    }

    /// [`FqiModel::fit`] of the same tuples, settings and seed once for each of `targets`,
    /// each model what `fit` gives for its target bit for bit. What does not depend on the
    /// target is done once: the first iteration fits L, with the same halves and trees'
    /// seeds, whatever the target (the experiment's thesis and residual ablations are such
    /// a pair: one of their ten iterations' fits is saved).
    pub fn fit_targets(
        data: &Dataset,
        config: &FqiConfig,
        targets: &[FqiTarget],
        h_range: (f64, f64),
        seed: u64,
    ) -> Result<Vec<Self>> {
        let mut models: Vec<Self> = Vec::with_capacity(targets.len());
        for &target in targets {
            let config = FqiConfig {
                target,
                ..config.clone()
            };
            let first = models.first().and_then(|m| m.iterations.first());
            models.push(Self::fit_with(data, &config, h_range, seed, false, first)?.0);
        }
        Ok(models)
    }

    /// [`FqiModel::fit`], with what each iteration saw: its Bellman residual and the
    /// statistics of the target it fit (the learner writes them to the run's metrics).
    pub fn fit_reporting(
        data: &Dataset,
        config: &FqiConfig,
        h_range: (f64, f64),
        seed: u64,
    ) -> Result<(Self, Vec<IterationStats>)> {
        Self::fit_with(data, config, h_range, seed, true, None)
    }

    /// The fit; with `reporting`, each iteration's statistics too (their Bellman residual
    /// needs Q_{n−1} at every tuple, a prediction the fit itself does not: without, the
    /// statistics are left out and the model is the same). `first`, when given, is the first
    /// iteration of a fit of the same tuples, settings and seed, taken in place of fitting
    /// it again.
    fn fit_with(
        data: &Dataset,
        config: &FqiConfig,
        h_range: (f64, f64),
        seed: u64,
        reporting: bool,
        first: Option<&DoubleQ>,
    ) -> Result<(Self, Vec<IterationStats>)> {
        let _span = tracing::info_span!("fqi", tuples = data.len(), iterations = config.iterations)
            .entered();
        config.validate()?;
        // The level reward is the same tuples' Ĵ(θ′) in place of L.
        let level;
        let data = match config.reward {
            crate::config::MetaReward::Gain => data,
            crate::config::MetaReward::Level => {
                level = data.with_level_reward()?;
                &level
            }
        };
        let (halves, inputs) = split_halves(data, seed)?;
        let x_halves = [
            inputs.select_rows(&halves[0]),
            inputs.select_rows(&halves[1]),
        ];
        let states = TargetStates::of(config.target, data);
        let mut model = FqiModel::empty(config, h_range, data.dim());
        let mut target = data.reward.clone();
        // V_{n−1} at every row's next state and (for the residual target) its state.
        let mut v_next = vec![0.0; data.len()];
        let mut v_here = vec![0.0; data.len()];
        let mut report = Vec::with_capacity(config.iterations);
        for it in 0..config.iterations {
            let _span = tracing::info_span!("iteration", it = it + 1).entered();
            let started = std::time::Instant::now();
            // Q_{n−1}(x, h) at every tuple when reporting (0 before the first iteration).
            let mut q_prev = vec![0.0; data.len()];
            if let Some(prev) = model.iterations.last() {
                let values = Values {
                    v_next: &mut v_next,
                    v_here: &mut v_here,
                };
                let q = model.back_up(prev, config, (&states, &inputs), values, reporting);
                q_prev = q.unwrap_or(q_prev);
                target = backup(config, &data.reward, &v_next, &v_here);
            }
            let backup_seconds = started.elapsed().as_secs_f64();
            let fit_half = |j: usize| {
                let y: Vec<f64> = halves[j].iter().map(|&r| target[r]).collect();
                let s = rng::derive_seed(seed, &[purpose::TREES, it as u64, j as u64]);
                ExtraTrees::fit(&x_halves[j], &y, &config.trees, s)
            };
            let started = std::time::Instant::now();
            match first.filter(|_| it == 0) {
                Some(first) => model.iterations.push(first.clone()),
                None => {
                    let (q1, q2) = rayon::join(|| fit_half(0), || fit_half(1));
                    model.iterations.push(DoubleQ { q1: q1?, q2: q2? });
                }
            }
            if !reporting {
                continue;
            }
            let mut stats =
                IterationStats::of(&target, &data.reward, config.gamma, &v_next, &q_prev);
            (stats.backup_seconds, stats.fit_seconds) =
                (backup_seconds, started.elapsed().as_secs_f64());
            tracing::debug!(
                it = it + 1,
                stats.bellman_residual,
                stats.target_mean,
                "fitted"
            );
            report.push(stats);
        }
        Ok((model, report))
    }

    /// The values of iteration `prev` that the next target needs: V_{n−1}(x′) into
    /// `values.v_next` (and, for the residual target, V_{n−1}(x) into `values.v_here`) by the
    /// exact max over h; with `q_too`, returns Q_{n−1}(x, h) at every tuple, for the
    /// Bellman residual.
    fn back_up(
        &self,
        prev: &DoubleQ,
        config: &FqiConfig,
        (states, inputs): (&TargetStates, &Matrix),
        values_of: Values,
        q_too: bool,
    ) -> Option<Vec<f64>> {
        let mut q_prev = q_too.then(|| prev.q_many(config.lambda, inputs));
        let max = values(&self.compile(prev), &states.distinct);
        let at = |rows: &[u32]| -> Vec<f64> { rows.iter().map(|&r| max[r as usize]).collect() };
        let max_next = at(&states.next);
        match config.target {
            FqiTarget::Thesis => *values_of.v_next = max_next,
            FqiTarget::Residual => {
                // Q_{n−1} = γ̃·V_{n−2}(x) + R_{n−1}(x, h), with V_{n−2} before it grows.
                q_prev
                    .iter_mut()
                    .flatten()
                    .zip(values_of.v_here.iter())
                    .for_each(|(q, v)| *q += config.gamma * v);
                let max_here = at(&states.here);
                accumulate(values_of.v_next, config.gamma, &max_next);
                accumulate(values_of.v_here, config.gamma, &max_here);
            }
        }
        q_prev
    }

    /// A model of no iterations yet, with `config`'s settings.
    fn empty(config: &FqiConfig, (h_min, h_max): (f64, f64), meta_state_dim: usize) -> Self {
        FqiModel {
            iterations: Vec::with_capacity(config.iterations),
            target: config.target,
            gamma: config.gamma,
            lambda: config.lambda,
            h_min,
            h_max,
            meta_state_dim,
            exact: OnceLock::new(),
        }
    }

    /// Checks a model that came from outside (see [`ExtraTrees::check`]) and its settings.
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.iterations.is_empty() {
            return Err("model without iterations".into());
        }
        if !(self.gamma >= 0.0 && self.gamma < 1.0) {
            return Err(format!("gamma {} outside [0, 1)", self.gamma));
        }
        if !crate::config::lambda_in_range(self.lambda) {
            return Err(format!("lambda {} outside (0.5, 1]", self.lambda));
        }
        if !(self.h_min.is_finite() && self.h_max.is_finite() && self.h_min < self.h_max) {
            return Err(format!("step-size range [{}, {}]", self.h_min, self.h_max));
        }
        for (i, q) in self.iterations.iter().enumerate() {
            for e in [&q.q1, &q.q2] {
                if e.n_features() != self.meta_state_dim + 1 {
                    return Err(format!(
                        "iteration {i}: {} features for meta state {} + h",
                        e.n_features(),
                        self.meta_state_dim
                    ));
                }
                e.check().map_err(|m| format!("iteration {i}: {m}"))?;
            }
        }
        Ok(())
    }

    /// The model of the last iteration alone: the same greedy choice, Q and spread at that
    /// iteration, at a fifth of the size for five iterations (what a shipped rule keeps).
    /// Only a model of the thesis's target is whole without the iterations before; a
    /// residual model needs them to add up its V, so it is returned as it is.
    pub fn last_iteration_only(mut self) -> Self {
        if self.target == FqiTarget::Thesis && self.iterations.len() > 1 {
            self.iterations.drain(..self.iterations.len() - 1);
            self.exact = OnceLock::new();
        }
        self
    }

    /// The iterations' models, first to last.
    pub fn iterations(&self) -> &[DoubleQ] {
        &self.iterations
    }

    /// λ of the double clipping.
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// The step-size range the max is taken over.
    pub fn h_range(&self) -> (f64, f64) {
        (self.h_min, self.h_max)
    }

    /// Dimension of the meta state the model takes.
    pub fn meta_state_dim(&self) -> usize {
        self.meta_state_dim
    }

    /// The greedy choice of iteration `iteration` (0-based) at meta state `x`.
    pub fn greedy(&self, iteration: usize, x: &[f64]) -> GreedyChoice {
        thread_local! {
            // The sweep's buffers span every segment of the model (~10 k for 2 × 100
            // trees): kept per thread, not allocated and zeroed at each meta-step.
            static SCRATCH: std::cell::RefCell<PieceScratch> = Default::default();
        }
        SCRATCH.with_borrow_mut(|s| self.exact()[iteration].max(x, s))
    }

    /// What the iterations fit (the thesis's Q, or its residual).
    pub fn target(&self) -> FqiTarget {
        self.target
    }

    /// V(x) = max_h Q(x, h) of the last iteration for every row of `x` (rows in parallel).
    /// For the residual target it adds the iterations up: V_n = γ̃·V_{n−1} + max_h R_n.
    pub fn values(&self, x: &Matrix) -> Vec<f64> {
        let exact = self.exact();
        match self.target {
            FqiTarget::Thesis => values(exact.last().expect("a fitted model has an iteration"), x),
            FqiTarget::Residual => {
                let mut v = vec![0.0; x.rows()];
                for q in exact {
                    accumulate(&mut v, self.gamma, &values(q, x));
                }
                v
            }
        }
    }

    /// Every iteration compiled for the max over h (compiled once, on first use).
    fn exact(&self) -> &[ExactMax] {
        self.exact
            .get_or_init(|| self.iterations.iter().map(|q| self.compile(q)).collect())
    }

    fn compile(&self, q: &DoubleQ) -> ExactMax {
        q.exact_max(self.lambda, self.h_min, self.h_max)
    }

    /// Feature importances of iteration `iteration`: the mean of both ensembles'. The last
    /// feature is h.
    pub fn feature_importances(&self, iteration: usize) -> Vec<f64> {
        let q = &self.iterations[iteration];
        q.q1.feature_importances()
            .iter()
            .zip(q.q2.feature_importances())
            .map(|(a, b)| 0.5 * (a + b))
            .collect()
    }
}

/// The target of an iteration: `L + γ̃·V_{n−1}(x′)`, less `γ̃·V_{n−1}(x)` for the residual.
fn backup(config: &FqiConfig, reward: &[f64], v_next: &[f64], v_here: &[f64]) -> Vec<f64> {
    let g = config.gamma;
    reward
        .iter()
        .zip(v_next.iter().zip(v_here))
        .map(|(l, (vn, vh))| match config.target {
            FqiTarget::Thesis => l + g * vn,
            FqiTarget::Residual => l + g * vn - g * vh,
        })
        .collect()
}

/// `v ← γ̃·v + max`: one iteration more of a residual model's value.
fn accumulate(v: &mut [f64], gamma: f64, max: &[f64]) {
    for (v, m) in v.iter_mut().zip(max) {
        *v = gamma * *v + m;
    }
}

/// The meta states whose max over h the targets need, each once: every next state x′, and
/// for the residual target every state x too.
///
/// A meta-episode's x′ at step t is its x at step t + 1, so the residual target's two maxima
/// per iteration share most of their states. The max is taken once per distinct row (equal
/// bits), and the max at a state does not depend on which states are walked beside it, so
/// every value is the one a max per row gives.
struct TargetStates {
    distinct: Matrix,
    /// Per tuple, the row of `distinct` that is its x′.
    next: Vec<u32>,
    /// Per tuple, the row of `distinct` that is its x (the residual target only).
    here: Vec<u32>,
}

impl TargetStates {
    fn of(target: FqiTarget, data: &Dataset) -> Self {
        let mut distinct = Matrix::with_cols(data.x_next.cols());
        let mut seen: std::collections::HashMap<Vec<u64>, u32> = Default::default();
        let mut rows_of = |m: &Matrix| -> Vec<u32> {
            (0..m.rows())
                .map(|i| {
                    let row = m.row(i);
                    let bits = row.iter().map(|v| v.to_bits()).collect();
                    *seen.entry(bits).or_insert_with(|| {
                        distinct.push_row(row);
                        distinct.rows() as u32 - 1
                    })
                })
                .collect()
        };
        let mut next = rows_of(&data.x_next);
        let mut here = match target {
            FqiTarget::Thesis => Vec::new(),
            FqiTarget::Residual => rows_of(&data.x),
        };
        // Near states in one block: the max is walked by blocks of states, and states that
        // take the same paths through a tree share its walk (each state's max is the same
        // bits whatever its block).
        let order = crate::block::nearby_order(&distinct);
        let mut rank = vec![0u32; order.len()];
        for (k, &i) in order.iter().enumerate() {
            rank[i] = k as u32;
        }
        next.iter_mut()
            .chain(here.iter_mut())
            .for_each(|r| *r = rank[*r as usize]);
        TargetStates {
            distinct: distinct.select_rows(&order),
            next,
            here,
        }
    }
}

/// max_h Q(x, h) for every row of `x` (rows in parallel).
fn values(q: &ExactMax, x: &Matrix) -> Vec<f64> {
    q.max_many(x).iter().map(|g| g.value).collect()
}

/// Splits the rows by meta-episode into two halves (a seeded shuffle of the episode keys) and
/// builds the regression inputs `[x, h]`.
fn split_halves(data: &Dataset, seed: u64) -> Result<([Vec<usize>; 2], Matrix)> {
    let mut episodes: Vec<u64> = data.episode.clone();
    episodes.sort_unstable();
    episodes.dedup();
    if episodes.len() < 2 {
        return Err(Error::Shape(format!(
            "FQI needs at least 2 meta-episodes (one per ensemble), got {}",
            episodes.len()
        )));
    }
    episodes.shuffle(&mut rng::derive(seed, &[purpose::SPLIT]));
    let mut first: Vec<u64> = episodes[..episodes.len() / 2].to_vec();
    first.sort_unstable();
    let mut halves = [Vec::new(), Vec::new()];
    for (r, e) in data.episode.iter().enumerate() {
        halves[usize::from(first.binary_search(e).is_err())].push(r);
    }
    let mut inputs = Matrix::with_cols(data.dim() + 1);
    let mut row = Vec::with_capacity(data.dim() + 1);
    for (r, x) in data.x.iter_rows().enumerate() {
        row.clear();
        row.extend_from_slice(x);
        row.push(data.h[r]);
        inputs.push_row(&row);
    }
    Ok((halves, inputs))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tuple::{MetaTuple, Provenance};

    /// Meta-episodes of `steps` steps whose x′ at step t is x at step t + 1, as the
    /// samplers make them.
    fn chained(episodes: u64, steps: u32) -> Dataset {
        let state = |e: u64, t: u32| vec![e as f64, f64::from(t), 0.5 * f64::from(t)];
        let tuples: Vec<MetaTuple> = (0..episodes)
            .flat_map(|e| {
                (0..steps).map(move |t| MetaTuple {
                    x: state(e, t),
                    h: 0.1,
                    x_next: state(e, t + 1),
                    reward: 1.0,
                    j_next: 1.0,
                    guarded: false,
                    provenance: Provenance {
                        sampler_id: 0,
                        meta_episode: e,
                        step: t,
                        seq: e * 100 + u64::from(t),
                        model_version: None,
                    },
                })
            })
            .collect();
        Dataset::from_tuples(&tuples).unwrap()
    }

    #[test]
    fn the_targets_take_each_distinct_state_once_and_every_row_finds_its_own() {
        // More distinct states than a block, so that they are reordered.
        let data = chained(40, 5);
        let thesis = TargetStates::of(FqiTarget::Thesis, &data);
        assert_eq!(thesis.distinct.rows(), 200, "every x′ differs");
        assert!(thesis.here.is_empty());
        let residual = TargetStates::of(FqiTarget::Residual, &data);
        // 5 steps share 4 states between x and x′: 6 distinct states a meta-episode.
        assert_eq!(residual.distinct.rows(), 40 * 6);
        for (m, rows) in [(&data.x_next, &residual.next), (&data.x, &residual.here)] {
            assert_eq!(rows.len(), data.len());
            for (i, &r) in rows.iter().enumerate() {
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(m.row(i)), bits(residual.distinct.row(r as usize)));
            }
        }
    }
}
