//! Bringing a cart to rest at the origin with two pushes: the suite's second two-action
//! family (besides CartPole).
//!
//! A double integrator on a line: each step pushes left (action 0) or right (action 1) with
//! force `g`, `v' = (1 − f)·v + Δt·g·(±1)`, `x' = x + Δt·v'`, Δt = 0.1, and costs `|x'|`. The
//! context `c = (g, f, x₀)` is the push's strength, the friction and the start (at rest).
//! A logistic policy on (x, v) pushes toward the switching line `x + τ·v = 0`; how sharp
//! and where depends on the context.

use super::{ActionSpace, ContextSpace, Env, Transition};
use crate::rng::Rng;

/// Steps per episode.
pub const HORIZON: usize = 40;
/// Integration step.
pub const DT: f64 = 0.1;

/// The cart. Observation: (x, v); action: 0 (left) or 1 (right).
#[derive(Debug, Clone, Default)]
pub struct BangBang {
    state: [f64; 2],
    force: f64,
    friction: f64,
}

impl BangBang {
    /// A new cart (call [`Env::reset`] before stepping).
    pub fn new() -> Self {
        Self::default()
    }
}

impl Env for BangBang {
    fn obs_dim(&self) -> usize {
        2
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }
    fn horizon(&self) -> usize {
        HORIZON
    }
    fn discount(&self) -> f64 {
        0.98
    }
    fn context_space(&self) -> ContextSpace {
        // Force g, friction f, start x₀.
        ContextSpace {
            low: vec![0.5, 0.0, -1.5],
            high: vec![2.0, 0.3, 1.5],
        }
    }
    fn reset(&mut self, context: &[f64], _rng: &mut Rng) {
        self.force = context[0];
        self.friction = context[1];
        self.state = [context[2], 0.0];
    }
    fn step(&mut self, action: &[f64], _rng: &mut Rng) -> Transition {
        let push = if action[0] >= 0.5 { 1.0 } else { -1.0 };
        let [x, v] = self.state;
        let v = (1.0 - self.friction) * v + DT * self.force * push;
        let x = (x + DT * v).clamp(-10.0, 10.0);
        self.state = [x, v];
        Transition {
            reward: -x.abs(),
            done: false,
        }
    }
    fn observation(&self) -> &[f64] {
        &self.state
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;

    #[test]
    fn a_switching_line_beats_pushing_one_way() {
        let mut rng = derive(0, &[]);
        let mut line = BangBang::new();
        line.reset(&[1.0, 0.1, 1.0], &mut rng);
        let mut right = line.clone();
        let (mut cost_line, mut cost_right) = (0.0, 0.0);
        for _ in 0..HORIZON {
            let (x, v) = (line.observation()[0], line.observation()[1]);
            let a = if x + 0.8 * v < 0.0 { 1.0 } else { 0.0 };
            cost_line -= line.step(&[a], &mut rng).reward;
            cost_right -= right.step(&[1.0], &mut rng).reward;
        }
        assert!(cost_line < cost_right / 2.0, "{cost_line} {cost_right}");
        assert!(
            line.observation()[0].abs() < 0.3,
            "{:?}",
            line.observation()
        );
    }
}
