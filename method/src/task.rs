//! A task of the contextual MDP: an environment with the policy that acts in it.
//!
//! Kept apart from the configuration so that the configuration can ask a task its sizes
//! (|θ|, the context's dimension) without the two modules importing each other.

use crate::env::{Env, EnvParams};
use crate::policy::{self, Policy};
use crate::registry::EnvSpec;

/// An environment with the policy that acts in it.
pub struct Task {
    /// The environment.
    pub env: Box<dyn Env>,
    /// The policy acting in it.
    pub policy: Box<dyn Policy>,
}

impl Task {
    /// A fresh environment of `spec` with a policy of standard deviation `sigma` (see
    /// `Config::task` for the task of a configuration).
    pub fn new(spec: &EnvSpec, params: &EnvParams, sigma: f64) -> Self {
        let env = spec.make(params);
        let policy = policy::for_action_space(env.obs_dim(), env.action_space(), sigma);
        Task { env, policy }
    }
}
