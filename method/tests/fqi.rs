//! Double-clipped FQI on meta-MDPs whose optimal Q is known, and the exact max over h.

use metastep_method::config::{FqiConfig, FqiTarget, MetaReward};
use metastep_method::fqi::{FqiModel, PieceScratch};
use metastep_method::rng::derive;
use metastep_method::trees::{ExtraTreesParams, MinSamplesSplit};
use metastep_method::tuple::{Dataset, MetaTuple, Provenance};
use rand::Rng;

fn tuple(episode: u64, step: u32, x: f64, h: f64, reward: f64, x_next: f64) -> MetaTuple {
    MetaTuple {
        x: vec![x],
        h,
        x_next: vec![x_next],
        reward,
        j_next: reward,
        guarded: false,
        provenance: Provenance {
            sampler_id: 0,
            meta_episode: episode,
            step,
            seq: episode * 100 + u64::from(step),
            model_version: None,
        },
    }
}

fn config(iterations: usize, lambda: f64, gamma: f64) -> FqiConfig {
    FqiConfig {
        iterations,
        lambda,
        gamma,
        reward: MetaReward::Gain,
        target: FqiTarget::Thesis,
        trees: ExtraTreesParams {
            n_trees: 50,
            min_samples_split: MinSamplesSplit::Count(10),
            max_features: None,
        },
    }
}

/// A meta-MDP whose state never changes: x ∈ [0, 1] is fixed per meta-episode, h ∈ [0, 1],
/// and L(x, h) = x − (h − x)², deterministic. Then max_h L = x at h = x, and the optimal
/// Q is Q*(x, h) = x − (h − x)² + γ̃·x/(1 − γ̃).
fn stationary_meta_mdp(episodes: u64, steps: u32) -> Dataset {
    let mut rng = derive(100, &[]);
    let mut tuples = Vec::new();
    for e in 0..episodes {
        let x: f64 = rng.random();
        for s in 0..steps {
            let h: f64 = rng.random();
            tuples.push(tuple(e, s, x, h, x - (h - x).powi(2), x));
        }
    }
    Dataset::from_tuples(&tuples).unwrap()
}

#[test]
fn converges_to_the_closed_form_optimal_q() {
    let gamma = 0.5;
    let data = stationary_meta_mdp(400, 20);
    let model = FqiModel::fit(&data, &config(12, 0.75, gamma), (0.0, 1.0), 1).unwrap();
    let q_star = |x: f64, h: f64| x - (h - x).powi(2) + gamma * x / (1.0 - gamma);
    let last = model.iterations().len() - 1;
    let mut worst: f64 = 0.0;
    let mut worst_h: f64 = 0.0;
    let mut s = PieceScratch::default();
    let exact = model.iterations()[last].exact_max(model.lambda(), 0.0, 1.0);
    for i in 1..20 {
        let x = i as f64 / 20.0;
        for j in 0..=10 {
            let h = j as f64 / 10.0;
            let q = model.iterations()[last].q(model.lambda(), &[x], h);
            worst = worst.max((q - q_star(x, h)).abs());
        }
        let g = exact.max(&[x], &mut s);
        worst_h = worst_h.max((g.h - x).abs());
        // V*(x) = x/(1 − γ̃)
        assert!(
            (g.value - x / (1.0 - gamma)).abs() < 0.05,
            "x = {x}: V {} vs {}",
            g.value,
            x / (1.0 - gamma)
        );
    }
    // Q* spans [−1, 2] here; the trees are fit on 8000 noise-free tuples.
    assert!(worst < 0.08, "max |Q − Q*| = {worst}");
    assert!(worst_h < 0.1, "max |h* − x| = {worst_h}");
    // Early iterations stop short of Q*: iteration 1 is L alone, V = x.
    let g1 = model.greedy(0, &[0.8]);
    assert!(
        (g1.value - 0.8).abs() < 0.05,
        "iteration 1 value {}",
        g1.value
    );
}

