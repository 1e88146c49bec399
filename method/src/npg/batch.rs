//! A training batch: the trajectories drawn at θ in the form the estimators need, and what
//! they estimate there (Ĵ, the GPOMDP gradient, the Fisher matrix), and at another θ′ by
//! importance sampling and the exact KL.

use super::rollout::{action_dim, mean_of_returns, rollout, Visit};
use crate::policy::Policy;
use crate::rng::Rng;
use crate::task::Task;
use crate::{Error, Result};
use std::cell::OnceCell;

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
        let (n, p) = (self.n, self.n_params);
        let j = self.mean_return()?;
        let mut grad = vec![0.0; p];
        self.gpomdp_terms(|_, k, term| grad[k] += term);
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

    /// Calls `f(i, k, c_{i,t,k}·(γᵗ r_{i,t} − b_{t,k}))` for every term of the GPOMDP sum, by
    /// meta-step t, then trajectory i, then component k: the order the gradient sums them in,
    /// so that every reader of the terms sees the same bits.
    fn gpomdp_terms(&self, mut f: impl FnMut(usize, usize, f64)) {
        let (n, h, p) = (self.n, self.horizon, self.n_params);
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
                    f(i, k, c[k] * (r - b));
                }
            }
        }
    }

    /// Each trajectory's own GPOMDP derivative along `d`, gᵢᵀd (their mean is ∇Jᵀd): what the
    /// gradient's signal-to-noise is measured on.
    pub fn directional_derivatives(&self, d: &[f64]) -> Vec<f64> {
        let mut per = vec![0.0; self.n];
        self.gpomdp_terms(|i, k, term| per[i] += term * d[k]);
        per
    }

    /// The standard deviation of the batch's returns (n − 1 in the denominator): the unit of
    /// the task-free features and of the normalised meta reward. Where every return is the
    /// same, the larger of their magnitude and 1, so that a unit is still defined.
    pub fn return_spread(&self) -> f64 {
        let n = self.returns.len();
        let mean = self.returns.iter().sum::<f64>() / n.max(1) as f64;
        let var = self.returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>()
            / n.saturating_sub(1).max(1) as f64;
        let sd = var.sqrt();
        if sd.is_finite() && sd > 1e-12 * mean.abs().max(1e-300) {
            sd
        } else {
            mean.abs().max(1.0)
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::env::EnvKind;
    use crate::npg::test_env::{bandit, Scripted};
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
}
