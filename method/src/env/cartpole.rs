//! CartPole (thesis §5.5) with gymnasium's `CartPole-v1` dynamics, bit for bit in the order of
//! operations, so that recorded gymnasium trajectories replay exactly (`tests/cartpole_fixture.rs`).

use super::{ActionSpace, ContextSpace, Env, Transition};
use crate::rng::Rng;
use rand::Rng as _;

/// Integration step τ (s).
pub const TAU: f64 = 0.02;
/// Magnitude of the push (N).
pub const FORCE_MAG: f64 = 10.0;
/// Cart mass (kg).
pub const MASS_CART: f64 = 1.0;
/// Half the pole length (m), gymnasium's `length`.
pub const HALF_LENGTH: f64 = 0.5;
/// Pole angle beyond which the episode fails: 12° as gymnasium computes it.
pub const THETA_THRESHOLD: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
/// Cart position beyond which the episode fails.
pub const X_THRESHOLD: f64 = 2.4;
/// Horizon H of the thesis.
pub const HORIZON: usize = 100;

/// Cart-pole balancing; context `c = (g, m_pole)`: gravity `~ U(9.8, 12.8)` and pole mass
/// `~ U(0.1, 3.0)`. Action 0 pushes left, 1 pushes right; reward +1 on every step, the
/// failing one included.
#[derive(Debug, Clone)]
pub struct CartPole {
    gravity: f64,
    mass_pole: f64,
    /// `mass_pole + MASS_CART` and `mass_pole * HALF_LENGTH`, kept with the context as
    /// gymnasium keeps them.
    total_mass: f64,
    polemass_length: f64,
    state: [f64; 4],
}

impl Default for CartPole {
    fn default() -> Self {
        let mut env = CartPole {
            gravity: 0.0,
            mass_pole: 0.0,
            total_mass: 0.0,
            polemass_length: 0.0,
            state: [0.0; 4],
        };
        env.set_context(&[9.8, 0.1]);
        env
    }
}

impl CartPole {
    /// A new environment (call [`Env::reset`] before stepping).
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets the physical state `(x, ẋ, θ, θ̇)` (for replaying recordings).
    pub fn set_state(&mut self, state: [f64; 4]) {
        self.state = state;
    }

    /// The physical state `(x, ẋ, θ, θ̇)`.
    pub fn state(&self) -> [f64; 4] {
        self.state
    }

    /// One step of the dynamics with a push to the right when `right` (gymnasium's `step`).
    #[inline]
    pub fn push(&mut self, right: bool) -> Transition {
        let [x, x_dot, theta, theta_dot] = self.state;
        let (total_mass, polemass_length) = (self.total_mass, self.polemass_length);
        let force = if right { FORCE_MAG } else { -FORCE_MAG };
        let costheta = theta.cos();
        let sintheta = theta.sin();
        // gymnasium squares with `np.square`: the square is rounded before it is multiplied.
        let temp = (force + polemass_length * (theta_dot * theta_dot) * sintheta) / total_mass;
        let thetaacc = (self.gravity * sintheta - costheta * temp)
            / (HALF_LENGTH * (4.0 / 3.0 - self.mass_pole * (costheta * costheta) / total_mass));
        let xacc = temp - polemass_length * thetaacc * costheta / total_mass;
        // Explicit Euler, as gymnasium's default `kinematics_integrator = "euler"`.
        let x = x + TAU * x_dot;
        let x_dot = x_dot + TAU * xacc;
        let theta = theta + TAU * theta_dot;
        let theta_dot = theta_dot + TAU * thetaacc;
        self.state = [x, x_dot, theta, theta_dot];
        // gymnasium: x < −2.4 or x > 2.4 or θ < −12° or θ > 12°.
        let done = !(-X_THRESHOLD..=X_THRESHOLD).contains(&x)
            || !(-THETA_THRESHOLD..=THETA_THRESHOLD).contains(&theta);
        Transition { reward: 1.0, done }
    }

    /// Sets the context `(g, m_pole)` without touching the state.
    pub fn set_context(&mut self, context: &[f64]) {
        self.gravity = context[0];
        self.mass_pole = context[1];
        self.total_mass = self.mass_pole + MASS_CART;
        self.polemass_length = self.mass_pole * HALF_LENGTH;
    }
}

/// Steps `lanes` independent CartPoles side by side in one thread, `steps` steps in all, with
/// uniformly random pushes (64 drawn per random word), resetting each on failure or at the
/// horizon with a fresh context: the stepping benchmarks' workload, through the concrete type
/// rather than the [`Env`] trait object.
///
/// Why lanes: one step is a chain of dependent divisions behind a `sincos` (gymnasium's order of
/// operations, kept bit for bit), so a single environment waits on latency; stepping a few
/// environments in turn lets the core overlap their chains, as a batched rollout would (the
/// vectorized gymnasium and EnvPool peers batch too). Each lane's trajectory is still
/// gymnasium's, bit for bit. Returns the number of episodes that ended and the sum of their
/// lengths.
pub fn random_pushes(steps: u64, lanes: usize, rng: &mut Rng) -> (u64, u64) {
    use rand::RngCore;
    assert!(lanes > 0, "random_pushes needs at least one lane");
    struct Lane {
        env: CartPole,
        t: usize,
        bits: u64,
        left: u32,
    }
    let space = CartPole::new().context_space();
    let mut lanes: Vec<Lane> = (0..lanes)
        .map(|_| {
            let mut env = CartPole::new();
            env.reset(&space.sample(rng), rng);
            Lane {
                env,
                t: 0,
                bits: 0,
                left: 0,
            }
        })
        .collect();
    let (mut episodes, mut checksum) = (0u64, 0u64);
    let (rounds, rest) = (
        steps / lanes.len() as u64,
        (steps % lanes.len() as u64) as usize,
    );
    let mut step = |lane: &mut Lane, rng: &mut Rng| {
        if lane.left == 0 {
            lane.bits = rng.next_u64();
            lane.left = 64;
        }
        let tr = lane.env.push(lane.bits & 1 == 1);
        lane.bits >>= 1;
        lane.left -= 1;
        lane.t += 1;
        if tr.done || lane.t == HORIZON {
            checksum = checksum.wrapping_add(lane.t as u64);
            lane.env.reset(&space.sample(rng), rng);
            lane.t = 0;
            episodes += 1;
        }
    };
    for _ in 0..rounds {
        for lane in lanes.iter_mut() {
            step(lane, rng);
        }
    }
    for lane in lanes.iter_mut().take(rest) {
        step(lane, rng);
    }
    (episodes, checksum)
}

impl Env for CartPole {
    fn obs_dim(&self) -> usize {
        4
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }
    fn horizon(&self) -> usize {
        HORIZON
    }
    fn discount(&self) -> f64 {
        // The thesis's optimum is J = 100 over H = 100: an undiscounted return.
        1.0
    }
    fn context_space(&self) -> ContextSpace {
        ContextSpace {
            low: vec![9.8, 0.1],
            high: vec![12.8, 3.0],
        }
    }
    fn reset(&mut self, context: &[f64], rng: &mut Rng) {
        self.set_context(context);
        for s in &mut self.state {
            *s = rng.random_range(-0.05..0.05);
        }
    }
    fn step(&mut self, action: &[f64], _rng: &mut Rng) -> Transition {
        self.push(action[0] >= 0.5)
    }
    fn observation(&self) -> &[f64] {
        &self.state
    }
}
