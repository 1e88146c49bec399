//! A scripted environment for the estimators' tests.

use crate::env::{ActionSpace, ContextSpace, Env, Transition};
use crate::rng::Rng;

/// A test environment: observation 1-dimensional and constant (`obs`), `horizon` steps,
/// reward `reward(a)` of the first action component, ending after the first step when
/// `one_step`.
pub(super) struct Scripted {
    pub(super) obs: [f64; 1],
    pub(super) horizon: usize,
    pub(super) one_step: bool,
    pub(super) reward: fn(f64) -> f64,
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
pub(super) fn bandit() -> Scripted {
    Scripted {
        obs: [0.0],
        horizon: 1,
        one_step: true,
        reward: |a| -(a - 1.0).powi(2),
    }
}
