//! The rules that look past the meta state: the lookahead oracle, the HOOF-style rule and
//! the trust-region step, TRPO's line search, the KL-adaptive step, what a step did (its
//! exact KL), and the independent scoring of an evaluation.

use metastep_method::config::{Config, ValidConfig};
use metastep_method::env::EnvKind;
use metastep_method::npg::MetaEpisode;
use metastep_method::pipeline::{self, EpisodeStreams};
use metastep_method::rng::derive;
use metastep_method::schedule::{
    grid, Fixed, Hoof, KlAdaptive, LineSearch, Oracle, StepSizeRule, TrustRegion,
};

fn config() -> Config {
    let mut c = Config::for_env(EnvKind::Nav2d);
    c.npg.batch_size = 12;
    c.eval.contexts = 3;
    c.eval.meta_horizon = 4;
    c.eval.score_batch = 16;
    c
}

fn episode(c: &ValidConfig) -> MetaEpisode<'_> {
    MetaEpisode::start(c, vec![0.3, -0.2], derive(7, &[1])).unwrap()
}

#[test]
fn importance_sampling_at_the_same_parameters_is_the_batch_mean() {
    let c = config().check().unwrap();
    let ep = episode(&c);
    let at_zero = ep.importance_estimate(0.0).unwrap();
    assert!((at_zero.j - ep.estimate().j).abs() < 1e-12, "{at_zero:?}");
    assert_eq!(at_zero.kl, 0.0);
    // Further steps leave the batch's policy further behind.
    let (near, far) = (
        ep.importance_estimate(0.2).unwrap(),
        ep.importance_estimate(4.0).unwrap(),
    );
    assert!(near.kl > 0.0 && far.kl > 10.0 * near.kl, "{near:?} {far:?}");
    assert!(far.j.is_finite());
}

#[test]
fn the_oracle_takes_the_best_lookahead_and_counts_its_samples() {
    let c = config();
    let candidates = grid(0.0, 8.0, 5);
    assert_eq!(candidates, vec![0.0, 2.0, 4.0, 6.0, 8.0]);
    let oracle = Oracle {
        grid: candidates.clone(),
    };
    let c = c.check().unwrap();
    let mut ep = episode(&c);
    let chosen = oracle.choose_at(1, &mut ep, &mut derive(9, &[])).unwrap();
    assert_eq!(
        ep.extra_trajectories(),
        (candidates.len() * c.npg.batch_size) as u64
    );
    // The same lookaheads by hand, on a twin episode with the same streams.
    let mut twin = episode(&c);
    let mut rng = derive(9, &[]);
    let looks: Vec<f64> = candidates
        .iter()
        .map(|&h| twin.lookahead(h, &mut rng).unwrap())
        .collect();
    let best = (0..looks.len()).fold(0, |b, k| if looks[k] > looks[b] { k } else { b });
    assert_eq!(chosen.h, candidates[best], "{looks:?}");
    // Looking ahead does not move the episode.
    assert_eq!(ep.theta(), twin.theta());
}

#[test]
fn hoof_respects_its_kl_bound() {
    let c = config().check().unwrap();
    let mut ep = episode(&c);
    let candidates = grid(0.0, 8.0, 9);
    let tight = Hoof {
        grid: candidates.clone(),
        kl_bound: 1e-12,
    };
    assert_eq!(
        tight.choose_at(1, &mut ep, &mut derive(0, &[])).unwrap().h,
        0.0
    );
    let loose = Hoof {
        grid: candidates.clone(),
        kl_bound: f64::MAX,
    };
    let h = loose.choose_at(1, &mut ep, &mut derive(0, &[])).unwrap().h;
    let best = candidates
        .iter()
        .map(|&h| (h, ep.importance_estimate(h).unwrap().j))
        .fold(
            (0.0, f64::NEG_INFINITY),
            |b, x| if x.1 > b.1 { x } else { b },
        );
    assert_eq!(h, best.0);
    assert_eq!(ep.extra_trajectories(), 0, "HOOF draws no new samples");
}

