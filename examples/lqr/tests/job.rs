//! The contextual LQR through the whole system, as a user's own environment: the
//! environment contract, the closed-form optimum, and the multi-process job of the user's
//! binary (`run`, an experiment with `--seeds`, `attach`, `status`).

#[path = "../../../tests/support/mod.rs"]
mod support;

use metastep::conformance;
use metastep::{Env, Rng};
use metastep_common::run::RunDir;
use metastep_example_lqr::{optimal_gain, optimal_theta, Lqr};
use metastep_method::rng::derive;
use support::*;

/// This test process reads the runs' configurations too: it knows the regulator as the
/// user's binary does.
fn register() {
    let registry = metastep::Registry::builtin().with(metastep_example_lqr::spec());
    metastep::method::registry::install(registry.unwrap());
}

/// A small configuration of the LQR job: `batch_size` trajectories per batch.
fn lqr_config(dir: &std::path::Path, batch_size: usize, extra: &str) -> std::path::PathBuf {
    write_config_for("lqr", dir, batch_size, extra)
}

#[test]
fn the_regulator_keeps_the_environment_contract() {
    conformance::check(
        &|| Box::new(Lqr::default()),
        &conformance::Options::default(),
    )
    .unwrap();
}

/// The discounted return of the noiseless linear policy `u = θ₀ x + θ₁`, averaged over starts.
fn discounted_return(context: &[f64], theta: [f64; 2]) -> f64 {
    let mut total = 0.0;
    for k in 0..50 {
        let mut env = Lqr::default();
        let mut rng: Rng = derive(7, &[k]);
        env.reset(context, &mut rng);
        let mut discount = 1.0;
        for _ in 0..env.horizon() {
            let u = theta[0] * env.observation()[0] + theta[1];
            total += discount * env.step(&[u], &mut rng).reward;
            discount *= env.discount();
        }
    }
    total / 50.0
}

#[test]
fn the_closed_form_gain_is_the_best_linear_policy_of_each_context() {
    for context in [[-2.0, 0.1], [0.5, 0.5], [1.5, 1.0]] {
        let best = optimal_theta(&context);
        let j = discounted_return(&context, best);
        for (dk, db) in [(0.05, 0.0), (-0.05, 0.0), (0.0, 0.05), (0.0, -0.05)] {
            let other = [best[0] + dk, best[1] + db];
            assert!(
                j > discounted_return(&context, other),
                "{context:?}: θ* = {best:?} is beaten by {other:?}"
            );
        }
    }
    // A cheaper push, a stronger gain; a free push jumps to the target.
    assert!(optimal_gain(0.1) > optimal_gain(1.0));
    assert!((optimal_gain(1e-9) - 1.0).abs() < 1e-6);
}

#[test]
fn the_users_binary_runs_the_whole_job_on_the_registered_environment() {
    register();
    let base = scratch("lqr-run");
    let config = lqr_config(&base, 8, "");
    let mut launch = Launch::with_config(&base, &config, 40, &["--samplers", "2"]);
    let run = launch.run_dir();
    assert!(launch.wait().success(), "{}", launch.log());
    let c = run.config().unwrap();
    assert_eq!(c.env, "lqr");
    assert_eq!(c.meta.h_max, 1.0, "the spec's defaults apply");
    let s = summary(&run);
    assert_eq!(s.tuples_sent, 40 * 5);
    assert_eq!(s.tuples_acked, s.tuples_sent);
    assert_eq!(s.learner.tuples_accepted, s.tuples_sent);
    assert_eq!(s.rejected.total(), 0);
    assert!(s.evaluator.versions_scored >= 1);
    assert!(s.problems.is_empty(), "{:?}", s.problems);
    let report = std::fs::read_to_string(run.report_path()).unwrap();
    assert!(
        report.contains("(lqr)") || report.contains("lqr"),
        "{report}"
    );
    assert!(run
        .root()
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .starts_with("lqr__"));
    let status = metastep_ok(&["status", "--run", run.root().to_str().unwrap()]);
    let status = String::from_utf8_lossy(&status.stdout);
    assert!(status.contains("state: completed"), "{status}");
    assert!(
        status.contains("progress: 200/200 tuples (100%)"),
        "{status}"
    );
    assert_no_leftovers(&run);
}

#[test]
fn an_experiment_of_three_seeds_scores_every_baseline_on_the_registered_environment() {
    let base = scratch("lqr-experiment");
    let config = lqr_config(
        &base,
        6,
        "validation_contexts = 3\ntrust_region_deltas = [0.01, 1.0]\nhoof_kl_bounds = [0.1, 1.0]",
    );
    let mut launch = Launch::with_config(&base, &config, 16, &["--seeds", "3"]);
    assert!(launch.wait().success(), "{}", launch.log());
    let root = std::fs::read_dir(base.join("runs"))
        .unwrap()
        .flatten()
        .next()
        .unwrap()
        .path();
    let dir = metastep::experiment::ExperimentDir::open(&root).unwrap();
    let info = dir.info().unwrap();
    assert_eq!((info.seeds, info.scored.len()), (3, 3));
    let csv = std::fs::read_to_string(dir.evaluations_csv()).unwrap();
    for method in [
        "fixed(0.125)",
        "fixed(1)",
        "1/t",
        "kl(0.01)",
        "hoof(0.1)",
        "fqi-thesis",
    ] {
        assert!(
            csv.lines().any(|l| l.split(',').nth(2) == Some(method)),
            "no {method} in evaluations.csv"
        );
    }
    let report = std::fs::read_to_string(root.join("report.md")).unwrap();
    assert!(report.contains("lqr"), "{report}");
    for run in &info.runs {
        let main = RunDir::open(&root.join(&run.main)).unwrap();
        assert_eq!(summary(&main).learner.tuples_accepted, 16 * 5);
        assert_no_leftovers(&main);
    }
}

#[test]
fn a_sampler_attached_with_the_users_binary_contributes_its_tuples() {
    let base = scratch("lqr-attach");
    // Heavy batches keep the launcher's samplers busy while the sampler is attached.
    let config = lqr_config(&base, 400, "[run]\nrefit_every = 100000");
    let mut launch = Launch::with_config(&base, &config, 4000, &["--samplers", "1"]);
    let run = launch.run_dir();
    wait_until("the first acknowledged tuples", || {
        sampler_stats(&run, 0).filter(|s| s.tuples_acked > 0)
    });
    let attach = attach_one_sampler(&run, 10).output().unwrap();
    assert!(
        attach.status.success(),
        "attach failed: {}",
        String::from_utf8_lossy(&attach.stderr)
    );
    let live = metastep_ok(&["status", "--run", run.root().to_str().unwrap()]);
    assert!(
        String::from_utf8_lossy(&live.stdout).contains("state: running"),
        "{}",
        String::from_utf8_lossy(&live.stdout)
    );
    signal(launch.pid(), libc::SIGINT);
    assert_eq!(launch.wait().code(), Some(130), "{}", launch.log());
    let attached = sampler_stats(&run, 1).expect("the attached sampler's stats");
    assert_eq!(attached.tuples_sent, 10 * 5);
    assert_eq!(attached.tuples_acked, 10 * 5);
    assert!(
        launch.log().contains("lqr-metastep run --resume"),
        "{}",
        launch.log()
    );
    assert_no_leftovers(&run);
}
