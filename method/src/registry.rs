//! Environments by name: the three built-in tasks and any a user registers.
//!
//! A configuration names its environment by a string (`env = "nav2d"`), so that a run folder's
//! `config.toml` reads the same whichever binary wrote it. The name is resolved against the
//! process's [`Registry`]: the built-in one, or the one a user's binary installs with
//! [`install`] before anything reads a configuration (`metastep::main_with` does that). Every
//! process of a job is the same executable started in another role, so each resolves the name
//! with the same registry. It is process-wide, as gymnasium's is, because a configuration is
//! plain data that crosses processes and files; a registry handed through every call that
//! reads one would not survive that trip.
//!
//! ```
//! use metastep_method::env::{ActionSpace, ContextSpace, Env, Transition};
//! use metastep_method::registry::{self, EnvSpec, MethodDefaults, Registry};
//! use metastep_method::rng::Rng;
//!
//! /// A point that drifts toward its push: reward −(x − goal)², goal in [−1, 1].
//! struct Drift { x: [f64; 1], goal: f64 }
//! impl Env for Drift {
//!     fn obs_dim(&self) -> usize { 1 }
//!     fn action_space(&self) -> ActionSpace { ActionSpace::Continuous { dim: 1 } }
//!     fn horizon(&self) -> usize { 10 }
//!     fn discount(&self) -> f64 { 0.99 }
//!     fn context_space(&self) -> ContextSpace { ContextSpace { low: vec![-1.0], high: vec![1.0] } }
//!     fn reset(&mut self, c: &[f64], _: &mut Rng) { self.goal = c[0]; self.x = [0.0]; }
//!     fn step(&mut self, a: &[f64], _: &mut Rng) -> Transition {
//!         self.x[0] += a[0].clamp(-1.0, 1.0);
//!         Transition { reward: -(self.x[0] - self.goal).powi(2), done: false }
//!     }
//!     fn observation(&self) -> &[f64] { &self.x }
//! }
//!
//! let drift = EnvSpec::new("drift", |_| Box::new(Drift { x: [0.0], goal: 0.0 }), MethodDefaults::for_h_max(2.0));
//! registry::install(Registry::builtin().with(drift)?);
//! assert_eq!(registry::installed().names(), ["nav2d", "minigolf", "cartpole", "drift"]);
//! let config = metastep_method::config::Config::for_registered("drift")?;
//! assert_eq!(config.meta.h_max, 2.0);
//! # Ok::<(), metastep_method::Error>(())
//! ```

use crate::env::{ActionSpace, Env, EnvKind, EnvParams};
use crate::policy::InitDist;
use crate::{Error, Result};
use std::fmt;
use std::sync::{Arc, RwLock};

/// What makes a fresh environment of a registered kind.
pub type MakeEnv = dyn Fn(&EnvParams) -> Box<dyn Env> + Send + Sync;

/// The defaults of the method on one environment, laid under every preset and config file
/// (the thesis's settings per environment, §5, for the built-in ones).
#[derive(Debug, Clone, PartialEq)]
pub struct MethodDefaults {
    /// Top of the step-size range `meta.h_max` (the bottom is 0).
    pub h_max: f64,
    /// Trees of each ExtraTrees fit.
    pub n_trees: usize,
    /// ExtraTrees' `min_samples_split` as a fraction of the dataset.
    pub min_split: f64,
    /// The initial θ of a meta-episode.
    pub init: InitDist,
    /// The fixed steps the evaluation compares with.
    pub fixed_alphas: Vec<f64>,
    /// α of the decreasing schedule α/t.
    pub decreasing_alpha: f64,
    /// A fall of J larger than this in one meta-step counts as a drop.
    pub drop: f64,
}

impl MethodDefaults {
    /// Defaults for a step-size range [0, `h_max`]: fixed steps at 1/8, 1/4, 1/2 and all of
    /// it, α/t from `h_max`, θ₀ ~ N(0, 0.1²), 50 trees splitting at 1% of the data, a drop
    /// being a fall of J by more than 1.
    pub fn for_h_max(h_max: f64) -> Self {
        MethodDefaults {
            h_max,
            n_trees: 50,
            min_split: 0.01,
            init: InitDist::Normal {
                mean: 0.0,
                std: 0.1,
            },
            fixed_alphas: vec![h_max / 8.0, h_max / 4.0, h_max / 2.0, h_max],
            decreasing_alpha: h_max,
            drop: 1.0,
        }
    }