#[test]
fn evaluations_are_scored_on_an_independent_batch() {
    let c = config();
    let fixed = Fixed(2.0);
    let c = c.check().unwrap();
    let trace = pipeline::run_meta_episode(
        &c,
        EpisodeStreams::held_out(&c, 0),
        &fixed,
        c.eval.meta_horizon,
    );
    assert_eq!(trace.scores.len(), c.eval.meta_horizon + 1);
    assert_eq!(trace.returns.len(), c.eval.meta_horizon + 1);
    // Another batch of the same policy: other trajectories, other estimates.
    assert!(trace.scores.iter().zip(&trace.returns).all(|(s, r)| s != r));
    // The scoring stream is part of the common random numbers: a second run agrees.
    let again = pipeline::run_meta_episode(
        &c,
        EpisodeStreams::held_out(&c, 0),
        &fixed,
        c.eval.meta_horizon,
    );
    assert_eq!(trace.scores, again.scores);
    // An oracle on the same context starts from the same scored J(θ₀).
    let oracle = Oracle {
        grid: grid(0.0, 8.0, 3),
    };
    let o = pipeline::run_meta_episode(&c, EpisodeStreams::held_out(&c, 0), &oracle, 2);
    assert_eq!(o.scores[0], trace.scores[0]);
    // 3 candidates × 12 trajectories at every step the guard did not hold back.
    let mut looked = 0;
    let expected: Vec<u64> = o
        .steps
        .iter()
        .map(|s| {
            looked += u64::from(!s.guarded);
            36 * looked
        })
        .collect();
    assert_eq!(o.extra_trajectories, expected);
    assert!(looked > 0);
}

#[test]
fn the_trust_region_step_has_the_kl_it_is_bounded_by() {
    let c = config().check().unwrap();
    let mut ep = episode(&c);
    let q = ep.fisher_norm_sq().expect("a step is taken");
    let rule = |delta| TrustRegion {
        delta,
        h_min: c.meta.h_min,
        h_max: c.meta.h_max,
    };
    let delta = 1e-3;
    let h = rule(delta)
        .choose_at(1, &mut ep, &mut derive(0, &[]))
        .unwrap()
        .h;
    assert!(h > 0.0 && h < c.meta.h_max, "{h}");
    // Its second-order KL is the bound ...
    assert!((0.5 * h * h * q - delta).abs() < 1e-12 * delta.max(1.0));
    // ... and the batch's own estimate of KL(π_θ ‖ π_θ′) agrees to second order.
    let kl = ep.importance_estimate(h).unwrap().kl;
    assert!(
        kl > 0.5 * delta && kl < 2.0 * delta,
        "KL {kl} for bound {delta}"
    );
    // A larger bound steps further; the step stays within the meta action's range.
    let far = rule(4.0 * delta)
        .choose_at(1, &mut ep, &mut derive(0, &[]))
        .unwrap()
        .h;
    assert!(
        (far - 2.0 * h).abs() < 1e-9 * h || far == c.meta.h_max,
        "{far} {h}"
    );
    let clipped = rule(1e12)
        .choose_at(1, &mut ep, &mut derive(0, &[]))
        .unwrap()
        .h;
    assert_eq!(clipped, c.meta.h_max);
    assert_eq!(ep.extra_trajectories(), 0, "no new samples");
}

#[test]
fn the_meta_state_carries_the_batchs_importance_estimates_when_asked() {
    let mut c = config();
    c.meta.importance_steps = vec![0.5, 2.0];
    let c = c.check().unwrap();
    let ep = episode(&c);
    let extra = extra_features(&c, &ep);
    for (i, &h) in [0.5, 2.0].iter().enumerate() {
        let e = ep.importance_estimate(h).unwrap();
        assert_eq!(extra[2 * i], e.j - ep.estimate().j);
        assert_eq!(extra[2 * i + 1], e.kl);
    }
    let names = c.meta_state_features();
    assert_eq!(
        names[names.len() - 4..],
        ["is_gain(0.5)", "is_kl(0.5)", "is_gain(2)", "is_kl(2)"]
    );
    let mut c = c.into_inner();
    c.meta.importance_steps = vec![-1.0];
    let e = c.check().unwrap_err().to_string();
    assert!(e.contains("meta.importance_steps"), "{e}");
}