#[test]
fn stronger_clipping_gives_lower_values() {
    // Noisy rewards make the two ensembles disagree; λ = 1 takes their minimum.
    let mut rng = derive(7, &[]);
    let mut tuples = Vec::new();
    for e in 0..200u64 {
        let mut x: f64 = rng.random();
        for s in 0..10 {
            let h: f64 = rng.random();
            let noise: f64 = rng.random::<f64>() - 0.5;
            let next = (x + 0.1 * (h - 0.5)).clamp(0.0, 1.0);
            tuples.push(tuple(e, s, x, h, x * h + noise, next));
            x = next;
        }
    }
    let data = Dataset::from_tuples(&tuples).unwrap();
    let strict = FqiModel::fit(&data, &config(2, 1.0, 0.9), (0.0, 1.0), 3).unwrap();
    let loose = FqiModel::fit(&data, &config(2, 0.6, 0.9), (0.0, 1.0), 3).unwrap();
    // Iteration 1 fits L alone: the same trees for both.
    assert_eq!(strict.iterations()[0], loose.iterations()[0]);
    // The targets of iteration 2 are lower for λ = 1 at every row, hence so is the mean of
    // the fitted values over the training rows (a leaf is the mean of its rows' targets).
    let mut s = PieceScratch::default();
    let q1 = &strict.iterations()[0];
    let (max_strict, max_loose) = (q1.exact_max(1.0, 0.0, 1.0), q1.exact_max(0.6, 0.0, 1.0));
    for i in 0..data.len() {
        let xn = data.x_next.row(i);
        let v_strict = max_strict.max(xn, &mut s).value;
        let v_loose = max_loose.max(xn, &mut s).value;
        assert!(v_strict <= v_loose, "row {i}: {v_strict} > {v_loose}");
    }
    let mean_v = |m: &FqiModel| m.values(&data.x).iter().sum::<f64>() / data.len() as f64;
    assert!(
        mean_v(&strict) < mean_v(&loose),
        "{} vs {}",
        mean_v(&strict),
        mean_v(&loose)
    );
}

#[test]
fn exact_max_is_at_least_any_grid_and_equal_on_the_breakpoints() {
    let data = stationary_meta_mdp(60, 10);
    let model = FqiModel::fit(&data, &config(3, 0.75, 0.5), (0.0, 1.0), 5).unwrap();
    let q = model.iterations().last().unwrap();
    let lambda = model.lambda();
    let mut s = PieceScratch::default();
    let compiled = q.exact_max(lambda, 0.0, 1.0);
    let mut rng = derive(8, &[]);
    for _ in 0..50 {
        let x = [rng.random::<f64>()];
        let exact = compiled.max(&x, &mut s);
        assert!(
            (exact.value - q.q(lambda, &x, exact.h)).abs() == 0.0,
            "value is Q at h*"
        );
        // Any grid: the exact max is at least its max. The sweep adds the trees' changes in
        // another order than predict sums them, so the two may differ by round-off (1e-12).
        for m in [2, 7, 30, 101] {
            let grid_max = (0..m)
                .map(|k| q.q(lambda, &x, k as f64 / (m - 1) as f64))
                .fold(f64::NEG_INFINITY, f64::max);
            assert!(
                exact.value >= grid_max - 1e-12,
                "grid of {m}: {grid_max} > exact {}",
                exact.value
            );
        }
        // A grid holding every breakpoint (each piece's right end) attains the exact max.
        let pieces = compiled.pieces(&x, &mut s);
        let on_breakpoints = pieces
            .iter()
            .map(|p| q.q(lambda, &x, p.0))
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(
            (exact.value - on_breakpoints).abs() <= 1e-12,
            "{} vs {on_breakpoints}",
            exact.value
        );
        // And the pieces are Q itself: each piece's value at its right end.
        for p in &pieces {
            assert!((p.1 - q.q(lambda, &x, p.0)).abs() <= 1e-12);
        }
    }
}

