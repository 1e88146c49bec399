//! The cross-task suite: task families of every kind the method meets, for meta-training one
//! step-size rule on many and scoring it on one it never saw ([`leave_one_out`]).
//!
//! A family is an environment with the policy's σ and the largest step h_max a user would
//! set on it. The suite spans continuous and two-action control, short (10) and long (200)
//! horizons, dense and end-only rewards, policy dimensions from 2 to 12, and reward scales
//! three orders of magnitude apart:
//!
//! | family | environment | actions | H | reward | θ |
//! | --- | --- | --- | ---: | --- | ---: |
//! | `nav2d`, `nav2d-s0.3` | Navigation2D, σ = 1 and 0.3 | continuous | 10 | dense | 6 |
//! | `minigolf`, `minigolf-s0.3` | Minigolf, σ = 1 and 0.3 | continuous | 20 | dense, a miss −100 | 2 |
//! | `cartpole` | CartPole | two | 200 | +1 a step | 5 |
//! | `lqr-1`, `lqr-3` | [`LinearQuadratic`] in 1 and 3 dimensions | continuous | 20 | quadratic | 2, 12 |
//! | `pendulum` | [`Pendulum`] balanced upright | continuous | 40 | quadratic, nonlinear law | 3 |
//! | `sparse-reach` | [`SparseReach`] | continuous | 10 | at the end only | 6 |
//! | `bang-bang` | [`BangBang`] | two | 40 | dense | 3 |
//!
//! The σ = 0.3 families scale h_max by 0.3, as the sensitivity study did; the generated
//! families' h_max is the smallest power of two above every fixed step that was best on
//! their validation contexts (the thesis widened Minigolf's and CartPole's ranges the same
//! way), chosen once before any test context was scored.

pub mod leave_one_out;
pub mod pretrain;

use crate::config::{Config, ValidConfig};
use crate::env::{BangBang, EnvKind, LinearQuadratic, Pendulum, SparseReach};
use crate::registry::{EnvSpec, MethodDefaults, Registry};
use crate::Result;

/// One family of the suite: a registered environment with the policy's σ and the largest
/// step a user sets on it.
#[derive(Debug, Clone, PartialEq)]
pub struct Family {
    /// The family's name in tables.
    pub name: &'static str,
    /// The registered environment it runs.
    pub env: &'static str,
    /// The Gaussian policy's σ (no effect on a two-action family).
    pub sigma: f64,
    /// The user's largest step size, `meta.h_max`.
    pub h_max: f64,
}

impl Family {
    /// This family's configuration for the cross-task rule: its environment's defaults with
    /// the family's σ and h_max, the task-free meta-MDP ([`Config::task_free`]), `episodes`
    /// meta-episodes of meta-training, 20 validation contexts beside the 20 test contexts,
    /// and the suite's one FQI setting (50 trees splitting at 1% of the data, whichever
    /// family is held out, so that no fold's model is set by the family it is scored on).
    /// Needs [`registry`] installed.
    pub fn config(&self, episodes: usize, seed: u64) -> Result<ValidConfig> {
        let mut c = Config::for_registered(self.env)?;
        c.policy.sigma = self.sigma;
        c.meta.h_max = self.h_max;
        c.eval.decreasing_alpha = self.h_max;
        let suite = MethodDefaults::for_h_max(self.h_max);
        c.eval.fixed_alphas = suite.fixed_alphas;
        c.fqi.trees.n_trees = suite.n_trees;
        c.fqi.trees.min_samples_split = crate::trees::MinSamplesSplit::Fraction(suite.min_split);
        c.eval.validation_contexts = 20;
        c.seed = seed;
        c.data.meta_episodes = episodes;
        c.task_free().check()
    }
}

/// The generated families' environments, as a user's would be registered.
pub fn generated_specs() -> Vec<EnvSpec> {
    vec![
        EnvSpec::new(
            "lqr-1",
            |_| Box::new(LinearQuadratic::new(1)),
            MethodDefaults::for_h_max(LQR1_H_MAX),
        ),
        EnvSpec::new(
            "lqr-3",
            |_| Box::new(LinearQuadratic::new(3)),
            MethodDefaults::for_h_max(LQR3_H_MAX),
        ),
        EnvSpec::new(
            "pendulum",
            |_| Box::new(Pendulum::new()),
            MethodDefaults::for_h_max(PENDULUM_H_MAX),
        ),
        EnvSpec::new(
            "sparse-reach",
            |_| Box::new(SparseReach::new()),
            MethodDefaults::for_h_max(REACH_H_MAX),
        ),
        EnvSpec::new(
            "bang-bang",
            |_| Box::new(BangBang::new()),
            MethodDefaults::for_h_max(BANG_BANG_H_MAX),
        ),
    ]
}

// Chosen by `examples/suite_ranges.rs` on validation contexts (its output is
// `docs/results/cross-task/ranges.csv`): the best fixed steps were 1, 0.5, 0.5, 1 and 2.
const LQR1_H_MAX: f64 = 2.0;
const LQR3_H_MAX: f64 = 1.0;
const PENDULUM_H_MAX: f64 = 1.0;
const REACH_H_MAX: f64 = 2.0;
const BANG_BANG_H_MAX: f64 = 4.0;

/// The built-in environments and the generated families' (install it before using
/// [`Family::config`]).
pub fn registry() -> Result<Registry> {
    generated_specs()
        .into_iter()
        .try_fold(Registry::builtin(), |r, spec| r.with(spec))
}

/// Every family of the suite, in table order.
pub fn families() -> Vec<Family> {
    let thesis = |kind: EnvKind, name, scale: f64| Family {
        name,
        env: kind.name(),
        sigma: scale,
        h_max: MethodDefaults::builtin(kind).h_max * scale,
    };
    let generated = |name: &'static str, h_max| Family {
        name,
        env: name,
        sigma: 1.0,
        h_max,
    };
    vec![
        thesis(EnvKind::Nav2d, "nav2d", 1.0),
        thesis(EnvKind::Nav2d, "nav2d-s0.3", 0.3),
        thesis(EnvKind::Minigolf, "minigolf", 1.0),
        thesis(EnvKind::Minigolf, "minigolf-s0.3", 0.3),
        thesis(EnvKind::Cartpole, "cartpole", 1.0),
        generated("lqr-1", LQR1_H_MAX),
        generated("lqr-3", LQR3_H_MAX),
        generated("pendulum", PENDULUM_H_MAX),
        generated("sparse-reach", REACH_H_MAX),
        generated("bang-bang", BANG_BANG_H_MAX),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{conformance, EnvParams};

    #[test]
    fn the_generated_families_keep_the_environment_contract() {
        for spec in generated_specs() {
            let make = || spec.make(&EnvParams::default());
            conformance::check(&make, &conformance::Options::default())
                .unwrap_or_else(|e| panic!("{}: {e}", spec.name()));
        }
    }

    #[test]
    fn every_family_has_a_checked_task_free_configuration() {
        crate::registry::install(registry().unwrap());
        let names: Vec<_> = families().iter().map(|f| f.name).collect();
        let mut unique = names.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(names.len(), unique.len());
        for f in families() {
            let c = f
                .config(10, 3)
                .unwrap_or_else(|e| panic!("{}: {e}", f.name));
            assert_eq!(c.meta.h_max, f.h_max);
            assert_eq!(c.policy.sigma, f.sigma);
            assert_eq!(c.fqi.trees.n_trees, 50, "{}", f.name);
            assert_eq!(c.eval.validation_contexts, 20);
        }
    }
}