#[test]
fn the_meta_state_carries_the_learnings_progress_when_asked() {
    let mut c = config();
    c.meta.progress_features = true;
    let c = c.check().unwrap();
    let ep = episode(&c);
    let [j, slope, curvature] = extra_features(&c, &ep)[..] else {
        panic!("three progress features, got {:?}", extra_features(&c, &ep));
    };
    assert_eq!(j, ep.estimate().j);
    // d is the natural gradient (F + δI)⁻¹∇J, normalized: an ascent direction, ∇Jᵀd > 0.
    assert!(slope > 0.0, "{slope}");
    // The trust-region step of δ is the h whose second-order KL h²·curvature/2 is δ.
    let h = ep.trust_region_step(0.3).unwrap();
    assert!(
        (h * h * curvature / 2.0 - 0.3).abs() < 1e-12,
        "{h} {curvature}"
    );
    let names = c.meta_state_features();
    assert_eq!(names[names.len() - 3..], ["j_hat", "slope", "curvature"]);
}

#[test]
fn the_meta_state_carries_the_meta_step_last_when_asked() {
    let mut c = config();
    c.meta.progress_features = true;
    c.meta.meta_step_feature = true;
    let c = c.check().unwrap();
    let mut ep = episode(&c);
    let extra = extra_features(&c, &ep);
    assert_eq!(extra.len(), 4, "{extra:?}");
    assert_eq!(extra[3], 1.0, "t is 1 at θ₀");
    let names = c.meta_state_features();
    assert_eq!(names[names.len() - 2..], ["curvature", "t"]);
    // The tuple's x and x′ carry the t before and after the step, and every meta-step
    // counts: an evaluation's `advance` (no meta states) and a step of h = 0 too.
    let last = c.meta_state_dim() - 1;
    let first = ep.step(0.5).unwrap();
    assert_eq!((first.x[last], first.x_next[last]), (1.0, 2.0));
    ep.advance(0.0).unwrap();
    assert_eq!(ep.meta_state()[last], 3.0);
    // t only adds a column: the features before it are those of the same episode without it.
    let mut without_t = c.as_config().clone();
    without_t.meta.meta_step_feature = false;
    let without_t = without_t.check().unwrap();
    let plain = episode(&without_t).meta_state().to_vec();
    assert_eq!(episode(&c).meta_state()[..last], plain[..]);
}

/// The features of `ep`'s meta state past the thesis's ⟨θ, ∇J, c⟩, after checking that the
/// thesis's part is what the same episode without them has: computing them draws no random
/// numbers, so nothing else moves.
fn extra_features(c: &Config, ep: &MetaEpisode) -> Vec<f64> {
    c.clone().check().unwrap();
    let x = ep.meta_state();
    assert_eq!(x.len(), c.meta_state_dim());
    let plain_config = config().check().unwrap();
    let plain = episode(&plain_config).meta_state().to_vec();
    assert_eq!(&x[..plain.len()], &plain[..]);
    x[plain.len()..].to_vec()
}

#[test]
fn a_step_records_its_exact_kl_and_length() {
    let c = config().check().unwrap();
    let mut ep = episode(&c);
    // Nav2D's policy is linear-Gaussian: the exact KL of a step is the mean over the batch's
    // states of ‖Δμ‖² / 2σ², so it grows with h², and the KL estimated from the batch's
    // empirical Fisher matrix (h² dᵀFd / 2, whose (a − μ)² are sampled) agrees with it up
    // to that sampling error (120 visited states here).
    let (small, large) = (ep.exact_kl(0.1).unwrap(), ep.exact_kl(0.2).unwrap());
    assert!((large / small - 4.0).abs() < 1e-9, "{small} {large}");
    let second_order = 0.01 * ep.fisher_norm_sq().unwrap() / 2.0;
    assert!(
        (small - second_order).abs() < 0.3 * second_order,
        "{small} vs {second_order}"
    );
    assert!(ep.previous_step().is_none());
    let kl = ep.exact_kl(1.5).unwrap();
    let step = ep.step(1.5).unwrap();
    assert_eq!(step.effect.kl, kl);
    assert!(
        (step.effect.step_norm - 1.5).abs() < 1e-12,
        "{:?}",
        step.effect
    );
    assert_eq!(ep.previous_step(), Some((1.5, step.effect)));
}