    /// The thesis's settings for a built-in environment.
    pub fn builtin(kind: EnvKind) -> Self {
        let normal = InitDist::Normal {
            mean: 0.0,
            std: 0.1,
        };
        match kind {
            EnvKind::Nav2d => MethodDefaults {
                h_max: 8.0,
                n_trees: 50,
                min_split: 0.01,
                init: normal,
                fixed_alphas: vec![1.0, 2.0, 5.0, 8.0],
                decreasing_alpha: 8.0,
                drop: 0.5,
            },
            EnvKind::Minigolf => MethodDefaults {
                h_max: 1.0,
                n_trees: 50,
                min_split: 0.01,
                init: InitDist::Uniform {
                    low: vec![-1.0, -2.0],
                    high: vec![2.0, 3.5],
                },
                fixed_alphas: vec![0.05, 0.1, 0.5, 1.0],
                decreasing_alpha: 1.0,
                drop: 5.0,
            },
            EnvKind::Cartpole => MethodDefaults {
                h_max: 10.0,
                n_trees: 150,
                min_split: 0.025,
                init: normal,
                fixed_alphas: vec![1.0, 2.5, 5.0, 7.5, 10.0],
                decreasing_alpha: 10.0,
                drop: 10.0,
            },
        }
    }
}

/// One registered environment: its name, how to make one, and the method's defaults on it.
#[derive(Clone)]
pub struct EnvSpec {
    name: &'static str,
    make: Arc<MakeEnv>,
    /// The method's defaults on this environment.
    pub defaults: MethodDefaults,
}

impl EnvSpec {
    /// An environment called `name` (used in configs, on the command line and in folder
    /// names: letters, digits, `-` and `_`), made by `make`.
    pub fn new(
        name: &'static str,
        make: impl Fn(&EnvParams) -> Box<dyn Env> + Send + Sync + 'static,
        defaults: MethodDefaults,
    ) -> Self {
        EnvSpec {
            name,
            make: Arc::new(make),
            defaults,
        }
    }

    /// A built-in environment.
    pub fn builtin(kind: EnvKind) -> Self {
        EnvSpec::new(
            kind.name(),
            move |params| kind.make(params),
            MethodDefaults::builtin(kind),
        )
    }

    /// The name configs use.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// A fresh environment.
    pub fn make(&self, params: &EnvParams) -> Box<dyn Env> {
        (self.make)(params)
    }

    /// Checks what the method needs of the spec before any run uses it: a usable name, an
    /// action space a linear policy covers, a step-size range.
    fn validate(&self) -> Result<()> {
        let field = format!("env `{}`", self.name);
        let usable = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
        if self.name.is_empty() || !self.name.chars().all(usable) || self.name.contains("__") {
            return Err(Error::config(
                field,
                "a name is letters, digits, `-` and single `_` (it is part of folder names)",
            ));
        }
        let env = self.make(&EnvParams::default());
        if let ActionSpace::Discrete { n } = env.action_space() {
            if n != 2 {
                return Err(Error::config(
                    field,
                    format!(
                        "a discrete action space must have 2 actions (a logistic policy), got {n}"
                    ),
                ));
            }
        }
        if !(self.defaults.h_max.is_finite() && self.defaults.h_max > 0.0) {
            return Err(Error::config(
                field,
                format!(
                    "defaults.h_max must be finite and > 0, got {}",
                    self.defaults.h_max
                ),
            ));
        }
        Ok(())
    }
}

impl fmt::Debug for EnvSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EnvSpec")
            .field("name", &self.name)
            .field("defaults", &self.defaults)
            .finish_non_exhaustive()
    }
}

/// The environments a process knows, by name, in the order they were registered.
#[derive(Debug, Clone)]
pub struct Registry {
    specs: Vec<EnvSpec>,
}

impl Registry {
    /// Navigation2D, Minigolf and CartPole.
    pub fn builtin() -> Self {
        Registry {
            specs: EnvKind::ALL.into_iter().map(EnvSpec::builtin).collect(),
        }
    }

