//! The experiment report is derived from the raw CSVs alone, and says what they say.

use metastep::experiment::{ExperimentDir, ExperimentInfo, SeedScores};
use metastep::report::{write_experiment_report, Estimate};
use metastep_method::config::{Config, ShiftConfig};
use metastep_method::env::EnvKind;
use metastep_method::npg::StepEffect;
use metastep_method::pipeline::Curve;
use std::path::PathBuf;

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("metastep-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A curve whose J on context k at step t is `start + slope·t + k`, with h = `h`.
fn curve(method: &str, start: f64, slope: f64, h: f64, extra: u64) -> Curve {
    let (contexts, t_max) = (2, 3);
    Curve {
        method: method.into(),
        returns: (0..contexts)
            .map(|k| {
                (0..=t_max)
                    .map(|t| start + slope * t as f64 + k as f64)
                    .collect()
            })
            .collect(),
        step_sizes: (0..contexts).map(|_| vec![h; t_max]).collect(),
        // A step of h records KL h²/100 and length h.
        effects: (0..contexts)
            .map(|_| {
                vec![
                    StepEffect {
                        kl: h * h / 100.0,
                        step_norm: h,
                    };
                    t_max
                ]
            })
            .collect(),
        extra_trajectories: (0..contexts)
            .map(|_| (1..=t_max as u64).map(|t| t * extra).collect())
            .collect(),
        failed: 0,
    }
}

/// A fresh experiment folder on Nav2D's defaults, for `seeds` seeds.
fn nav2d_experiment(name: &str, seeds: usize) -> (PathBuf, ExperimentDir) {
    let root = temp_dir(name);
    let info = ExperimentInfo {
        preset: None,
        seeds,
        base_seed: 0,
        runs: Vec::new(),
        scored: Vec::new(),
        seed_seconds: Vec::new(),
        budget: Default::default(),
        pretrained: None,
    };
    let dir = ExperimentDir::create(&root, &Config::for_env(EnvKind::Nav2d), &info).unwrap();
    (root, dir)
}

fn field<'a>(summary: &'a str, method: &str, column: &str) -> &'a str {
    let mut lines = summary.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == column).unwrap();
    let row = lines
        .find(|l| l.split(',').next() == Some(method))
        .unwrap_or_else(|| panic!("no row {method}"));
    row.split(',').nth(col).unwrap()
}

