//! Benchmarks of the method's hot paths, one group per performance target: environment
//! stepping, ExtraTrees fit and predict (ours and smartcore's), the exact max over h against
//! a 30-point grid, and the FQI loop. Single thread unless a name says otherwise. See BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use metastep_method::config::{FqiConfig, FqiTarget, MetaReward};
use metastep_method::env::{self, cartpole, EnvKind, EnvParams};
use metastep_method::fqi::{FqiModel, PieceScratch};
use metastep_method::matrix::Matrix;
use metastep_method::rng::{derive, Rng};
use metastep_method::trees::{ExtraTrees, ExtraTreesParams, MinSamplesSplit};
use metastep_method::tuple::{Dataset, MetaTuple, Provenance};
use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};
use smartcore::ensemble::extra_trees_regressor::{
    ExtraTreesRegressor as SmartcoreExtraTrees, ExtraTreesRegressorParameters,
};
use smartcore::linalg::basic::matrix::DenseMatrix;
use std::hint::black_box;

fn single_thread<T>(f: impl FnOnce() -> T + Send) -> T
where
    T: Send,
{
    with_threads(1, f)
}

/// Runs `f` on a pool of `n` threads, so that a figure states the threads it had (the
/// side-by-side scripts give scikit-learn the same `n_jobs`).
fn with_threads<T>(n: usize, f: impl FnOnce() -> T + Send) -> T
where
    T: Send,
{
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .unwrap()
        .install(f)
}

/// Friedman #1 data as the shared benchmark script makes it (13 features, noise 1).
fn friedman(n: usize, d: usize, rng: &mut Rng) -> (Matrix, Vec<f64>) {
    let mut x = Matrix::with_cols(d);
    let mut y = Vec::with_capacity(n);
    for _ in 0..n {
        let r: Vec<f64> = (0..d).map(|_| rng.random::<f64>()).collect();
        let z: f64 = StandardNormal.sample(rng);
        let pi = std::f64::consts::PI;
        y.push(
            10.0 * (pi * r[0] * r[1]).sin()
                + 20.0 * (r[2] - 0.5).powi(2)
                + 10.0 * r[3]
                + 5.0 * r[4]
                + 3.0 * (4.0 * r[5]).cos() * r[6]
                + z,
        );
        x.push_row(&r);
    }
    (x, y)
}

/// The shared FQI script's synthetic meta-tuples: 14-dimensional meta states, h in [0, 8].
fn synthetic_tuples(rows: usize, rng: &mut Rng) -> Dataset {
    let (d, t) = (14, 10);
    let mut tuples = Vec::with_capacity(rows);
    for e in 0..(rows / t) as u64 {
        let mut x: Vec<f64> = (0..d).map(|_| StandardNormal.sample(rng)).collect();
        for s in 0..t as u32 {
            let h = 8.0 * rng.random::<f64>();
            let noise: f64 = StandardNormal.sample(rng);
            let gain = h * x[0].tanh() - 0.08 * h * h * (1.0 + x[1] * x[1]) + 0.3 * noise;
            let xn: Vec<f64> = x
                .iter()
                .map(|v| {
                    let z: f64 = StandardNormal.sample(rng);
                    v + 0.1 * h * z - 0.05 * h * v
                })
                .collect();
            tuples.push(MetaTuple {
                x: x.clone(),
                h,
                x_next: xn.clone(),
                reward: gain,
                j_next: gain,
                guarded: false,
                provenance: Provenance {
                    sampler_id: 0,
                    meta_episode: e,
                    step: s,
                    seq: e * t as u64 + u64::from(s),
                    model_version: None,
                },
            });
            x = xn;
        }
    }
    Dataset::from_tuples(&tuples).unwrap()
}

fn fqi_config(iterations: usize) -> FqiConfig {
    FqiConfig {
        iterations,
        lambda: 0.75,
        gamma: 0.9,
        reward: MetaReward::Gain,
        target: FqiTarget::Thesis,
        trees: ExtraTreesParams {
            n_trees: 100,
            min_samples_split: MinSamplesSplit::Fraction(0.01),
            max_features: None,
        },
    }
}

fn envs(c: &mut Criterion) {
    let mut g = c.benchmark_group("env");
    let steps = 1_000_000u64;
    g.throughput(Throughput::Elements(steps));
    g.bench_function("cartpole_1M_steps_random_actions", |b| {
        b.iter(|| black_box(cartpole::random_pushes(steps, 1, &mut derive(0, &[]))))
    });
    g.bench_function("cartpole_1M_steps_random_actions_4_lanes", |b| {
        b.iter(|| black_box(cartpole::random_pushes(steps, 4, &mut derive(0, &[]))))
    });
    for kind in [EnvKind::Nav2d, EnvKind::Minigolf] {
        let mut env = kind.make(&EnvParams::default());
        g.bench_function(format!("{}_1M_steps_random_actions", kind.name()), |b| {
            b.iter(|| black_box(env::random_steps(&mut *env, steps, &mut derive(0, &[]))))
        });
    }
    g.finish();
}