    /// This registry with `spec` added; an error if its name is taken or unusable, or the
    /// method cannot act in it.
    pub fn with(mut self, spec: EnvSpec) -> Result<Self> {
        spec.validate()?;
        if self.specs.iter().any(|s| s.name == spec.name) {
            return Err(Error::config(
                format!("env `{}`", spec.name),
                "is registered already",
            ));
        }
        self.specs.push(spec);
        Ok(self)
    }

    /// The registered names, in order.
    pub fn names(&self) -> Vec<&'static str> {
        self.specs.iter().map(|s| s.name).collect()
    }

    /// The spec called `name`, or an error listing the registered names.
    pub fn get(&self, name: &str) -> Result<&EnvSpec> {
        self.specs.iter().find(|s| s.name == name).ok_or_else(|| {
            Error::config(
                "env",
                format!(
                    "must be one of {} (the environments this binary registered), got `{name}`",
                    self.names().join(", ")
                ),
            )
        })
    }
}

static INSTALLED: RwLock<Option<Arc<Registry>>> = RwLock::new(None);

/// Makes `registry` the one this process resolves environment names with. Call it first,
/// before any configuration is read (a user's `main` does, through `metastep::main_with`).
pub fn install(registry: Registry) {
    *INSTALLED.write().unwrap_or_else(|e| e.into_inner()) = Some(Arc::new(registry));
}

/// The registry of this process: the installed one, else the built-in one.
pub fn installed() -> Arc<Registry> {
    let guard = INSTALLED.read().unwrap_or_else(|e| e.into_inner());
    match guard.as_ref() {
        Some(r) => Arc::clone(r),
        None => Arc::new(Registry::builtin()),
    }
}

/// The installed spec called `name`, or an error listing the registered names.
pub fn lookup(name: &str) -> Result<EnvSpec> {
    installed().get(name).cloned()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Transition;

    #[test]
    fn an_unknown_name_lists_the_registered_ones() {
        let e = Registry::builtin().get("pong").unwrap_err().to_string();
        assert!(e.contains("nav2d, minigolf, cartpole"), "{e}");
        assert!(e.contains("`pong`"), "{e}");
    }

    #[test]
    fn a_taken_or_unusable_name_is_refused() {
        let nav = EnvSpec::builtin(EnvKind::Nav2d);
        let e = Registry::builtin().with(nav).unwrap_err().to_string();
        assert!(e.contains("registered already"), "{e}");
        for bad in ["", "a b", "a__b", "a/b"] {
            let mut spec = EnvSpec::builtin(EnvKind::Cartpole);
            spec.name = bad;
            let e = Registry::builtin().with(spec).unwrap_err().to_string();
            assert!(e.contains("folder names"), "{bad:?}: {e}");
        }
    }

    /// Three actions: the logistic policy cannot act in it.
    struct ThreeWay([f64; 1]);
    impl Env for ThreeWay {
        fn obs_dim(&self) -> usize {
            1
        }
        fn action_space(&self) -> ActionSpace {
            ActionSpace::Discrete { n: 3 }
        }
        fn horizon(&self) -> usize {
            1
        }
        fn discount(&self) -> f64 {
            1.0
        }
        fn context_space(&self) -> crate::env::ContextSpace {
            crate::env::ContextSpace {
                low: vec![0.0],
                high: vec![1.0],
            }
        }
        fn reset(&mut self, _: &[f64], _: &mut crate::rng::Rng) {}
        fn step(&mut self, _: &[f64], _: &mut crate::rng::Rng) -> Transition {
            Transition {
                reward: 0.0,
                done: true,
            }
        }
        fn observation(&self) -> &[f64] {
            &self.0
        }
    }

    #[test]
    fn an_action_space_no_policy_covers_is_refused_at_registration() {
        let spec = EnvSpec::new(
            "three",
            |_| Box::new(ThreeWay([0.0])),
            MethodDefaults::for_h_max(1.0),
        );
        let e = Registry::builtin().with(spec).unwrap_err().to_string();
        assert!(e.contains("2 actions") && e.contains("got 3"), "{e}");
        let mut spec = EnvSpec::builtin(EnvKind::Nav2d);
        spec.name = "nav-b";
        spec.defaults.h_max = f64::NAN;
        let e = Registry::builtin().with(spec).unwrap_err().to_string();
        assert!(e.contains("h_max"), "{e}");
    }
}
