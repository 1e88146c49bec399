//! The method's sections of the configuration: the policy, NPG, the meta-MDP, the data,
//! FQI, the evaluation and the optimum search, each with its validation. (One file past 600
//! lines on purpose: each section's fields and their checks stand side by side, and the
//! cross-section checks are in `Config::check`.)

use crate::check;
use crate::policy::InitDist;
use crate::trees::ExtraTreesParams;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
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
    /// Features whose meaning does not depend on the task: what the current batch says of
    /// a ladder of KL budgets along the natural direction (their importance-sampled gains in
    /// units of the batch's spread of returns and how far their exact KL departs from the
    /// budget), the direction's normalised slope and signal-to-noise, the last step's
    /// realised gain, KL and realised-to-predicted ratio, and the meta-step's share of the
    /// evaluation's horizon ([`crate::npg::task_free`]). No θ, ∇J or c: the same features,
    /// in the same units, on every task, so that tuples of many tasks pool and one model
    /// serves a task it never saw.
    TaskFree,
}

impl MetaStateKind {
    /// All kinds, in a fixed order.
    pub const ALL: [MetaStateKind; 4] = [
        MetaStateKind::ThetaGradContext,
        MetaStateKind::ThetaGrad,
        MetaStateKind::ThetaContext,
        MetaStateKind::TaskFree,
    ];

    /// The name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            MetaStateKind::ThetaGradContext => "theta-grad-context",
            MetaStateKind::ThetaGrad => "theta-grad",
            MetaStateKind::ThetaContext => "theta-context",
            MetaStateKind::TaskFree => "task-free",
        }
    }

    /// Whether θ is part of x: every kind but the task-free one.
    pub fn has_theta(self) -> bool {
        !matches!(self, MetaStateKind::TaskFree)
    }

    /// Whether the gradient is part of x.
    pub fn has_grad(self) -> bool {
        matches!(
            self,
            MetaStateKind::ThetaGradContext | MetaStateKind::ThetaGrad
        )
    }

    /// Whether the context is part of x.
    pub fn has_context(self) -> bool {
        matches!(
            self,
            MetaStateKind::ThetaGradContext | MetaStateKind::ThetaContext
        )
    }

    /// Dimension of x for `n_params` policy parameters and a context of `context_dim`:
    /// the task-free kind's does not depend on either.
    pub fn dim(self, n_params: usize, context_dim: usize) -> usize {
        self.feature_names(n_params, context_dim).len()
    }

    /// Builds x = ⟨θ, ∇J, c⟩ (or its selected parts), in that order; empty for the
    /// task-free kind, whose features the meta-episode computes from its batch
    /// ([`crate::npg::MetaEpisode::meta_state`]).
    pub fn build(self, theta: &[f64], grad: &[f64], context: &[f64]) -> Vec<f64> {
        let mut x = Vec::with_capacity(theta.len() * 2 + context.len());
        if self.has_theta() {
            x.extend_from_slice(theta);
        }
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
        if self == MetaStateKind::TaskFree {
            return crate::npg::task_free::feature_names();
        }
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
                        "must be one of theta-grad-context, theta-grad, theta-context, task-free, got `{s}`"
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
    /// The learned rule's meta action in trust-region units: a KL bound δ in [low, high],
    /// stepped as h = sqrt(2δ / dᵀF d) along the unit natural direction d (at most
    /// `eval.baseline_h_max`), as the trust region steps. The same δ then means the same
    /// change of policy in every state and at every σ, where a step length's effect grows
    /// with the Fisher matrix. `importance_steps` are then KL bounds too. None (the thesis):
    /// the meta action is the step length h in [`h_min`, `h_max`].
    ///
    /// [`h_min`]: MetaConfig::h_min
    /// [`h_max`]: MetaConfig::h_max
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kl_action: Option<KlAction>,
    /// The learned rule's meta action as a multiple m of TRPO's line-search step: the
    /// meta-episode steps m·h_ls, where h_ls is the step the line search of the KL bound
    /// `delta` accepts on the current batch (0 where it accepts none), at most
    /// `eval.baseline_h_max`. m = 1 is that line search, so the trees learn where to depart
    /// from it (longer at the start, shorter on a poor batch) rather than a step length whose
    /// good value moves with θ. `importance_steps` are then multiples too. None (the thesis):
    /// the step length. Exclusive with `kl_action`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub line_search_scale: Option<LineSearchScale>,
    /// The meta state also carries how far the learning has come, from what the batch at θ
    /// already gives: Ĵ(θ), the first-order gain of a unit step ∇Jᵀd and the curvature
    /// dᵀ(F + δI)d along the unit natural direction d (a step h changes the policy by a KL
    /// of about h²·dᵀ(F + δI)d/2). θ and c determine them too, but only through a function
    /// the trees would have to learn from the tuples; false (the thesis): not carried.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub progress_features: bool,
    /// The meta state also carries t, the index of the meta-step about to be made (1 at θ₀),
    /// last: the meta-MDP of a finite evaluation is not stationary, and the best step-size
    /// schedule in hindsight falls with t where θ, ∇J and c tell t only through how far the
    /// learning has come. Past the training meta-horizon the trees read t as its last value.
    /// A rule that reads it keeps the meta-episode's clock: a training loop that asks it for
    /// h says which update it is at. False (the thesis): not carried.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub meta_step_feature: bool,
    /// The meta reward in units of the batch's spread of returns: L = (Ĵ(θ′) − Ĵ(θ)) / s(θ),
    /// s the standard deviation of the returns of the batch at θ, so that the rewards of
    /// tasks whose returns differ in scale (or by a constant) are pooled in one unit. The
    /// tuple's `j_next` stays Ĵ(θ′). False (the thesis): L = Ĵ(θ′) − Ĵ(θ).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub normalized_reward: bool,
}

