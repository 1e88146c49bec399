//! The speed paths are the slow paths, bit for bit: rules evaluated together on a tree of
//! shared meta-episodes make exactly the traces each makes alone, a score drawn without the
//! estimators' bookkeeping is the batch's mean return, a step without meta states is the
//! step with them, and a fit without its statistics is the same model.

use metastep_method::config::{Config, ValidConfig};
use metastep_method::env::EnvKind;
use metastep_method::fqi::FqiModel;
use metastep_method::npg::{sample_mean_return, Batch, MetaEpisode};
use metastep_method::pipeline::{self, EpisodeStreams, Split};
use metastep_method::rng::derive;
use metastep_method::schedule::{
    grid, Decreasing, Fixed, Hoof, KlAdaptive, LineSearch, Oracle, StepSizeRule, TrustRegion,
};

fn config(env: EnvKind) -> Config {
    let mut c = Config::for_env(env);
    c.npg.batch_size = 10;
    c.eval.contexts = 3;
    c.eval.validation_contexts = 2;
    c.eval.meta_horizon = 6;
    c.eval.score_batch = 12;
    c.meta.importance_steps = vec![0.5, 2.0];
    c.clone().check().unwrap();
    c
}

/// Rules of every kind, with some that must coincide (a trust region clamped to its largest
/// step is that fixed step; HOOF with bounds no candidate reaches is one rule), one that is
/// not deterministic (the oracle), and one that breaks (a step size of NaN).
fn rules(c: &Config) -> Vec<Box<dyn StepSizeRule>> {
    let top = 4.0;
    let candidates = grid(0.0, top, 9);
    vec![
        Box::new(Fixed(top)),
        Box::new(Fixed(0.5)),
        Box::new(Decreasing(2.0)),
        Box::new(TrustRegion {
            delta: 1e6,
            h_min: 0.0,
            h_max: top,
        }),
        Box::new(TrustRegion {
            delta: 0.01,
            h_min: 0.0,
            h_max: top,
        }),
        Box::new(LineSearch::trpo(0.1, top)),
        Box::new(KlAdaptive {
            target: 0.05,
            factor: 1.5,
            h_min: 0.0,
            h_max: top,
        }),
        Box::new(Hoof {
            grid: candidates.clone(),
            kl_bound: 1e6,
        }),
        Box::new(Hoof {
            grid: candidates.clone(),
            kl_bound: 1e7,
        }),
        Box::new(Hoof {
            grid: candidates.clone(),
            kl_bound: 0.05,
        }),
        Box::new(Oracle {
            grid: grid(c.meta.h_min, c.meta.h_max, 5),
        }),
        Box::new(Fixed(f64::NAN)),
    ]
}

#[test]
fn rules_evaluated_together_make_the_traces_each_makes_alone() {
    for env in [EnvKind::Nav2d, EnvKind::Minigolf, EnvKind::Cartpole] {
        let c = config(env);
        let rules = rules(&c);
        let refs: Vec<&dyn StepSizeRule> = rules.iter().map(|r| r.as_ref()).collect();
        for split in [Split::Test, Split::Validation] {
            let c = c.clone().check().unwrap();
            let together = pipeline::evaluate_in(&c, split, &refs);
            for (rule, curve) in refs.iter().zip(&together.curves) {
                assert_eq!(curve.method, rule.name());
                let mut failed = 0;
                for k in 0..split.contexts(&c) {
                    let streams = EpisodeStreams::held_out_in(&c, split, k);
                    let alone =
                        pipeline::score_meta_episode(&c, streams, *rule, c.eval.meta_horizon);
                    failed += usize::from(alone.error.is_some());
                    let what = format!("{env:?} {} {split:?} context {k}", rule.name());
                    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&curve.returns[k]), bits(&alone.scores), "{what}");
                    let h: Vec<f64> = alone.steps.iter().map(|s| s.h).collect();
                    assert_eq!(bits(&curve.step_sizes[k]), bits(&h), "{what}");
                    let effects: Vec<_> = alone.steps.iter().map(|s| s.effect).collect();
                    assert_eq!(curve.effects[k], effects, "{what}");
                    assert_eq!(
                        curve.extra_trajectories[k], alone.extra_trajectories,
                        "{what}"
                    );
                }
                assert_eq!(curve.failed, failed, "{env:?} {}", rule.name());
            }
            // The rules meant to coincide did, and the broken one failed everywhere.
            let curve = |name: &str| {
                together
                    .curves
                    .iter()
                    .find(|c| c.method == name)
                    .unwrap_or_else(|| panic!("{name}"))
            };
            assert_eq!(curve("fixed(4)").returns, curve("kl(1000000)").returns);
            assert_eq!(
                curve("hoof(1000000)").returns,
                curve("hoof(10000000)").returns
            );
            assert_eq!(curve("fixed(NaN)").failed, split.contexts(&c));
        }
    }
}

