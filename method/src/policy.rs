//! Linear policies (thesis eq. 5.2) with their log-probability and score `∇θ log π(a|s)`.
//!
//! Both act on the features `φ(s) = [s; 1]`. Parameters are stored row-major per action
//! component: `θ[j·(d+1) + i]` weighs feature `i` for action component `j`.

use crate::env::ActionSpace;
use crate::rng::Rng;
use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// A parametric stochastic policy.
pub trait Policy: Send + Sync {
    /// Number of parameters, |θ|.
    fn n_params(&self) -> usize;
    /// Draws an action for observation `obs` into `action`.
    fn sample(&self, theta: &[f64], obs: &[f64], rng: &mut Rng, action: &mut [f64]);
    /// `log π_θ(action | obs)`.
    fn log_prob(&self, theta: &[f64], obs: &[f64], action: &[f64]) -> f64;
    /// Writes the score `∇θ log π_θ(action | obs)` into `grad` (length `n_params`).
    fn grad_log_prob(&self, theta: &[f64], obs: &[f64], action: &[f64], grad: &mut [f64]);
    /// Draws an action into `action` and writes its score into `grad`: bit for bit what
    /// [`Policy::sample`] then [`Policy::grad_log_prob`] give. A training batch needs both
    /// at every step, and a policy may share their work (the linear part, a sigmoid).
    fn sample_scored(
        &self,
        theta: &[f64],
        obs: &[f64],
        rng: &mut Rng,
        action: &mut [f64],
        grad: &mut [f64],
    ) {
        self.sample(theta, obs, rng, action);
        self.grad_log_prob(theta, obs, action, grad);
    }
    /// The exact KL(π_θ(·|obs) ‖ π_θ′(·|obs)) at one observation: what a step from `theta`
    /// to `theta_new` changes there, in closed form for these policies (no sampling).
    fn kl(&self, theta: &[f64], theta_new: &[f64], obs: &[f64]) -> f64;
}

/// `θ_jᵀ [s; 1]` for action component `j`.
#[inline]
fn linear(theta_j: &[f64], obs: &[f64]) -> f64 {
    let d = obs.len();
    let mut z = theta_j[d];
    for i in 0..d {
        z += theta_j[i] * obs[i];
    }
    z
}

/// Writes `scale · [s; 1]` into `out`.
#[inline]
fn scaled_features(obs: &[f64], scale: f64, out: &mut [f64]) {
    let d = obs.len();
    for i in 0..d {
        out[i] = scale * obs[i];
    }
    out[d] = scale;
}

/// Linear-Gaussian policy `a ~ N(θᵀ[s; 1], σ² I)` for continuous actions.
///
/// The environment clips the action; the log-probability is that of the unclipped draw, as
/// usual for clipped Gaussian policies.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearGaussian {
    /// Observation dimension d.
    pub obs_dim: usize,
    /// Action dimension m.
    pub act_dim: usize,
    /// Standard deviation σ of every action component.
    pub sigma: f64,
}

impl Policy for LinearGaussian {
    fn n_params(&self) -> usize {
        (self.obs_dim + 1) * self.act_dim
    }
    fn sample(&self, theta: &[f64], obs: &[f64], rng: &mut Rng, action: &mut [f64]) {
        for (j, a) in action.iter_mut().enumerate().take(self.act_dim) {
            let z: f64 = StandardNormal.sample(rng);
            *a = linear(&theta[j * (self.obs_dim + 1)..], obs) + self.sigma * z;
        }
    }
    fn sample_scored(
        &self,
        theta: &[f64],
        obs: &[f64],
        rng: &mut Rng,
        action: &mut [f64],
        grad: &mut [f64],
    ) {
        let stride = self.obs_dim + 1;
        let var = self.sigma * self.sigma;
        for (j, a) in action.iter_mut().enumerate().take(self.act_dim) {
            let z: f64 = StandardNormal.sample(rng);
            let mean = linear(&theta[j * stride..], obs);
            *a = mean + self.sigma * z;
            scaled_features(
                obs,
                (*a - mean) / var,
                &mut grad[j * stride..(j + 1) * stride],
            );
        }
    }
    fn log_prob(&self, theta: &[f64], obs: &[f64], action: &[f64]) -> f64 {
        let var = self.sigma * self.sigma;
        let norm = -0.5 * (2.0 * std::f64::consts::PI * var).ln();
        (0..self.act_dim)
            .map(|j| {
                let r = action[j] - linear(&theta[j * (self.obs_dim + 1)..], obs);
                norm - r * r / (2.0 * var)
            })
            .sum()
    }
    fn grad_log_prob(&self, theta: &[f64], obs: &[f64], action: &[f64], grad: &mut [f64]) {
        // ∂/∂θ_j log N(a_j; θ_jᵀφ, σ²) = (a_j − θ_jᵀφ)/σ² · φ
        let stride = self.obs_dim + 1;
        let var = self.sigma * self.sigma;
        for j in 0..self.act_dim {
            let r = action[j] - linear(&theta[j * stride..], obs);
            scaled_features(obs, r / var, &mut grad[j * stride..(j + 1) * stride]);
        }
    }
    fn kl(&self, theta: &[f64], theta_new: &[f64], obs: &[f64]) -> f64 {
        // Two Gaussians of the same covariance σ²I: ‖μ′ − μ‖² / 2σ².
        let stride = self.obs_dim + 1;
        let sq: f64 = (0..self.act_dim)
            .map(|j| {
                let d = linear(&theta_new[j * stride..], obs) - linear(&theta[j * stride..], obs);
                d * d
            })
            .sum();
        sq / (2.0 * self.sigma * self.sigma)
    }
}