/// The range of the learned rule's meta action in trust-region units (`meta.kl_action`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KlAction {
    /// Smallest KL bound δ.
    pub low: f64,
    /// Largest KL bound δ.
    pub high: f64,
    /// Step each bound as TRPO's line search does — from its trust-region step, shrunk by
    /// 0.8 up to ten times until the importance-sampled gain on the batch is positive and
    /// the exact KL at most δ, else no step — so the learned rule chooses the line search's
    /// δ at every meta-step. False: the trust-region step itself.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub line_search: bool,
    /// The meta action is log₁₀ δ, in [log₁₀ `low`, log₁₀ `high`]: KL budgets a decade
    /// apart are as far apart for the trees wherever they lie, as budgets that mean the same
    /// on every task span several decades (the task-free rule's unit). False: δ itself.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub log: bool,
}

impl KlAction {
    /// The KL bound δ of the meta action `action`.
    pub fn delta(&self, action: f64) -> f64 {
        if self.log {
            10f64.powf(action)
        } else {
            action
        }
    }

    /// The range of the meta action: [`low`, `high`], or their log₁₀ under `log`.
    ///
    /// [`low`]: KlAction::low
    /// [`high`]: KlAction::high
    pub fn range(&self) -> (f64, f64) {
        if self.log {
            (self.low.log10(), self.high.log10())
        } else {
            (self.low, self.high)
        }
    }
}

/// The range of the learned rule's meta action as multiples of TRPO's line-search step
/// (`meta.line_search_scale`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LineSearchScale {
    /// The KL bound δ of the line search whose accepted step is the unit.
    pub delta: f64,
    /// Smallest multiple m.
    pub low: f64,
    /// Largest multiple m.
    pub high: f64,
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
    /// The KL bounds δ an experiment tries for TRPO's backtracking line search `ls(δ)`;
    /// empty: no line-search rows.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub line_search_deltas: Vec<f64>,
    /// The KL targets an experiment tries for the KL-adaptive step `kl-adaptive(target)`;
    /// empty: no such rows.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub kl_targets: Vec<f64>,
    /// The largest step the baselines that set h themselves may take (trust region, line
    /// search, KL-adaptive, HOOF's candidates): baselines are not bound to the learned rule's
    /// meta-action range, so that a baseline that wants longer steps shows it. None: h_max.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub baseline_h_max: Option<f64>,
    /// Contexts outside the training box, a third split every method is also scored on
    /// (choices are still made on validation); none: no such split.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shift: Option<ShiftConfig>,
    /// The search for the best step-size schedule in hindsight on every test context (a
    /// ceiling row, the `hindsight` module); none: no such row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hindsight: Option<HindsightConfig>,
    /// An experiment also fits the learned rule (the residual target, on the run's whole
    /// meta state) on the tuples of both of a seed's runs, its own and the exploration
    /// ablation's: twice the data for the price of one more fit, as generation already made
    /// them. A candidate of the learned family like the others (`…[data=both]`), which
    /// validation may choose; false: not fit.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fit_both_runs: bool,
}

