//! The learned rule's meta action in trust-region units (`meta.kl_action`): a KL bound δ the
//! meta-episode steps as the trust region does, while the tuple keeps δ; and as a multiple
//! of TRPO's line-search step (`meta.line_search_scale`).

use metastep_method::config::{Config, KlAction, LineSearchScale, ValidConfig};
use metastep_method::env::EnvKind;
use metastep_method::npg::MetaEpisode;
use metastep_method::pipeline::{self, EpisodeStreams};
use metastep_method::rng::{derive, Rng};
use metastep_method::schedule::{LineSearch, MetaStateRule, StepChoice, StepSizeRule, TrustRegion};
use metastep_method::tuple::Provenance;

fn in_kl_units(env: EnvKind) -> Config {
    let mut c = Config::for_env(env);
    c.data.meta_episodes = 6;
    c.data.meta_horizon = 5;
    c.npg.batch_size = 8;
    c.meta.kl_action = Some(KlAction {
        low: 0.0,
        high: 0.5,
        line_search: false,
        log: false,
    });
    c.meta.importance_steps = vec![0.05, 0.2];
    c.eval.baseline_h_max = Some(4.0 * c.meta.h_max);
    c.clone().check().unwrap();
    c
}

/// A learned rule's stand-in: always the meta action δ.
struct Action(f64);
impl MetaStateRule for Action {
    fn name(&self) -> String {
        format!("action({})", self.0)
    }
    fn choose(&self, _: usize, _: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice::plain(self.0)
    }
    fn chooses_meta_action(&self) -> bool {
        true
    }
}

fn provenance() -> Provenance {
    Provenance {
        sampler_id: 0,
        meta_episode: 0,
        step: 0,
        seq: 0,
        model_version: None,
    }
}

fn streams(c: &Config) -> EpisodeStreams {
    EpisodeStreams::new(c, 0, 3)
}

/// The meta action `delta` makes the same meta-episode as `baseline` (the same steps, bit for
/// bit), while its steps record the action and the baseline's their length.
fn assert_steps_as(c: &ValidConfig, delta: f64, baseline: &dyn StepSizeRule) {
    let learned = pipeline::run_meta_episode(c, streams(c), &Action(delta), 5);
    let other = pipeline::run_meta_episode(c, streams(c), baseline, 5);
    let name = baseline.name();
    assert!(learned.error.is_none() && other.error.is_none(), "{name}");
    assert_eq!(learned.steps.len(), 5);
    for (a, b) in learned.steps.iter().zip(&other.steps) {
        assert_eq!(a.h.to_bits(), b.h.to_bits(), "{name}");
        assert_eq!(a.j_next.to_bits(), b.j_next.to_bits(), "{name}");
        assert_eq!(a.action, delta);
        assert_eq!(b.action, b.h);
        assert_eq!(a.clone().into_tuple(provenance()).h, delta);
    }
}

#[test]
fn a_meta_action_in_kl_units_steps_as_the_trust_region_and_the_tuple_keeps_the_kl() {
    for env in [EnvKind::Nav2d, EnvKind::Minigolf, EnvKind::Cartpole] {
        let c = in_kl_units(env);
        let top = c.eval.baseline_h_max(c.meta.h_max);
        for delta in [0.01, 0.3] {
            let trust = TrustRegion {
                delta,
                h_min: c.meta.h_min,
                h_max: top,
            };
            let c = c.clone().check().unwrap();
            assert_steps_as(&c, delta, &trust);
            let learned = pipeline::run_meta_episode(&c, streams(&c), &Action(delta), 5);
            assert!(
                learned.steps.iter().any(|s| s.h != delta),
                "{env:?}: a KL is no length"
            );
        }
    }
}

