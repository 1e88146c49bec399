//! One natural policy gradient meta-step (thesis §4.4, §5.1).
//!
//! A batch of N trajectories at θ gives, at no extra cost, the return estimate Ĵ(θ), the
//! GPOMDP gradient ∇J with a per-step, per-component variance-minimizing baseline, and the
//! Fisher matrix F. The natural gradient solves `(F + δI) x = ∇J` by conjugate gradient and is
//! divided by its L2 norm (thesis §5.1), so that the step size h alone sets the step length:
//! `θ′ = θ + h · x/‖x‖`. The batch drawn at θ′ then gives Ĵ(θ′), hence the meta reward
//! `L = Ĵ(θ′) − Ĵ(θ)` (thesis eq. 4.2), and the next meta state — one batch per meta-step.

use crate::config::Config;
use crate::policy::Policy;
use crate::rng::Rng;
use crate::task::Task;
use crate::tuple::{MetaTuple, Provenance};
use crate::{Error, Result};
use rand::{Rng as _, SeedableRng};
use std::cell::{OnceCell, RefCell};
use std::sync::atomic::{AtomicU64, Ordering};

/// The trajectories of one batch, kept in the form the estimators need.
///
/// Trajectories that end before the horizon are padded to H with reward 0 and a frozen
/// cumulative score: they stay in the baseline's average. Averaging only over trajectories
/// still alive would make the baseline equal the reward in CartPole (+1 on every alive step)
/// and the gradient exactly zero.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    n: usize,
    horizon: usize,
    n_params: usize,
    /// γᵗ r_t, trajectory-major, `n × H`.
    disc_rewards: Vec<f64>,
    /// Σ_{k≤t} ∇log π(a_k|s_k), `n × H × p`.
    cum_scores: Vec<f64>,
    /// Discounted return of each trajectory.
    returns: Vec<f64>,
    /// Σ over every visited (s, a) of ∇log π ∇log πᵀ, `p × p`.
    fisher_sum: Vec<f64>,
    /// Number of visited (s, a) pairs.
    steps: usize,
    /// Observation and action at every visited step, trajectory-major (`Σ lens` rows), for
    /// importance weights of other parameters ([`Batch::importance`]).
    obs: Vec<f64>,
    actions: Vec<f64>,
    /// Steps each trajectory lasted.
    lens: Vec<usize>,
    obs_dim: usize,
    act_dim: usize,
    /// The θ the batch was drawn at, and log π_θ(a|s) at every visited step, computed the
    /// first time an importance weight asks for them: every step size a rule or the meta
    /// state tries divides by the same probabilities.
    theta: Vec<f64>,
    log_probs: OnceCell<Vec<f64>>,
}

/// Ĵ(θ′) estimated from a batch drawn at θ, by weighted importance sampling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImportanceEstimate {
    /// `Σ wᵢ Rᵢ / Σ wᵢ` with `wᵢ = Π_t π_θ′(a_t|s_t) / π_θ(a_t|s_t)` over trajectory i.
    pub j: f64,
    /// KL(π_θ ‖ π_θ′) estimated on the batch's own (s, a) by the mean of `(r − 1) − log r`,
    /// `r = π_θ′(a|s) / π_θ(a|s)`: unbiased because a ~ π_θ (E\[r\] = 1), and never negative,
    /// unlike the plain mean of `−log r`, which small steps can push below zero.
    pub kl: f64,
}

/// What a rollout hands over as it runs: the hook of [`rollout`], so that one loop draws
/// every trajectory (a training batch keeps what the estimators need, a score only the
/// returns) and both draw exactly the same random numbers.
trait Visit {
    /// Draws the action at `obs` from `policy` at `theta` into `action` (before the
    /// environment steps).
    fn act(
        &mut self,
        policy: &dyn Policy,
        theta: &[f64],
        obs: &[f64],
        rng: &mut Rng,
        action: &mut [f64],
    );
    /// The step's discounted reward γᵗ r_t.
    fn reward(&mut self, i: usize, t: usize, discounted: f64);
    /// Trajectory `i` ended after `len` steps with discounted return `ret`.
    fn end(&mut self, i: usize, len: usize, ret: f64);
}

/// Environment steps every rollout of this process has made: what an experiment measures
/// its distance to the environment's own speed by.
static ENV_STEPS: AtomicU64 = AtomicU64::new(0);

/// Environment steps every rollout of this process has made so far (training batches,
/// scores, lookaheads, every thread).
pub fn env_steps() -> u64 {
    ENV_STEPS.load(Ordering::Relaxed)
}

