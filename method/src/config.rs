//! The run configuration: every setting of the method, with defaults per environment and a
//! validation that names the offending field and its allowed range.
//!
//! Settings the thesis leaves open (policy σ, batch size, meta discount γ̃, damping, the
//! zero-gradient guard; see the project's method notes) are fields here, never constants in
//! code, so that presets and ablations can set them and reports can state them.

use crate::check;
use crate::env::{EnvKind, EnvParams};
use crate::policy::InitDist;
use crate::task::Task;
use crate::trees::{ExtraTreesParams, MinSamplesSplit};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Which quantities form the meta state x (thesis §4.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MetaStateKind {
    /// x = ⟨θ, ∇J, c⟩ (the thesis's default).
    ThetaGradContext,
    /// x = ⟨θ, ∇J⟩: the task is seen only through the gradient.
    ThetaGrad,
    /// x = ⟨θ, c⟩.
    ThetaContext,
}

impl MetaStateKind {
    /// All kinds, in a fixed order.
    pub const ALL: [MetaStateKind; 3] = [
        MetaStateKind::ThetaGradContext,
        MetaStateKind::ThetaGrad,
        MetaStateKind::ThetaContext,
    ];

    /// The name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            MetaStateKind::ThetaGradContext => "theta-grad-context",
            MetaStateKind::ThetaGrad => "theta-grad",
            MetaStateKind::ThetaContext => "theta-context",
        }
    }

    /// Whether the gradient is part of x.
    pub fn has_grad(self) -> bool {
        !matches!(self, MetaStateKind::ThetaContext)
    }

    /// Whether the context is part of x.
    pub fn has_context(self) -> bool {
        !matches!(self, MetaStateKind::ThetaGrad)
    }

    /// Dimension of x for `n_params` policy parameters and a context of `context_dim`.
    pub fn dim(self, n_params: usize, context_dim: usize) -> usize {
        n_params
            + if self.has_grad() { n_params } else { 0 }
            + if self.has_context() { context_dim } else { 0 }
    }

    /// Builds x = ⟨θ, ∇J, c⟩ (or its selected parts), in that order.
    pub fn build(self, theta: &[f64], grad: &[f64], context: &[f64]) -> Vec<f64> {
        let mut x = Vec::with_capacity(self.dim(theta.len(), context.len()));
        x.extend_from_slice(theta);
        if self.has_grad() {
            x.extend_from_slice(grad);
        }
        if self.has_context() {
            x.extend_from_slice(context);
        }
        x
    }

    /// Names of the meta-state features, in the order of [`MetaStateKind::build`].
    pub fn feature_names(self, n_params: usize, context_dim: usize) -> Vec<String> {
        let mut names: Vec<String> = (0..n_params).map(|i| format!("theta{i}")).collect();
        if self.has_grad() {
            names.extend((0..n_params).map(|i| format!("grad{i}")));
        }
        if self.has_context() {
            names.extend((0..context_dim).map(|i| format!("c{i}")));
        }
        names
    }
}

impl fmt::Display for MetaStateKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for MetaStateKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        MetaStateKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                Error::config(
                    "meta.meta_state",
                    format!(
                        "must be one of theta-grad-context, theta-grad, theta-context, got `{s}`"
                    ),
                )
            })
    }
}

/// The policy of the inner task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// σ of the linear-Gaussian policy (unused by CartPole's logistic policy). With actions
    /// clipped, a small σ saturates after one large step and the gradient becomes round-off.
    pub sigma: f64,
    /// Distribution of the initial θ of each meta-episode.
    pub init: InitDist,
}

/// One natural policy gradient update (thesis §5.1, eq. 5.4, normalized).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NpgConfig {
    /// Trajectories per batch, N.
    pub batch_size: usize,
    /// Damping δ added to the Fisher diagonal before solving `(F + δI) x = ∇J`.
    pub damping: f64,
    /// Below this L2 norm of the natural gradient no step is taken (and it is counted):
    /// normalizing round-off would make a unit step in a random direction.
    pub guard: f64,
    /// Largest number of conjugate-gradient iterations.
    pub cg_iterations: usize,
}

