//! A task of the contextual MDP: an environment with the policy that acts in it.
//!
//! Kept apart from the configuration so that the configuration can ask a task its sizes
//! (|θ|, the context's dimension) without the two modules importing each other.

use crate::env::{Env, EnvKind, EnvParams};
use crate::policy::{self, Policy};

/// An environment with the policy that acts in it.
pub struct Task {
    /// The environment.
    pub env: Box<dyn Env>,
    /// The policy acting in it.
    pub policy: Box<dyn Policy>,
}

impl Task {
    /// The task of `kind` with a policy of standard deviation `sigma` (see
    /// `Config::task` for the task of a configuration).
    pub fn of_kind(kind: EnvKind, params: &EnvParams, sigma: f64) -> Self {
        let env = kind.make(params);
        let policy = policy::for_action_space(env.obs_dim(), env.action_space(), sigma);
        Task { env, policy }
    }
}

/// Number of policy parameters |θ| for `kind`.
pub fn n_params(kind: EnvKind) -> usize {
    Task::of_kind(kind, &EnvParams::default(), 1.0)
        .policy
        .n_params()
}
