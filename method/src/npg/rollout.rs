//! The one rollout loop: every trajectory of a training batch, a score or a lookahead is
//! drawn here, and a [`Visit`] hook keeps what its caller needs, so that all of them draw
//! exactly the same random numbers.

use crate::policy::Policy;
use crate::rng::Rng;
use crate::task::Task;
use crate::{Error, Result};
use rand::{Rng as _, SeedableRng};
use std::sync::atomic::{AtomicU64, Ordering};

/// What a rollout hands over as it runs: the hook of [`rollout`], so that one loop draws
/// every trajectory (a training batch keeps what the estimators need, a score only the
/// returns) and both draw exactly the same random numbers.
pub(super) trait Visit {
    /// Draws the action at `obs` from `policy` at `theta` into `action` (before the
    /// environment steps).
    fn act(
        &mut self,
        policy: &dyn Policy,
        theta: &[f64],
        obs: &[f64],
        rng: &mut Rng,
        action: &mut [f64],
    );
    /// The step's discounted reward γᵗ r_t.
    fn reward(&mut self, i: usize, t: usize, discounted: f64);
    /// Trajectory `i` ended after `len` steps with discounted return `ret`.
    fn end(&mut self, i: usize, len: usize, ret: f64);
}

/// Environment steps every rollout of this process has made: what an experiment measures
/// its distance to the environment's own speed by.
static ENV_STEPS: AtomicU64 = AtomicU64::new(0);

/// Environment steps every rollout of this process has made so far (training batches,
/// scores, lookaheads, every thread).
pub fn env_steps() -> u64 {
    ENV_STEPS.load(Ordering::Relaxed)
}

/// Draws `n` trajectories of `env` under `policy` at `theta` in `context` from `rng`,
/// handing each step to `visit`.
pub(super) fn rollout<V: Visit>(
    (env, policy): (&mut (dyn crate::env::Env + 'static), &dyn Policy),
    context: &[f64],
    theta: &[f64],
    n: usize,
    rng: &mut Rng,
    visit: &mut V,
) {
    let h = env.horizon();
    let gamma = env.discount();
    let mut action = vec![0.0; action_dim(env.action_space())];
    let mut steps = 0;
    for i in 0..n {
        // Each trajectory draws from its own sub-stream: a trajectory that ends earlier
        // under another θ does not shift the random numbers of the ones after it, which
        // keeps common random numbers coupled across methods.
        let mut rng = Rng::from_seed(rng.random());
        let rng = &mut rng;
        env.reset(context, rng);
        let mut discount = 1.0;
        let mut ret = 0.0;
        let mut t = 0;
        while t < h {
            visit.act(policy, theta, env.observation(), rng, &mut action);
            let tr = env.step(&action, rng);
            let dr = discount * tr.reward;
            visit.reward(i, t, dr);
            ret += dr;
            discount *= gamma;
            t += 1;
            if tr.done {
                break;
            }
        }
        steps += t as u64;
        visit.end(i, t, ret);
    }
    ENV_STEPS.fetch_add(steps, Ordering::Relaxed);
}

/// The length of an action vector in `space` (a discrete action is one number).
pub(super) fn action_dim(space: crate::env::ActionSpace) -> usize {
    match space {
        crate::env::ActionSpace::Continuous { dim } => dim,
        crate::env::ActionSpace::Discrete { .. } => 1,
    }
}

/// Ĵ(θ) from `n` fresh trajectories drawn from `rng`: bit for bit what
/// [`super::Batch::sample`] then [`super::Batch::mean_return`] give (the same draws in the same order),
/// without keeping what the estimators need. A score or a lookahead wants the returns alone.
pub fn sample_mean_return(
    task: &mut Task,
    context: &[f64],
    theta: &[f64],
    n: usize,
    rng: &mut Rng,
) -> Result<f64> {
    struct Returns(Vec<f64>);
    impl Visit for Returns {
        fn act(
            &mut self,
            policy: &dyn Policy,
            theta: &[f64],
            obs: &[f64],
            rng: &mut Rng,
            action: &mut [f64],
        ) {
            policy.sample(theta, obs, rng, action);
        }
        fn reward(&mut self, _: usize, _: usize, _: f64) {}
        fn end(&mut self, _: usize, _: usize, ret: f64) {
            self.0.push(ret);
        }
    }
    let mut returns = Returns(Vec::with_capacity(n));
    let task = (task.env.as_mut(), task.policy.as_ref());
    rollout(task, context, theta, n, rng, &mut returns);
    mean_of_returns(&returns.0)
}

/// The mean of `returns`; an error if it is not finite.
pub(super) fn mean_of_returns(returns: &[f64]) -> Result<f64> {
    let j = returns.iter().sum::<f64>() / returns.len() as f64;
    if j.is_finite() {
        Ok(j)
    } else {
        Err(Error::NonFinite { what: "return" })
    }
}
