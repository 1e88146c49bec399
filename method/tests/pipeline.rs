//! The in-process pipeline: determinism, held-out contexts, common random numbers, and how a
//! meta-episode that hits a non-finite estimate is reported.

use metastep_method::config::Config;
use metastep_method::env::{ActionSpace, ContextSpace, Env, EnvKind, Transition};
use metastep_method::npg::MetaEpisode;
use metastep_method::pipeline;
use metastep_method::policy::LinearGaussian;
use metastep_method::rng::{derive, Rng};
use metastep_method::schedule::{Decreasing, Fixed, MetaStateRule, StepChoice};
use metastep_method::task::Task;
use metastep_method::Error;

fn small(env: EnvKind) -> Config {
    let mut c = Config::for_env(env);
    c.data.meta_episodes = 12;
    c.data.meta_horizon = 4;
    c.npg.batch_size = 6;
    c.eval.contexts = 3;
    c.eval.meta_horizon = 4;
    c.clone().check().unwrap();
    c
}

#[test]
fn generation_is_the_same_on_any_thread_count() {
    for env in EnvKind::ALL {
        let c = small(env).check().unwrap();
        let a = pipeline::generate(&c, 2, 0..12);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let b = pool.install(|| pipeline::generate(&c, 2, 0..12));
        assert_eq!(a.tuples, b.tuples, "{env}");
        assert_eq!(a.tuples.len(), 12 * 4, "{env}: n x T tuples");
        for (i, t) in a.tuples.iter().enumerate() {
            assert_eq!(t.provenance.seq, i as u64);
            assert_eq!(t.provenance.sampler_id, 2);
            assert!(t.h >= c.meta.h_min && t.h < c.meta.h_max);
            t.validate().unwrap();
        }
        // Consecutive tuples of a meta-episode chain: x′ of one is x of the next.
        for w in a.tuples.windows(2) {
            if w[0].provenance.meta_episode == w[1].provenance.meta_episode {
                assert_eq!(w[0].x_next, w[1].x);
            }
        }
        // Another sampler draws other tasks.
        let other = pipeline::generate(&c, 3, 0..12);
        assert_ne!(other.tuples[0].x, a.tuples[0].x);
    }
}

#[test]
fn evaluation_uses_held_out_contexts_and_common_random_numbers() {
    let c = small(EnvKind::Nav2d);
    let fixed = Fixed(2.0);
    let decreasing = Decreasing(2.0);
    let c = c.check().unwrap();
    let eval = pipeline::evaluate(&c, &[&fixed, &decreasing]);
    // Training contexts come from another stream.
    let train = pipeline::generate(&c, 0, 0..12);
    for ctx in &eval.contexts {
        assert!(train.tuples.iter().all(|t| &t.x[12..] != ctx.as_slice()));
    }
    // Both rules start from the same θ₀ and the same first batch: the same Ĵ(θ₀). Their
    // first step is the same (α/t = α at t = 1), so Ĵ(θ₁) agrees too; then they part.
    for k in 0..c.eval.contexts {
        let (a, b) = (&eval.curves[0].returns[k], &eval.curves[1].returns[k]);
        assert_eq!(a.len(), c.eval.meta_horizon + 1);
        assert_eq!(a[0], b[0]);
        assert_eq!(a[1], b[1]);
        assert_eq!(eval.curves[1].step_sizes[k], vec![2.0, 1.0, 2.0 / 3.0, 0.5]);
    }
    assert!(eval.table().contains("fixed(2)") && eval.table().contains("2/t"));
}

/// Rewards turn NaN once the mean action grows past 50: a simulator that breaks far from
/// where it was tested.
struct Fragile;
impl Env for Fragile {
    fn obs_dim(&self) -> usize {
        1
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous { dim: 1 }
    }
    fn horizon(&self) -> usize {
        2
    }
    fn discount(&self) -> f64 {
        1.0
    }
    fn context_space(&self) -> ContextSpace {
        ContextSpace {
            low: vec![0.0],
            high: vec![1.0],
        }
    }
    fn reset(&mut self, _: &[f64], _: &mut Rng) {}
    fn step(&mut self, a: &[f64], _: &mut Rng) -> Transition {
        let reward = if a[0].abs() > 50.0 {
            f64::NAN
        } else {
            -(a[0] - 1.0).powi(2)
        };
        Transition {
            reward,
            done: false,
        }
    }
    fn observation(&self) -> &[f64] {
        &[1.0]
    }
}

