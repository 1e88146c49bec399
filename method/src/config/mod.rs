//! The run configuration: every setting of the method, with defaults per environment and a
//! check that names the offending field and its allowed range.
//!
//! A file, a preset or flags give a [`Config`], the raw form, which may hold anything serde
//! accepts. [`Config::check`] is the one way to a [`ValidConfig`]: every section's checks
//! (beside its fields in `sections` and `run`), then the checks across sections. The method's
//! entry points (a meta-episode, generation, evaluation, the ceilings) and the processes take
//! a `ValidConfig`, so a function that receives one knows it was checked, and none checks
//! again.
//!
//! Settings the thesis leaves open (policy σ, batch size, meta discount γ̃, damping, the
//! zero-gradient guard; see the project's method notes) are fields here, never constants in
//! code, so that presets and ablations can set them and reports can state them.

mod file;
mod run;
mod sections;

pub use file::{preset, preset_config, ConfigFile, PRESETS};
pub use run::{Durability, Explore, RunSettings};
pub use sections::{
    lambda_in_range, DataConfig, EvalConfig, FqiConfig, FqiTarget, HindsightConfig, KlAction,
    LineSearchScale, MetaConfig, MetaReward, MetaStateKind, NpgConfig, OptimumConfig,
    OptimumSearch, PolicyConfig, ShiftConfig,
};

use crate::env::{EnvKind, EnvParams};
use crate::registry::{self, EnvSpec, MethodDefaults};
use crate::task::Task;
use crate::trees::{ExtraTreesParams, MinSamplesSplit};
use crate::{Error, Result};
use file::merge_tables;
use sections::defaults;
use serde::{Deserialize, Serialize};

/// The names of the features `meta.progress_features` adds to x, in their order: Ĵ(θ), the
/// first-order gain of a unit step ∇Jᵀd, the curvature dᵀ(F + δI)d.
pub const PROGRESS_FEATURES: [&str; 3] = ["j_hat", "slope", "curvature"];

/// The name of the feature `meta.meta_step_feature` adds to x: the meta-step t.
pub const META_STEP_FEATURE: &str = "t";

/// The value of the feature `meta.meta_step_feature` appends to x before update `t` (1 at
/// the first): written once, so that a meta-episode and a controller outside it (the Python
/// package's) give a model the same x.
pub fn meta_step_value(t: usize) -> f64 {
    t as f64
}

/// Everything a run of the method needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The task family: a name in the process's [`registry`] (`nav2d`, `minigolf`,
    /// `cartpole`, or one a user registered).
    pub env: String,
    /// Environment parameters that are not part of the context.
    #[serde(default)]
    pub env_params: EnvParams,
    /// Root seed of every random stream.
    pub seed: u64,
    /// The inner policy.
    pub policy: PolicyConfig,
    /// The NPG update.
    pub npg: NpgConfig,
    /// Meta state and step-size range.
    pub meta: MetaConfig,
    /// Phase 1.
    pub data: DataConfig,
    /// Phase 2.
    pub fqi: FqiConfig,
    /// Phase 3.
    pub eval: EvalConfig,
    /// The process system.
    #[serde(default)]
    pub run: RunSettings,
}

/// Samplers a run admits at most (the launcher's own and attached ones together); the IPC
/// services are made with room for this many.
pub const MAX_SAMPLERS: u32 = 64;

impl Config {
    /// Defaults for the built-in `env`, following the thesis where it states a value (h range,
    /// trees, min split, initial θ) and the method notes or our measurements where it does
    /// not (σ ≈ 1, γ̃ = 0.9).
    pub fn for_env(env: EnvKind) -> Self {
        Config::with_defaults(env.name(), MethodDefaults::builtin(env))
    }

    /// Defaults for the environment registered as `name` (built-in or a user's); an error
    /// listing the registered names if there is none.
    pub fn for_registered(name: &str) -> Result<Self> {
        let spec = registry::lookup(name)?;
        Ok(Config::with_defaults(spec.name(), spec.defaults))
    }

