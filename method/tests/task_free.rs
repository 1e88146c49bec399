//! The task-free meta state, its KL action on a log scale and the normalised meta reward:
//! the invariances that let tuples of different tasks pool and one model read a task it never
//! saw. Each test runs the same meta-episode on a task and on a transformed copy of it (the
//! same random numbers, so the same trajectories up to the transformation) and compares what
//! the learned rule sees and chooses.

use metastep_method::config::{Config, MetaStateKind, ValidConfig};
use metastep_method::env::{ActionSpace, ContextSpace, Env, EnvKind, Transition};
use metastep_method::fqi::FqiModel;
use metastep_method::npg::task_free::{feature_names, KL_LADDER};
use metastep_method::npg::{MetaEpisode, MetaStep};
use metastep_method::pipeline;
use metastep_method::policy::LinearGaussian;
use metastep_method::rng::{derive, Rng};
use metastep_method::schedule::{Greedy, MetaStateRule};
use metastep_method::task::Task;
use metastep_method::tuple::Dataset;
use std::sync::Arc;

/// A goal out of Navigation2D's reach in its 10 steps: no trajectory ends early, so adding a
/// constant to every reward adds the same constant to every return.
const FAR_GOAL: [f64; 2] = [1.5, -1.2];

/// The KL budgets the meta-episodes below step by, as log₁₀ δ.
const ACTIONS: [f64; 4] = [-2.0, -1.0, -0.5, -1.5];

/// Navigation2D with the task-free meta state, log-KL meta action and normalised reward.
fn task_free() -> Config {
    let mut c = Config::for_env(EnvKind::Nav2d).task_free();
    c.npg.batch_size = 12;
    c.data.meta_episodes = 24;
    c.data.meta_horizon = 4;
    c.fqi.iterations = 2;
    c.fqi.trees.n_trees = 10;
    c.eval.meta_horizon = 4;
    c
}

/// `inner` with every reward r as `scale · r + shift` and `extra` observation components
/// that are always 0 (a linear policy on it has more parameters, none of which changes an
/// action).
struct Wrapped {
    inner: Box<dyn Env>,
    scale: f64,
    shift: f64,
    extra: usize,
    obs: Vec<f64>,
}

impl Wrapped {
    fn affine(inner: Box<dyn Env>, scale: f64, shift: f64) -> Self {
        Wrapped {
            inner,
            scale,
            shift,
            extra: 0,
            obs: Vec::new(),
        }
    }

    fn padded(inner: Box<dyn Env>, extra: usize) -> Self {
        Wrapped {
            inner,
            scale: 1.0,
            shift: 0.0,
            extra,
            obs: Vec::new(),
        }
    }

    fn refresh(&mut self) {
        let inner = self.inner.observation();
        self.obs.clear();
        self.obs.extend_from_slice(inner);
        self.obs.resize(inner.len() + self.extra, 0.0);
    }
}

impl Env for Wrapped {
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim() + self.extra
    }
    fn action_space(&self) -> ActionSpace {
        self.inner.action_space()
    }
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    fn discount(&self) -> f64 {
        self.inner.discount()
    }
    fn context_space(&self) -> ContextSpace {
        self.inner.context_space()
    }
    fn reset(&mut self, c: &[f64], rng: &mut Rng) {
        self.inner.reset(c, rng);
        self.refresh();
    }
    fn step(&mut self, a: &[f64], rng: &mut Rng) -> Transition {
        let t = self.inner.step(a, rng);
        self.refresh();
        Transition {
            reward: self.scale * t.reward + self.shift,
            done: t.done,
        }
    }
    fn observation(&self) -> &[f64] {
        &self.obs
    }
}

/// Navigation2D's task with its environment wrapped by `wrap`, the policy fitted to it.
fn wrapped(c: &ValidConfig, wrap: impl FnOnce(Box<dyn Env>) -> Box<dyn Env>) -> Task {
    let env = wrap(c.task().env);
    let ActionSpace::Continuous { dim } = env.action_space() else {
        unreachable!("Navigation2D's actions are continuous")
    };
    let policy = LinearGaussian {
        obs_dim: env.obs_dim(),
        act_dim: dim,
        sigma: c.policy.sigma,
    };
    Task {
        env,
        policy: Box::new(policy),
    }
}

/// The meta states before each step and the steps of one meta-episode on `task`, from
/// θ = 0 (the same policy whatever the number of parameters) and the same random numbers.
fn run(c: &ValidConfig, task: Task) -> (Vec<Vec<f64>>, Vec<MetaStep>) {
    let theta = vec![0.0; task.policy.n_params()];
    let rng = derive(11, &[3]);
    let mut ep = MetaEpisode::at(c, task, FAR_GOAL.to_vec(), theta, rng).unwrap();
    let mut states = Vec::new();
    let mut steps = Vec::new();
    for &a in &ACTIONS {
        states.push(ep.meta_state().to_vec());
        let h = ep.step_length(a).unwrap();
        let mut step = ep.step(h).unwrap();
        step.action = a;
        steps.push(step);
    }
    states.push(ep.meta_state().to_vec());
    (states, steps)
}