/// The meta-MDP's state and action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetaConfig {
    /// The features of x.
    pub meta_state: MetaStateKind,
    /// Smallest step size h.
    pub h_min: f64,
    /// Largest step size h.
    pub h_max: f64,
    /// Step sizes at which the meta state also carries what the current batch says of a
    /// step, by weighted importance sampling (as the HOOF-style rule reads it): the
    /// estimated gain Ĵ(θ + h·d) − Ĵ(θ) and KL(π_θ ‖ π_θ+h·d) for each. No extra
    /// trajectories; empty (the thesis's meta state): none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub importance_steps: Vec<f64>,
}

/// Phase 1 data generation (thesis Algorithm 10).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Number of meta-episodes n.
    pub meta_episodes: usize,
    /// Meta-steps per meta-episode T.
    pub meta_horizon: usize,
}

/// Fitted Q Iteration with double clipping (thesis Algorithm 11, §4.4.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FqiConfig {
    /// Number of FQI iterations K (iteration 1 fits L).
    pub iterations: usize,
    /// Weight λ of min(Q₁, Q₂) in the target; must be in (0.5, 1].
    pub lambda: f64,
    /// Meta discount γ̃ in [0, 1).
    pub gamma: f64,
    /// The meta reward the targets are built on.
    #[serde(default)]
    pub reward: MetaReward,
    /// What each iteration regresses: the thesis's Q target, or its residual over the state's
    /// discounted value (advantage learning).
    #[serde(default)]
    pub target: FqiTarget,
    /// The ExtraTrees regressor of each ensemble.
    pub trees: ExtraTreesParams,
}

/// What FQI iteration n fits.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FqiTarget {
    /// The thesis's target y = L + γ̃·V_{n−1}(x′) with V = max_h Q (Algorithm 11).
    #[default]
    Thesis,
    /// The residual R_n(x, h) of that target over γ̃·V_{n−1}(x), with Q_n = γ̃·V_{n−1}(x) +
    /// R_n and V_n(x) = γ̃·V_{n−1}(x) + max_h R_n(x, h) (advantage learning, Baird 1995). The
    /// argmax over h is the same problem, but the trees no longer spend their splits on how
    /// good the state already is, which otherwise leaves Q nearly flat in h from iteration 2.
    Residual,
}

impl FqiTarget {
    /// `thesis` or `residual`.
    pub fn name(self) -> &'static str {
        match self {
            FqiTarget::Thesis => "thesis",
            FqiTarget::Residual => "residual",
        }
    }
}

/// The meta reward of a tuple.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MetaReward {
    /// The thesis's gain L = Ĵ(θ′) − Ĵ(θ) (eq. 4.2). Its discounted sum telescopes, so speed
    /// is rewarded only through γ̃; subtracting Ĵ(θ) removes the level of the state from
    /// the target, which keeps the trees' splits on h.
    #[default]
    Gain,
    /// The level Ĵ(θ′): its discounted sum is an area under the learning curve, which
    /// rewards speed directly.
    Level,
}

impl MetaReward {
    /// `gain` or `level`.
    pub fn name(self) -> &'static str {
        match self {
            MetaReward::Gain => "gain",
            MetaReward::Level => "level",
        }
    }
}

/// Phase 3: evaluation on held-out contexts (thesis Algorithm 12).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Number of held-out contexts.
    pub contexts: usize,
    /// Meta-steps per evaluation meta-episode.
    pub meta_horizon: usize,
    /// Fixed step sizes α of the baselines.
    pub fixed_alphas: Vec<f64>,
    /// α of the α/t baseline.
    pub decreasing_alpha: f64,
    /// Trajectories of the independent batch that scores J(θ_t) at every meta-step (drawn
    /// apart from the training batch, with the same random numbers for every method).
    #[serde(default = "defaults::score_batch")]
    pub score_batch: usize,
    /// Step sizes the lookahead oracle and the HOOF-style rule choose among, evenly spaced
    /// over [h_min, h_max].
    #[serde(default = "defaults::candidates")]
    pub candidates: usize,
    /// The HOOF-style rule's bound on KL(π_θ ‖ π_θ′).
    #[serde(default = "defaults::hoof_kl")]
    pub hoof_kl: f64,
    /// The bounds an experiment tries for the HOOF-style rule, the best chosen on the
    /// validation contexts; empty: `hoof_kl` alone.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hoof_kl_bounds: Vec<f64>,
    /// The KL bounds δ an experiment tries for the trust-region step `kl(δ)`, the best chosen
    /// on the validation contexts; empty: no trust-region rows.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub trust_region_deltas: Vec<f64>,
    /// Held-out contexts an experiment makes its choices on, disjoint from the `contexts`
    /// it reports; 0: no validation split (every choice is then made on the reported
    /// contexts, and the report says so).
    #[serde(default)]
    pub validation_contexts: usize,
    /// The search for the best linear policy of every test context, which regret to the
    /// per-context optimum is measured against; none: no such regret.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub optimum: Option<OptimumConfig>,
    /// A fall of J larger than this in one meta-step counts as a drop.
    #[serde(default = "defaults::drop")]
    pub drop: f64,
    /// Root seed of the held-out contexts, when it is not the run's `seed`: the runs of an
    /// experiment share their held-out contexts, so that the spread over seeds measures
    /// the method and not how hard each seed's contexts happen to be.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub context_seed: Option<u64>,
}