    /// Every setting, with the method's defaults `d` of the environment `env`.
    fn with_defaults(env: &str, d: MethodDefaults) -> Self {
        Config {
            env: env.to_string(),
            env_params: EnvParams::default(),
            seed: 0,
            policy: PolicyConfig {
                sigma: 1.0,
                init: d.init,
            },
            npg: NpgConfig {
                batch_size: 30,
                damping: 1e-3,
                guard: 1e-8,
                cg_iterations: 50,
            },
            meta: MetaConfig {
                meta_state: MetaStateKind::ThetaGradContext,
                h_min: 0.0,
                h_max: d.h_max,
                importance_steps: Vec::new(),
                kl_action: None,
                line_search_scale: None,
                progress_features: false,
                meta_step_feature: false,
                normalized_reward: false,
            },
            data: DataConfig {
                meta_episodes: 1000,
                meta_horizon: 10,
            },
            fqi: FqiConfig {
                iterations: 5,
                lambda: 0.75,
                gamma: 0.9,
                reward: MetaReward::Gain,
                target: FqiTarget::Thesis,
                trees: ExtraTreesParams {
                    n_trees: d.n_trees,
                    min_samples_split: MinSamplesSplit::Fraction(d.min_split),
                    max_features: None,
                },
            },
            eval: EvalConfig {
                contexts: 20,
                meta_horizon: 20,
                fixed_alphas: d.fixed_alphas,
                decreasing_alpha: d.decreasing_alpha,
                score_batch: defaults::score_batch(),
                candidates: defaults::candidates(),
                hoof_kl: defaults::hoof_kl(),
                hoof_kl_bounds: Vec::new(),
                trust_region_deltas: Vec::new(),
                validation_contexts: 0,
                optimum: None,
                drop: d.drop,
                context_seed: None,
                line_search_deltas: Vec::new(),
                kl_targets: Vec::new(),
                baseline_h_max: None,
                shift: None,
                hindsight: None,
                fit_both_runs: false,
            },
            run: RunSettings::default(),
        }
    }

    /// This configuration with the task-free meta-MDP: the task-free meta state, the meta
    /// action log₁₀ δ of a KL budget δ in [10⁻³, 1] (stepped as the trust region steps) and
    /// the meta reward in units of the batch's spread of returns, so that its tuples pool
    /// with those of any other task and its model reads any other task's meta state. Not
    /// checked yet.
    pub fn task_free(mut self) -> Config {
        self.meta.meta_state = MetaStateKind::TaskFree;
        self.meta.kl_action = Some(KlAction {
            low: 1e-3,
            high: 1.0,
            line_search: false,
            log: true,
        });
        self.meta.importance_steps.clear();
        self.meta.progress_features = false;
        self.meta.normalized_reward = true;
        self
    }

    /// The registered environment this configuration names.
    pub fn env_spec(&self) -> Result<EnvSpec> {
        registry::lookup(&self.env)
    }

    /// The task of this configuration: its environment with the policy that fits it.
    ///
    /// # Panics
    /// If the environment is not registered: [`Config::check`] refuses such a
    /// configuration, and every configuration a run reads is checked first.
    pub fn task(&self) -> Task {
        let spec = self.env_spec().unwrap_or_else(|e| panic!("{e}"));
        Task::new(&spec, &self.env_params, self.policy.sigma)
    }

    /// Names of the meta-state features of `kind` for this configuration's task (without
    /// the importance-sampling features).
    pub fn meta_state_names(&self, kind: MetaStateKind) -> Vec<String> {
        let task = self.task();
        kind.feature_names(task.policy.n_params(), task.env.context_space().dim())
    }

    /// Names of every feature of the configured meta state x: those of its kind, then the
    /// importance-sampling features of `meta.importance_steps`, then the progress features
    /// when `meta.progress_features` is set, then t when `meta.meta_step_feature` is.
    pub fn meta_state_features(&self) -> Vec<String> {
        let mut names = self.meta_state_names(self.meta.meta_state);
        for h in &self.meta.importance_steps {
            names.push(format!("is_gain({h})"));
            names.push(format!("is_kl({h})"));
        }
        if self.meta.progress_features {
            names.extend(PROGRESS_FEATURES.map(String::from));
        }
        if self.meta.meta_step_feature {
            names.push(META_STEP_FEATURE.into());
        }
        names
    }

    /// Dimension of the configured meta state x.
    pub fn meta_state_dim(&self) -> usize {
        self.meta_state_features().len()
    }

    /// Names of the regression inputs: the meta-state features, then `h`.
    pub fn feature_names(&self) -> Vec<String> {
        let mut names = self.meta_state_features();
        names.push("h".into());
        names
    }

    /// Lays `over` (a preset's or a config file's table) onto this configuration, field by
    /// field; `source` names where `over` came from in the error of a field that does not
    /// fit. The result is not validated yet.
    pub fn layered(self, over: toml::Table, source: &str) -> Result<Config> {
        let env = self.env.clone();
        let mut table = toml::Table::try_from(self).expect("a config serializes");
        merge_tables(&mut table, over);
        table.insert("env".into(), toml::Value::String(env));
        serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(
            |e: serde_path_to_error::Error<toml::de::Error>| {
                let field = e.path().to_string();
                // serde says `expected usize`; a user wrote a number.
                let said = e.inner().message().to_string();
                let said = ["usize", "u64", "u32"].iter().fold(said, |m, t| {
                    m.replace(&format!("expected {t}"), "expected a whole number ≥ 0")
                });
                let message = format!("{said} (in {source})");
                Error::config(field, message)
            },
        )
    }