/// Draws `n` trajectories of `env` under `policy` at `theta` in `context` from `rng`,
/// handing each step to `visit`.
fn rollout<V: Visit>(
    (env, policy): (&mut (dyn crate::env::Env + 'static), &dyn Policy),
    context: &[f64],
    theta: &[f64],
    n: usize,
    rng: &mut Rng,
    visit: &mut V,
) {
    let h = env.horizon();
    let gamma = env.discount();
    let mut action = vec![0.0; action_dim(env.action_space())];
    let mut steps = 0;
    for i in 0..n {
        // Each trajectory draws from its own sub-stream: a trajectory that ends earlier
        // under another θ does not shift the random numbers of the ones after it, which
        // keeps common random numbers coupled across methods.
        let mut rng = Rng::from_seed(rng.random());
        let rng = &mut rng;
        env.reset(context, rng);
        let mut discount = 1.0;
        let mut ret = 0.0;
        let mut t = 0;
        while t < h {
            visit.act(policy, theta, env.observation(), rng, &mut action);
            let tr = env.step(&action, rng);
            let dr = discount * tr.reward;
            visit.reward(i, t, dr);
            ret += dr;
            discount *= gamma;
            t += 1;
            if tr.done {
                break;
            }
        }
        steps += t as u64;
        visit.end(i, t, ret);
    }
    ENV_STEPS.fetch_add(steps, Ordering::Relaxed);
}

/// The length of an action vector in `space` (a discrete action is one number).
fn action_dim(space: crate::env::ActionSpace) -> usize {
    match space {
        crate::env::ActionSpace::Continuous { dim } => dim,
        crate::env::ActionSpace::Discrete { .. } => 1,
    }
}

/// Ĵ(θ) from `n` fresh trajectories drawn from `rng`: bit for bit what
/// [`Batch::sample`] then [`Batch::mean_return`] give (the same draws in the same order),
/// without keeping what the estimators need. A score or a lookahead wants the returns alone.
pub fn sample_mean_return(
    task: &mut Task,
    context: &[f64],
    theta: &[f64],
    n: usize,
    rng: &mut Rng,
) -> Result<f64> {
    struct Returns(Vec<f64>);
    impl Visit for Returns {
        fn act(
            &mut self,
            policy: &dyn Policy,
            theta: &[f64],
            obs: &[f64],
            rng: &mut Rng,
            action: &mut [f64],
        ) {
            policy.sample(theta, obs, rng, action);
        }
        fn reward(&mut self, _: usize, _: usize, _: f64) {}
        fn end(&mut self, _: usize, _: usize, ret: f64) {
            self.0.push(ret);
        }
    }
    let mut returns = Returns(Vec::with_capacity(n));
    let task = (task.env.as_mut(), task.policy.as_ref());
    rollout(task, context, theta, n, rng, &mut returns);
    mean_of_returns(&returns.0)
}

/// The mean of `returns`; an error if it is not finite.
fn mean_of_returns(returns: &[f64]) -> Result<f64> {
    let j = returns.iter().sum::<f64>() / returns.len() as f64;
    if j.is_finite() {
        Ok(j)
    } else {
        Err(Error::NonFinite { what: "return" })
    }
}

/// A training batch as [`rollout`] fills it: the policy's score at every step, its running
/// sum, the Fisher sum, the visited states and actions.
struct Record<'b> {
    batch: &'b mut Batch,
    score: Vec<f64>,
    cum: Vec<f64>,
}

impl Visit for Record<'_> {
    fn act(
        &mut self,
        policy: &dyn Policy,
        theta: &[f64],
        obs: &[f64],
        rng: &mut Rng,
        action: &mut [f64],
    ) {
        policy.sample_scored(theta, obs, rng, action, &mut self.score);
        self.batch.obs.extend_from_slice(obs);
        self.batch.actions.extend_from_slice(action);
    }
    fn reward(&mut self, i: usize, t: usize, discounted: f64) {
        let b = &mut *self.batch;
        let (h, p) = (b.horizon, b.n_params);
        for (c, s) in self.cum.iter_mut().zip(&self.score) {
            *c += s;
        }
        // F is symmetric and score[a]·score[b] = score[b]·score[a] exactly: the upper
        // triangle is summed here, in step order, and mirrored once the batch is drawn.
        for a in 0..p {
            let row = &mut b.fisher_sum[a * p..(a + 1) * p];
            for (f, s) in row[a..].iter_mut().zip(&self.score[a..]) {
                *f += self.score[a] * s;
            }
        }
        b.steps += 1;
        b.disc_rewards[i * h + t] = discounted;
        b.cum_scores[(i * h + t) * p..(i * h + t + 1) * p].copy_from_slice(&self.cum);
    }
    fn end(&mut self, i: usize, len: usize, ret: f64) {
        let b = &mut *self.batch;
        let (h, p) = (b.horizon, b.n_params);
        for pad in len..h {
            b.cum_scores[(i * h + pad) * p..(i * h + pad + 1) * p].copy_from_slice(&self.cum);
        }
        b.returns.push(ret);
        b.lens.push(len);
        self.cum.iter_mut().for_each(|c| *c = 0.0);
    }
}

impl Batch {
    /// Draws `n` trajectories of the task at `theta` in `context`, reusing this buffer.
    pub fn sample(
        &mut self,
        task: &mut Task,
        context: &[f64],
        theta: &[f64],
        n: usize,
        rng: &mut Rng,
    ) {
        let (h, p) = (task.env.horizon(), task.policy.n_params());
        self.n = n;
        self.horizon = h;
        self.n_params = p;
        self.disc_rewards.clear();
        self.disc_rewards.resize(n * h, 0.0);
        self.cum_scores.clear();
        self.cum_scores.resize(n * h * p, 0.0);
        self.returns.clear();
        self.fisher_sum.clear();
        self.fisher_sum.resize(p * p, 0.0);
        self.steps = 0;
        self.obs_dim = task.env.obs_dim();
        self.act_dim = action_dim(task.env.action_space());
        self.obs.clear();
        self.actions.clear();
        self.lens.clear();
        self.theta.clear();
        self.theta.extend_from_slice(theta);
        self.log_probs = OnceCell::new();
        let (env, policy) = (task.env.as_mut(), task.policy.as_ref());
        let mut record = Record {
            batch: self,
            score: vec![0.0; p],
            cum: vec![0.0; p],
        };
        rollout((env, policy), context, theta, n, rng, &mut record);
        for a in 0..p {
            for b in 0..a {
                self.fisher_sum[a * p + b] = self.fisher_sum[b * p + a];
            }
        }
    }

    /// Ĵ(θ): the mean discounted return; an error if it is not finite.
    pub fn mean_return(&self) -> Result<f64> {
        mean_of_returns(&self.returns)
    }