#[test]
fn with_line_search_a_meta_action_steps_as_trpos_line_search_of_that_bound() {
    for env in [EnvKind::Nav2d, EnvKind::Minigolf, EnvKind::Cartpole] {
        let mut c = in_kl_units(env);
        c.meta.kl_action.as_mut().unwrap().line_search = true;
        let top = c.eval.baseline_h_max(c.meta.h_max);
        for delta in [0.01, 0.3] {
            let c = c.clone().check().unwrap();
            assert_steps_as(&c, delta, &LineSearch::trpo(delta, top));
        }
    }
}

#[test]
fn the_step_of_a_kl_bound_is_the_second_order_trust_region_step_within_the_cap() {
    let c = in_kl_units(EnvKind::Nav2d);
    let top = c.eval.baseline_h_max(c.meta.h_max);
    let context = c.task().env.context_space().sample(&mut derive(1, &[]));
    let c = c.check().unwrap();
    let ep = MetaEpisode::start(&c, context, derive(2, &[])).unwrap();
    let q = ep.fisher_norm_sq().expect("a step is made");
    for delta in [0.0, 1e-3, 0.1, 0.5] {
        let h = ep.step_length(delta).unwrap();
        assert_eq!(h, (2.0 * delta / q).sqrt().min(top));
        assert!(h <= top);
        // Its second-order KL is the bound, where the cap does not hold it back.
        if h < top {
            assert!((h * h * q / 2.0 - delta).abs() <= 1e-12 * delta.max(1.0));
        }
    }
    assert_eq!(
        ep.step_length(1e12).unwrap(),
        top,
        "a huge bound stops at the cap"
    );
    // In step units the action is the length.
    let plain = Config::for_env(EnvKind::Nav2d);
    let context = plain.task().env.context_space().sample(&mut derive(1, &[]));
    let plain = plain.check().unwrap();
    let ep = MetaEpisode::start(&plain, context, derive(2, &[])).unwrap();
    assert_eq!(ep.step_length(0.7).unwrap(), 0.7);
}

#[test]
fn generation_in_kl_units_explores_the_kl_range_and_the_features_are_at_kl_bounds() {
    let c = in_kl_units(EnvKind::Minigolf).check().unwrap();
    let data = pipeline::generate(&c, 0, 0..6);
    assert_eq!(data.tuples.len(), 6 * 5);
    let (low, high) = c.meta.action_range();
    assert!(data.tuples.iter().all(|t| (low..=high).contains(&t.h)));
    // The importance features of the first meta state are those of the trust-region steps
    // of the bounds, not of steps of those lengths.
    assert_features_at(&c, &data.tuples[0].x, |ep, delta| ep.kl_step_length(delta));
}