    /// Lays a configuration file onto this configuration: [`Config::layered`], with the
    /// error of a field that does not fit naming the file and the field's line.
    pub fn layered_file(self, file: &ConfigFile) -> Result<Config> {
        let source = file.path.display().to_string();
        self.layered(file.table.clone(), &source)
            .map_err(|e| file.locate(e))
    }

    /// Checks every section and how they fit together, and gives the checked form; the
    /// error names the first field out of range.
    pub fn check(self) -> Result<ValidConfig> {
        self.validate()?;
        Ok(ValidConfig(self))
    }

    /// Every check of [`Config::check`].
    fn validate(&self) -> Result<()> {
        let n_params = Task::new(&self.env_spec()?, &self.env_params, 1.0)
            .policy
            .n_params();
        self.env_params.validate()?;
        self.policy.validate(&self.env, n_params)?;
        self.npg.validate()?;
        self.meta.validate()?;
        self.data.validate()?;
        self.fqi.validate()?;
        self.eval.validate()?;
        if let Some(o) = &self.eval.optimum {
            o.validate(n_params)?;
        }
        if let Some(shift) = &self.eval.shift {
            shift.validate(&self.task().env.context_space())?;
        }
        if let Some(h) = self.eval.baseline_h_max {
            if h < self.meta.h_max {
                return Err(Error::config(
                    "eval.baseline_h_max",
                    format!(
                        "must be at least meta.h_max ({}): baselines may reach further than the learned rule, not less far; got {h}",
                        self.meta.h_max
                    ),
                ));
            }
        }
        if self.meta.normalized_reward && self.fqi.reward != MetaReward::Gain {
            return Err(Error::config(
                "meta.normalized_reward",
                "normalises the gain L; with fqi.reward = \"level\" FQI fits Ĵ(θ′) instead: set one of them",
            ));
        }
        self.run.validate()?;
        let share = self.run.episodes_per_sampler(self.data.meta_episodes);
        if self.run.rounds as u64 > share {
            return Err(Error::config(
                "run.rounds",
                format!(
                    "must be at most a sampler's share of data.meta_episodes ({share}), got {}",
                    self.run.rounds
                ),
            ));
        }
        if self.seed > i64::MAX as u64 {
            return Err(Error::config(
                "seed",
                format!("must be at most {}, got {}", i64::MAX, self.seed),
            ));
        }
        Ok(())
    }
}

/// A [`Config`] that [`Config::check`] passed: every field in its range, the environment
/// registered, the sections consistent with each other.
///
/// It reads as a `Config` (`Deref`) but cannot be changed in place: a changed setting goes
/// back through [`ValidConfig::into_inner`] and [`Config::check`], so that no unchecked
/// value reaches the method or a process.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(transparent)]
pub struct ValidConfig(Config);

impl ValidConfig {
    /// The raw form, to change a setting and check it again.
    pub fn into_inner(self) -> Config {
        self.0
    }

    /// The checked configuration as a plain `&Config`.
    pub fn as_config(&self) -> &Config {
        &self.0
    }
}

