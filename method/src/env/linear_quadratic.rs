//! A contextual linear-quadratic regulator in `d` dimensions: a family of random linear
//! systems with quadratic cost, one of the suite's generated families.
//!
//! The state `x ∈ ℝᵈ` starts uniform in [−1, 1]ᵈ and moves as `x' = (1 + a)·x + k·S x + u`,
//! where `S` is the cyclic difference `(S x)ᵢ = x_{i+1} − x_{i−1}` (a rotation-like coupling
//! of neighbouring coordinates, zero when d = 1), and each step costs `‖x'‖² + r·‖u‖²`. The
//! context `c = (a, k, r)` is the drift (a > 0 is unstable), the coupling and the price of
//! a push. Several dimensions of one law give the suite tasks whose policy dimension
//! differs (d = 1: 2 parameters; d = 3: 12) with the same meaning of a step.

use super::{ActionSpace, ContextSpace, Env, Transition};
use crate::rng::Rng;
use rand::Rng as _;

/// Steps per episode.
pub const HORIZON: usize = 20;
/// Largest push per coordinate and step.
pub const U_MAX: f64 = 1.0;
/// The state stays in [−X_MAX, X_MAX]ᵈ, so that every cost is bounded.
pub const X_MAX: f64 = 10.0;

/// The regulator of dimension `dim`. Observation: `x`; action: the push `u ∈ ℝᵈ`.
#[derive(Debug, Clone)]
pub struct LinearQuadratic {
    x: Vec<f64>,
    next: Vec<f64>,
    drift: f64,
    coupling: f64,
    push_cost: f64,
}

impl LinearQuadratic {
    /// A regulator of `dim` ≥ 1 coordinates (call [`Env::reset`] before stepping).
    pub fn new(dim: usize) -> Self {
        let dim = dim.max(1);
        LinearQuadratic {
            x: vec![0.0; dim],
            next: vec![0.0; dim],
            drift: 0.0,
            coupling: 0.0,
            push_cost: 0.0,
        }
    }
}

impl Env for LinearQuadratic {
    fn obs_dim(&self) -> usize {
        self.x.len()
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous { dim: self.x.len() }
    }
    fn horizon(&self) -> usize {
        HORIZON
    }
    fn discount(&self) -> f64 {
        0.95
    }
    fn context_space(&self) -> ContextSpace {
        // The drift a, the coupling k, the price r of a push.
        ContextSpace {
            low: vec![-0.1, -0.2, 0.05],
            high: vec![0.1, 0.2, 1.0],
        }
    }
    fn reset(&mut self, context: &[f64], rng: &mut Rng) {
        self.drift = context[0];
        self.coupling = context[1];
        self.push_cost = context[2];
        for x in &mut self.x {
            *x = rng.random_range(-1.0..1.0);
        }
    }
    fn step(&mut self, action: &[f64], _rng: &mut Rng) -> Transition {
        let d = self.x.len();
        let mut cost = 0.0;
        for (i, a) in action.iter().enumerate().take(d) {
            let u = a.clamp(-U_MAX, U_MAX);
            let coupled = if d > 1 {
                self.x[(i + 1) % d] - self.x[(i + d - 1) % d]
            } else {
                0.0
            };
            let x =
                ((1.0 + self.drift) * self.x[i] + self.coupling * coupled + u).clamp(-X_MAX, X_MAX);
            self.next[i] = x;
            cost += x * x + self.push_cost * u * u;
        }
        std::mem::swap(&mut self.x, &mut self.next);
        Transition {
            reward: -cost,
            done: false,
        }
    }
    fn observation(&self) -> &[f64] {
        &self.x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;

    #[test]
    fn moves_by_the_law_and_charges_state_and_push() {
        let mut env = LinearQuadratic::new(3);
        let mut rng = derive(0, &[]);
        env.reset(&[0.1, 0.2, 0.5], &mut rng);
        let x0 = env.observation().to_vec();
        let t = env.step(&[0.5, -2.0, 0.0], &mut rng);
        let u = [0.5, -1.0, 0.0];
        let mut cost = 0.0;
        for i in 0..3 {
            let want = 1.1 * x0[i] + 0.2 * (x0[(i + 1) % 3] - x0[(i + 2) % 3]) + u[i];
            assert!((env.observation()[i] - want).abs() < 1e-12);
            cost += want * want + 0.5 * u[i] * u[i];
        }
        assert!((t.reward + cost).abs() < 1e-12);
    }

    #[test]
    fn one_dimension_has_no_coupling() {
        let mut env = LinearQuadratic::new(1);
        let mut rng = derive(1, &[]);
        env.reset(&[0.0, 0.2, 0.1], &mut rng);
        let x0 = env.observation()[0];
        env.step(&[0.0], &mut rng);
        assert_eq!(env.observation()[0], x0);
    }
}