/// A grid search over θ, refined in rounds around its best point (the `optimum` module).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimumConfig {
    /// Lower corner of the first round's box, one value per policy parameter.
    pub low: Vec<f64>,
    /// Upper corner of the first round's box.
    pub high: Vec<f64>,
    /// Grid points per parameter in each round.
    pub points: usize,
    /// Trajectories that score each grid point.
    pub batch: usize,
    /// Rounds; each searches a box of four grid steps around the best point so far.
    pub rounds: usize,
    /// Fresh trajectories that score the winner (its J is what is reported).
    pub score_batch: usize,
}

impl OptimumConfig {
    /// Checks the box against the task's `n_params` and the grid's size.
    pub fn validate(&self, n_params: usize) -> Result<()> {
        if self.low.len() != n_params || self.high.len() != n_params {
            return Err(Error::config(
                "eval.optimum",
                format!(
                    "low and high must have {n_params} components, got {} and {}",
                    self.low.len(),
                    self.high.len()
                ),
            ));
        }
        if let Some(i) = (0..n_params).find(|&i| {
            !(self.low[i].is_finite() && self.high[i].is_finite() && self.low[i] < self.high[i])
        }) {
            return Err(Error::config(
                "eval.optimum",
                format!(
                    "need finite low[{i}] < high[{i}], got {} and {}",
                    self.low[i], self.high[i]
                ),
            ));
        }
        check::at_least("eval.optimum.points", self.points, 2)?;
        if (self.points as f64).powi(n_params as i32) > 1e5 {
            return Err(Error::config(
                "eval.optimum.points",
                format!(
                    "{}^{n_params} grid points are too many (at most 100 000)",
                    self.points
                ),
            ));
        }
        check::at_least("eval.optimum.batch", self.batch, 1)?;
        check::at_least("eval.optimum.rounds", self.rounds, 1)?;
        check::at_least("eval.optimum.score_batch", self.score_batch, 1)
    }
}

/// Defaults of fields that older configuration files may lack.
mod defaults {
    pub fn score_batch() -> usize {
        50
    }
    pub fn candidates() -> usize {
        17
    }
    pub fn hoof_kl() -> f64 {
        0.5
    }
    /// Generic: a drop is a fall of more than 1 in J. The environments' defaults set
    /// their own (see [`super::Config::for_env`]).
    pub fn drop() -> f64 {
        1.0
    }
}

/// How a sampler picks h while collecting tuples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Explore {
    /// h ~ U(h_min, h_max), as the thesis does.
    Uniform,
    /// The latest model's greedy h with probability 1 − ε, a uniform h otherwise.
    EpsilonGreedy(f64),
}

impl fmt::Display for Explore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Explore::Uniform => f.write_str("uniform"),
            Explore::EpsilonGreedy(e) => write!(f, "epsilon-greedy:{e}"),
        }
    }
}

impl FromStr for Explore {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            Error::config(
                "run.explore",
                format!("must be `uniform` or `epsilon-greedy:EPS` with EPS in [0, 1], got `{s}`"),
            )
        };
        if s == "uniform" {
            return Ok(Explore::Uniform);
        }
        let eps: f64 = s
            .strip_prefix("epsilon-greedy:")
            .ok_or_else(bad)?
            .parse()
            .map_err(|_| bad())?;
        if (0.0..=1.0).contains(&eps) {
            Ok(Explore::EpsilonGreedy(eps))
        } else {
            Err(bad())
        }
    }
}

