//! Navigation2D (thesis §5.3, after Finn et al. 2017): a point walks from the origin to a goal.

use super::{ActionSpace, ContextSpace, Env, Transition};
use crate::rng::Rng;

/// Largest speed per axis and step, `v_max` (thesis eq. 5.5).
pub const V_MAX: f64 = 0.1;
/// Distance per coordinate under which the goal counts as reached.
pub const GOAL_TOLERANCE: f64 = 0.01;
/// Horizon H.
pub const HORIZON: usize = 10;

/// Point navigation to a goal `c = (x_goal, y_goal) ~ U(−1, 1)²`.
///
/// The state is the position, starting at (0, 0). An action `(v_x, v_y)` is clipped to
/// `[−v_max, v_max]²` and added to the position; the reward is the negative distance to the
/// goal after the move (thesis eq. 5.6, with the sign that makes it a cost).
#[derive(Debug, Clone, Default)]
pub struct Navigation2D {
    position: [f64; 2],
    goal: [f64; 2],
}

impl Navigation2D {
    /// A new environment (call [`Env::reset`] before stepping).
    pub fn new() -> Self {
        Self::default()
    }
}

impl Env for Navigation2D {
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
        // The thesis reports the undiscounted cumulative cost over the 10 steps.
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
    }
    fn step(&mut self, action: &[f64], _rng: &mut Rng) -> Transition {
        for (p, &a) in self.position.iter_mut().zip(action) {
            *p += a.clamp(-V_MAX, V_MAX);
        }
        let dx = self.position[0] - self.goal[0];
        let dy = self.position[1] - self.goal[1];
        Transition {
            reward: -(dx * dx + dy * dy).sqrt(),
            done: dx.abs() <= GOAL_TOLERANCE && dy.abs() <= GOAL_TOLERANCE,
        }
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
    fn clips_moves_and_rewards_negative_distance() {
        let mut env = Navigation2D::new();
        let mut rng = derive(0, &[]);
        env.reset(&[0.5, -0.3], &mut rng);
        assert_eq!(env.observation(), &[0.0, 0.0]);
        let t = env.step(&[3.0, -0.05], &mut rng);
        assert_eq!(env.observation(), &[0.1, -0.05]);
        let expected = -((0.1f64 - 0.5).powi(2) + (-0.05f64 + 0.3).powi(2)).sqrt();
        assert_eq!(t.reward, expected);
        assert!(!t.done);
    }

    #[test]
    fn done_within_tolerance_of_goal() {
        let mut env = Navigation2D::new();
        let mut rng = derive(0, &[]);
        env.reset(&[0.105, -0.095], &mut rng);
        let t = env.step(&[0.1, -0.1], &mut rng);
        assert!(t.done, "both coordinates within 0.01");
        env.reset(&[0.115, 0.0], &mut rng);
        let t = env.step(&[0.1, 0.0], &mut rng);
        assert!(!t.done, "x is 0.015 away");
    }
}
