//! Balancing a pendulum upright: the suite's nonlinear continuous family.
//!
//! The angle θ from upright and its rate ω start near the top (θ, ω uniform in
//! [−0.4, 0.4] × [−0.5, 0.5]) and follow `ω' = ω + Δt·(g/l·sin θ − b·ω + u/(m·l²))`,
//! `θ' = θ + Δt·ω'` with Δt = 0.05 and the torque `u` clipped to [−U_MAX, U_MAX]; each step
//! costs `θ'² + 0.1·ω'² + 0.001·u²` with θ' wrapped to [−π, π], so a pendulum that falls
//! pays for the rest of the episode (no early end, which would reward falling fast). The
//! context `c = (m, l, b)` is the mass, the length and the friction: a linear feedback on
//! (θ, ω) balances every one, with gains that depend on it.

use super::{ActionSpace, ContextSpace, Env, Transition};
use crate::rng::Rng;
use rand::Rng as _;
use std::f64::consts::PI;

/// Steps per episode.
pub const HORIZON: usize = 40;
/// Largest torque.
pub const U_MAX: f64 = 10.0;
/// Integration step, seconds.
pub const DT: f64 = 0.05;
/// Gravity, m/s².
pub const GRAVITY: f64 = 9.81;

/// The pendulum. Observation: (θ, ω); action: the torque.
#[derive(Debug, Clone, Default)]
pub struct Pendulum {
    state: [f64; 2],
    mass: f64,
    length: f64,
    friction: f64,
}

impl Pendulum {
    /// A new pendulum (call [`Env::reset`] before stepping).
    pub fn new() -> Self {
        Self::default()
    }
}

/// `angle` wrapped to [−π, π].
fn wrap(angle: f64) -> f64 {
    (angle + PI).rem_euclid(2.0 * PI) - PI
}

impl Env for Pendulum {
    fn obs_dim(&self) -> usize {
        2
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous { dim: 1 }
    }
    fn horizon(&self) -> usize {
        HORIZON
    }
    fn discount(&self) -> f64 {
        0.99
    }
    fn context_space(&self) -> ContextSpace {
        // Mass m (kg), length l (m), friction b (1/s).
        ContextSpace {
            low: vec![0.5, 0.5, 0.0],
            high: vec![1.5, 1.5, 0.5],
        }
    }
    fn reset(&mut self, context: &[f64], rng: &mut Rng) {
        self.mass = context[0];
        self.length = context[1];
        self.friction = context[2];
        self.state = [rng.random_range(-0.4..0.4), rng.random_range(-0.5..0.5)];
    }
    fn step(&mut self, action: &[f64], _rng: &mut Rng) -> Transition {
        let u = action[0].clamp(-U_MAX, U_MAX);
        let [theta, omega] = self.state;
        let (m, l, b) = (self.mass, self.length, self.friction);
        let accel = GRAVITY / l * theta.sin() - b * omega + u / (m * l * l);
        let omega = (omega + DT * accel).clamp(-8.0 * PI, 8.0 * PI);
        let theta = wrap(theta + DT * omega);
        self.state = [theta, omega];
        Transition {
            reward: -(theta * theta + 0.1 * omega * omega + 0.001 * u * u),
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
    fn falls_without_torque_and_stands_with_feedback() {
        let mut rng = derive(0, &[]);
        let mut fall = Pendulum::new();
        fall.reset(&[1.0, 1.0, 0.0], &mut rng);
        let mut held = fall.clone();
        let (mut cost_fall, mut cost_held, mut lowest) = (0.0, 0.0, 0.0f64);
        for _ in 0..HORIZON {
            cost_fall -= fall.step(&[0.0], &mut rng).reward;
            // Without friction it swings through the bottom and back up, so look at all of it.
            lowest = lowest.max(fall.observation()[0].abs());
            let (t, w) = (held.observation()[0], held.observation()[1]);
            cost_held -= held.step(&[-30.0 * t - 8.0 * w], &mut rng).reward;
        }
        assert!(
            lowest > PI / 2.0,
            "it never fell below the horizontal: {lowest}"
        );
        assert!(
            held.observation()[0].abs() < 0.05,
            "{:?}",
            held.observation()
        );
        assert!(cost_held < cost_fall / 5.0, "{cost_held} {cost_fall}");
    }

    #[test]
    fn the_angle_stays_wrapped() {
        assert!((wrap(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap(-0.25) + 0.25).abs() < 1e-12);
    }
}