#[test]
fn needs_two_meta_episodes() {
    let data = Dataset::from_tuples(&[
        tuple(0, 0, 0.5, 0.5, 1.0, 0.5),
        tuple(0, 1, 0.5, 0.2, 1.0, 0.5),
    ])
    .unwrap();
    let err = FqiModel::fit(&data, &config(1, 0.75, 0.5), (0.0, 1.0), 0).unwrap_err();
    assert!(
        err.to_string().contains("at least 2 meta-episodes"),
        "{err}"
    );
}

/// The flat-in-h failure, reproduced: a meta-MDP whose state value varies far more across
/// states than h moves the reward. The state never changes within a meta-episode
/// (x′ = x ∈ [0, 10]); L(x, h) = 0.1·x − (h − 0.5)² + noise, so h* = 0.5 in every state,
/// while V grows by 0.1·x per iteration (to 1·x at γ̃ = 0.9). The thesis's target
/// L + γ̃·V(x′) spends more of the trees' splits on x at every iteration; the residual
/// target regresses what x does not explain, which here is L itself.
fn state_dominated_meta_mdp(seed: u64) -> Dataset {
    let mut rng = derive(seed, &[]);
    let mut tuples = Vec::new();
    for e in 0..300 {
        let x: f64 = 10.0 * rng.random::<f64>();
        for s in 0..10 {
            let h: f64 = rng.random();
            let noise = 0.2 * (rng.random::<f64>() - 0.5);
            tuples.push(tuple(e, s, x, h, 0.1 * x - (h - 0.5).powi(2) + noise, x));
        }
    }
    Dataset::from_tuples(&tuples).unwrap()
}

/// Mean |h* − 0.5| of the greedy rule of `model`'s last iteration over states 0.25, 0.75, …
fn greedy_error(model: &FqiModel) -> f64 {
    let last = model.iterations().len() - 1;
    let states: Vec<f64> = (0..20).map(|k| 0.25 + 0.5 * k as f64).collect();
    states
        .iter()
        .map(|&x| (model.greedy(last, &[x]).h - 0.5).abs())
        .sum::<f64>()
        / states.len() as f64
}

#[test]
fn the_residual_target_keeps_q_steep_in_h_where_the_thesis_target_goes_flat() {
    for seed in [1, 2, 3] {
        let data = state_dominated_meta_mdp(seed);
        let mut thesis = config(4, 0.75, 0.9);
        thesis.trees.min_samples_split = MinSamplesSplit::Fraction(0.02);
        let residual = FqiConfig {
            target: FqiTarget::Residual,
            ..thesis.clone()
        };
        let t = FqiModel::fit(&data, &thesis, (0.0, 1.0), seed).unwrap();
        let r = FqiModel::fit(&data, &residual, (0.0, 1.0), seed).unwrap();
        // Iteration 1 fits L in both.
        assert_eq!(t.iterations()[0], r.iterations()[0]);
        let h_importance = |m: &FqiModel, it: usize| m.feature_importances(it)[1];
        let first = h_importance(&t, 0);
        let (it, ir) = (h_importance(&t, 3), h_importance(&r, 3));
        let (et, er) = (greedy_error(&t), greedy_error(&r));
        eprintln!(
            "seed {seed}: importance of h {first:.4} at iteration 1, {it:.4} (thesis) {ir:.4} \
             (residual) at 4; |h* - 0.5| {et:.3} {er:.3}"
        );
        // The failure: h's share of the splits collapses from iteration 1 on.
        assert!(
            it < first / 5.0,
            "seed {seed}: thesis {it} vs first {first}"
        );
        // The fix: it stays near its first-iteration level, and the greedy h is right.
        assert!(
            ir > first / 2.0,
            "seed {seed}: residual {ir} vs first {first}"
        );
        assert!(er < 0.1, "seed {seed}: greedy error {er}");
        // Both estimate about the same value of a state after 4 iterations: at most
        // V_4(x) = 0.1·x·(1 + γ̃ + γ̃² + γ̃³) = 0.3439·x, less what the clipping's min takes.
        let x = metastep_method::matrix::Matrix::from_row_major(1, 1, vec![5.0]);
        let (vt, vr) = (t.values(&x)[0], r.values(&x)[0]);
        eprintln!("seed {seed}: V(5) {vt:.3} (thesis) {vr:.3} (residual)");
        assert!(
            (1.3..1.8).contains(&vt) && (1.3..1.8).contains(&vr),
            "{vt} {vr}"
        );
        assert!((vt - vr).abs() < 0.2, "{vt} {vr}");
    }
}