/// Every feature of `a` and `b` within `tol` of each other, relative to its size.
fn assert_close(a: &[Vec<f64>], b: &[Vec<f64>], tol: f64, what: &str) {
    let names = feature_names();
    for (t, (xa, xb)) in a.iter().zip(b).enumerate() {
        assert_eq!(xa.len(), names.len(), "{what}: meta-step {t}");
        assert_eq!(xb.len(), names.len(), "{what}: meta-step {t}");
        for (k, (va, vb)) in xa.iter().zip(xb).enumerate() {
            assert!(
                (va - vb).abs() <= tol * (1.0 + va.abs().max(vb.abs())),
                "{what}: meta-step {t}, {}: {va} against {vb}",
                names[k]
            );
        }
    }
}

/// The greedy rule chooses the same step in each meta state of `a` as in `b`'s.
fn assert_same_greedy_steps(greedy: &Greedy, a: &[Vec<f64>], b: &[Vec<f64>], what: &str) {
    for (t, (x, y)) in a.iter().zip(b).enumerate() {
        let mut rng = derive(0, &[]);
        let (ha, hb) = (
            greedy.choose(1, x, &mut rng).h,
            greedy.choose(1, y, &mut rng).h,
        );
        assert_eq!(ha, hb, "{what}: meta-step {t}");
    }
}

/// A small model on the task-free tuples of plain Navigation2D.
fn model(c: &ValidConfig) -> Greedy {
    let generated = pipeline::generate(c, 0, 0..c.data.meta_episodes as u64);
    let data = Dataset::from_tuples(&generated.tuples).unwrap();
    let fit = FqiModel::fit(&data, &c.fqi, c.meta.action_range(), 5).unwrap();
    Greedy::last(Arc::new(fit))
}

#[test]
fn the_features_do_not_depend_on_the_tasks_dimensions() {
    let c = task_free().check().unwrap();
    assert_eq!(c.meta.meta_state, MetaStateKind::TaskFree);
    assert!(c.meta.normalized_reward && c.meta.kl_action.is_some_and(|k| k.log));
    let names = feature_names();
    assert_eq!(names.len(), 2 * KL_LADDER.len() + 6);
    assert_eq!(c.meta_state_features(), names);
    // Minigolf has 2 parameters and a 2-dimensional context, CartPole 5 and 2,
    // Navigation2D 6 and 2: the meta state is the same size and the same columns.
    for env in [EnvKind::Minigolf, EnvKind::Cartpole] {
        let mut other = Config::for_env(env);
        other.meta.meta_state = MetaStateKind::TaskFree;
        assert_eq!(other.check().unwrap().meta_state_features(), names, "{env}");
    }
    let (states, _) = run(&c, c.task());
    assert!(states.iter().flatten().all(|v| v.is_finite()));
    // Before the first step there is no last step; after it there is.
    let last_gain = names.iter().position(|n| n == "tf_last_gain").unwrap();
    assert_eq!(states[0][last_gain], 0.0);
    assert!(states[1][last_gain] != 0.0, "{:?}", states[1]);
    // The horizon share counts the meta-steps.
    let share = names.iter().position(|n| n == "tf_progress").unwrap();
    let shares: Vec<f64> = states.iter().map(|x| x[share]).collect();
    assert_eq!(shares, vec![0.25, 0.5, 0.75, 1.0, 1.25]);
}

#[test]
fn rewards_scaled_and_shifted_give_the_same_features_rewards_and_greedy_steps() {
    let c = task_free().check().unwrap();
    let (plain, plain_steps) = run(&c, c.task());
    let greedy = model(&c);
    for (scale, shift) in [(100.0, 0.0), (1.0, 7.0), (100.0, -3.0), (0.01, 250.0)] {
        let task = wrapped(&c, |env| Box::new(Wrapped::affine(env, scale, shift)));
        let (states, steps) = run(&c, task);
        let what = format!("rewards × {scale} + {shift}");
        assert_close(&plain, &states, 1e-6, &what);
        for (a, b) in plain_steps.iter().zip(&steps) {
            // The normalised meta reward is the same; the raw returns are not.
            assert!(
                (a.reward - b.reward).abs() <= 1e-6 * (1.0 + a.reward.abs()),
                "{what}"
            );
            assert!(
                (a.effect.kl - b.effect.kl).abs() <= 1e-9 * (1.0 + a.effect.kl),
                "{what}"
            );
        }
        // The task did change: its returns are the plain task's, scaled and shifted.
        let env = c.task().env;
        let steps_sum: f64 = (0..env.horizon())
            .map(|t| env.discount().powi(t as i32))
            .sum();
        let want = scale * plain_steps[0].j + shift * steps_sum;
        assert!(
            (steps[0].j - want).abs() <= 1e-9 * want.abs().max(1.0),
            "{what}: {} against {want}",
            steps[0].j
        );
        assert_same_greedy_steps(&greedy, &plain, &states, &what);
    }
}