/// h = 0.5, then a step so large that the next batch breaks.
struct Wild;
impl MetaStateRule for Wild {
    fn name(&self) -> String {
        "wild".into()
    }
    fn choose(&self, t: usize, _: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice::plain(if t == 1 { 0.5 } else { 1e6 })
    }
}

#[test]
fn a_non_finite_estimate_is_an_error_and_earlier_steps_are_kept() {
    let c = small(EnvKind::Minigolf);
    let task = || Task {
        env: Box::new(Fragile),
        policy: Box::new(LinearGaussian {
            obs_dim: 1,
            act_dim: 1,
            sigma: 1.0,
        }),
    };
    let c = c.check().unwrap();
    let mut ep = MetaEpisode::with_task(&c, task(), vec![0.5], derive(1, &[])).unwrap();
    let first = ep.step(0.5).unwrap();
    assert!(first.reward.is_finite());
    let err = ep.step(1e6).unwrap_err();
    assert!(matches!(err, Error::NonFinite { what: "return" }), "{err}");
    // The episode stays at the last good θ: its meta state is still finite.
    assert!(ep.meta_state().iter().all(|v| v.is_finite()));
    assert_eq!(ep.meta_state(), first.x_next);
}

#[test]
fn a_non_finite_estimate_ends_the_meta_episode_with_its_steps() {
    let c = small(EnvKind::Minigolf).check().unwrap();
    let trace = pipeline::run_meta_episode_on(
        &c,
        Task {
            env: Box::new(Fragile),
            policy: Box::new(LinearGaussian {
                obs_dim: 1,
                act_dim: 1,
                sigma: 1.0,
            }),
        },
        pipeline::EpisodeStreams {
            context: vec![0.5],
            env_rng: derive(1, &[]),
            rule_rng: derive(2, &[]),
            score_rng: None,
        },
        &Wild,
        5,
    );
    assert_eq!(trace.steps.len(), 1, "the good step is kept");
    assert_eq!(trace.returns.len(), 2);
    assert!(matches!(trace.error, Some(Error::NonFinite { .. })));
}

#[test]
fn shifted_contexts_lie_outside_the_training_box_and_inside_theirs() {
    let mut c = small(EnvKind::Minigolf);
    let train = c.task().env.context_space();
    let (low, high) = (vec![0.55, 0.04], vec![1.15, 0.25]);
    c.eval.shift = Some(metastep_method::config::ShiftConfig {
        low: low.clone(),
        high: high.clone(),
        contexts: 50,
    });
    c.clone().check().unwrap();
    let wide = ContextSpace { low, high };
    for k in 0..50 {
        let ctx = pipeline::held_out_context_in(&c, pipeline::Split::Shift, k);
        assert!(wide.contains(&ctx) && !train.contains(&ctx), "{k}: {ctx:?}");
        assert_ne!(
            ctx,
            pipeline::held_out_context_in(&c, pipeline::Split::Test, k)
        );
    }
    // A box that does not contain the training box, or reaches nowhere past it, is refused,
    // naming the field.
    for (low, high) in [
        (vec![0.75, 0.04], vec![1.15, 0.25]),
        (train.low.clone(), train.high.clone()),
        (vec![0.55], vec![1.15]),
    ] {
        c.eval.shift = Some(metastep_method::config::ShiftConfig {
            low,
            high,
            contexts: 5,
        });
        match c.clone().check() {
            Err(Error::Config { field, .. }) => assert_eq!(field, "eval.shift"),
            other => panic!("expected a config error, got {other:?}"),
        }
    }
    c.eval.shift = None;
    c.eval.baseline_h_max = Some(0.5);
    match c.clone().check() {
        Err(Error::Config { field, .. }) => assert_eq!(field, "eval.baseline_h_max"),
        other => panic!("expected a config error, got {other:?}"),
    }
}