/// Linear-logistic policy for two actions: `P(a = 1 | s) = sigmoid(θᵀ[s; 1])`.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearLogistic {
    /// Observation dimension d.
    pub obs_dim: usize,
}

#[inline]
fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// `ln sigmoid(z) = −ln(1 + e^{−z})`, without overflow for large |z|.
fn log_sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        -(-z).exp().ln_1p()
    } else {
        z - z.exp().ln_1p()
    }
}

/// `(ln sigmoid(z), ln sigmoid(−z))` bit for bit as [`log_sigmoid`] gives each, from one
/// `ln(1 + e^{−|z|})`: both branches of `log_sigmoid` take the same logarithm at `z` and
/// at `−z`.
fn log_sigmoid_pair(z: f64) -> (f64, f64) {
    if z >= 0.0 {
        let u = (-z).exp().ln_1p();
        (-u, -z - u)
    } else {
        let u = z.exp().ln_1p();
        (z - u, -u)
    }
}

impl Policy for LinearLogistic {
    fn n_params(&self) -> usize {
        self.obs_dim + 1
    }
    fn sample(&self, theta: &[f64], obs: &[f64], rng: &mut Rng, action: &mut [f64]) {
        let p1 = sigmoid(linear(theta, obs));
        action[0] = if rng.random::<f64>() < p1 { 1.0 } else { 0.0 };
    }
    fn sample_scored(
        &self,
        theta: &[f64],
        obs: &[f64],
        rng: &mut Rng,
        action: &mut [f64],
        grad: &mut [f64],
    ) {
        let p1 = sigmoid(linear(theta, obs));
        let a = if rng.random::<f64>() < p1 { 1.0 } else { 0.0 };
        action[0] = a;
        scaled_features(obs, a - p1, grad);
    }
    fn log_prob(&self, theta: &[f64], obs: &[f64], action: &[f64]) -> f64 {
        let z = linear(theta, obs);
        if action[0] >= 0.5 {
            log_sigmoid(z)
        } else {
            log_sigmoid(-z)
        }
    }
    fn grad_log_prob(&self, theta: &[f64], obs: &[f64], action: &[f64], grad: &mut [f64]) {
        // ∇θ log π(a|s) = (a − sigmoid(θᵀφ)) · φ
        let p1 = sigmoid(linear(theta, obs));
        let a = if action[0] >= 0.5 { 1.0 } else { 0.0 };
        scaled_features(obs, a - p1, grad);
    }
    fn kl(&self, theta: &[f64], theta_new: &[f64], obs: &[f64]) -> f64 {
        // Two Bernoulli distributions: p ln(p/q) + (1 − p) ln((1 − p)/(1 − q)), with the logs
        // taken as log-sigmoids so that saturated logits stay finite.
        let (z, z_new) = (linear(theta, obs), linear(theta_new, obs));
        let p = sigmoid(z);
        let ((ls, ls_neg), (ls_new, ls_neg_new)) = (log_sigmoid_pair(z), log_sigmoid_pair(z_new));
        let kl = p * (ls - ls_new) + (1.0 - p) * (ls_neg - ls_neg_new);
        kl.max(0.0)
    }
}

