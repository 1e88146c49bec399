//! Minigolf (thesis §5.4, after Penner 2002, "The physics of putting").

use super::{ActionSpace, ContextSpace, Env, Transition};
use crate::rng::Rng;
use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};

/// Ball radius r (m).
pub const BALL_RADIUS: f64 = 0.02135;
/// Hole diameter D (m).
pub const HOLE_DIAMETER: f64 = 0.10;
/// Gravitational acceleration g (m/s²).
pub const GRAVITY: f64 = 9.81;
/// Smallest and largest putter angular velocity ω.
pub const OMEGA_RANGE: (f64, f64) = (1e-5, 10.0);
/// Largest initial distance x₀ (m): x₀ ~ U(0, 20).
pub const MAX_DISTANCE: f64 = 20.0;
/// Horizon H.
pub const HORIZON: usize = 20;
/// Reward of a shot that overshoots the hole (the episode ends).
pub const OVERSHOOT_REWARD: f64 = -100.0;

/// A putt towards a hole on a flat green; context `c = (l, ρ)`: putter length
/// `l ~ U(0.7, 1)` and friction `ρ ~ U(0.065, 0.196)`.
///
/// The state is the distance `x` to the hole. The swing `ω` gives `v₀ = ω·l·(1 + ε)`; with
/// deceleration `d = (5/7)·ρ·g`, `v_min = √((10/7)·ρ·g·x)` and
/// `v_max = √((2D − r)²·g/(2r) + v_min²)`: a weak shot (`v₀ < v_min`) costs −1 and leaves the
/// ball at `x − v₀²/(2d)`, a strong one (`v₀ > v_max`) costs −100 and ends the episode, and
/// otherwise the ball drops (reward 0, done).
#[derive(Debug, Clone)]
pub struct Minigolf {
    noise_std: f64,
    putter_length: f64,
    friction: f64,
    distance: [f64; 1],
}

impl Minigolf {
    /// A new environment whose swing noise ε has standard deviation `noise_std` (thesis: 0.25).
    pub fn new(noise_std: f64) -> Self {
        Minigolf {
            noise_std,
            putter_length: 1.0,
            friction: 0.1,
            distance: [0.0],
        }
    }

    /// Sets the ball's distance to the hole (for tests and hand-built states).
    pub fn set_distance(&mut self, x: f64) {
        self.distance[0] = x;
    }

    /// ε ~ N(0, σ²), redrawn until |ε| ≤ 1 so that `v₀` is never negative.
    fn noise(&self, rng: &mut Rng) -> f64 {
        if self.noise_std == 0.0 {
            return 0.0;
        }
        loop {
            let z: f64 = StandardNormal.sample(rng);
            let eps = self.noise_std * z;
            if eps.abs() <= 1.0 {
                return eps;
            }
        }
    }
}

impl Env for Minigolf {
    fn obs_dim(&self) -> usize {
        1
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
        ContextSpace {
            low: vec![0.7, 0.065],
            high: vec![1.0, 0.196],
        }
    }
    fn reset(&mut self, context: &[f64], rng: &mut Rng) {
        self.putter_length = context[0];
        self.friction = context[1];
        self.distance[0] = MAX_DISTANCE * rng.random::<f64>();
    }
    fn step(&mut self, action: &[f64], rng: &mut Rng) -> Transition {
        let omega = action[0].clamp(OMEGA_RANGE.0, OMEGA_RANGE.1);
        let v0 = omega * self.putter_length * (1.0 + self.noise(rng));
        let x = self.distance[0];
        let decel = 5.0 / 7.0 * self.friction * GRAVITY;
        let v_min_sq = 10.0 / 7.0 * self.friction * GRAVITY * x;
        let v_min = v_min_sq.sqrt();
        let gap = 2.0 * HOLE_DIAMETER - BALL_RADIUS;
        let v_max = (gap * gap * GRAVITY / (2.0 * BALL_RADIUS) + v_min_sq).sqrt();
        if v0 < v_min {
            self.distance[0] = x - v0 * v0 / (2.0 * decel);
            Transition {
                reward: -1.0,
                done: false,
            }
        } else if v0 > v_max {
            Transition {
                reward: OVERSHOOT_REWARD,
                done: true,
            }
        } else {
            self.distance[0] = 0.0;
            Transition {
                reward: 0.0,
                done: true,
            }
        }
    }
    fn observation(&self) -> &[f64] {
        &self.distance
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;

    // Hand computation for l = 1, ρ = 0.1, x = 2, no noise:
    // d = 5/7·0.1·9.81 = 0.700714…, x₁ = 2 − 1/(2d) = 1.286442…, v_min = √(2.802857…) = 1.674173…,
    // v_max = √(0.17865²·9.81/0.0427 + 2.802857…) = 3.183598…
    fn green(x: f64) -> (Minigolf, Rng) {
        let mut env = Minigolf::new(0.0);
        let mut rng = derive(0, &[]);
        env.reset(&[1.0, 0.1], &mut rng);
        env.set_distance(x);
        (env, rng)
    }

    #[test]
    fn weak_shot_rolls_short_and_costs_one() {
        let (mut env, mut rng) = green(2.0);
        let t = env.step(&[1.0], &mut rng);
        assert_eq!(
            t,
            Transition {
                reward: -1.0,
                done: false
            }
        );
        let expected = 2.0 - 1.0 / (2.0 * (5.0 / 7.0 * 0.1 * 9.81));
        assert!((env.observation()[0] - expected).abs() < 1e-15);
        assert!((env.observation()[0] - 1.286_442_4).abs() < 1e-6);
    }

    #[test]
    fn shot_between_v_min_and_v_max_drops() {
        let (mut env, mut rng) = green(2.0);
        assert_eq!(
            env.step(&[1.675], &mut rng),
            Transition {
                reward: 0.0,
                done: true
            }
        );
        let (mut env, mut rng) = green(2.0);
        assert_eq!(
            env.step(&[3.18], &mut rng),
            Transition {
                reward: 0.0,
                done: true
            }
        );
    }

    #[test]
    fn strong_shot_overshoots() {
        let (mut env, mut rng) = green(2.0);
        assert_eq!(
            env.step(&[3.19], &mut rng),
            Transition {
                reward: -100.0,
                done: true
            }
        );
        let (mut env, mut rng) = green(2.0);
        let t = env.step(&[50.0], &mut rng); // clipped to ω = 10: still over v_max
        assert_eq!(t.reward, -100.0);
    }

    #[test]
    fn putter_length_scales_velocity_and_omega_is_clipped() {
        let mut env = Minigolf::new(0.0);
        let mut rng = derive(0, &[]);
        env.reset(&[0.7, 0.1], &mut rng);
        env.set_distance(2.0);
        // ω = 2 gives v₀ = 1.4 < v_min with l = 0.7 (it dropped with l = 1).
        assert_eq!(env.step(&[2.0], &mut rng).reward, -1.0);
        env.set_distance(2.0);
        // A negative ω is clipped to 1e-5: the ball barely moves.
        env.step(&[-3.0], &mut rng);
        assert!((2.0 - env.observation()[0]) < 1e-9);
    }

    #[test]
    fn noise_is_bounded_and_reset_draws_distance_in_range() {
        let mut env = Minigolf::new(5.0);
        let mut rng = derive(1, &[]);
        for _ in 0..1000 {
            assert!(env.noise(&mut rng).abs() <= 1.0);
        }
        for _ in 0..1000 {
            env.reset(&[0.8, 0.1], &mut rng);
            let x = env.observation()[0];
            assert!((0.0..MAX_DISTANCE).contains(&x));
        }
    }
}
