//! A meta-episode: NPG on one task, one meta-step per call of [`MetaEpisode::step`], with
//! its meta state and the step sizes tried at the current θ.

use super::batch::{Batch, BatchEstimate, ImportanceEstimate};
use super::direction::{natural_direction, Direction};
use super::rollout::sample_mean_return;
use super::task_free::StepOutcome;
use crate::config::{MetaStateKind, ValidConfig};
use crate::rng::Rng;
use crate::task::Task;
use crate::tuple::{MetaTuple, Provenance};
use crate::{Error, Result};
use std::cell::{OnceCell, RefCell};

/// What one meta-step produced: the meta transition and the returns around it.
#[derive(Debug, Clone, PartialEq)]
pub struct MetaStep {
    /// Meta state before the step (empty from [`MetaEpisode::advance`]).
    pub x: Vec<f64>,
    /// The step size chosen: the step length along the unit natural direction.
    pub h: f64,
    /// The meta action that chose it, what the tuple records: h itself, or the KL bound the
    /// learned rule chose under `meta.kl_action` ([`MetaEpisode::step_length`]).
    pub action: f64,
    /// Meta state after the step (empty from [`MetaEpisode::advance`]).
    pub x_next: Vec<f64>,
    /// Meta reward L = Ĵ(θ′) − Ĵ(θ); under `meta.normalized_reward`, that over the spread of
    /// the batch at θ ([`Batch::return_spread`]).
    pub reward: f64,
    /// Ĵ(θ).
    pub j: f64,
    /// Ĵ(θ′).
    pub j_next: f64,
    /// The guard held the step back (θ′ = θ).
    pub guarded: bool,
    /// What the step did to the policy: its exact KL and its length.
    pub effect: StepEffect,
}

/// What one step did to the policy, measured on the batch that chose it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepEffect {
    /// The exact KL(π_θ ‖ π_θ′), averaged over the states of the batch drawn at θ
    /// ([`Batch::mean_kl`]).
    pub kl: f64,
    /// ‖θ′ − θ‖: h for the unit natural direction, 0 when the guard held the step back.
    pub step_norm: f64,
}

impl MetaStep {
    /// The meta-tuple (x, h, x′, L) this step makes, with where it came from; its h is the
    /// meta action.
    pub fn into_tuple(self, provenance: Provenance) -> MetaTuple {
        MetaTuple {
            x: self.x,
            h: self.action,
            x_next: self.x_next,
            reward: self.reward,
            j_next: self.j_next,
            guarded: self.guarded,
            provenance,
        }
    }
}

/// A meta-episode: NPG on one task, one meta-step per call of [`MetaEpisode::step`].
pub struct MetaEpisode<'c> {
    pub(super) config: &'c ValidConfig,
    task: Task,
    context: Vec<f64>,
    theta: Vec<f64>,
    estimate: BatchEstimate,
    direction: Direction,
    batch: Batch,
    rng: Rng,
    guarded_steps: usize,
    extra_trajectories: u64,
    /// The step size and effect of the last step made: the memory a rule may keep across
    /// meta-steps (a KL-adaptive step) lives here, with the meta-episode, so that one rule
    /// serves many meta-episodes at once.
    previous: Option<(f64, StepEffect)>,
    /// Meta-steps made so far: the meta state's t (`meta.meta_step_feature`) is one more.
    steps_made: usize,
    /// What the last step did in the units of its batch, for the task-free meta state
    /// (`None` before the first step, and in every other meta state).
    last_outcome: Option<StepOutcome>,
    /// The meta state at the current θ, built the first time it is asked for: its
    /// importance-sampling features cost a pass over the batch per step size, and many
    /// callers (a rule, then the step's x, then the next step's) ask for the same one.
    meta_state: OnceCell<Vec<f64>>,
    /// The importance-sampling estimates and exact KLs tried at the current θ, by the bits
    /// of h: rules that share this meta-episode (an evaluation's, [`crate::pipeline`]) try
    /// the same step sizes on the same batch.
    tried: RefCell<Tried>,
}