/// The beam search for the best schedule in hindsight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HindsightConfig {
    /// Prefixes kept after each meta-step (beside every constant schedule).
    pub beam: usize,
    /// Candidate step sizes, evenly spaced over [h_min, the baselines' largest step].
    pub candidates: usize,
}

/// The box the `shift` split draws its contexts from, outside the training box.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShiftConfig {
    /// Lower corner; at most the training box's.
    pub low: Vec<f64>,
    /// Upper corner; at least the training box's.
    pub high: Vec<f64>,
    /// Number of shifted contexts.
    pub contexts: usize,
}

impl ShiftConfig {
    /// Checks the box against the training box `train`: the same dimension, containing it,
    /// and larger in some direction (else no context lies outside it).
    pub fn validate(&self, train: &crate::env::ContextSpace) -> Result<()> {
        check::at_least("eval.shift.contexts", self.contexts, 1)?;
        let n = train.dim();
        if self.low.len() != n || self.high.len() != n {
            return Err(Error::config(
                "eval.shift",
                format!(
                    "low and high must have {n} components (the context's), got {} and {}",
                    self.low.len(),
                    self.high.len()
                ),
            ));
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let contains = (0..n).all(|i| self.low[i] <= train.low[i] && self.high[i] >= train.high[i]);
        if !finite(&self.low) || !finite(&self.high) || !contains {
            return Err(Error::config(
                "eval.shift",
                format!(
                    "the box must be finite and contain the training box {:?}..{:?}, got {:?}..{:?}",
                    train.low, train.high, self.low, self.high
                ),
            ));
        }
        if (0..n).all(|i| self.low[i] == train.low[i] && self.high[i] == train.high[i]) {
            return Err(Error::config(
                "eval.shift",
                "the box must reach past the training box somewhere, else no context is shifted",
            ));
        }
        Ok(())
    }
}

/// The search for the best linear policy of a context (the `optimum` module): a grid over
/// θ refined in rounds around its best point, or, where θ has too many components for a
/// grid, the cross-entropy method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimumConfig {
    /// `grid` (the default) or `cem`.
    #[serde(default, skip_serializing_if = "OptimumSearch::is_grid")]
    pub search: OptimumSearch,
    /// Lower corner of the first round's box, one value per policy parameter.
    pub low: Vec<f64>,
    /// Upper corner of the first round's box.
    pub high: Vec<f64>,
    /// Grid points per parameter in each round; for `cem`, the population of each round.
    pub points: usize,
    /// Trajectories that score each grid point.
    pub batch: usize,
    /// Rounds; each searches a box of four grid steps around the best point so far (for
    /// `cem`: each draws from the Gaussian fit to the last round's best eighth).
    pub rounds: usize,
    /// Fresh trajectories that score the winner (its J is what is reported).
    pub score_batch: usize,
}

/// How the best linear policy is searched for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimumSearch {
    /// A grid over the box, refined in rounds (`points`^|θ| points a round).
    #[default]
    Grid,
    /// The cross-entropy method: `points` draws a round from a Gaussian, first spanning the
    /// box, then fit to the best eighth of each round.
    Cem,
}