impl Serialize for Explore {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Explore {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// When the learner acknowledges a tuple: once the tuple log has handed it to the operating
/// system (it survives the learner's crash), or once the log is fsynced (it survives a power
/// loss or a kernel crash too). Either way one flush or fsync covers every tuple the learner
/// took since the last (group commit).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Durability {
    /// Flushed to the operating system.
    #[default]
    Os,
    /// fsynced to the disk.
    Fsync,
}

/// The process system: how many samplers, when the learner refits, how samplers explore.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSettings {
    /// Samplers the launcher starts; `data.meta_episodes` is split among them (an attached
    /// sampler runs one share as well).
    pub samplers: usize,
    /// The learner refits whenever the dataset has grown by this many tuples, and once at
    /// the end.
    pub refit_every: usize,
    /// How samplers pick h.
    pub explore: Explore,
    /// Collect in this many rounds (0: no rounds). Each sampler's share of meta-episodes is
    /// cut into `rounds` equal runs; the meta-episodes of round k act with model version
    /// k − 1, fit on exactly the tuples of rounds 1 … k − 1, and the learner refits only when
    /// every sampler of the job has finished a round (`refit_every` is then unused). Without
    /// rounds the learner refits every `refit_every` tuples and a sampler acts with
    /// whichever model has reached it: faster, but under ε-greedy the tuples then depend on
    /// timing. With rounds they are a function of the configuration alone.
    pub rounds: usize,
    /// How long a sampler waits for acknowledgements without progress before it gives up.
    pub ack_timeout_s: f64,
    /// When a tuple is acknowledged: `os` (flushed to the operating system) or `fsync`.
    pub durability: Durability,
    /// Times the launcher restarts a sampler killed by a signal, with the same id and its
    /// sequence continued; 0 leaves it ended.
    pub sampler_restarts: u32,
    /// The most tuples one refit fits on (0: all of them). A refit's cost grows a little
    /// faster than the dataset, so without a bound the model samplers act with grows ever
    /// staler as a long job goes on; past the bound each refit takes each sampler's newest
    /// whole meta-episodes (its share of the bound), which under ε-greedy are the states the
    /// current rule visits. Below the bound a refit is on every tuple, as before.
    pub refit_max_tuples: usize,
}

impl Default for RunSettings {
    fn default() -> Self {
        RunSettings {
            samplers: 2,
            refit_every: 2500,
            explore: Explore::Uniform,
            rounds: 0,
            ack_timeout_s: 60.0,
            durability: Durability::Os,
            sampler_restarts: 3,
            refit_max_tuples: 200_000,
        }
    }
}

impl RunSettings {
    /// Meta-episodes of one sampler's share of `total`.
    pub fn episodes_per_sampler(&self, total: usize) -> u64 {
        total.div_ceil(self.samplers.max(1)) as u64
    }

    /// Meta-episodes of one sampler's round, `None` without rounds.
    pub fn round_length(&self, total: usize) -> Option<u64> {
        (self.rounds > 0).then(|| {
            self.episodes_per_sampler(total)
                .div_ceil(self.rounds as u64)
        })
    }

    /// Rounds a sampler's share really has (the last one may be short, and a share that
    /// does not divide leaves fewer than `rounds`); 0 without rounds.
    pub fn round_count(&self, total: usize) -> u64 {
        self.round_length(total)
            .map_or(0, |len| self.episodes_per_sampler(total).div_ceil(len))
    }

    /// The model version a sampler's meta-episode `episode` acts with under rounds: the
    /// number of rounds before its own (0: none yet, explore uniformly).
    pub fn round_model(&self, total: usize, episode: u64) -> Option<u64> {
        self.round_length(total).map(|len| episode / len)
    }
}

/// The built-in presets: name and TOML text (partial configurations laid over the
/// environment's defaults; each file says why it chose what the thesis leaves open).
pub const PRESETS: [(&str, &str); 3] = [
    ("thesis-nav2d", include_str!("../presets/thesis-nav2d.toml")),
    (
        "thesis-minigolf",
        include_str!("../presets/thesis-minigolf.toml"),
    ),
    (
        "thesis-cartpole",
        include_str!("../presets/thesis-cartpole.toml"),
    ),
];