/// What [`MetaEpisode::importance_estimate`] and [`MetaEpisode::exact_kl`] computed at the
/// current θ.
#[derive(Debug, Clone, Default)]
struct Tried {
    importance: Vec<(u64, ImportanceEstimate)>,
    kl: Vec<(u64, f64)>,
}

/// The value of `key` in `memo`, computed by `f` and kept the first time.
fn memoized<T: Copy>(memo: &mut Vec<(u64, T)>, key: u64, f: impl FnOnce() -> T) -> T {
    if let Some((_, v)) = memo.iter().find(|(k, _)| *k == key) {
        return *v;
    }
    let v = f();
    memo.push((key, v));
    v
}

impl<'c> MetaEpisode<'c> {
    /// Starts on the task of `context`: draws θ₀ from the configured distribution and
    /// samples the first batch, all from `rng`.
    pub fn start(config: &'c ValidConfig, context: Vec<f64>, rng: Rng) -> Result<Self> {
        Self::with_task(config, config.task(), context, rng)
    }

    /// As [`MetaEpisode::start`], on a task of the caller's (an environment of its own).
    pub fn with_task(
        config: &'c ValidConfig,
        task: Task,
        context: Vec<f64>,
        mut rng: Rng,
    ) -> Result<Self> {
        let theta = config.policy.init.sample(task.policy.n_params(), &mut rng);
        Self::at(config, task, context, theta, rng)
    }

    /// A meta-episode on `task` that starts at the caller's `theta` rather than at a draw of
    /// `policy.init`: a training loop of the user's own, at the θ it has reached, or two
    /// tasks compared from the same policy with the same random numbers; the first batch is
    /// drawn from `rng`.
    pub fn at(
        config: &'c ValidConfig,
        mut task: Task,
        context: Vec<f64>,
        theta: Vec<f64>,
        mut rng: Rng,
    ) -> Result<Self> {
        if theta.len() != task.policy.n_params() || theta.iter().any(|t| !t.is_finite()) {
            return Err(crate::Error::Shape(format!(
                "θ must have the policy's {} finite parameters, got {} values",
                task.policy.n_params(),
                theta.len()
            )));
        }
        let mut batch = Batch::default();
        batch.sample(&mut task, &context, &theta, config.npg.batch_size, &mut rng);
        let estimate = batch.estimate()?;
        let direction = natural_direction(
            &estimate,
            config.npg.damping,
            config.npg.guard,
            config.npg.cg_iterations,
        )?;
        Ok(MetaEpisode {
            config,
            task,
            context,
            theta,
            estimate,
            direction,
            batch,
            rng,
            guarded_steps: 0,
            extra_trajectories: 0,
            previous: None,
            steps_made: 0,
            last_outcome: None,
            meta_state: OnceCell::new(),
            tried: RefCell::default(),
        })
    }

