//! The rules that look past the meta state: the lookahead oracle, the HOOF-style rule and
//! the trust-region step, and the independent scoring of an evaluation.

use metastep_method::config::Config;
use metastep_method::env::EnvKind;
use metastep_method::npg::MetaEpisode;
use metastep_method::pipeline::{self, EpisodeStreams};
use metastep_method::rng::derive;
use metastep_method::schedule::{grid, Fixed, Hoof, Oracle, StepSizeRule, TrustRegion};

fn config() -> Config {
    let mut c = Config::for_env(EnvKind::Nav2d);
    c.npg.batch_size = 12;
    c.eval.contexts = 3;
    c.eval.meta_horizon = 4;
    c.eval.score_batch = 16;
    c
}

fn episode(c: &Config) -> MetaEpisode<'_> {
    MetaEpisode::start(c, vec![0.3, -0.2], derive(7, &[1])).unwrap()
}

#[test]
fn importance_sampling_at_the_same_parameters_is_the_batch_mean() {
    let c = config();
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
    let c = config();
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
    let c = config();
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
    c.validate().unwrap();
    let ep = episode(&c);
    let x = ep.meta_state();
    assert_eq!(x.len(), c.meta_state_dim());
    // Computing them draws no random numbers: the thesis's part of x is the same.
    let plain_config = config();
    let plain = episode(&plain_config).meta_state();
    assert_eq!(&x[..plain.len()], &plain[..]);
    for (i, &h) in [0.5, 2.0].iter().enumerate() {
        let e = ep.importance_estimate(h).unwrap();
        assert_eq!(x[plain.len() + 2 * i], e.j - ep.estimate().j);
        assert_eq!(x[plain.len() + 2 * i + 1], e.kl);
    }
    let names = c.meta_state_features();
    assert_eq!(
        names[plain.len()..],
        ["is_gain(0.5)", "is_kl(0.5)", "is_gain(2)", "is_kl(2)"]
    );
    c.meta.importance_steps = vec![-1.0];
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("meta.importance_steps"), "{e}");
}