/// The importance features of the first meta state `x` (meta-episode 0 of sampler 0) are the
/// estimates at the step `length(ep, a)` of each of `meta.importance_steps`' actions a.
fn assert_features_at(c: &ValidConfig, x: &[f64], length: impl Fn(&MetaEpisode<'_>, f64) -> f64) {
    let streams = EpisodeStreams::new(c, 0, 0);
    let ep = MetaEpisode::start(c, streams.context.clone(), streams.env_rng).unwrap();
    let base = c.meta_state_names(c.meta.meta_state).len();
    for (k, &a) in c.meta.importance_steps.iter().enumerate() {
        let e = ep.importance_estimate(length(&ep, a)).unwrap();
        assert_eq!(x[base + 2 * k], e.j - ep.estimate().j, "gain at {a}");
        assert_eq!(x[base + 2 * k + 1], e.kl, "KL at {a}");
    }
}

#[test]
fn a_kl_action_range_out_of_order_names_its_field() {
    let mut c = in_kl_units(EnvKind::Nav2d);
    c.meta.kl_action = Some(KlAction {
        low: 0.5,
        high: 0.5,
        line_search: false,
        log: false,
    });
    let e = c.clone().check().unwrap_err().to_string();
    assert!(e.contains("meta.kl_action.high"), "{e}");
    c.meta.kl_action = Some(KlAction {
        low: -1.0,
        high: 0.5,
        line_search: false,
        log: false,
    });
    let e = c.clone().check().unwrap_err().to_string();
    assert!(e.contains("meta.kl_action.low"), "{e}");
}

fn in_line_search_units(env: EnvKind, delta: f64) -> Config {
    let mut c = Config::for_env(env);
    c.data.meta_episodes = 6;
    c.data.meta_horizon = 5;
    c.npg.batch_size = 8;
    c.meta.line_search_scale = Some(LineSearchScale {
        delta,
        low: 0.0,
        high: 2.0,
    });
    c.meta.importance_steps = vec![0.5, 1.5];
    c.eval.baseline_h_max = Some(4.0 * c.meta.h_max);
    c.clone().check().unwrap();
    c
}

#[test]
fn a_multiple_of_one_steps_as_trpos_line_search_and_the_tuple_keeps_the_multiple() {
    for env in [EnvKind::Nav2d, EnvKind::Minigolf, EnvKind::Cartpole] {
        for delta in [0.01, 0.3] {
            let c = in_line_search_units(env, delta);
            let top = c.eval.baseline_h_max(c.meta.h_max);
            let c = c.check().unwrap();
            assert_steps_as(&c, 1.0, &LineSearch::trpo(delta, top));
        }
    }
}

#[test]
fn a_multiple_scales_the_accepted_step_within_the_cap_and_zero_makes_no_step() {
    let c = in_line_search_units(EnvKind::Nav2d, 0.3);
    let top = c.eval.baseline_h_max(c.meta.h_max);
    let context = c.task().env.context_space().sample(&mut derive(1, &[]));
    let c = c.check().unwrap();
    let ep = MetaEpisode::start(&c, context, derive(2, &[])).unwrap();
    let unit = ep.line_search_step(0.3, 0.8, 10, top).unwrap();
    assert!(unit > 0.0, "the search accepts a step at θ₀");
    for m in [0.0, 0.5, 1.0, 2.0] {
        assert_eq!(ep.step_length(m).unwrap(), (m * unit).min(top));
    }
    assert_eq!(
        ep.step_length(1e9).unwrap(),
        top,
        "a huge multiple stops at the cap"
    );
    let zero = pipeline::run_meta_episode(&c, streams(&c), &Action(0.0), 3);
    assert!(zero.steps.iter().all(|s| s.h == 0.0 && s.action == 0.0));
}

#[test]
fn in_line_search_units_the_features_are_at_multiples_of_the_accepted_step() {
    let c = in_line_search_units(EnvKind::Minigolf, 0.3)
        .check()
        .unwrap();
    let data = pipeline::generate(&c, 0, 0..6);
    assert_eq!(data.tuples.len(), 6 * 5);
    assert!(data.tuples.iter().all(|t| (0.0..=2.0).contains(&t.h)));
    assert_features_at(&c, &data.tuples[0].x, |ep, m| {
        ep.scaled_line_search_step(m, 0.3).unwrap()
    });
}

#[test]
fn a_line_search_scale_names_its_field_and_excludes_a_kl_action() {
    let mut c = in_line_search_units(EnvKind::Nav2d, 0.3);
    c.meta.line_search_scale.as_mut().unwrap().delta = 0.0;
    let e = c.clone().check().unwrap_err().to_string();
    assert!(e.contains("meta.line_search_scale.delta"), "{e}");
    let mut c = in_line_search_units(EnvKind::Nav2d, 0.3);
    c.meta.line_search_scale.as_mut().unwrap().high = f64::NAN;
    let e = c.clone().check().unwrap_err().to_string();
    assert!(e.contains("meta.line_search_scale.high"), "{e}");
    let mut c = in_line_search_units(EnvKind::Nav2d, 0.3);
    c.meta.kl_action = Some(KlAction {
        low: 0.0,
        high: 1.0,
        line_search: false,
        log: false,
    });
    let e = c.clone().check().unwrap_err().to_string();
    assert!(
        e.contains("meta.line_search_scale") && e.contains("meta.kl_action"),
        "{e}"
    );
}