impl OptimumSearch {
    fn is_grid(&self) -> bool {
        *self == OptimumSearch::Grid
    }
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
        if self.search == OptimumSearch::Cem {
            check::at_least("eval.optimum.points", self.points, 16)?;
        } else if (self.points as f64).powi(n_params as i32) > 1e5 {
            return Err(Error::config(
                "eval.optimum.points",
                format!(
                    "{}^{n_params} grid points are too many (at most 100 000; search = \"cem\" scales to more parameters)",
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
pub(super) mod defaults {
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

/// Whether λ, the weight of min(Q₁, Q₂), is in (0.5, 1] (thesis §4.4.2: λ > 0.5; λ = 1 is
/// clipped double Q-learning).
pub fn lambda_in_range(lambda: f64) -> bool {
    lambda > 0.5 && lambda <= 1.0
}

impl PolicyConfig {
    /// Checks σ and the initial-θ distribution for `env`, whose policy has `n` parameters.
    pub fn validate(&self, env: &str, n: usize) -> Result<()> {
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
    /// Checks the step-size range, the meta action's unit and the meta state's features.
    pub fn validate(&self) -> Result<()> {
        for &h in &self.importance_steps {
            check::positive("meta.importance_steps", h)?;
        }
        check::range_above_zero("meta.h_min", self.h_min, "meta.h_max", self.h_max)?;
        if let Some(kl) = &self.kl_action {
            check::range_above_zero("meta.kl_action.low", kl.low, "meta.kl_action.high", kl.high)?;
            if kl.log && kl.low <= 0.0 {
                return Err(Error::config(
                    "meta.kl_action.low",
                    format!("must be above 0 with meta.kl_action.log (its log₁₀ is the meta action), got {}", kl.low),
                ));
            }
        }
        if self.meta_state == MetaStateKind::TaskFree && self.progress_features {
            return Err(Error::config(
                "meta.progress_features",
                "is in the task's units (Ĵ, ∇Jᵀd, dᵀFd); the task-free meta state carries them normalised: leave it false",
            ));
        }
        if let Some(scale) = &self.line_search_scale {
            check::positive("meta.line_search_scale.delta", scale.delta)?;
            check::range_above_zero(
                "meta.line_search_scale.low",
                scale.low,
                "meta.line_search_scale.high",
                scale.high,
            )?;
            if self.kl_action.is_some() {
                return Err(Error::config(
                    "meta.line_search_scale",
                    "is exclusive with meta.kl_action: the meta action has one unit",
                ));
            }
        }
        Ok(())
    }

    /// The range of the learned rule's meta action: what its exploration draws from and its
    /// greedy choice maximizes over. [`h_min`, `h_max`] in step lengths, or the KL bounds
    /// of `kl_action`, or the multiples of `line_search_scale`.
    ///
    /// [`h_min`]: MetaConfig::h_min
    /// [`h_max`]: MetaConfig::h_max
    pub fn action_range(&self) -> (f64, f64) {
        match (&self.kl_action, &self.line_search_scale) {
            (Some(kl), _) => kl.range(),
            (None, Some(scale)) => (scale.low, scale.high),
            (None, None) => (self.h_min, self.h_max),
        }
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
    /// [`Config::check`] and again by `FqiModel::fit`, which takes the section alone.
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
    /// The largest step of the baselines that set h themselves, given the learned rule's
    /// `h_max`: `baseline_h_max`, else `h_max`.
    pub fn baseline_h_max(&self, h_max: f64) -> f64 {
        self.baseline_h_max.unwrap_or(h_max)
    }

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
        if let Some(h) = self.baseline_h_max {
            check::positive("eval.baseline_h_max", h)?;
        }
        if let Some(hs) = &self.hindsight {
            check::at_least("eval.hindsight.beam", hs.beam, 1)?;
            check::at_least("eval.hindsight.candidates", hs.candidates, 2)?;
        }
        for (field, grid) in [
            ("eval.hoof_kl_bounds", &self.hoof_kl_bounds),
            ("eval.trust_region_deltas", &self.trust_region_deltas),
            ("eval.line_search_deltas", &self.line_search_deltas),
            ("eval.kl_targets", &self.kl_targets),
        ] {
            for &v in grid {
                check::positive(field, v)?;
            }
        }
        check::positive("eval.drop", self.drop)
    }
}