    /// Ĵ at `theta_new` from this batch, drawn at `theta` (HOOF, Paul et al. 2019).
    ///
    /// The weights are normalised (self-normalised importance sampling): biased but with a
    /// bounded variance, and exactly the batch mean at `theta_new == theta`.
    pub fn importance(
        &self,
        policy: &dyn Policy,
        theta: &[f64],
        theta_new: &[f64],
    ) -> ImportanceEstimate {
        let (d, a) = (self.obs_dim, self.act_dim);
        let at = |k: usize| {
            (
                &self.obs[k * d..(k + 1) * d],
                &self.actions[k * a..(k + 1) * a],
            )
        };
        let cached = (theta == self.theta.as_slice()).then(|| {
            self.log_probs.get_or_init(|| {
                let rows = self.lens.iter().sum::<usize>();
                (0..rows)
                    .map(|k| {
                        let (obs, act) = at(k);
                        policy.log_prob(theta, obs, act)
                    })
                    .collect()
            })
        });
        let mut log_w = Vec::with_capacity(self.n);
        let mut kl = 0.0;
        let mut row = 0;
        for &len in &self.lens {
            let mut lw = 0.0;
            for k in row..row + len {
                let (obs, act) = at(k);
                let old = match cached {
                    Some(log_probs) => log_probs[k],
                    None => policy.log_prob(theta, obs, act),
                };
                let diff = policy.log_prob(theta_new, obs, act) - old;
                lw += diff;
                kl += diff.exp_m1() - diff;
            }
            row += len;
            log_w.push(lw);
        }
        let max = log_w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (mut num, mut den) = (0.0, 0.0);
        for (lw, r) in log_w.iter().zip(&self.returns) {
            let w = (lw - max).exp();
            num += w * r;
            den += w;
        }
        ImportanceEstimate {
            j: num / den,
            kl: kl / row.max(1) as f64,
        }
    }

    /// The exact KL(π_θ ‖ π_θ′) averaged over the batch's visited states (drawn at `theta`):
    /// the divergence TRPO bounds and PPO-style schedules watch, in closed form per state.
    pub fn mean_kl(&self, policy: &dyn Policy, theta: &[f64], theta_new: &[f64]) -> f64 {
        // Rows by the visited-step count, as `importance` reads them: an environment without
        // observations (a policy of the bias alone) still has its steps.
        let (d, rows) = (self.obs_dim, self.lens.iter().sum::<usize>());
        let sum: f64 = (0..rows)
            .map(|k| policy.kl(theta, theta_new, &self.obs[k * d..(k + 1) * d]))
            .sum();
        sum / rows.max(1) as f64
    }

    /// Discounted return of each trajectory.
    pub fn returns(&self) -> &[f64] {
        &self.returns
    }

    /// Ĵ(θ), ∇J by GPOMDP with baseline, and F, from this batch; an error if any is not finite.
    ///
    /// GPOMDP: `∇J = (1/N) Σ_i Σ_t (Σ_{k≤t} ∇log π_k)(γᵗ r_t − b_t)`, with the component-wise
    /// variance-minimizing baseline `b_t = Σ_i c_{i,t}² γᵗ r_{i,t} / Σ_i c_{i,t}²` where
    /// `c_{i,t}` is the cumulative score. Fisher: `F = (1/M) Σ ∇log π ∇log πᵀ` over the M
    /// visited (s, a) pairs.
    pub fn estimate(&self) -> Result<BatchEstimate> {
        let (n, h, p) = (self.n, self.horizon, self.n_params);
        let j = self.mean_return()?;
        let mut grad = vec![0.0; p];
        let mut num = vec![0.0; p];
        let mut den = vec![0.0; p];
        for t in 0..h {
            num.iter_mut().for_each(|v| *v = 0.0);
            den.iter_mut().for_each(|v| *v = 0.0);
            for i in 0..n {
                let r = self.disc_rewards[i * h + t];
                let c = &self.cum_scores[(i * h + t) * p..(i * h + t + 1) * p];
                for k in 0..p {
                    let c2 = c[k] * c[k];
                    num[k] += c2 * r;
                    den[k] += c2;
                }
            }
            for i in 0..n {
                let r = self.disc_rewards[i * h + t];
                let c = &self.cum_scores[(i * h + t) * p..(i * h + t + 1) * p];
                for k in 0..p {
                    let b = if den[k] > 0.0 { num[k] / den[k] } else { 0.0 };
                    grad[k] += c[k] * (r - b);
                }
            }
        }
        grad.iter_mut().for_each(|g| *g /= n as f64);
        if grad.iter().any(|g| !g.is_finite()) {
            return Err(Error::NonFinite { what: "gradient" });
        }
        let m = self.steps.max(1) as f64;
        let fisher: Vec<f64> = self.fisher_sum.iter().map(|f| f / m).collect();
        if fisher.iter().any(|f| !f.is_finite()) {
            return Err(Error::NonFinite { what: "fisher" });
        }
        Ok(BatchEstimate { j, grad, fisher })
    }
}

/// What one batch estimates at θ.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchEstimate {
    /// Ĵ(θ): mean discounted return.
    pub j: f64,
    /// ∇J (GPOMDP with baseline).
    pub grad: Vec<f64>,
    /// Fisher information matrix, `p × p` row-major.
    pub fisher: Vec<f64>,
}

/// Solves `(A + δI) x = b` for a symmetric positive semi-definite `A` (`p × p` row-major) by
/// conjugate gradient, stopping after `max_iter` iterations or when ‖r‖² ≤ 1e-20·‖b‖².
pub fn conjugate_gradient(a: &[f64], b: &[f64], damping: f64, max_iter: usize) -> Vec<f64> {
    let p = b.len();
    let apply = |v: &[f64], out: &mut [f64]| {
        for (i, o) in out.iter_mut().enumerate() {
            *o = damping * v[i]
                + a[i * p..(i + 1) * p]
                    .iter()
                    .zip(v)
                    .map(|(x, y)| x * y)
                    .sum::<f64>();
        }
    };
    let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(x, y)| x * y).sum::<f64>();
    let mut x = vec![0.0; p];
    let mut r = b.to_vec();
    let mut d = r.clone();
    let mut ad = vec![0.0; p];
    let mut rr = dot(&r, &r);
    let stop = 1e-20 * rr;
    for _ in 0..max_iter {
        if rr <= stop || rr == 0.0 {
            break;
        }
        apply(&d, &mut ad);
        let dad = dot(&d, &ad);
        if dad <= 0.0 {
            break;
        }
        let alpha = rr / dad;
        for i in 0..p {
            x[i] += alpha * d[i];
            r[i] -= alpha * ad[i];
        }
        let rr_new = dot(&r, &r);
        let beta = rr_new / rr;
        rr = rr_new;
        for i in 0..p {
            d[i] = r[i] + beta * d[i];
        }
    }
    x
}