/// Lays `over` onto `base`, table by table: how a preset, then a config file, refine the
/// environment's defaults.
fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// A configuration file a user wrote: its table, and its text to find a field's line in.
#[derive(Debug, Clone)]
pub struct ConfigFile {
    /// Where it was read from.
    pub path: PathBuf,
    text: String,
    table: toml::Table,
}

impl ConfigFile {
    /// Reads and parses `path`: an error names the file (and the line of a TOML error).
    pub fn read(path: &Path) -> Result<ConfigFile> {
        let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
        // A TOML error is a configuration error too (exit code 2), named by file and line.
        let table = toml::from_str(&text).map_err(|e: toml::de::Error| {
            let line = e.span().map_or(0, |s| {
                text[..s.start.min(text.len())].lines().count().max(1)
            });
            Error::config(
                path.display().to_string(),
                format!("line {line}: {}", e.message()),
            )
        })?;
        Ok(ConfigFile {
            path: path.to_path_buf(),
            text,
            table,
        })
    }

    /// The environment the file names, if it names one.
    pub fn env(&self) -> Result<Option<EnvKind>> {
        match self.table.get("env") {
            None => Ok(None),
            Some(v) => v
                .as_str()
                .ok_or_else(|| self.locate(Error::config("env", "must be a string")))?
                .parse::<EnvKind>()
                .map(Some)
                .map_err(|e| self.locate(e)),
        }
    }

    /// The line that sets the dotted `field` (`npg.batch_size`: the key `batch_size` under
    /// `[npg]`), if the file sets it.
    pub fn line_of(&self, field: &str) -> Option<usize> {
        let (section, key) = field.rsplit_once('.').unwrap_or(("", field));
        let mut current = String::new();
        for (n, line) in self.text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if let Some(header) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                current = header.trim().to_string();
            } else if current == section
                && line
                    .split_once('=')
                    .is_some_and(|(k, _)| k.trim().trim_matches('"') == key)
            {
                return Some(n + 1);
            }
        }
        None
    }

    /// A config error about a field this file sets, with the file and the line added.
    pub fn locate(&self, error: Error) -> Error {
        match error {
            Error::Config { field, message } => match self.line_of(&field) {
                Some(line) => {
                    let message = message.replace(&format!(" (in {})", self.path.display()), "");
                    let at = format!("{}, line {line}", self.path.display());
                    Error::config(field, format!("{message} (set in {at})"))
                }
                None => Error::Config { field, message },
            },
            other => other,
        }
    }
}

/// The configuration of preset `name`: its TOML laid over the defaults of its environment.
pub fn preset_config(name: &str) -> Result<Config> {
    let over: toml::Table = toml::from_str(preset(name)?)
        .map_err(|e| Error::config(format!("preset {name}"), e.to_string()))?;
    let env: EnvKind = over
        .get("env")
        .and_then(|v| v.as_str())
        .ok_or_else(|| Error::config(format!("preset {name}"), "names no env"))?
        .parse()?;
    let config = Config::for_env(env).layered(over, &format!("preset {name}"))?;
    config.validate()?;
    Ok(config)
}

/// The TOML text of preset `name`, or an error listing the presets.
pub fn preset(name: &str) -> Result<&'static str> {
    PRESETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, text)| *text)
        .ok_or_else(|| {
            let names: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
            Error::config(
                "--preset",
                format!("must be one of {}, got `{name}`", names.join(", ")),
            )
        })
}

/// Everything a run of the method needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The task family.
    pub env: EnvKind,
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

/// What the environments' defaults differ in (the thesis's settings per environment, §5).
struct EnvDefaults {
    h_max: f64,
    n_trees: usize,
    min_split: f64,
    init: InitDist,
    fixed_alphas: Vec<f64>,
    decreasing_alpha: f64,
    drop: f64,
}