#[test]
fn report_numbers_are_the_csv_numbers_and_rebuild_identically() {
    let root = temp_dir("experiment-report");
    let mut config = Config::for_env(EnvKind::Nav2d);
    config.eval.drop = 0.5;
    config.eval.validation_contexts = 2;
    config.eval.shift = Some(ShiftConfig {
        low: vec![-2.0, -2.0],
        high: vec![2.0, 2.0],
        contexts: 2,
    });
    let info = ExperimentInfo {
        preset: None,
        seeds: 2,
        base_seed: 0,
        runs: Vec::new(),
        scored: Vec::new(),
        seed_seconds: Vec::new(),
        budget: Default::default(),
        pretrained: None,
    };
    let dir = ExperimentDir::create(&root, &config, &info).unwrap();
    for seed in 0..2 {
        let s = seed as f64;
        let mut fqi_it1 = curve("fqi-thesis-it1", -9.0, 1.0, 3.0, 0);
        // A drop of 2 at step 2 on context 0 (with the threshold at 0.5).
        fqi_it1.returns[0][2] -= 3.0;
        dir.append(&SeedScores {
            seed,
            phases: Vec::new(),
            curves: vec![
                fqi_it1,
                curve("fqi-thesis", -9.0, 2.0 + 0.02 * s, 6.0, 0),
                // Better than the thesis's target on test, worse on validation.
                curve("fqi-residual", -9.0, 2.2, 6.0, 0),
                curve("fixed(1)", -9.0, 1.0, 1.0, 0),
                curve("fixed(2)", -9.0, 1.5 - 0.01 * s, 2.0, 0),
                curve("fixed(3)", -9.0, 1.3, 3.0, 0),
                curve("8/t", -9.0, 1.2, 4.0, 0),
                curve("oracle", -9.0, 2.5, 5.0, 30),
                // The ceiling row: as good as the oracle here, so the best J per context
                // (and every regret) stays the oracle's.
                curve("hindsight", -9.0, 2.5, 4.0, 500),
                curve("hoof(0.5)", -9.0, 1.4, 2.5, 0),
                curve("ls(0.01)", -9.0, 1.1, 1.5, 0),
                curve("ls(0.1)", -9.0, 1.2, 2.0, 0),
                curve("kl-adaptive(0.1)", -9.0, 1.25, 2.0, 0),
            ],
            validation: vec![
                curve("fqi-thesis-it1", -9.0, 1.0, 3.0, 0),
                curve("fqi-thesis", -9.0, 2.0, 6.0, 0),
                curve("fqi-residual", -9.0, 1.9, 6.0, 0),
                // The best fixed α on validation is not the best on test.
                curve("fixed(1)", -9.0, 1.6 + 0.01 * s, 1.0, 0),
                curve("fixed(2)", -9.0, 1.5, 2.0, 0),
                curve("fixed(3)", -9.0, 1.3, 3.0, 0),
                curve("8/t", -9.0, 1.2, 4.0, 0),
                curve("hoof(0.5)", -9.0, 1.4, 2.5, 0),
                // Validation picks the smaller δ, test would have picked the larger.
                curve("ls(0.01)", -9.0, 1.3, 1.5, 0),
                curve("ls(0.1)", -9.0, 1.2, 2.0, 0),
                curve("kl-adaptive(0.1)", -9.0, 1.25, 2.0, 0),
            ],
            // Outside the training box the learned rule falls behind fixed(1), one seed by
            // more than the other.
            shift: vec![
                curve("fqi-thesis", -9.0, 0.5 - 0.01 * s, 6.0, 0),
                curve("fqi-thesis-it1", -9.0, 0.5, 3.0, 0),
                curve("fqi-residual", -9.0, 0.5, 6.0, 0),
                curve("fixed(1)", -9.0, 1.0, 1.0, 0),
                curve("fixed(2)", -9.0, 1.0, 2.0, 0),
                curve("fixed(3)", -9.0, 1.0, 3.0, 0),
                curve("8/t", -9.0, 1.0, 4.0, 0),
                curve("hoof(0.5)", -9.0, 1.0, 2.5, 0),
                curve("ls(0.01)", -9.0, 1.0, 1.5, 0),
                curve("ls(0.1)", -9.0, 1.0, 2.0, 0),
                curve("kl-adaptive(0.1)", -9.0, 1.0, 2.0, 0),
            ],
            importances: vec![(
                "fqi-thesis".into(),
                vec![
                    ("theta0".into(), 0.25 + 0.1 * s),
                    ("h".into(), 0.75 - 0.1 * s),
                ],
            )],
        })
        .unwrap();
    }
    write_experiment_report(&root).unwrap();
    let summary = std::fs::read_to_string(root.join("summary.csv")).unwrap();
    // FQI's seed curves over t = 1..3 (context mean −8.5): mean J = −8.5 + 2·slope.
    let fqi = Estimate::of(&[-8.5 + 2.0 * 2.0, -8.5 + 2.0 * 2.02]);
    let mean: f64 = field(&summary, "fqi-thesis", "mean_j").parse().unwrap();
    let half: f64 = field(&summary, "fqi-thesis", "mean_j_ci").parse().unwrap();
    assert!((mean - fqi.mean).abs() < 1e-12 && (half - fqi.half).abs() < 1e-12);
    // Every choice is made on validation: fixed(1) and the thesis's target, although
    // fixed(2) and the residual target are ahead on test.
    assert_eq!(field(&summary, "fixed(1)", "chosen"), "fixed");
    assert_eq!(field(&summary, "fixed(1)", "best_fixed"), "true");
    assert_eq!(field(&summary, "fixed(2)", "best_fixed"), "false");
    assert_eq!(field(&summary, "fixed(2)", "chosen"), "");
    assert_eq!(field(&summary, "fqi-thesis", "chosen"), "fqi");
    assert_eq!(field(&summary, "fqi-residual", "chosen"), "");
    assert_eq!(field(&summary, "hoof(0.5)", "chosen"), "hoof");
    let v: f64 = field(&summary, "fixed(1)", "validation_mean_j")
        .parse()
        .unwrap();
    assert!((v - (-8.5 + 2.0 * 1.605)).abs() < 1e-12, "{v}");
    assert_eq!(field(&summary, "oracle", "validation_mean_j"), "");
    assert_eq!(field(&summary, "oracle", "extra_trajectories"), "90");
    // One drop on one of two contexts, in both seeds.
    assert_eq!(field(&summary, "fqi-thesis-it1", "drops"), "0.5");
    assert_eq!(field(&summary, "fqi-thesis", "drops"), "0");
    // Oracle: J₀ = −8.5, final −8.5 + 7.5 = −1; 90% of the gain is −1.75, reached at t = 3.
    // FQI's mean curve (slope 2.01) ends at −8.5 + 3·2.01 = −2.47: never.
    assert_eq!(field(&summary, "oracle", "steps_to_90_oracle"), "3");
    assert_eq!(field(&summary, "fqi-thesis", "steps_to_90_oracle"), "");
    // Regret: the best J per context is the oracle's last; the oracle's own regret at t is
    // 2.5·(3 − t), mean over t = 1..3 is 2.5.
    let regret: f64 = field(&summary, "oracle", "regret").parse().unwrap();
    assert!((regret - 2.5).abs() < 1e-12, "{regret}");

    let report = std::fs::read_to_string(root.join("report.md")).unwrap();
    assert!(report.contains("fixed(1) **(best fixed)**"), "{report}");
    assert!(
        report.contains("| fixed α | fixed(1) (at its grid's edge) |"),
        "{report}"
    );
    assert!(report.contains(&format!("{:.3} ± {:.3}", fqi.mean, fqi.half)));
    // Paired by seed, fqi-thesis − fixed(1) is 2·(1 + 0.02·s) − 0.02·s... above 0.
    assert!(
        report.contains("Does fqi-thesis beat the best fixed α, fixed(1)?")
            && report.contains("yes (the 95% interval is above 0)"),
        "{report}"
    );
    assert!(report.contains("| fqi-residual |"), "{report}");
    // The line search and the KL-adaptive step are families chosen on validation too.
    assert_eq!(field(&summary, "ls(0.01)", "chosen"), "ls");
    assert_eq!(field(&summary, "ls(0.1)", "chosen"), "");
    assert_eq!(field(&summary, "kl-adaptive(0.1)", "chosen"), "kla");
    assert!(
        report.contains("Does fqi-thesis beat the best line search δ, ls(0.01)?"),
        "{report}"
    );
    // On shifted contexts: fqi-thesis − fixed(1) = 2·(0.5 − 0.01·s − 1) per seed, so
    // −1.0 and −1.02: below 0.
    let shift = Estimate::of(&[-1.0, -1.02]);
    assert!(
        report.contains("## Shifted contexts")
            && report.contains(&format!(
                "| fixed(1) | {} | {} | no: it is lower (the 95% interval is below 0) |",
                Estimate::of(&[-8.5 + 2.0, -8.5 + 2.0]).show(),
                shift.show()
            )),
        "{report}"
    );
    // Every step recorded its KL (h²/100) and length (h), by meta-step in step_sizes.csv.
    let steps = std::fs::read_to_string(root.join("step_sizes.csv")).unwrap();
    assert!(
        steps.starts_with(
            "method,t,mean,ci_low,ci_high,kl,kl_ci_low,kl_ci_high,step_norm,step_norm_ci_low,step_norm_ci_high\n"
        ),
        "{steps}"
    );
    let row = steps.lines().find(|l| l.starts_with("ls(0.1),2,")).unwrap();
    let cells: Vec<f64> = row.split(',').skip(2).map(|v| v.parse().unwrap()).collect();
    assert_eq!((cells[0], cells[3], cells[6]), (2.0, 0.04, 2.0), "{row}");
    assert!(report.contains("| ls(0.01) | 1.500 | 0.0225 |"), "{report}");
    // The hindsight ceiling: mean J −3.5, 3.0 above the best fixed α (−6.5); ls(0.01) at
    // −6.3 has 0.2 / 3 of that gain.
    assert!(
        report.contains("## Ceilings")
            && report.contains("| (the best schedule in hindsight) | hindsight |")
            && report.contains("| ls(0.01) | -6.300 ± 0.000 | 0.07 |")
            && report.contains("| hindsight | -3.500 ± 0.000 | 1.00 |"),
        "{report}"
    );
    // How well validation ranks the learned rule's candidates.
    assert!(report.contains("rank correlation (Spearman)"), "{report}");
    for plot in [
        "returns_per_context",
        "step_sizes",
        "step_kl",
        "fqi_iterations",
        "baselines",
        "fixed_alphas",
        "ablations",
        "importances",
    ] {
        let png = std::fs::read(root.join("plots").join(format!("{plot}.png"))).unwrap();
        assert_eq!(&png[..4], b"\x89PNG", "{plot}");
    }
    // No meta-state ablation was scored: no plot of the learned rule alone, none named.
    assert!(!root.join("plots/meta_states.png").exists());
    assert!(!report.contains("meta_states.png"), "{report}");
    let importances = std::fs::read_to_string(root.join("importances_summary.csv")).unwrap();
    assert!(importances.contains("fqi-thesis,h,0.7"), "{importances}");

    // Rebuilt from the CSVs alone: the same report.
    std::fs::remove_file(root.join("summary.csv")).unwrap();
    std::fs::remove_dir_all(root.join("plots")).unwrap();
    write_experiment_report(&root).unwrap();
    assert_eq!(
        std::fs::read_to_string(root.join("report.md")).unwrap(),
        report
    );
    assert_eq!(
        std::fs::read_to_string(root.join("summary.csv")).unwrap(),
        summary
    );
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn an_experiment_from_before_the_validation_split_still_reports() {
    let (root, dir) = nav2d_experiment("experiment-v1", 1);
    let mut csv = format!("{}\n", metastep::experiment::EVALUATIONS_HEADER_V1);
    for (method, slope) in [("fqi", 1.0), ("fixed(1)", 0.5), ("fixed(2)", 0.8)] {
        for t in 0..3 {
            let h = if t == 0 { String::new() } else { "1".into() };
            csv += &format!("0,{method},0,{t},{},{h},0\n", -3.0 + slope * t as f64);
        }
    }
    std::fs::write(dir.evaluations_csv(), csv).unwrap();
    write_experiment_report(&root).unwrap();
    let summary = std::fs::read_to_string(root.join("summary.csv")).unwrap();
    assert_eq!(field(&summary, "fqi", "chosen"), "fqi");
    assert_eq!(field(&summary, "fixed(2)", "best_fixed"), "true");
    let report = std::fs::read_to_string(root.join("report.md")).unwrap();
    assert!(
        report.contains("chosen **on the reported contexts**"),
        "{report}"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_corrupt_evaluations_csv_names_its_line() {
    let (root, dir) = nav2d_experiment("experiment-corrupt", 1);
    let csv = dir.evaluations_csv();
    let header = std::fs::read_to_string(&csv).unwrap();
    std::fs::write(
        &csv,
        format!("{header}0,test,fqi,0,0,-3.5,,0,,\n0,test,fqi,0,1,oops,1,0,0.1,1\n"),
    )
    .unwrap();
    let err = write_experiment_report(&root).unwrap_err().to_string();
    assert!(
        err.contains("line 3") && err.contains("J is not a number"),
        "{err}"
    );
    std::fs::write(&csv, &header).unwrap();
    let err = write_experiment_report(&root).unwrap_err().to_string();
    assert!(err.contains("no scored seed"), "{err}");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_resume_keeps_the_complete_rows_of_the_scored_seeds_only() {
    let (root, dir) = nav2d_experiment("experiment-keep", 12);
    for seed in [1, 12] {
        dir.append(&SeedScores {
            seed,
            phases: Vec::new(),
            curves: vec![curve("fqi", 1.0, 0.5, 2.0, 0)],
            validation: Vec::new(),
            shift: Vec::new(),
            importances: vec![("fqi".into(), vec![("h".into(), 0.5)])],
        })
        .unwrap();
    }
    let complete = std::fs::read_to_string(dir.evaluations_csv()).unwrap();
    assert!(complete.contains("\n12,test,fqi,"));
    // Seed 12's rows are on disk but it was never recorded as scored, and a crash tore the
    // next append after its first character, "1", which would read as seed 1.
    std::fs::write(dir.evaluations_csv(), complete + "1").unwrap();
    dir.keep_seeds(&[1]).unwrap();
    let kept = std::fs::read_to_string(dir.evaluations_csv()).unwrap();
    let mut lines = kept.lines();
    assert_eq!(lines.next(), Some(metastep::experiment::EVALUATIONS_HEADER));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(
        rows.len(),
        2 * 4,
        "seed 1's rows: 2 contexts × 4 meta-steps"
    );
    assert!(rows.iter().all(|r| r.starts_with("1,")), "{kept}");
    let importances = std::fs::read_to_string(dir.importances_csv()).unwrap();
    assert_eq!(importances.lines().count(), 2, "{importances}");
    assert!(importances.lines().nth(1).unwrap().starts_with("1,"));
    std::fs::remove_dir_all(&root).unwrap();
}