/// The update direction of one meta-step.
#[derive(Debug, Clone, PartialEq)]
pub enum Direction {
    /// The normalized natural gradient `x/‖x‖`.
    Step(Vec<f64>),
    /// ‖x‖ fell below the guard: no step is taken.
    Guarded {
        /// The norm that was too small.
        norm: f64,
    },
}

/// The normalized natural gradient of `est`, or [`Direction::Guarded`] below `guard`.
pub fn natural_direction(
    est: &BatchEstimate,
    damping: f64,
    guard: f64,
    cg_iterations: usize,
) -> Result<Direction> {
    let x = conjugate_gradient(&est.fisher, &est.grad, damping, cg_iterations);
    let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !norm.is_finite() {
        return Err(Error::NonFinite {
            what: "natural gradient",
        });
    }
    if norm <= guard || norm == 0.0 {
        return Ok(Direction::Guarded { norm });
    }
    Ok(Direction::Step(x.into_iter().map(|v| v / norm).collect()))
}

/// The factor each backtrack of TRPO's line search multiplies the step by.
pub const TRPO_SHRINK: f64 = 0.8;
/// Steps TRPO's line search tries, the full one first.
pub const TRPO_TRIES: usize = 10;

/// What one meta-step produced: the meta transition and the returns around it.
#[derive(Debug, Clone, PartialEq)]
pub struct MetaStep {
    /// Meta state before the step (empty from [`MetaEpisode::advance`]).
    pub x: Vec<f64>,
    /// The step size chosen: the step length along the unit natural direction.
    pub h: f64,
    /// The meta action that chose it, what the tuple records: h itself, or the KL bound the
    /// learned rule chose under `meta.kl_action` ([`MetaEpisode::step_length`]).
    pub action: f64,
    /// Meta state after the step (empty from [`MetaEpisode::advance`]).
    pub x_next: Vec<f64>,
    /// Meta reward L = Ĵ(θ′) − Ĵ(θ).
    pub reward: f64,
    /// Ĵ(θ).
    pub j: f64,
    /// Ĵ(θ′).
    pub j_next: f64,
    /// The guard held the step back (θ′ = θ).
    pub guarded: bool,
    /// What the step did to the policy: its exact KL and its length.
    pub effect: StepEffect,
}

/// What one step did to the policy, measured on the batch that chose it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepEffect {
    /// The exact KL(π_θ ‖ π_θ′), averaged over the states of the batch drawn at θ
    /// ([`Batch::mean_kl`]).
    pub kl: f64,
    /// ‖θ′ − θ‖: h for the unit natural direction, 0 when the guard held the step back.
    pub step_norm: f64,
}

impl MetaStep {
    /// The meta-tuple (x, h, x′, L) this step makes, with where it came from; its h is the
    /// meta action.
    pub fn into_tuple(self, provenance: Provenance) -> MetaTuple {
        MetaTuple {
            x: self.x,
            h: self.action,
            x_next: self.x_next,
            reward: self.reward,
            j_next: self.j_next,
            guarded: self.guarded,
            provenance,
        }
    }
}

/// A meta-episode: NPG on one task, one meta-step per call of [`MetaEpisode::step`].
pub struct MetaEpisode<'c> {
    config: &'c Config,
    task: Task,
    context: Vec<f64>,
    theta: Vec<f64>,
    estimate: BatchEstimate,
    direction: Direction,
    batch: Batch,
    rng: Rng,
    guarded_steps: usize,
    extra_trajectories: u64,
    /// The step size and effect of the last step made: the memory a rule may keep across
    /// meta-steps (a KL-adaptive step) lives here, with the meta-episode, so that one rule
    /// serves many meta-episodes at once.
    previous: Option<(f64, StepEffect)>,
    /// Meta-steps made so far: the meta state's t (`meta.meta_step_feature`) is one more.
    steps_made: usize,
    /// The meta state at the current θ, built the first time it is asked for: its
    /// importance-sampling features cost a pass over the batch per step size, and many
    /// callers (a rule, then the step's x, then the next step's) ask for the same one.
    meta_state: OnceCell<Vec<f64>>,
    /// The importance-sampling estimates and exact KLs tried at the current θ, by the bits
    /// of h: rules that share this meta-episode (an evaluation's, [`crate::pipeline`]) try
    /// the same step sizes on the same batch.
    tried: RefCell<Tried>,
}

/// What [`MetaEpisode::importance_estimate`] and [`MetaEpisode::exact_kl`] computed at the
/// current θ.
#[derive(Debug, Clone, Default)]
struct Tried {
    importance: Vec<(u64, ImportanceEstimate)>,
    kl: Vec<(u64, f64)>,
}

/// The value of `key` in `memo`, computed by `f` and kept the first time.
fn memoized<T: Copy>(memo: &mut Vec<(u64, T)>, key: u64, f: impl FnOnce() -> T) -> T {
    if let Some((_, v)) = memo.iter().find(|(k, _)| *k == key) {
        return *v;
    }
    let v = f();
    memo.push((key, v));
    v
}

impl<'c> MetaEpisode<'c> {
    /// Starts on the task of `context`: draws θ₀ from the configured distribution and
    /// samples the first batch, all from `rng`.
    pub fn start(config: &'c Config, context: Vec<f64>, rng: Rng) -> Result<Self> {
        Self::with_task(config, config.task(), context, rng)
    }

