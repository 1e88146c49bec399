//! The task-free meta state (`meta.meta_state = "task-free"`): what the batch at θ says of
//! the next step, in units that mean the same on every task.
//!
//! The thesis's x = ⟨θ, ∇J, c⟩ has the task's policy dimension, context dimension and reward
//! units, so a model of one task cannot read another's. These features are instead:
//!
//! - for each KL budget δ of a fixed ladder ([`KL_LADDER`]), the trust-region step h(δ) along
//!   the natural direction d and what the current batch says of it: the importance-sampled
//!   gain Ĵ_IS(θ + h(δ)·d) − Ĵ(θ) in units of the batch's spread of returns s (the standard
//!   deviation of its returns), and the ratio of the step's exact KL to δ (1 where the
//!   Fisher matrix's quadratic model of the KL holds);
//! - the natural direction's first-order gain per unit √KL, ∇Jᵀd·√(2 / dᵀ(F + δI)d) / s;
//! - the gradient's signal-to-noise: the t-statistic of the trajectories' own derivatives
//!   along d;
//! - the last step's realised gain in units of its batch's spread, its exact KL, and the
//!   ratio of its realised to its predicted (importance-sampled) gain — the trust-region
//!   ratio by which classical optimizers resize their radius; zeros before the first step;
//! - the meta-step's share of the evaluation's horizon, t / `eval.meta_horizon`.
//!
//! Scaling every reward by a > 0 or adding a constant to every reward of a fixed-length
//! task leaves each feature as it is (up to rounding), and so do parameters the policy does
//! not use (a zero-padded observation), since a KL budget and the natural direction do not
//! depend on how θ is parameterised; `method/tests/task_free.rs` checks each of these.

use super::meta_episode::MetaEpisode;

/// The KL budgets the features read the batch at: half a decade apart, from a step that
/// hardly changes the policy to one that changes it as far as importance weights still
/// inform.
pub const KL_LADDER: [f64; 7] = [1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0];

/// A feature's bound: a ratio or t-statistic past it says no more than the bound does, and
/// the trees are spared values no tuple of another task will have.
const CLIP: f64 = 1e3;

/// The names of the task-free features, in their order.
pub fn feature_names() -> Vec<String> {
    let mut names: Vec<String> = KL_LADDER.iter().map(|d| format!("tf_gain({d})")).collect();
    names.extend(KL_LADDER.iter().map(|d| format!("tf_kl_ratio({d})")));
    names.extend(
        [
            "tf_slope",
            "tf_snr",
            "tf_last_gain",
            "tf_last_kl",
            "tf_last_ratio",
            "tf_progress",
        ]
        .map(String::from),
    );
    names
}

/// What the last step did, for the next meta state: its realised and its predicted gain,
/// each in units of the spread of the batch that chose it, and its exact KL.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// (Ĵ(θ′) − Ĵ(θ)) / s(θ).
    pub realised: f64,
    /// (Ĵ_IS(θ′) − Ĵ(θ)) / s(θ) on the batch at θ.
    pub predicted: f64,
    /// The exact KL(π_θ ‖ π_θ′) on the batch's states.
    pub kl: f64,
}

impl StepOutcome {
    /// Realised over predicted gain, within ±[`CLIP`]; 0 where nothing was predicted.
    fn ratio(&self) -> f64 {
        if self.predicted.abs() < 1e-12 {
            return 0.0;
        }
        clip(self.realised / self.predicted)
    }
}

fn clip(v: f64) -> f64 {
    if v.is_finite() {
        v.clamp(-CLIP, CLIP)
    } else {
        0.0
    }
}

impl MetaEpisode<'_> {
    /// The task-free features at the current θ (see the module's documentation).
    pub(super) fn task_free_features(&self) -> Vec<f64> {
        let s = self.return_spread();
        let mut gains = Vec::with_capacity(KL_LADDER.len());
        let mut ratios = Vec::with_capacity(KL_LADDER.len());
        for &delta in &KL_LADDER {
            let (gain, ratio) = self.ladder_rung(delta, s);
            gains.push(gain);
            ratios.push(ratio);
        }
        let mut x = gains;
        x.extend(ratios);
        x.push(self.unit_kl_slope(s));
        x.push(clip(self.directional_t_statistic()));
        let last = self.last_outcome();
        x.push(last.map_or(0.0, |o| clip(o.realised)));
        x.push(last.map_or(0.0, |o| clip(o.kl)));
        x.push(last.map_or(0.0, |o| o.ratio()));
        x.push(self.horizon_share());
        x
    }

    /// The gain and the KL ratio of the trust-region step of `delta`: zeros where no step
    /// is taken (the guard, or a flat Fisher matrix), no gain at a large ratio where the
    /// estimate broke (a step so long that every weight underflows).
    fn ladder_rung(&self, delta: f64, s: f64) -> (f64, f64) {
        let Some(h) = self.trust_region_step(delta) else {
            return (0.0, 0.0);
        };
        let gain = self
            .importance_estimate(h)
            .ok()
            .map(|e| (e.j - self.estimate().j) / s)
            .filter(|g| g.is_finite());
        let kl = self.exact_kl(h).ok().filter(|k| k.is_finite());
        match (gain, kl) {
            (Some(g), Some(k)) => (clip(g), clip(k / delta)),
            _ => (0.0, CLIP),
        }
    }

    /// ∇Jᵀd·√(2 / dᵀ(F + δI)d) / s: the first-order gain of the step whose KL is 1, in
    /// units of the spread; 0 where no step is taken.
    fn unit_kl_slope(&self, s: f64) -> f64 {
        match (self.direction_slope(), self.fisher_norm_sq()) {
            (Some(slope), Some(q)) if q > 0.0 => clip(slope * (2.0 / q).sqrt() / s),
            _ => 0.0,
        }
    }

    /// The meta-step about to be made as a share of the evaluation's horizon.
    fn horizon_share(&self) -> f64 {
        (self.steps_made() + 1) as f64 / self.config.eval.meta_horizon.max(1) as f64
    }
}