#[test]
fn the_bellman_residual_starts_at_the_rewards_and_shrinks_as_the_iterations_converge() {
    let data = stationary_meta_mdp(60, 20);
    let cfg = config(8, 0.75, 0.5);
    let (model, report) = FqiModel::fit_reporting(&data, &cfg, (0.0, 1.0), 7).unwrap();
    assert_eq!(model, FqiModel::fit(&data, &cfg, (0.0, 1.0), 7).unwrap());
    assert_eq!(report.len(), 8);
    // Iteration 1 backs up Q₀ = 0: its target is L and its residual √mean(L²).
    let n = data.reward.len() as f64;
    let rms = (data.reward.iter().map(|l| l * l).sum::<f64>() / n).sqrt();
    let mean = data.reward.iter().sum::<f64>() / n;
    assert!((report[0].bellman_residual - rms).abs() < 1e-12);
    assert!((report[0].target_mean - mean).abs() < 1e-12);
    let min = data.reward.iter().copied().fold(f64::INFINITY, f64::min);
    assert_eq!(report[0].target_min, min);
    // Each backup moves Q by about γ̃ⁿ⁻¹·x: by iteration 8 little is left but the fit's noise.
    let last = report[7].bellman_residual;
    assert!(
        last < report[0].bellman_residual / 4.0 && last < report[1].bellman_residual,
        "residuals {:?}",
        report
            .iter()
            .map(|r| r.bellman_residual)
            .collect::<Vec<_>>()
    );
}

#[test]
fn fitting_several_targets_at_once_gives_each_targets_own_fit() {
    let data = stationary_meta_mdp(60, 6);
    for reward in [MetaReward::Gain, MetaReward::Level] {
        let base = FqiConfig {
            reward,
            ..config(3, 0.75, 0.9)
        };
        let targets = [FqiTarget::Thesis, FqiTarget::Residual];
        let together = FqiModel::fit_targets(&data, &base, &targets, (0.0, 1.0), 7).unwrap();
        assert_eq!(together.len(), 2);
        for (model, target) in together.iter().zip(targets) {
            let alone = FqiConfig {
                target,
                ..base.clone()
            };
            let own = FqiModel::fit(&data, &alone, (0.0, 1.0), 7).unwrap();
            assert_eq!(model, &own, "{target:?}, {reward:?}");
            assert_eq!(model.target(), target);
        }
        // The targets differ from the second iteration on, so the models do too.
        assert_eq!(together[0].iterations()[0], together[1].iterations()[0]);
        assert_ne!(together[0].iterations()[1], together[1].iterations()[1]);
    }
}

#[test]
fn the_last_iteration_alone_chooses_and_values_as_the_whole_model_does() {
    let data = stationary_meta_mdp(60, 6);
    let whole = FqiModel::fit(&data, &config(3, 0.75, 0.9), (0.0, 1.0), 7).unwrap();
    let last = whole.clone().last_iteration_only();
    assert_eq!(last.iterations(), &whole.iterations()[2..]);
    assert!(last.check().is_ok());
    for x in [0.1, 0.4, 0.8] {
        let (a, b) = (whole.greedy(2, &[x]), last.greedy(0, &[x]));
        assert_eq!(
            (a.h.to_bits(), a.value.to_bits()),
            (b.h.to_bits(), b.value.to_bits())
        );
    }
    // A residual model needs its earlier iterations for V: it keeps them.
    let residual = FqiConfig {
        target: FqiTarget::Residual,
        ..config(3, 0.75, 0.9)
    };
    let whole = FqiModel::fit(&data, &residual, (0.0, 1.0), 7).unwrap();
    assert_eq!(whole.clone().last_iteration_only(), whole);
}