    /// As [`MetaEpisode::start`], on a task of the caller's (an environment of its own).
    pub fn with_task(
        config: &'c Config,
        mut task: Task,
        context: Vec<f64>,
        mut rng: Rng,
    ) -> Result<Self> {
        let theta = config.policy.init.sample(task.policy.n_params(), &mut rng);
        let mut batch = Batch::default();
        batch.sample(&mut task, &context, &theta, config.npg.batch_size, &mut rng);
        let estimate = batch.estimate()?;
        let direction = natural_direction(
            &estimate,
            config.npg.damping,
            config.npg.guard,
            config.npg.cg_iterations,
        )?;
        Ok(MetaEpisode {
            config,
            task,
            context,
            theta,
            estimate,
            direction,
            batch,
            rng,
            guarded_steps: 0,
            extra_trajectories: 0,
            previous: None,
            steps_made: 0,
            meta_state: OnceCell::new(),
            tried: RefCell::default(),
        })
    }

    /// A copy of this meta-episode on `task` (a fresh task of the same kind): the same θ,
    /// batch, direction and random stream, so that both go on exactly alike. A search over
    /// step-size sequences in hindsight branches the meta-episode this way.
    pub fn fork(&self, task: Task) -> MetaEpisode<'c> {
        MetaEpisode {
            config: self.config,
            task,
            context: self.context.clone(),
            theta: self.theta.clone(),
            estimate: self.estimate.clone(),
            direction: self.direction.clone(),
            batch: self.batch.clone(),
            rng: self.rng.clone(),
            guarded_steps: self.guarded_steps,
            extra_trajectories: self.extra_trajectories,
            previous: self.previous,
            steps_made: self.steps_made,
            meta_state: self.meta_state.clone(),
            tried: self.tried.clone(),
        }
    }

    /// The current meta state x: ⟨θ, ∇J, c⟩ (or the configured parts), then, for each step
    /// size of `meta.importance_steps`, the importance-sampling gain and KL of that step,
    /// then the progress features and the meta-step t where the configuration asks for them.
    pub fn meta_state(&self) -> &[f64] {
        self.meta_state.get_or_init(|| self.build_meta_state())
    }

    fn build_meta_state(&self) -> Vec<f64> {
        let mut x =
            self.config
                .meta
                .meta_state
                .build(&self.theta, &self.estimate.grad, &self.context);
        // In the learned rule's units: a step length, a KL bound (`meta.kl_action`) or a
        // multiple of the line search's step (`meta.line_search_scale`).
        for &a in &self.config.meta.importance_steps {
            let h = match (
                &self.config.meta.kl_action,
                &self.config.meta.line_search_scale,
            ) {
                (Some(_), _) => self.kl_step_length(a),
                // A feature reads what a step would do: where the search's estimates break,
                // it reads as no step rather than stopping the meta-episode.
                (None, Some(scale)) => self.scaled_line_search_step(a, scale.delta).unwrap_or(0.0),
                (None, None) => a,
            };
            x.extend(self.importance_features(h));
        }
        if self.config.meta.progress_features {
            x.extend(self.progress_features());
        }
        if self.config.meta.meta_step_feature {
            x.push(crate::config::meta_step_value(self.steps_made + 1));
        }
        x
    }

    /// `[Ĵ(θ), ∇Jᵀd, dᵀ(F + δI)d]` (`meta.progress_features`): how good θ is, and what the
    /// batch's first- and second-order view says a step along d gains and changes. Slope and
    /// curvature are zeros when the guard holds the step back, as no step is taken.
    fn progress_features(&self) -> [f64; 3] {
        let j = self.estimate.j;
        let Direction::Step(d) = &self.direction else {
            return [j, 0.0, 0.0];
        };
        let slope = self.estimate.grad.iter().zip(d).map(|(g, v)| g * v).sum();
        let curvature = self.fisher_norm_sq().unwrap_or(0.0);
        [j, slope, curvature]
    }

    /// `[Ĵ_IS(θ + h·d) − Ĵ(θ), KL]` on the current batch: zeros when the guard holds the
    /// step back (no step is taken, so nothing changes); a non-finite estimate (a step so
    /// long that every weight underflows) reads as no gain at a large KL.
    fn importance_features(&self, h: f64) -> [f64; 2] {
        if self.guarded() {
            return [0.0, 0.0];
        }
        match self.importance_estimate(h) {
            Ok(e) if e.j.is_finite() && e.kl.is_finite() => [e.j - self.estimate.j, e.kl],
            _ => [0.0, f64::MAX.sqrt()],
        }
    }

    /// Current policy parameters θ.
    pub fn theta(&self) -> &[f64] {
        &self.theta
    }

    /// The task's context c.
    pub fn context(&self) -> &[f64] {
        &self.context
    }

    /// What the last batch estimated at θ.
    pub fn estimate(&self) -> &BatchEstimate {
        &self.estimate
    }

    /// How many steps the guard held back so far.
    pub fn guarded_steps(&self) -> usize {
        self.guarded_steps
    }

    /// Trajectories drawn beyond the training batches: the lookahead batches of
    /// [`MetaEpisode::lookahead`].
    pub fn extra_trajectories(&self) -> u64 {
        self.extra_trajectories
    }

    /// dᵀ(F + δI)d for the unit natural direction d of the next step, with the damping the
    /// direction was solved with: the second-order KL of a step h·d is h²·dᵀ(F + δI)d / 2.
    /// `None` when the guard holds the step back.
    pub fn fisher_norm_sq(&self) -> Option<f64> {
        let Direction::Step(d) = &self.direction else {
            return None;
        };
        let p = d.len();
        let f = &self.estimate.fisher;
        let quadratic: f64 = (0..p)
            .map(|i| {
                d[i] * f[i * p..(i + 1) * p]
                    .iter()
                    .zip(d)
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
            })
            .sum();
        Some(quadratic + self.config.npg.damping)
    }

    /// The step length of the learned rule's meta action `action`: the action itself in step
    /// units (the thesis), or, under `meta.kl_action`, the step of the KL bound δ = `action`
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
                self.line_search_step(action, TRPO_SHRINK, TRPO_TRIES, self.step_cap())
            }
            (Some(_), _) => Ok(self.kl_step_length(action)),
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

    /// The step size and effect of the last meta-step made; `None` before the first.
    pub fn previous_step(&self) -> Option<(f64, StepEffect)> {
        self.previous
    }

    /// The exact KL(π_θ ‖ π_θ+h·d) on the current batch's states: what step `h` would do.
    pub fn exact_kl(&self, h: f64) -> Result<f64> {
        let theta = self.stepped(h)?;
        let kl = || {
            self.batch
                .mean_kl(self.task.policy.as_ref(), &self.theta, &theta)
        };
        Ok(memoized(&mut self.tried.borrow_mut().kl, h.to_bits(), kl))
    }

    /// Whether the zero-gradient guard holds the next step back (h has no effect).
    pub fn guarded(&self) -> bool {
        matches!(self.direction, Direction::Guarded { .. })
    }

    /// θ′ = θ + h·ĝ, or θ when the guard holds the step back; an error if not finite.
    fn stepped(&self, h: f64) -> Result<Vec<f64>> {
        if !h.is_finite() {
            return Err(Error::NonFinite { what: "step size" });
        }
        let theta_next: Vec<f64> = match &self.direction {
            Direction::Step(dir) => self.theta.iter().zip(dir).map(|(t, d)| t + h * d).collect(),
            Direction::Guarded { .. } => self.theta.clone(),
        };
        if theta_next.iter().any(|t| !t.is_finite()) {
            return Err(Error::NonFinite {
                what: "policy parameters",
            });
        }
        Ok(theta_next)
    }

    /// Ĵ(θ + h·ĝ) from a fresh batch of the training batch's size drawn from `rng`, without
    /// moving: what a lookahead oracle pays to try a step. Counted in
    /// [`MetaEpisode::extra_trajectories`].
    pub fn lookahead(&mut self, h: f64, rng: &mut Rng) -> Result<f64> {
        let theta = self.stepped(h)?;
        let n = self.config.npg.batch_size;
        self.extra_trajectories += n as u64;
        sample_mean_return(&mut self.task, &self.context, &theta, n, rng)
    }

    /// Ĵ(θ + h·ĝ) by importance sampling on the current training batch: no new samples.
    pub fn importance_estimate(&self, h: f64) -> Result<ImportanceEstimate> {
        let theta = self.stepped(h)?;
        let estimate = || {
            self.batch
                .importance(self.task.policy.as_ref(), &self.theta, &theta)
        };
        let mut tried = self.tried.borrow_mut();
        Ok(memoized(&mut tried.importance, h.to_bits(), estimate))
    }

    /// Ĵ(θ) from an independent batch of `n` trajectories drawn from `rng`: the score of
    /// the current policy, kept apart from the batch the gradient came from.
    pub fn score(&mut self, n: usize, rng: &mut Rng) -> Result<f64> {
        sample_mean_return(&mut self.task, &self.context, &self.theta, n, rng)
    }

    /// Ĵ(θ + h·ĝ) from an independent batch of `n` trajectories drawn from `rng`, without
    /// moving: bit for bit what [`MetaEpisode::advance`] by `h` then [`MetaEpisode::score`]
    /// give, as the score depends on θ′ alone (every trajectory resets the environment). A
    /// search that ranks steps before it takes them pays for the training batch at θ′ only
    /// for the steps it keeps.
    pub fn score_step(&mut self, h: f64, n: usize, rng: &mut Rng) -> Result<f64> {
        let theta = self.stepped(h)?;
        sample_mean_return(&mut self.task, &self.context, &theta, n, rng)
    }

    /// Applies step size `h`: θ′ = θ + h·ĝ (θ′ = θ when guarded), samples the batch at θ′ and
    /// returns the meta transition. On error (a non-finite estimate) the episode is left at θ
    /// and should be abandoned by the caller, which counts it.
    pub fn step(&mut self, h: f64) -> Result<MetaStep> {
        let x = self.meta_state().to_vec();
        let mut step = self.advance(h)?;
        step.x = x;
        step.x_next = self.meta_state().to_vec();
        Ok(step)
    }

    /// [`MetaEpisode::step`] without the meta states: `x` and `x_next` of the step are
    /// empty. What an evaluation makes, which keeps only h and what the step did, so that
    /// a rule that never looks at the meta state (a fixed step, a trust region) does not
    /// pay for its importance-sampling features.
    pub fn advance(&mut self, h: f64) -> Result<MetaStep> {
        let guarded = self.guarded();
        let theta_next = self.stepped(h)?;
        let effect = StepEffect {
            kl: self
                .batch
                .mean_kl(self.task.policy.as_ref(), &self.theta, &theta_next),
            step_norm: self
                .theta
                .iter()
                .zip(&theta_next)
                .map(|(a, b)| (b - a) * (b - a))
                .sum::<f64>()
                .sqrt(),
        };
        self.batch.sample(
            &mut self.task,
            &self.context,
            &theta_next,
            self.config.npg.batch_size,
            &mut self.rng,
        );
        let estimate = self.batch.estimate()?;
        let direction = natural_direction(
            &estimate,
            self.config.npg.damping,
            self.config.npg.guard,
            self.config.npg.cg_iterations,
        )?;
        let reward = estimate.j - self.estimate.j;
        let j = self.estimate.j;
        self.theta = theta_next;
        self.estimate = estimate;
        self.direction = direction;
        self.meta_state = OnceCell::new();
        self.tried = RefCell::default();
        self.guarded_steps += usize::from(guarded);
        self.previous = Some((h, effect));
        self.steps_made += 1;
        Ok(MetaStep {
            x: Vec::new(),
            h,
            action: h,
            x_next: Vec::new(),
            reward,
            j,
            j_next: self.estimate.j,
            guarded,
            effect,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{ActionSpace, ContextSpace, Env, EnvKind, Transition};
    use crate::rng::derive;

    #[test]
    fn the_fisher_sum_is_every_visited_score_outer_product_in_step_order() {
        for kind in [EnvKind::Nav2d, EnvKind::Minigolf, EnvKind::Cartpole] {
            let config = crate::config::Config::for_env(kind);
            let mut task = config.task();
            let context = task.env.context_space().sample(&mut derive(3, &[]));
            let p = task.policy.n_params();
            let theta = config.policy.init.sample(p, &mut derive(4, &[]));
            let mut batch = Batch::default();
            batch.sample(&mut task, &context, &theta, 7, &mut derive(5, &[]));
            // The sum of the definition, every element in step order as the old loop made it.
            let (d, a) = (batch.obs_dim, batch.act_dim);
            let mut want = vec![0.0; p * p];
            let mut score = vec![0.0; p];
            for k in 0..batch.steps {
                let (obs, act) = (
                    &batch.obs[k * d..(k + 1) * d],
                    &batch.actions[k * a..(k + 1) * a],
                );
                task.policy.grad_log_prob(&theta, obs, act, &mut score);
                for i in 0..p {
                    for j in 0..p {
                        want[i * p + j] += score[i] * score[j];
                    }
                }
            }
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&batch.fisher_sum), bits(&want), "{kind:?}");
        }
    }

    #[test]
    fn conjugate_gradient_matches_direct_solve() {
        let mut rng = derive(5, &[]);
        for p in [1, 2, 5, 6, 9] {
            let m = crate::policy::InitDist::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .sample(p * p, &mut rng);
            let mat = nalgebra::DMatrix::from_row_slice(p, p, &m);
            let spd = &mat * mat.transpose() + nalgebra::DMatrix::identity(p, p) * 0.1;
            let b = crate::policy::InitDist::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .sample(p, &mut rng);
            let damping = 1e-3;
            let a: Vec<f64> = (0..p * p).map(|k| spd[(k / p, k % p)]).collect();
            let x = conjugate_gradient(&a, &b, damping, 10 * p);
            let direct = (spd + nalgebra::DMatrix::identity(p, p) * damping)
                .lu()
                .solve(&nalgebra::DVector::from_column_slice(&b))
                .unwrap();
            for i in 0..p {
                assert!(
                    (x[i] - direct[i]).abs() < 1e-8 * (1.0 + direct[i].abs()),
                    "p={p}: {x:?} vs {direct}"
                );
            }
        }
    }

    #[test]
    fn natural_direction_has_unit_norm_and_guard_holds_round_off() {
        let est = BatchEstimate {
            j: 0.0,
            grad: vec![0.3, -2.0, 0.7],
            fisher: vec![2.0, 0.1, 0.0, 0.1, 1.0, 0.2, 0.0, 0.2, 0.5],
        };
        match natural_direction(&est, 1e-3, 1e-8, 50).unwrap() {
            Direction::Step(d) => {
                assert!((d.iter().map(|v| v * v).sum::<f64>().sqrt() - 1.0).abs() < 1e-12)
            }
            other => panic!("expected a step, got {other:?}"),
        }
        let tiny = BatchEstimate {
            grad: vec![1e-16, 0.0, -1e-16],
            ..est.clone()
        };
        assert!(matches!(
            natural_direction(&tiny, 1e-3, 1e-8, 50).unwrap(),
            Direction::Guarded { .. }
        ));
        let nan = BatchEstimate {
            grad: vec![f64::NAN, 0.0, 0.0],
            ..est
        };
        assert!(matches!(
            natural_direction(&nan, 1e-3, 1e-8, 50),
            Err(Error::NonFinite { .. })
        ));
    }

    /// A test environment: observation 1-dimensional and constant (`obs`), `horizon` steps,
    /// reward `reward(a)` of the first action component, ending after the first step when
    /// `one_step`.
    struct Scripted {
        obs: [f64; 1],
        horizon: usize,
        one_step: bool,
        reward: fn(f64) -> f64,
    }

    impl Env for Scripted {
        fn obs_dim(&self) -> usize {
            1
        }
        fn action_space(&self) -> ActionSpace {
            ActionSpace::Continuous { dim: 1 }
        }
        fn horizon(&self) -> usize {
            self.horizon
        }
        fn discount(&self) -> f64 {
            1.0
        }
        fn context_space(&self) -> ContextSpace {
            ContextSpace {
                low: vec![],
                high: vec![],
            }
        }
        fn reset(&mut self, _: &[f64], _: &mut Rng) {}
        fn step(&mut self, a: &[f64], _: &mut Rng) -> Transition {
            Transition {
                reward: (self.reward)(a[0]),
                done: self.one_step,
            }
        }
        fn observation(&self) -> &[f64] {
            &self.obs
        }
    }

    /// A one-step bandit with `J(θ) = E[−(a − 1)²] = −(θ₁ − 1)² − σ²` for `a ~ N(θ₁, σ²)`
    /// (obs 0, so only the bias θ₁ acts; θ₀ has no effect and ∂J/∂θ₀ = 0).
    fn bandit() -> Scripted {
        Scripted {
            obs: [0.0],
            horizon: 1,
            one_step: true,
            reward: |a| -(a - 1.0).powi(2),
        }
    }

    #[test]
    fn gpomdp_matches_closed_form_gradient() {
        let sigma = 0.5;
        let mut task = Task {
            env: Box::new(bandit()),
            policy: Box::new(crate::policy::LinearGaussian {
                obs_dim: 1,
                act_dim: 1,
                sigma,
            }),
        };
        let theta = [0.0, -0.5];
        let mut batch = Batch::default();
        batch.sample(&mut task, &[], &theta, 200_000, &mut derive(11, &[]));
        let est = batch.estimate().unwrap();
        // J = −(−0.5 − 1)² − 0.25 = −2.5; ∂J/∂θ₁ = −2(θ₁ − 1) = 3.
        assert!((est.j + 2.5).abs() < 0.02, "{}", est.j);
        assert_eq!(est.grad[0], 0.0);
        assert!((est.grad[1] - 3.0).abs() < 0.03, "{:?}", est.grad);
        // Fisher of N(θ₁, σ²) in θ₁ is 1/σ² = 4.
        assert!((est.fisher[3] - 4.0).abs() < 0.05, "{:?}", est.fisher);
    }

    /// A goal out of reach in H = 10 steps of at most 0.1: no trajectory ends early, so the
    /// sample-path J has no jumps.
    const GOAL: &[f64] = &[1.5, -1.2];

    /// J(θ) on Nav2D by Monte Carlo with common random numbers (the same stream for every θ),
    /// so that finite differences see the smooth sample-path J.
    fn nav2d_j(config: &Config, theta: &[f64], n: usize) -> f64 {
        let mut task = config.task();
        let mut batch = Batch::default();
        batch.sample(&mut task, GOAL, theta, n, &mut derive(21, &[]));
        batch.estimate().unwrap().j
    }

    #[test]
    fn gpomdp_matches_finite_differences_of_j_on_nav2d() {
        // Low noise: σ = 0.05 and a θ whose mean actions stay inside the ±0.1 clip.
        let mut config = Config::for_env(EnvKind::Nav2d);
        config.policy.sigma = 0.05;
        let theta = [0.1, 0.0, 0.04, 0.0, 0.1, -0.03];
        let mut task = config.task();
        let mut batch = Batch::default();
        batch.sample(&mut task, GOAL, &theta, 100_000, &mut derive(22, &[]));
        let est = batch.estimate().unwrap();
        let eps = 1e-5;
        let fd: Vec<f64> = (0..theta.len())
            .map(|i| {
                let mut tp = theta.to_vec();
                let mut tm = theta.to_vec();
                tp[i] += eps;
                tm[i] -= eps;
                (nav2d_j(&config, &tp, 20_000) - nav2d_j(&config, &tm, 20_000)) / (2.0 * eps)
            })
            .collect();
        let err = est
            .grad
            .iter()
            .zip(&fd)
            .map(|(g, f)| (g - f).powi(2))
            .sum::<f64>()
            .sqrt();
        let size = fd.iter().map(|f| f * f).sum::<f64>().sqrt();
        assert!(
            err < 0.05 * size,
            "GPOMDP {:?} vs finite differences {fd:?}",
            est.grad
        );
    }

    #[test]
    fn cartpole_gradient_is_not_zero() {
        // With the baseline over alive trajectories only, every CartPole gradient is exactly 0.
        let config = Config::for_env(EnvKind::Cartpole);
        let mut task = config.task();
        let mut batch = Batch::default();
        batch.sample(&mut task, &[9.8, 1.0], &[0.0; 5], 100, &mut derive(1, &[]));
        let est = batch.estimate().unwrap();
        assert!(
            est.grad.iter().map(|g| g.abs()).sum::<f64>() > 1.0,
            "{:?}",
            est.grad
        );
    }

    #[test]
    fn non_finite_return_is_an_error() {
        let mut task = Task {
            env: Box::new(Scripted {
                obs: [1.0],
                horizon: 3,
                one_step: false,
                reward: |_| f64::NAN,
            }), // a corrupted simulator
            policy: Box::new(crate::policy::LinearGaussian {
                obs_dim: 1,
                act_dim: 1,
                sigma: 1.0,
            }),
        };
        let mut batch = Batch::default();
        batch.sample(&mut task, &[], &[0.0, 0.0], 4, &mut derive(0, &[]));
        assert!(matches!(
            batch.estimate(),
            Err(Error::NonFinite { what: "return" })
        ));
    }

    #[test]
    fn trajectories_stop_at_the_horizon() {
        // Minigolf with ω clipped to 1e-5: every shot is weak (−1) and the ball never drops,
        // so every trajectory runs exactly H = 20 steps and returns −Σ_{t<20} 0.99ᵗ.
        let mut config = Config::for_env(EnvKind::Minigolf);
        config.env_params.minigolf_noise_std = 0.0;
        config.policy.sigma = 1e-3;
        let mut task = config.task();
        let mut batch = Batch::default();
        batch.sample(&mut task, &[0.8, 0.1], &[0.0, -5.0], 7, &mut derive(2, &[]));
        assert_eq!(batch.steps, 7 * 20);
        let expected = -(0..20).map(|t| 0.99f64.powi(t)).sum::<f64>();
        assert!(
            batch.returns().iter().all(|r| (r - expected).abs() < 1e-12),
            "{:?}",
            batch.returns()
        );
        // Nav2D with the goal out of reach: exactly H = 10 steps each.
        let config = Config::for_env(EnvKind::Nav2d);
        let mut task = config.task();
        batch.sample(&mut task, GOAL, &[0.0; 6], 5, &mut derive(2, &[]));
        assert_eq!(batch.steps, 5 * 10);
        // CartPole: episodes end at the failing step (+1 included), never past H = 100.
        let config = Config::for_env(EnvKind::Cartpole);
        let mut task = config.task();
        batch.sample(&mut task, &[9.8, 0.5], &[0.0; 5], 50, &mut derive(2, &[]));
        assert!(batch
            .returns()
            .iter()
            .all(|&r| (1.0..=100.0).contains(&r) && r.fract() == 0.0));
        assert_eq!(batch.steps as f64, batch.returns().iter().sum::<f64>());
    }

    #[test]
    fn meta_step_reward_is_the_gain_and_state_moves_by_h() {
        let config = Config::for_env(EnvKind::Nav2d);
        let mut ep = MetaEpisode::start(&config, vec![0.5, 0.5], derive(3, &[])).unwrap();
        let theta0 = ep.theta().to_vec();
        let s = ep.step(2.0).unwrap();
        assert!((s.reward - (s.j_next - s.j)).abs() < 1e-12);
        assert_eq!(s.x.len(), 6 + 6 + 2);
        assert_eq!(&s.x[..6], &theta0[..]);
        assert_eq!(&s.x_next[..6], ep.theta());
        let moved = theta0
            .iter()
            .zip(ep.theta())
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!((moved - 2.0).abs() < 1e-12, "step length {moved}");
        assert!(matches!(
            ep.step(f64::NAN),
            Err(Error::NonFinite { what: "step size" })
        ));
    }
}