#[test]
fn a_policy_with_more_parameters_gives_the_same_features_and_greedy_steps() {
    let c = task_free().check().unwrap();
    let (plain, plain_steps) = run(&c, c.task());
    let greedy = model(&c);
    for extra in [1, 4, 10] {
        let task = wrapped(&c, |env| Box::new(Wrapped::padded(env, extra)));
        let params = task.policy.n_params();
        assert!(params > c.task().policy.n_params());
        let (states, steps) = run(&c, task);
        let what = format!("{extra} unused observations ({params} parameters)");
        assert_close(&plain, &states, 1e-9, &what);
        for (a, b) in plain_steps.iter().zip(&steps) {
            assert!(
                (a.reward - b.reward).abs() <= 1e-9 * (1.0 + a.reward.abs()),
                "{what}"
            );
        }
        assert_same_greedy_steps(&greedy, &plain, &states, &what);
    }
}

#[test]
fn the_thesis_meta_state_is_not_invariant_where_the_task_free_one_is() {
    // The control: with the thesis's meta state the same transformations change x (its
    // gradient is in the rewards' units, its θ has the policy's dimension), so the tests
    // above measure the task-free features and not a property of any meta state.
    let mut c = task_free();
    c.meta.meta_state = MetaStateKind::ThetaGradContext;
    let c = c.check().unwrap();
    let (plain, _) = run(&c, c.task());
    let scaled = wrapped(&c, |env| Box::new(Wrapped::affine(env, 100.0, 0.0)));
    let (states, _) = run(&c, scaled);
    let grad = plain[0].len() / 2 - 1;
    assert!(
        (plain[0][grad] * 100.0 - states[0][grad]).abs() < 1e-6 * states[0][grad].abs().max(1.0)
    );
    assert!(plain[0][grad] != states[0][grad]);
    let padded = wrapped(&c, |env| Box::new(Wrapped::padded(env, 2)));
    let (states, _) = run(&c, padded);
    assert_ne!(plain[0].len(), states[0].len());
}

#[test]
fn the_log_kl_action_steps_as_the_trust_region_of_its_budget() {
    let c = task_free().check().unwrap();
    assert_eq!(c.meta.action_range(), (-3.0, 0.0));
    let ep = MetaEpisode::start(&c, FAR_GOAL.to_vec(), derive(2, &[])).unwrap();
    for a in [-3.0, -1.0, 0.0] {
        let want = ep.kl_step_length(10f64.powf(a));
        assert_eq!(
            ep.step_length(a).unwrap().to_bits(),
            want.to_bits(),
            "log δ = {a}"
        );
    }
}

#[test]
fn bad_combinations_are_refused_naming_the_field() {
    let mut c = task_free();
    c.meta.kl_action.as_mut().unwrap().low = 0.0;
    let e = c.check().unwrap_err().to_string();
    assert!(e.contains("meta.kl_action.low"), "{e}");
    let mut c = task_free();
    c.meta.progress_features = true;
    let e = c.check().unwrap_err().to_string();
    assert!(e.contains("meta.progress_features"), "{e}");
    let mut c = task_free();
    c.fqi.reward = metastep_method::config::MetaReward::Level;
    let e = c.check().unwrap_err().to_string();
    assert!(e.contains("meta.normalized_reward"), "{e}");
}

#[test]
fn a_meta_episode_at_a_given_theta_refuses_a_theta_of_the_wrong_shape() {
    let c = task_free().check().unwrap();
    for theta in [vec![0.0; 3], vec![f64::NAN; 6]] {
        let e = MetaEpisode::at(&c, c.task(), FAR_GOAL.to_vec(), theta, derive(1, &[]));
        assert!(
            matches!(e, Err(metastep_method::Error::Shape(_))),
            "{:?}",
            e.err()
        );
    }
    let ep = MetaEpisode::at(
        &c,
        c.task(),
        FAR_GOAL.to_vec(),
        vec![0.1; 6],
        derive(1, &[]),
    );
    assert_eq!(ep.unwrap().theta(), &[0.1; 6]);
}
