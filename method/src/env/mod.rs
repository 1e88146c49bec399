//! Contextual MDPs (thesis §4.1, §5.3–5.5): one [`Env`] trait, the thesis's three tasks and
//! the cross-task suite's generated families ([`crate::suite`]).
//!
//! A context `c` is a small vector of task parameters drawn uniformly in a box
//! ([`ContextSpace`], thesis eq. 5.1). [`Env::reset`] takes the context and a generator, so a
//! task instance is fully determined by `(c, rng)`: that is what lets every method in an
//! evaluation face the same tasks and the same trajectories (common random numbers).

mod bang_bang;
pub mod cartpole;
pub mod conformance;
mod linear_quadratic;
mod minigolf;
mod nav2d;
mod pendulum;
mod sparse_reach;

pub use bang_bang::BangBang;
pub use cartpole::CartPole;
pub use linear_quadratic::LinearQuadratic;
pub use minigolf::Minigolf;
pub use nav2d::Navigation2D;
pub use pendulum::Pendulum;
pub use sparse_reach::SparseReach;

use crate::rng::Rng;
use crate::{Error, Result};
use rand::Rng as _;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// What one environment step returned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// The reward of this step.
    pub reward: f64,
    /// The episode has ended (goal reached, failure); the horizon is handled by the caller.
    pub done: bool,
}

/// The shape of an environment's actions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ActionSpace {
    /// `dim` real actions; the environment clips them itself.
    Continuous {
        /// Number of action components.
        dim: usize,
    },
    /// One of `n` actions, passed to [`Env::step`] as `action[0] = index as f64`.
    Discrete {
        /// Number of actions.
        n: usize,
    },
}

/// A box of contexts, sampled uniformly (thesis eq. 5.1: `c ~ U(c_min, c_max)`).
#[derive(Debug, Clone, PartialEq)]
pub struct ContextSpace {
    /// Lower corner.
    pub low: Vec<f64>,
    /// Upper corner.
    pub high: Vec<f64>,
}

impl ContextSpace {
    /// Number of context components.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Draws one context uniformly in the box.
    pub fn sample(&self, rng: &mut Rng) -> Vec<f64> {
        self.low
            .iter()
            .zip(&self.high)
            .map(|(&lo, &hi)| lo + (hi - lo) * rng.random::<f64>())
            .collect()
    }

    /// Whether `c` lies in the box (bounds included).
    pub fn contains(&self, c: &[f64]) -> bool {
        c.len() == self.dim()
            && c.iter()
                .zip(self.low.iter().zip(&self.high))
                .all(|(v, (lo, hi))| (lo..=hi).contains(&v))
    }
}

/// One task family of the contextual MDP.
///
/// The environment holds its own state; [`Env::observation`] borrows it so that rollouts copy
/// nothing. The horizon is not enforced by `step`: rollouts stop at [`Env::horizon`] steps.
pub trait Env: Send {
    /// Dimension of the observation.
    fn obs_dim(&self) -> usize;
    /// The shape of the actions.
    fn action_space(&self) -> ActionSpace;
    /// Maximal episode length H.
    fn horizon(&self) -> usize;
    /// Discount factor γ of the task's return.
    fn discount(&self) -> f64;
    /// The box contexts are drawn from.
    fn context_space(&self) -> ContextSpace;
    /// Sets the task parameters from `context` and draws the initial state.
    fn reset(&mut self, context: &[f64], rng: &mut Rng);
    /// Applies `action` and returns the reward and whether the episode ended.
    fn step(&mut self, action: &[f64], rng: &mut Rng) -> Transition;
    /// The current observation.
    fn observation(&self) -> &[f64];
}

/// The task families metastep knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    /// Navigation2D (thesis §5.3).
    Nav2d,
    /// Minigolf (thesis §5.4).
    Minigolf,
    /// CartPole (thesis §5.5).
    Cartpole,
}

impl EnvKind {
    /// All kinds, in a fixed order.
    pub const ALL: [EnvKind; 3] = [EnvKind::Nav2d, EnvKind::Minigolf, EnvKind::Cartpole];

    /// The name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            EnvKind::Nav2d => "nav2d",
            EnvKind::Minigolf => "minigolf",
            EnvKind::Cartpole => "cartpole",
        }
    }

    /// A fresh environment of this kind with the given parameters.
    pub fn make(self, params: &EnvParams) -> Box<dyn Env> {
        match self {
            EnvKind::Nav2d => Box::new(Navigation2D::new()),
            EnvKind::Minigolf => Box::new(Minigolf::new(params.minigolf_noise_std)),
            EnvKind::Cartpole => Box::new(CartPole::new()),
        }
    }
}

impl fmt::Display for EnvKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for EnvKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        EnvKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                Error::config(
                    "env",
                    format!("must be one of nav2d, minigolf, cartpole, got `{s}`"),
                )
            })
    }
}

/// Steps `env` `steps` times with uniformly random actions (each continuous component in
/// [−10, 10], a discrete index uniform), resetting on termination or at the horizon with a
/// fresh context: the workload of the stepping benchmarks. Returns the number of episodes
/// that ended and the sum of their lengths (a checksum that keeps the work observable).
pub fn random_steps(env: &mut dyn Env, steps: u64, rng: &mut Rng) -> (u64, u64) {
    let space = env.context_space();
    let actions = env.action_space();
    let dim = match actions {
        ActionSpace::Continuous { dim } => dim,
        ActionSpace::Discrete { .. } => 1,
    };
    let mut action = vec![0.0; dim];
    env.reset(&space.sample(rng), rng);
    let (mut t, mut episodes, mut checksum) = (0usize, 0u64, 0u64);
    for _ in 0..steps {
        for a in action.iter_mut() {
            *a = match actions {
                ActionSpace::Continuous { .. } => rng.random_range(-1.0..1.0) * 10.0,
                ActionSpace::Discrete { n } => rng.random_range(0..n) as f64,
            };
        }
        let tr = env.step(&action, rng);
        t += 1;
        if tr.done || t == env.horizon() {
            checksum = checksum.wrapping_add(t as u64);
            env.reset(&space.sample(rng), rng);
            t = 0;
            episodes += 1;
        }
    }
    (episodes, checksum)
}

/// Environment parameters that are not part of the context.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvParams {
    /// Standard deviation of Minigolf's multiplicative swing noise ε (thesis §5.4: 0.25).
    pub minigolf_noise_std: f64,
}

impl Default for EnvParams {
    fn default() -> Self {
        EnvParams {
            minigolf_noise_std: 0.25,
        }
    }
}

impl EnvParams {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        crate::check::non_negative("env_params.minigolf_noise_std", self.minigolf_noise_std)
    }
}