fn extratrees(c: &mut Criterion) {
    let mut rng = derive(1, &[]);
    let (x, y) = friedman(20_000, 13, &mut rng);
    let (xt, yt) = friedman(20_000, 13, &mut rng);
    let params = ExtraTreesParams {
        n_trees: 100,
        min_samples_split: MinSamplesSplit::Fraction(0.01),
        max_features: None,
    };
    let mut g = c.benchmark_group("extratrees");
    g.sample_size(10);
    g.bench_function("fit_20k_rows_13_features_100_trees", |b| {
        b.iter(|| single_thread(|| ExtraTrees::fit(&x, &y, &params, 0).unwrap()))
    });
    // Navigation2D's width: its meta state of 25 columns and h.
    let (x26, y26) = friedman(20_000, 26, &mut rng);
    let params20 = ExtraTreesParams {
        n_trees: 20,
        ..params.clone()
    };
    g.bench_function("fit_20k_rows_26_features_20_trees", |b| {
        b.iter(|| single_thread(|| ExtraTrees::fit(&x26, &y26, &params20, 0).unwrap()))
    });
    let model = ExtraTrees::fit(&x, &y, &params, 0).unwrap();
    g.bench_function("predict_20k_rows_100_trees", |b| {
        b.iter(|| single_thread(|| model.predict_many(&xt)))
    });
    // smartcore's ExtraTreesRegressor on the same rows and settings: every feature a
    // candidate at each split, min split 1% of the rows (smartcore takes a count), one thread.
    let to_dense = |m: &Matrix| {
        let data: Vec<f64> = m.iter_rows().flatten().copied().collect();
        DenseMatrix::new(m.rows(), m.cols(), data, false).unwrap()
    };
    let (sx, sxt) = (to_dense(&x), to_dense(&xt));
    let sparams = ExtraTreesRegressorParameters::default()
        .with_n_trees(100)
        .with_m(13)
        .with_min_samples_split(params.min_samples_split.resolve(x.rows()))
        .with_seed(0);
    g.bench_function("smartcore_fit_20k_rows_13_features_100_trees", |b| {
        b.iter(|| SmartcoreExtraTrees::fit(&sx, &y, sparams.clone()).unwrap())
    });
    let theirs = SmartcoreExtraTrees::fit(&sx, &y, sparams.clone()).unwrap();
    g.bench_function("smartcore_predict_20k_rows_100_trees", |b| {
        b.iter(|| theirs.predict(&sxt).unwrap())
    });
    g.finish();
    // Accuracy beside the times: a faster fit must not be a worse one.
    eprintln!(
        "extratrees held-out R²: ours {:.4}, smartcore {:.4}",
        r2(&model.predict_many(&xt), &yt),
        r2(&theirs.predict(&sxt).unwrap(), &yt)
    );
}

fn r2(pred: &[f64], y: &[f64]) -> f64 {
    let mean = y.iter().sum::<f64>() / y.len() as f64;
    let ss_res: f64 = pred.iter().zip(y).map(|(p, t)| (p - t).powi(2)).sum();
    let ss_tot: f64 = y.iter().map(|t| (t - mean).powi(2)).sum();
    1.0 - ss_res / ss_tot
}

fn max_over_h(c: &mut Criterion) {
    let mut rng = derive(2, &[]);
    let data = synthetic_tuples(20_000, &mut rng);
    let model = FqiModel::fit(&data, &fqi_config(1), (0.0, 8.0), 0).unwrap();
    let q = &model.iterations()[0];
    let states: Vec<&[f64]> = (0..2000).map(|i| data.x.row(i)).collect();
    let mut g = c.benchmark_group("max_over_h");
    g.throughput(Throughput::Elements(states.len() as u64));
    g.sample_size(10);
    g.bench_function("exact_2k_states_2x100_trees", |b| {
        let exact = q.exact_max(0.75, 0.0, 8.0);
        let mut s = PieceScratch::default();
        b.iter(|| {
            states
                .iter()
                .map(|x| exact.max(x, &mut s).value)
                .sum::<f64>()
        })
    });
    let mut block = Matrix::with_cols(data.x.cols());
    states.iter().for_each(|x| block.push_row(x));
    g.bench_function("exact_batched_2k_states_2x100_trees", |b| {
        let exact = q.exact_max(0.75, 0.0, 8.0);
        b.iter(|| {
            single_thread(|| exact.max_many(&block))
                .iter()
                .map(|g| g.value)
                .sum::<f64>()
        })
    });
    g.bench_function("exact_batched_2k_states_2x100_trees_2_threads", |b| {
        let exact = q.exact_max(0.75, 0.0, 8.0);
        b.iter(|| {
            with_threads(2, || exact.max_many(&block))
                .iter()
                .map(|g| g.value)
                .sum::<f64>()
        })
    });
    g.bench_function("grid30_2k_states_2x100_trees", |b| {
        b.iter(|| {
            states
                .iter()
                .map(|x| {
                    (0..30)
                        .map(|k| q.q(0.75, x, 8.0 * k as f64 / 29.0))
                        .fold(f64::NEG_INFINITY, f64::max)
                })
                .sum::<f64>()
        })
    });
    g.finish();
}

fn fqi(c: &mut Criterion) {
    let mut rng = derive(3, &[]);
    let data = synthetic_tuples(20_000, &mut rng);
    let mut g = c.benchmark_group("fqi");
    g.sample_size(10);
    g.bench_function("5_iterations_20k_tuples_2x100_trees_2_threads", |b| {
        b.iter_batched(
            || data.clone(),
            |d| FqiModel::fit(&d, &fqi_config(5), (0.0, 8.0), 0).unwrap(),
            BatchSize::LargeInput,
        )
    });
    g.finish();
}

criterion_group!(benches, envs, extratrees, max_over_h, fqi);
criterion_main!(benches);