impl std::ops::Deref for ValidConfig {
    type Target = Config;
    fn deref(&self) -> &Config {
        &self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::InitDist;

    fn field_of(c: &Config) -> String {
        match c.validate() {
            Err(Error::Config { field, .. }) => field,
            other => panic!("expected a config error, got {other:?}"),
        }
    }

    #[test]
    fn check_gives_the_same_settings_or_names_the_field() {
        let mut c = Config::for_env(EnvKind::Minigolf);
        c.npg.batch_size = 7;
        let checked = c.clone().check().unwrap();
        assert_eq!(checked.npg.batch_size, 7);
        assert_eq!(checked.as_config(), &c);
        assert_eq!(checked.into_inner(), c);
        c.npg.batch_size = 0;
        match c.check() {
            Err(Error::Config { field, .. }) => assert_eq!(field, "npg.batch_size"),
            other => panic!("expected a config error, got {other:?}"),
        }
    }

    #[test]
    fn defaults_are_valid() {
        for env in EnvKind::ALL {
            Config::for_env(env).validate().unwrap();
        }
    }

    #[test]
    fn presets_carry_the_thesis_settings() {
        // Minigolf's range is the one departure: the thesis sets h in [0, 1], the preset
        // [0, 8], chosen on validation (its file says why); every other setting here is the
        // thesis's.
        let expect = [
            ("thesis-nav2d", EnvKind::Nav2d, 8.0, 50, 0.01),
            ("thesis-minigolf", EnvKind::Minigolf, 8.0, 50, 0.01),
            ("thesis-cartpole", EnvKind::Cartpole, 10.0, 150, 0.025),
        ];
        assert_eq!(PRESETS.len(), expect.len());
        for (name, env, h_max, trees, split) in expect {
            let c = preset_config(name).unwrap();
            assert_eq!(c.env, env.name(), "{name}");
            assert_eq!((c.meta.h_min, c.meta.h_max), (0.0, h_max), "{name}");
            assert_eq!(c.fqi.trees.n_trees, trees, "{name}");
            assert_eq!(
                c.fqi.trees.min_samples_split,
                MinSamplesSplit::Fraction(split),
                "{name}"
            );
            assert_eq!(c.meta.meta_state, MetaStateKind::ThetaGradContext, "{name}");
            assert_eq!(c.eval.contexts, 20, "{name}");
            let init_ok = match (&c.policy.init, env) {
                (InitDist::Uniform { low, high }, EnvKind::Minigolf) => {
                    low == &[-1.0, -2.0] && high == &[2.0, 3.5]
                }
                (InitDist::Normal { mean, std }, _) => *mean == 0.0 && *std == 0.1,
                _ => false,
            };
            assert!(init_ok, "{name}: {:?}", c.policy.init);
        }
        let err = preset("thesis-mars").unwrap_err().to_string();
        assert!(
            err.contains("thesis-nav2d, thesis-minigolf, thesis-cartpole"),
            "{err}"
        );
    }

    #[test]
    fn invalid_values_name_their_field() {
        let base = Config::for_env(EnvKind::Nav2d);
        let mut c = base.clone();
        c.meta.h_max = c.meta.h_min;
        assert_eq!(field_of(&c), "meta.h_max");
        let mut c = base.clone();
        c.npg.batch_size = 0;
        assert_eq!(field_of(&c), "npg.batch_size");
        let mut c = base.clone();
        c.fqi.lambda = 0.5;
        assert_eq!(field_of(&c), "fqi.lambda");
        let mut c = base.clone();
        c.fqi.gamma = 1.0;
        assert_eq!(field_of(&c), "fqi.gamma");
        let mut c = base.clone();
        c.policy.sigma = f64::NAN;
        assert_eq!(field_of(&c), "policy.sigma");
        let mut c = base.clone();
        c.fqi.trees.n_trees = 0;
        assert_eq!(field_of(&c), "fqi.trees.n_trees");
        let mut c = base.clone();
        c.fqi.trees.min_samples_split = MinSamplesSplit::Fraction(1.5);
        assert_eq!(field_of(&c), "fqi.trees.min_samples_split");
        let mut c = base.clone();
        c.eval.trust_region_deltas = vec![0.1, -1.0];
        assert_eq!(field_of(&c), "eval.trust_region_deltas");
        let mut c = base.clone();
        c.eval.hoof_kl_bounds = vec![f64::NAN];
        assert_eq!(field_of(&c), "eval.hoof_kl_bounds");
        let mut c = base;
        c.eval.optimum = Some(OptimumConfig {
            search: OptimumSearch::Grid,
            low: vec![0.0],
            high: vec![1.0],
            points: 5,
            batch: 10,
            rounds: 1,
            score_batch: 10,
        });
        // Nav2D's policy has more than one parameter.
        assert_eq!(field_of(&c), "eval.optimum");
        let msg = Error::config("fqi.lambda", "must be in (0.5, 1], got 0.5").to_string();
        assert!(msg.contains("fqi.lambda") && msg.contains("(0.5, 1]"));
    }

    #[test]
    fn explore_parses_and_round_trips_through_toml() {
        assert_eq!("uniform".parse::<Explore>().unwrap(), Explore::Uniform);
        assert_eq!(
            "epsilon-greedy:0.2".parse::<Explore>().unwrap(),
            Explore::EpsilonGreedy(0.2)
        );
        let e = "epsilon-greedy:2"
            .parse::<Explore>()
            .unwrap_err()
            .to_string();
        assert!(e.contains("run.explore"), "{e}");
        let mut c = Config::for_env(EnvKind::Minigolf);
        c.run.explore = Explore::EpsilonGreedy(0.25);
        let text = toml::to_string_pretty(&c).unwrap();
        assert_eq!(toml::from_str::<Config>(&text).unwrap(), c);
        let unknown = toml::from_str::<Config>(&text.replace("[npg]", "[npg]\nbogus = 1"));
        assert!(unknown.unwrap_err().to_string().contains("bogus"));
    }

    #[test]
    fn a_run_fits_no_models_only_where_its_samplers_act_without_them() {
        let mut c = Config::for_env(EnvKind::Minigolf);
        c.run.fit_models = false;
        c.validate().unwrap();
        for (explore, rounds) in [(Explore::EpsilonGreedy(0.25), 0), (Explore::Uniform, 2)] {
            c.run.explore = explore;
            c.run.rounds = rounds;
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("run.fit_models") && e.contains("rounds"), "{e}");
        }
    }