/// How the policy of a meta-episode is initialized (thesis §5.3–5.5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum InitDist {
    /// Every component `~ N(mean, std²)`.
    Normal {
        /// Mean of each component.
        mean: f64,
        /// Standard deviation of each component.
        std: f64,
    },
    /// Component `i ~ U(low[i], high[i])`.
    Uniform {
        /// Lower bounds, one per parameter.
        low: Vec<f64>,
        /// Upper bounds, one per parameter.
        high: Vec<f64>,
    },
}

impl InitDist {
    /// Draws an initial θ of `n` parameters.
    pub fn sample(&self, n: usize, rng: &mut Rng) -> Vec<f64> {
        match self {
            InitDist::Normal { mean, std } => (0..n)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(rng);
                    mean + std * z
                })
                .collect(),
            InitDist::Uniform { low, high } => low
                .iter()
                .zip(high)
                .map(|(&lo, &hi)| lo + (hi - lo) * rng.random::<f64>())
                .collect(),
        }
    }
}

/// The policy that fits an action space: Gaussian for continuous, logistic for two actions.
pub fn for_action_space(obs_dim: usize, space: ActionSpace, sigma: f64) -> Box<dyn Policy> {
    match space {
        ActionSpace::Continuous { dim } => Box::new(LinearGaussian {
            obs_dim,
            act_dim: dim,
            sigma,
        }),
        ActionSpace::Discrete { n } => {
            assert_eq!(n, 2, "linear-logistic policy covers two actions");
            Box::new(LinearLogistic { obs_dim })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;

    #[test]
    fn the_log_sigmoid_pair_is_both_log_sigmoids_bit_for_bit() {
        let mut zs = vec![0.0, -0.0, 1e-300, -1e-300, 700.0, -700.0, 1e308, -1e308];
        zs.extend((-400..=400).map(|k| k as f64 * 0.0625 + 0.001));
        for z in zs {
            let (a, b) = log_sigmoid_pair(z);
            assert_eq!(a.to_bits(), log_sigmoid(z).to_bits(), "{z}");
            assert_eq!(b.to_bits(), log_sigmoid(-z).to_bits(), "{z}");
        }
        let (a, b) = log_sigmoid_pair(f64::NAN);
        assert!(a.is_nan() && b.is_nan());
    }

    #[test]
    fn drawing_with_the_score_is_drawing_then_scoring_bit_for_bit() {
        let policies: Vec<Box<dyn Policy>> = vec![
            Box::new(LinearGaussian {
                obs_dim: 3,
                act_dim: 2,
                sigma: 0.7,
            }),
            Box::new(LinearLogistic { obs_dim: 4 }),
        ];
        for policy in &policies {
            let mut rng = derive(11, &[]);
            let p = policy.n_params();
            let dim = if p == 8 { 2 } else { 1 };
            for _ in 0..200 {
                let theta: Vec<f64> = (0..p).map(|_| rng.random_range(-3.0..3.0)).collect();
                let obs: Vec<f64> = (0..p / dim - 1)
                    .map(|_| rng.random_range(-2.0..2.0))
                    .collect();
                let (mut a1, mut g1) = (vec![0.0; dim], vec![0.0; p]);
                let (mut a2, mut g2) = (vec![0.0; dim], vec![0.0; p]);
                let (mut r1, mut r2) = (rng.clone(), rng.clone());
                policy.sample(&theta, &obs, &mut r1, &mut a1);
                policy.grad_log_prob(&theta, &obs, &a1, &mut g1);
                policy.sample_scored(&theta, &obs, &mut r2, &mut a2, &mut g2);
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a1), bits(&a2));
                assert_eq!(bits(&g1), bits(&g2));
                assert_eq!(r1, r2, "the same draws");
                rng = r1;
            }
        }
    }

    /// Central finite differences of `log_prob` in each parameter.
    fn finite_diff(p: &dyn Policy, theta: &[f64], obs: &[f64], action: &[f64]) -> Vec<f64> {
        let eps = 1e-6;
        (0..theta.len())
            .map(|i| {
                let mut tp = theta.to_vec();
                let mut tm = theta.to_vec();
                tp[i] += eps;
                tm[i] -= eps;
                (p.log_prob(&tp, obs, action) - p.log_prob(&tm, obs, action)) / (2.0 * eps)
            })
            .collect()
    }

    fn check(p: &dyn Policy, obs_dim: usize, act_dim: usize) {
        let mut rng = derive(3, &[]);
        for _ in 0..50 {
            let theta = InitDist::Normal {
                mean: 0.0,
                std: 1.5,
            }
            .sample(p.n_params(), &mut rng);
            let obs = InitDist::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .sample(obs_dim, &mut rng);
            let mut action = vec![0.0; act_dim];
            p.sample(&theta, &obs, &mut rng, &mut action);
            let mut grad = vec![f64::NAN; p.n_params()];
            p.grad_log_prob(&theta, &obs, &action, &mut grad);
            let fd = finite_diff(p, &theta, &obs, &action);
            for (g, f) in grad.iter().zip(&fd) {
                assert!(
                    (g - f).abs() < 1e-6 * (1.0 + f.abs()),
                    "analytic {g} vs finite difference {f}"
                );
            }
        }
    }

    #[test]
    fn gaussian_score_matches_finite_differences() {
        check(
            &LinearGaussian {
                obs_dim: 2,
                act_dim: 2,
                sigma: 0.7,
            },
            2,
            2,
        );
        check(
            &LinearGaussian {
                obs_dim: 1,
                act_dim: 1,
                sigma: 1.3,
            },
            1,
            1,
        );
    }

    #[test]
    fn logistic_score_matches_finite_differences() {
        check(&LinearLogistic { obs_dim: 4 }, 4, 1);
    }

    #[test]
    fn logistic_probabilities_sum_to_one_even_for_large_logits() {
        let p = LinearLogistic { obs_dim: 1 };
        for z in [-800.0, -30.0, -1.0, 0.0, 2.0, 40.0, 900.0] {
            let theta = [0.0, z];
            let s: f64 = [0.0, 1.0]
                .iter()
                .map(|&a| p.log_prob(&theta, &[0.3], &[a]).exp())
                .sum();
            assert!((s - 1.0).abs() < 1e-12, "z = {z}: {s}");
            assert!(p.log_prob(&theta, &[0.3], &[1.0]).is_finite());
        }
    }

    /// The closed-form KL against its definition: the exact sum over the two actions for
    /// the logistic policy, a Monte Carlo mean of log π_θ − log π_θ′ for the Gaussian one.
    #[test]
    fn exact_kl_matches_its_definition() {
        let logistic = LinearLogistic { obs_dim: 2 };
        let (theta, theta_new, obs) = ([0.4, -1.0, 0.3], [1.5, 0.2, -0.7], [0.8, -1.1]);
        let by_sum: f64 = [0.0, 1.0]
            .iter()
            .map(|&a| {
                let lp = logistic.log_prob(&theta, &obs, &[a]);
                lp.exp() * (lp - logistic.log_prob(&theta_new, &obs, &[a]))
            })
            .sum();
        let exact = logistic.kl(&theta, &theta_new, &obs);
        assert!((exact - by_sum).abs() < 1e-12, "{exact} vs {by_sum}");
        assert_eq!(logistic.kl(&theta, &theta, &obs), 0.0);
        assert!(logistic
            .kl(&[0.0, 0.0, 900.0], &[0.0, 0.0, -900.0], &obs)
            .is_finite());

        let gaussian = LinearGaussian {
            obs_dim: 1,
            act_dim: 2,
            sigma: 0.6,
        };
        let (theta, theta_new, obs) = ([0.2, 0.1, -0.5, 1.0], [0.5, -0.2, 0.1, 0.8], [1.3]);
        let mut rng = derive(9, &[]);
        let n = 200_000;
        let mut action = [0.0; 2];
        let mc = (0..n)
            .map(|_| {
                gaussian.sample(&theta, &obs, &mut rng, &mut action);
                gaussian.log_prob(&theta, &obs, &action)
                    - gaussian.log_prob(&theta_new, &obs, &action)
            })
            .sum::<f64>()
            / n as f64;
        let exact = gaussian.kl(&theta, &theta_new, &obs);
        assert!((exact - mc).abs() < 0.02 * exact, "{exact} vs {mc}");
    }

    #[test]
    fn gaussian_sample_mean_is_linear_in_features() {
        let p = LinearGaussian {
            obs_dim: 1,
            act_dim: 1,
            sigma: 0.5,
        };
        let theta = [2.0, -1.0];
        let mut rng = derive(9, &[]);
        let mut a = [0.0];
        let n = 40_000;
        let mean: f64 = (0..n)
            .map(|_| {
                p.sample(&theta, &[3.0], &mut rng, &mut a);
                a[0]
            })
            .sum::<f64>()
            / n as f64;
        // E[a] = 2·3 − 1 = 5; standard error 0.5/√n = 0.0025.
        assert!((mean - 5.0).abs() < 0.015, "{mean}");
    }
}
