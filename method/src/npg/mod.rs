//! One natural policy gradient meta-step (thesis §4.4, §5.1), by concept.
//!
//! A batch of N trajectories at θ gives, at no extra cost, the return estimate Ĵ(θ), the
//! GPOMDP gradient ∇J with a per-step, per-component variance-minimizing baseline, and the
//! Fisher matrix F. The natural gradient solves `(F + δI) x = ∇J` by conjugate gradient and is
//! divided by its L2 norm (thesis §5.1), so that the step size h alone sets the step length:
//! `θ′ = θ + h · x/‖x‖`. The batch drawn at θ′ then gives Ĵ(θ′), hence the meta reward
//! `L = Ĵ(θ′) − Ĵ(θ)` (thesis eq. 4.2), and the next meta state — one batch per meta-step.
//!
//! - [`rollout`](self::rollout): the one loop that draws every trajectory, with its hook;
//! - [`batch`](self::batch): a training batch and its estimates (Ĵ, GPOMDP ∇J, F, importance
//!   sampling, exact KL);
//! - [`direction`](self::direction): the natural direction by conjugate gradient on F;
//! - [`meta_episode`](self::meta_episode): NPG on one task, one meta-step per call, with its
//!   meta state;
//! - [`step_length`](self::step_length): the step a KL bound or TRPO's line search makes
//!   along the natural direction, which the trust-region rules and the KL meta action share;
//! - [`task_free`]: the meta state whose features mean the same on every task.

mod batch;
mod direction;
mod meta_episode;
mod rollout;
mod step_length;
pub mod task_free;

pub use batch::{Batch, BatchEstimate, ImportanceEstimate};
pub use direction::{conjugate_gradient, natural_direction, Direction};
pub use meta_episode::{MetaEpisode, MetaStep, StepEffect};
pub use rollout::{env_steps, sample_mean_return};
pub use step_length::{TRPO_SHRINK, TRPO_TRIES};

#[cfg(test)]
mod test_env;