impl EnvDefaults {
    fn of(env: EnvKind) -> Self {
        let normal = InitDist::Normal {
            mean: 0.0,
            std: 0.1,
        };
        match env {
            EnvKind::Nav2d => EnvDefaults {
                h_max: 8.0,
                n_trees: 50,
                min_split: 0.01,
                init: normal,
                fixed_alphas: vec![1.0, 2.0, 5.0, 8.0],
                decreasing_alpha: 8.0,
                drop: 0.5,
            },
            EnvKind::Minigolf => EnvDefaults {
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
            EnvKind::Cartpole => EnvDefaults {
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

/// Whether λ, the weight of min(Q₁, Q₂), is in (0.5, 1] (thesis §4.4.2: λ > 0.5; λ = 1 is
/// clipped double Q-learning).
pub fn lambda_in_range(lambda: f64) -> bool {
    lambda > 0.5 && lambda <= 1.0
}

impl PolicyConfig {
    /// Checks σ and the initial-θ distribution for `env`.
    pub fn validate(&self, env: EnvKind) -> Result<()> {
        check::positive("policy.sigma", self.sigma)?;
        match &self.init {
            InitDist::Normal { mean, std } => {
                if !mean.is_finite() {
                    return Err(Error::config(
                        "policy.init.mean",
                        format!("must be finite, got {mean}"),
                    ));
                }
                check::non_negative("policy.init.std", *std)
            }
            InitDist::Uniform { low, high } => {
                let n = crate::task::n_params(env);
                if low.len() != n || high.len() != n {
                    return Err(Error::config(
                        "policy.init",
                        format!(
                            "uniform bounds must have {n} components for {env}, got {} and {}",
                            low.len(),
                            high.len()
                        ),
                    ));
                }
                match (0..n)
                    .find(|&i| !(low[i].is_finite() && high[i].is_finite() && low[i] <= high[i]))
                {
                    Some(i) => Err(Error::config(
                        "policy.init",
                        format!(
                            "need finite low[{i}] <= high[{i}], got {} and {}",
                            low[i], high[i]
                        ),
                    )),
                    None => Ok(()),
                }
            }
        }
    }
}

impl NpgConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        check::at_least("npg.batch_size", self.batch_size, 1)?;
        check::non_negative("npg.damping", self.damping)?;
        check::non_negative("npg.guard", self.guard)?;
        check::at_least("npg.cg_iterations", self.cg_iterations, 1)
    }
}

impl MetaConfig {
    /// Checks the step-size range.
    pub fn validate(&self) -> Result<()> {
        for &h in &self.importance_steps {
            check::positive("meta.importance_steps", h)?;
        }
        check::non_negative("meta.h_min", self.h_min)?;
        if !(self.h_max.is_finite() && self.h_max > self.h_min) {
            return Err(Error::config(
                "meta.h_max",
                format!(
                    "must be finite and > meta.h_min = {}, got {}",
                    self.h_min, self.h_max
                ),
            ));
        }
        Ok(())
    }
}

impl DataConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        check::at_least("data.meta_episodes", self.meta_episodes, 1)?;
        check::at_least("data.meta_horizon", self.meta_horizon, 1)
    }
}

impl FqiConfig {
    /// Checks every field's range: the one check of FQI's settings, made by
    /// [`Config::validate`] and again by `FqiModel::fit`.
    pub fn validate(&self) -> Result<()> {
        check::at_least("fqi.iterations", self.iterations, 1)?;
        check::within(
            "fqi.lambda",
            self.lambda,
            lambda_in_range(self.lambda),
            "(0.5, 1]",
        )?;
        check::within(
            "fqi.gamma",
            self.gamma,
            self.gamma >= 0.0 && self.gamma < 1.0,
            "[0, 1)",
        )?;
        self.trees.validate("fqi.trees")
    }
}

impl EvalConfig {
    /// The HOOF-style rule's bounds an experiment tries.
    pub fn hoof_bounds(&self) -> Vec<f64> {
        if self.hoof_kl_bounds.is_empty() {
            vec![self.hoof_kl]
        } else {
            self.hoof_kl_bounds.clone()
        }
    }

    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        check::at_least("eval.contexts", self.contexts, 1)?;
        check::at_least("eval.meta_horizon", self.meta_horizon, 1)?;
        if let Some(a) = self
            .fixed_alphas
            .iter()
            .find(|a| !(a.is_finite() && **a >= 0.0))
        {
            return Err(Error::config(
                "eval.fixed_alphas",
                format!("every α must be finite and >= 0, got {a}"),
            ));
        }
        check::positive("eval.decreasing_alpha", self.decreasing_alpha)?;
        check::at_least("eval.score_batch", self.score_batch, 1)?;
        check::at_least("eval.candidates", self.candidates, 2)?;
        check::positive("eval.hoof_kl", self.hoof_kl)?;
        for (field, grid) in [
            ("eval.hoof_kl_bounds", &self.hoof_kl_bounds),
            ("eval.trust_region_deltas", &self.trust_region_deltas),
        ] {
            for &v in grid {
                check::positive(field, v)?;
            }
        }
        check::positive("eval.drop", self.drop)
    }
}