    /// A copy of this meta-episode on `task` (a fresh task of the same kind): the same θ,
    /// batch, direction and random stream, so that both go on exactly alike. A search over
    /// step-size sequences in hindsight branches the meta-episode this way.
    pub fn fork(&self, task: Task) -> MetaEpisode<'c> {
        MetaEpisode {
            config: self.config,
            task,
            context: self.context.clone(),
            theta: self.theta.clone(),
            estimate: self.estimate.clone(),
            direction: self.direction.clone(),
            batch: self.batch.clone(),
            rng: self.rng.clone(),
            guarded_steps: self.guarded_steps,
            extra_trajectories: self.extra_trajectories,
            previous: self.previous,
            steps_made: self.steps_made,
            last_outcome: self.last_outcome,
            meta_state: self.meta_state.clone(),
            tried: self.tried.clone(),
        }
    }

    /// The current meta state x: ⟨θ, ∇J, c⟩ (or the configured parts), then, for each step
    /// size of `meta.importance_steps`, the importance-sampling gain and KL of that step,
    /// then the progress features and the meta-step t where the configuration asks for them.
    pub fn meta_state(&self) -> &[f64] {
        self.meta_state.get_or_init(|| self.build_meta_state())
    }

    fn build_meta_state(&self) -> Vec<f64> {
        let kind = self.config.meta.meta_state;
        let mut x = kind.build(&self.theta, &self.estimate.grad, &self.context);
        if kind == MetaStateKind::TaskFree {
            x.extend(self.task_free_features());
        }
        // In the learned rule's units: a step length, a KL bound (`meta.kl_action`) or a
        // multiple of the line search's step (`meta.line_search_scale`).
        for &a in &self.config.meta.importance_steps {
            let h = match (
                &self.config.meta.kl_action,
                &self.config.meta.line_search_scale,
            ) {
                (Some(_), _) => self.kl_step_length(a),
                // A feature reads what a step would do: where the search's estimates break,
                // it reads as no step rather than stopping the meta-episode.
                (None, Some(scale)) => self.scaled_line_search_step(a, scale.delta).unwrap_or(0.0),
                (None, None) => a,
            };
            x.extend(self.importance_features(h));
        }
        if self.config.meta.progress_features {
            x.extend(self.progress_features());
        }
        if self.config.meta.meta_step_feature {
            x.push(crate::config::meta_step_value(self.steps_made + 1));
        }
        x
    }

    /// `[Ĵ(θ), ∇Jᵀd, dᵀ(F + δI)d]` (`meta.progress_features`): how good θ is, and what the
    /// batch's first- and second-order view says a step along d gains and changes. Slope and
    /// curvature are zeros when the guard holds the step back, as no step is taken.
    fn progress_features(&self) -> [f64; 3] {
        let j = self.estimate.j;
        let Direction::Step(d) = &self.direction else {
            return [j, 0.0, 0.0];
        };
        let slope = self.estimate.grad.iter().zip(d).map(|(g, v)| g * v).sum();
        let curvature = self.fisher_norm_sq().unwrap_or(0.0);
        [j, slope, curvature]
    }

    /// ∇Jᵀd along the unit natural direction d; `None` when the guard holds the step back.
    pub fn direction_slope(&self) -> Option<f64> {
        let Direction::Step(d) = &self.direction else {
            return None;
        };
        Some(self.estimate.grad.iter().zip(d).map(|(g, v)| g * v).sum())
    }

    /// The t-statistic of the trajectories' own derivatives along the natural direction,
    /// mean / (standard deviation / √N): how far the batch's gradient stands above its noise,
    /// whatever the units of θ and of the rewards; 0 when the guard holds the step back.
    pub fn directional_t_statistic(&self) -> f64 {
        let Direction::Step(d) = &self.direction else {
            return 0.0;
        };
        let per = self.batch.directional_derivatives(d);
        let n = per.len() as f64;
        let mean = per.iter().sum::<f64>() / n;
        let var = per.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        if var > 0.0 {
            mean / (var / n).sqrt()
        } else {
            0.0
        }
    }

    /// The spread of the current batch's returns ([`Batch::return_spread`]).
    pub fn return_spread(&self) -> f64 {
        self.batch.return_spread()
    }

    /// What the last step did in the units of its batch (task-free meta state only).
    pub fn last_outcome(&self) -> Option<StepOutcome> {
        self.last_outcome
    }

    /// Meta-steps made so far.
    pub fn steps_made(&self) -> usize {
        self.steps_made
    }

    /// `[Ĵ_IS(θ + h·d) − Ĵ(θ), KL]` on the current batch: zeros when the guard holds the
    /// step back (no step is taken, so nothing changes); a non-finite estimate (a step so
    /// long that every weight underflows) reads as no gain at a large KL.
    fn importance_features(&self, h: f64) -> [f64; 2] {
        if self.guarded() {
            return [0.0, 0.0];
        }
        match self.importance_estimate(h) {
            Ok(e) if e.j.is_finite() && e.kl.is_finite() => [e.j - self.estimate.j, e.kl],
            _ => [0.0, f64::MAX.sqrt()],
        }
    }

    /// Current policy parameters θ.
    pub fn theta(&self) -> &[f64] {
        &self.theta
    }

    /// The task's context c.
    pub fn context(&self) -> &[f64] {
        &self.context
    }

    /// What the last batch estimated at θ.
    pub fn estimate(&self) -> &BatchEstimate {
        &self.estimate
    }

    /// How many steps the guard held back so far.
    pub fn guarded_steps(&self) -> usize {
        self.guarded_steps
    }

    /// Trajectories drawn beyond the training batches: the lookahead batches of
    /// [`MetaEpisode::lookahead`].
    pub fn extra_trajectories(&self) -> u64 {
        self.extra_trajectories
    }

    /// dᵀ(F + δI)d for the unit natural direction d of the next step, with the damping the
    /// direction was solved with: the second-order KL of a step h·d is h²·dᵀ(F + δI)d / 2.
    /// `None` when the guard holds the step back.
    pub fn fisher_norm_sq(&self) -> Option<f64> {
        let Direction::Step(d) = &self.direction else {
            return None;
        };
        let p = d.len();
        let f = &self.estimate.fisher;
        let quadratic: f64 = (0..p)
            .map(|i| {
                d[i] * f[i * p..(i + 1) * p]
                    .iter()
                    .zip(d)
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
            })
            .sum();
        Some(quadratic + self.config.npg.damping)
    }

    /// The step size and effect of the last meta-step made; `None` before the first.
    pub fn previous_step(&self) -> Option<(f64, StepEffect)> {
        self.previous
    }

    /// The exact KL(π_θ ‖ π_θ+h·d) on the current batch's states: what step `h` would do.
    pub fn exact_kl(&self, h: f64) -> Result<f64> {
        let theta = self.stepped(h)?;
        let kl = || {
            self.batch
                .mean_kl(self.task.policy.as_ref(), &self.theta, &theta)
        };
        Ok(memoized(&mut self.tried.borrow_mut().kl, h.to_bits(), kl))
    }

    /// Whether the zero-gradient guard holds the next step back (h has no effect).
    pub fn guarded(&self) -> bool {
        matches!(self.direction, Direction::Guarded { .. })
    }

    /// θ′ = θ + h·ĝ, or θ when the guard holds the step back; an error if not finite.
    fn stepped(&self, h: f64) -> Result<Vec<f64>> {
        if !h.is_finite() {
            return Err(Error::NonFinite { what: "step size" });
        }
        let theta_next: Vec<f64> = match &self.direction {
            Direction::Step(dir) => self.theta.iter().zip(dir).map(|(t, d)| t + h * d).collect(),
            Direction::Guarded { .. } => self.theta.clone(),
        };
        if theta_next.iter().any(|t| !t.is_finite()) {
            return Err(Error::NonFinite {
                what: "policy parameters",
            });
        }
        Ok(theta_next)
    }

    /// Ĵ(θ + h·ĝ) from a fresh batch of the training batch's size drawn from `rng`, without
    /// moving: what a lookahead oracle pays to try a step. Counted in
    /// [`MetaEpisode::extra_trajectories`].
    pub fn lookahead(&mut self, h: f64, rng: &mut Rng) -> Result<f64> {
        let theta = self.stepped(h)?;
        let n = self.config.npg.batch_size;
        self.extra_trajectories += n as u64;
        sample_mean_return(&mut self.task, &self.context, &theta, n, rng)
    }

    /// Ĵ(θ + h·ĝ) by importance sampling on the current training batch: no new samples.
    pub fn importance_estimate(&self, h: f64) -> Result<ImportanceEstimate> {
        let theta = self.stepped(h)?;
        let estimate = || {
            self.batch
                .importance(self.task.policy.as_ref(), &self.theta, &theta)
        };
        let mut tried = self.tried.borrow_mut();
        Ok(memoized(&mut tried.importance, h.to_bits(), estimate))
    }

    /// Ĵ(θ) from an independent batch of `n` trajectories drawn from `rng`: the score of
    /// the current policy, kept apart from the batch the gradient came from.
    pub fn score(&mut self, n: usize, rng: &mut Rng) -> Result<f64> {
        sample_mean_return(&mut self.task, &self.context, &self.theta, n, rng)
    }

    /// Ĵ(θ + h·ĝ) from an independent batch of `n` trajectories drawn from `rng`, without
    /// moving: bit for bit what [`MetaEpisode::advance`] by `h` then [`MetaEpisode::score`]
    /// give, as the score depends on θ′ alone (every trajectory resets the environment). A
    /// search that ranks steps before it takes them pays for the training batch at θ′ only
    /// for the steps it keeps.
    pub fn score_step(&mut self, h: f64, n: usize, rng: &mut Rng) -> Result<f64> {
        let theta = self.stepped(h)?;
        sample_mean_return(&mut self.task, &self.context, &theta, n, rng)
    }

    /// Applies step size `h`: θ′ = θ + h·ĝ (θ′ = θ when guarded), samples the batch at θ′ and
    /// returns the meta transition. On error (a non-finite estimate) the episode is left at θ
    /// and should be abandoned by the caller, which counts it.
    pub fn step(&mut self, h: f64) -> Result<MetaStep> {
        let x = self.meta_state().to_vec();
        let mut step = self.advance(h)?;
        step.x = x;
        step.x_next = self.meta_state().to_vec();
        Ok(step)
    }

    /// [`MetaEpisode::step`] without the meta states: `x` and `x_next` of the step are
    /// empty. What an evaluation makes, which keeps only h and what the step did, so that
    /// a rule that never looks at the meta state (a fixed step, a trust region) does not
    /// pay for its importance-sampling features.
    pub fn advance(&mut self, h: f64) -> Result<MetaStep> {
        let guarded = self.guarded();
        let theta_next = self.stepped(h)?;
        let task_free = self.config.meta.meta_state == MetaStateKind::TaskFree;
        let spread =
            (task_free || self.config.meta.normalized_reward).then(|| self.batch.return_spread());
        // What the batch at θ predicts of this step, before the batch moves on.
        let predicted = if task_free {
            Some(self.importance_estimate(h)?.j - self.estimate.j)
        } else {
            None
        };
        let effect = StepEffect {
            kl: self
                .batch
                .mean_kl(self.task.policy.as_ref(), &self.theta, &theta_next),
            step_norm: self
                .theta
                .iter()
                .zip(&theta_next)
                .map(|(a, b)| (b - a) * (b - a))
                .sum::<f64>()
                .sqrt(),
        };
        self.batch.sample(
            &mut self.task,
            &self.context,
            &theta_next,
            self.config.npg.batch_size,
            &mut self.rng,
        );
        let estimate = self.batch.estimate()?;
        let direction = natural_direction(
            &estimate,
            self.config.npg.damping,
            self.config.npg.guard,
            self.config.npg.cg_iterations,
        )?;
        let gain = estimate.j - self.estimate.j;
        let reward = match spread {
            Some(s) if self.config.meta.normalized_reward => gain / s,
            _ => gain,
        };
        let j = self.estimate.j;
        self.last_outcome = match (spread, predicted) {
            (Some(s), Some(p)) => Some(StepOutcome {
                realised: gain / s,
                predicted: p / s,
                kl: effect.kl,
            }),
            _ => None,
        };
        self.theta = theta_next;
        self.estimate = estimate;
        self.direction = direction;
        self.meta_state = OnceCell::new();
        self.tried = RefCell::default();
        self.guarded_steps += usize::from(guarded);
        self.previous = Some((h, effect));
        self.steps_made += 1;
        Ok(MetaStep {
            x: Vec::new(),
            h,
            action: h,
            x_next: Vec::new(),
            reward,
            j,
            j_next: self.estimate.j,
            guarded,
            effect,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::env::EnvKind;
    use crate::rng::derive;

    #[test]
    fn meta_step_reward_is_the_gain_and_state_moves_by_h() {
        let config = Config::for_env(EnvKind::Nav2d).check().unwrap();
        let mut ep = MetaEpisode::start(&config, vec![0.5, 0.5], derive(3, &[])).unwrap();
        let theta0 = ep.theta().to_vec();
        let s = ep.step(2.0).unwrap();
        assert!((s.reward - (s.j_next - s.j)).abs() < 1e-12);
        assert_eq!(s.x.len(), 6 + 6 + 2);
        assert_eq!(&s.x[..6], &theta0[..]);
        assert_eq!(&s.x_next[..6], ep.theta());
        let moved = theta0
            .iter()
            .zip(ep.theta())
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!((moved - 2.0).abs() < 1e-12, "step length {moved}");
        assert!(matches!(
            ep.step(f64::NAN),
            Err(Error::NonFinite { what: "step size" })
        ));
    }
}