    #[test]
    fn rounds_cut_each_share_and_name_the_model_each_meta_episode_acts_with() {
        let mut run = RunSettings {
            samplers: 2,
            rounds: 4,
            ..RunSettings::default()
        };
        // 1000 meta-episodes: 500 a sampler, rounds of 125.
        assert_eq!(run.round_length(1000), Some(125));
        assert_eq!(run.round_count(1000), 4);
        let models: Vec<_> = [0, 124, 125, 250, 499]
            .iter()
            .map(|&e| run.round_model(1000, e).unwrap())
            .collect();
        assert_eq!(models, [0, 0, 1, 2, 3]);
        // A share of 10 in rounds of 2 (six asked, five there).
        run.rounds = 6;
        assert_eq!(run.round_length(20), Some(2));
        assert_eq!(run.round_count(20), 5);
        run.rounds = 0;
        assert_eq!(run.round_length(1000), None);
        assert_eq!(run.round_count(1000), 0);
        let mut c = Config::for_env(EnvKind::Nav2d);
        c.data.meta_episodes = 20;
        c.run.rounds = 11;
        assert_eq!(field_of(&c), "run.rounds");
        c.run.rounds = 10;
        c.validate().unwrap();
    }

    #[test]
    fn durability_parses_from_toml_and_names_its_field_when_wrong() {
        let layer = |text: &str| {
            let table: toml::Table = toml::from_str(text).unwrap();
            Config::for_env(EnvKind::Nav2d).layered(table, "test.toml")
        };
        let c = layer("[run]\ndurability = \"fsync\"").unwrap();
        assert_eq!(c.run.durability, Durability::Fsync);
        assert_eq!(RunSettings::default().durability, Durability::Os);
        let e = layer("[run]\ndurability = \"sometimes\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("test.toml") && e.contains("sometimes"), "{e}");
    }

    #[test]
    fn unknown_env_is_a_clear_error() {
        let e = "pong".parse::<EnvKind>().unwrap_err().to_string();
        assert!(
            e.contains("`env`") && e.contains("pong") && e.contains("nav2d"),
            "{e}"
        );
        assert_eq!("minigolf".parse::<EnvKind>().unwrap(), EnvKind::Minigolf);
        // A configuration (a run folder's, a file's) naming an environment this process has
        // not registered: refused by validation, listing the registered ones.
        let mut c = Config::for_env(EnvKind::Nav2d);
        c.env = "lqr".into();
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("nav2d, minigolf, cartpole") && e.contains("`lqr`"),
            "{e}"
        );
        let e = Config::for_registered("lqr").unwrap_err().to_string();
        assert!(e.contains("this binary registered"), "{e}");
    }

    #[test]
    fn meta_state_layout() {
        let (t, g, c) = ([1.0, 2.0], [3.0, 4.0], [5.0]);
        assert_eq!(
            MetaStateKind::ThetaGradContext.build(&t, &g, &c),
            vec![1.0, 2.0, 3.0, 4.0, 5.0]
        );
        assert_eq!(
            MetaStateKind::ThetaGrad.build(&t, &g, &c),
            vec![1.0, 2.0, 3.0, 4.0]
        );
        assert_eq!(
            MetaStateKind::ThetaContext.build(&t, &g, &c),
            vec![1.0, 2.0, 5.0]
        );
        for k in MetaStateKind::ALL {
            // The task-free kind's features come from the batch, not from θ, ∇J and c.
            let built = if k.has_theta() { k.dim(2, 1) } else { 0 };
            assert_eq!(k.build(&t, &g, &c).len(), built, "{k}");
            assert_eq!(k.feature_names(2, 1).len(), k.dim(2, 1));
            assert_eq!(k.name().parse::<MetaStateKind>().unwrap(), k);
        }
        assert_eq!(
            MetaStateKind::TaskFree.dim(2, 1),
            MetaStateKind::TaskFree.dim(30, 7)
        );
    }
}