#[test]
fn a_score_without_the_estimators_is_the_batch_mean_bit_for_bit() {
    for env in [EnvKind::Nav2d, EnvKind::Minigolf, EnvKind::Cartpole] {
        let c = config(env);
        let context = c.task().env.context_space().sample(&mut derive(1, &[]));
        let theta = c
            .policy
            .init
            .sample(c.task().policy.n_params(), &mut derive(2, &[]));
        let mut batch = Batch::default();
        batch.sample(&mut c.task(), &context, &theta, 25, &mut derive(3, &[]));
        let fast = sample_mean_return(&mut c.task(), &context, &theta, 25, &mut derive(3, &[]));
        assert_eq!(
            fast.unwrap().to_bits(),
            batch.mean_return().unwrap().to_bits(),
            "{env:?}"
        );
    }
}

#[test]
fn a_step_without_meta_states_is_the_step_with_them() {
    let c = config(EnvKind::Minigolf).check().unwrap();
    let start = || MetaEpisode::start(&c, vec![0.9, 0.1], derive(4, &[1])).unwrap();
    let (mut with, mut without) = (start(), start());
    for h in [0.3, 1.0, 0.0, 2.0] {
        let x = with.meta_state().to_vec();
        // Asking again (or for an estimate a rule already made) gives the same numbers.
        assert_eq!(with.meta_state(), &x[..]);
        assert_eq!(
            with.importance_estimate(h).unwrap(),
            with.importance_estimate(h).unwrap()
        );
        let full = with.step(h).unwrap();
        let lean = without.advance(h).unwrap();
        assert_eq!(full.x, x);
        assert_eq!(full.x_next, with.meta_state());
        assert!(lean.x.is_empty() && lean.x_next.is_empty());
        assert_eq!(
            (full.h, full.reward, full.j_next),
            (lean.h, lean.reward, lean.j_next)
        );
        assert_eq!((full.guarded, full.effect), (lean.guarded, lean.effect));
        assert_eq!(with.meta_state(), without.meta_state());
    }
}

#[test]
fn a_fit_without_its_statistics_is_the_same_model() {
    let mut c = config(EnvKind::Nav2d);
    c.data.meta_episodes = 40;
    c.data.meta_horizon = 4;
    c.fqi.iterations = 3;
    c.fqi.trees.n_trees = 6;
    let c = c.check().unwrap();
    let data = dataset(&c);
    let range = (c.meta.h_min, c.meta.h_max);
    for target in [
        metastep_method::config::FqiTarget::Thesis,
        metastep_method::config::FqiTarget::Residual,
    ] {
        let mut fqi = c.fqi.clone();
        fqi.target = target;
        let plain = FqiModel::fit(&data, &fqi, range, 5).unwrap();
        let (reported, stats) = FqiModel::fit_reporting(&data, &fqi, range, 5).unwrap();
        assert_eq!(plain, reported, "{target:?}");
        assert_eq!(stats.len(), 3);
    }
}

/// Tuples of a small generation, as a dataset.
fn dataset(c: &ValidConfig) -> metastep_method::tuple::Dataset {
    let generated = pipeline::generate(c, 0, 0..c.data.meta_episodes as u64);
    metastep_method::tuple::Dataset::from_tuples(&generated.tuples).unwrap()
}