#[test]
fn the_line_search_backtracks_to_a_positive_gain_within_its_bound() {
    let c = config().check().unwrap();
    let mut ep = episode(&c);
    let j = ep.estimate().j;
    let full =
        |delta: f64, ep: &MetaEpisode<'_>| (2.0 * delta / ep.fisher_norm_sq().unwrap()).sqrt();
    for delta in [0.01, 0.1, 1.0, 10.0] {
        let ls = LineSearch::trpo(delta, 100.0);
        let h = ls.choose_at(1, &mut ep, &mut derive(0, &[])).unwrap().h;
        if h == 0.0 {
            continue;
        }
        // One of the tried steps: the full step shrunk by 0.8 a whole number of times.
        let k = (h / full(delta, &ep)).ln() / 0.8f64.ln();
        assert!(
            (k - k.round()).abs() < 1e-9 && k.round() < 10.0,
            "δ {delta}: k = {k}"
        );
        assert!(ep.exact_kl(h).unwrap() <= delta, "δ {delta}");
        assert!(ep.importance_estimate(h).unwrap().j > j, "δ {delta}");
        // And every longer step tried before it failed one of the tests.
        for longer in 0..k.round() as i32 {
            let hl = full(delta, &ep) * 0.8f64.powi(longer);
            let passes =
                ep.importance_estimate(hl).unwrap().j > j && ep.exact_kl(hl).unwrap() <= delta;
            assert!(!passes, "δ {delta}: {hl} passed before {h}");
        }
    }
    // A bound no step can meet: no step at all, as TRPO keeps the old policy.
    let none = LineSearch {
        tries: 3,
        ..LineSearch::trpo(1e-300, 100.0)
    };
    let h = none.choose_at(1, &mut ep, &mut derive(0, &[])).unwrap().h;
    assert!(h == 0.0 || ep.exact_kl(h).unwrap() <= 1e-300);
    // The cap: never past h_max.
    let capped = LineSearch::trpo(1e6, 0.5);
    assert!(capped.choose_at(1, &mut ep, &mut derive(0, &[])).unwrap().h <= 0.5);
}

#[test]
fn the_kl_adaptive_step_follows_the_kl_of_the_last_step() {
    let c = config();
    let target = 0.05;
    let rule = KlAdaptive {
        target,
        factor: 1.5,
        h_min: 0.0,
        h_max: 16.0,
    };
    let c = c.check().unwrap();
    let mut ep = episode(&c);
    let mut rng = derive(0, &[]);
    // First step: the trust-region step of the target.
    let first = rule.choose_at(1, &mut ep, &mut rng).unwrap().h;
    let tr = TrustRegion {
        delta: target,
        h_min: 0.0,
        h_max: 16.0,
    };
    assert_eq!(first, tr.choose_at(1, &mut ep, &mut rng).unwrap().h);
    let mut h = first;
    for t in 2..8 {
        let step = ep.step(h).unwrap();
        let next = rule.choose_at(t, &mut ep, &mut rng).unwrap().h;
        let expected = if step.effect.kl > 2.0 * target {
            h / 1.5
        } else if step.effect.kl < target / 2.0 {
            h * 1.5
        } else {
            h
        };
        assert_eq!(
            next,
            expected.clamp(0.0, 16.0),
            "t {t}: kl {}",
            step.effect.kl
        );
        h = next;
    }
    // The rule holds no state of its own: a fresh meta-episode starts again.
    let mut fresh = episode(&c);
    assert_eq!(rule.choose_at(1, &mut fresh, &mut rng).unwrap().h, first);
}
