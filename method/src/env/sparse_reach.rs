//! Reaching a goal that pays only at the end: the suite's sparse-reward family.
//!
//! A point starts at the origin of the plane; an action `(v_x, v_y)` is clipped to
//! [−V_MAX, V_MAX]² and moves it. Every step but the last pays 0; the last pays the negative
//! distance to the goal, `c = (x_goal, y_goal) ~ U(−1, 1)²`. Navigation2D's goal with its
//! reward withheld until the episode ends: the gradient then comes from one reward per
//! trajectory, which makes its estimate noisier at the same batch.

use super::{ActionSpace, ContextSpace, Env, Transition};
use crate::rng::Rng;

/// Steps per episode; the reward comes at the last.
pub const HORIZON: usize = 10;
/// Largest move per axis and step.
pub const V_MAX: f64 = 0.2;

/// The point and its goal. Observation: the position.
#[derive(Debug, Clone, Default)]
pub struct SparseReach {
    position: [f64; 2],
    goal: [f64; 2],
    steps: usize,
}

impl SparseReach {
    /// A new environment (call [`Env::reset`] before stepping).
    pub fn new() -> Self {
        Self::default()
    }
}

impl Env for SparseReach {
    fn obs_dim(&self) -> usize {
        2
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous { dim: 2 }
    }
    fn horizon(&self) -> usize {
        HORIZON
    }
    fn discount(&self) -> f64 {
        1.0
    }
    fn context_space(&self) -> ContextSpace {
        ContextSpace {
            low: vec![-1.0, -1.0],
            high: vec![1.0, 1.0],
        }
    }
    fn reset(&mut self, context: &[f64], _rng: &mut Rng) {
        self.goal = [context[0], context[1]];
        self.position = [0.0, 0.0];
        self.steps = 0;
    }
    fn step(&mut self, action: &[f64], _rng: &mut Rng) -> Transition {
        for (p, &a) in self.position.iter_mut().zip(action) {
            *p += a.clamp(-V_MAX, V_MAX);
        }
        self.steps += 1;
        let last = self.steps >= HORIZON;
        let reward = if last {
            let dx = self.position[0] - self.goal[0];
            let dy = self.position[1] - self.goal[1];
            -(dx * dx + dy * dy).sqrt()
        } else {
            0.0
        };
        Transition { reward, done: last }
    }
    fn observation(&self) -> &[f64] {
        &self.position
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;

    #[test]
    fn pays_only_the_final_distance() {
        let mut env = SparseReach::new();
        let mut rng = derive(0, &[]);
        env.reset(&[0.5, -1.0], &mut rng);
        for _ in 0..HORIZON - 1 {
            let t = env.step(&[1.0, -0.1], &mut rng);
            assert_eq!(t.reward, 0.0);
            assert!(!t.done);
        }
        let t = env.step(&[1.0, -0.1], &mut rng);
        assert!(t.done);
        let (x, y) = (2.0f64, -1.0f64);
        assert!((t.reward + ((x - 0.5).powi(2) + (y + 1.0).powi(2)).sqrt()).abs() < 1e-12);
        env.reset(&[0.0, 0.0], &mut rng);
        assert!(
            !env.step(&[0.0, 0.0], &mut rng).done,
            "reset restarts the count"
        );
    }
}