impl RunSettings {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        if !(1..=MAX_SAMPLERS as usize).contains(&self.samplers) {
            return Err(Error::config(
                "run.samplers",
                format!("must be in [1, {MAX_SAMPLERS}], got {}", self.samplers),
            ));
        }
        check::at_least("run.refit_every", self.refit_every, 1)?;
        if self.refit_max_tuples != 0 && self.refit_max_tuples < 1000 {
            return Err(Error::config(
                "run.refit_max_tuples",
                format!(
                    "must be 0 (no bound) or at least 1000, got {}",
                    self.refit_max_tuples
                ),
            ));
        }
        check::positive("run.ack_timeout_s", self.ack_timeout_s)?;
        if let Explore::EpsilonGreedy(e) = self.explore {
            check::within(
                "run.explore",
                e,
                (0.0..=1.0).contains(&e),
                "[0, 1] (epsilon)",
            )?;
        }
        Ok(())
    }
}

/// Samplers a run admits at most (the launcher's own and attached ones together); the IPC
/// services are made with room for this many.
pub const MAX_SAMPLERS: u32 = 64;

impl Config {
    /// Defaults for `env`, following the thesis where it states a value (h range, trees, min
    /// split, initial θ) and the method notes or our measurements where it does not (σ ≈ 1, γ̃ = 0.9).
    pub fn for_env(env: EnvKind) -> Self {
        let d = EnvDefaults::of(env);
        Config {
            env,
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
            },
            run: RunSettings::default(),
        }
    }

    /// The task of this configuration: its environment with the policy that fits it.
    pub fn task(&self) -> Task {
        Task::of_kind(self.env, &self.env_params, self.policy.sigma)
    }

    /// Names of the meta-state features of `kind` for this configuration's task (without
    /// the importance-sampling features).
    pub fn meta_state_names(&self, kind: MetaStateKind) -> Vec<String> {
        let task = self.task();
        kind.feature_names(task.policy.n_params(), task.env.context_space().dim())
    }

    /// Names of every feature of the configured meta state x: those of its kind, then the
    /// importance-sampling features of `meta.importance_steps`.
    pub fn meta_state_features(&self) -> Vec<String> {
        let mut names = self.meta_state_names(self.meta.meta_state);
        for h in &self.meta.importance_steps {
            names.push(format!("is_gain({h})"));
            names.push(format!("is_kl({h})"));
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
        let env = self.env;
        let mut table = toml::Table::try_from(self).expect("a config serializes");
        merge_tables(&mut table, over);
        table.insert("env".into(), toml::Value::String(env.name().into()));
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

    /// Checks every section; the error names the first field out of range.
    pub fn validate(&self) -> Result<()> {
        self.env_params.validate()?;
        self.policy.validate(self.env)?;
        self.npg.validate()?;
        self.meta.validate()?;
        self.data.validate()?;
        self.fqi.validate()?;
        self.eval.validate()?;
        if let Some(o) = &self.eval.optimum {
            o.validate(crate::task::n_params(self.env))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn field_of(c: &Config) -> String {
        match c.validate() {
            Err(Error::Config { field, .. }) => field,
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
        let expect = [
            ("thesis-nav2d", EnvKind::Nav2d, 8.0, 50, 0.01),
            ("thesis-minigolf", EnvKind::Minigolf, 1.0, 50, 0.01),
            ("thesis-cartpole", EnvKind::Cartpole, 10.0, 150, 0.025),
        ];
        assert_eq!(PRESETS.len(), expect.len());
        for (name, env, h_max, trees, split) in expect {
            let c = preset_config(name).unwrap();
            assert_eq!(c.env, env, "{name}");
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
            assert_eq!(k.dim(2, 1), k.build(&t, &g, &c).len());
            assert_eq!(k.feature_names(2, 1).len(), k.dim(2, 1));
            assert_eq!(k.name().parse::<MetaStateKind>().unwrap(), k);
        }
    }
}
