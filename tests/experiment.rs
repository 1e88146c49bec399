//! `metastep run --seeds K`: an experiment of independent runs over the process system,
//! scored and reported.

mod support;

use metastep::experiment::ExperimentDir;
use metastep_common::run::RunDir;
use std::collections::BTreeMap;
use support::*;

#[test]
fn an_experiment_scores_every_method_on_every_seed_and_its_report_rebuilds() {
    let base = scratch("experiment");
    let config = write_config(
        &base,
        8,
        "validation_contexts = 3\ntrust_region_deltas = [0.01, 1.0]\nhoof_kl_bounds = [0.1, 1.0]\n\
         line_search_deltas = [0.01, 1.0]\nkl_targets = [0.01]\n\
         shift = { low = [-2.0, -2.0], high = [2.0, 2.0], contexts = 2 }\nfit_both_runs = true\n\
         [run]\nrounds = 2",
    );
    let mut launch = Launch::with_config(&base, &config, 24, &["--seeds", "2", "--seed", "3"]);
    let status = launch.wait();
    assert!(status.success(), "launcher failed: {}", launch.log());
    let root = made_folder(&base);
    let dir = ExperimentDir::open(&root).unwrap();
    let info = dir.info().unwrap();
    assert_eq!((info.seeds, info.base_seed, info.runs.len()), (2, 3, 2));
    let mut generation_steps = 0;
    for (s, seed_runs) in info.runs.iter().enumerate() {
        let explore = seed_runs.explore.as_ref().expect("an exploration run");
        // The uniform run's tuples depend on no model: it collects without rounds and its
        // learner fits none (the experiment fits its rules itself); the ε-greedy run keeps
        // the configuration's two rounds and fits each round's model.
        for (path, explore_name, rounds, models) in [
            (&seed_runs.main, "uniform", 0, 0),
            (explore, "epsilon-greedy:0.3", 2, 2),
        ] {
            let run = RunDir::open(&root.join(path)).unwrap();
            let c = run.config().unwrap();
            assert_eq!(c.seed, 3 + s as u64);
            assert_eq!(c.run.explore.to_string(), explore_name);
            assert_eq!(c.run.rounds, rounds, "{explore_name}");
            // Every seed is scored on the experiment's held-out contexts.
            assert_eq!(c.eval.context_seed, Some(3));
            let sm = summary(&run);
            assert_eq!(sm.learner.model_versions, models, "{explore_name}");
            assert_eq!(sm.tuples_sent, 24 * 5);
            assert_eq!(sm.learner.tuples_accepted, sm.tuples_sent);
            // Every meta-step draws a batch of at least one step per trajectory.
            let sampled: u64 = sm.samplers.iter().map(|s| s.env_steps).sum();
            assert!(
                sampled >= sm.tuples_sent * c.npg.batch_size as u64,
                "{sampled}"
            );
            generation_steps += sampled + sm.evaluator.env_steps;
            assert_no_leftovers(&run);
        }
    }

    // Every method, seed, split, context and meta-step has its row.
    let csv = std::fs::read_to_string(dir.evaluations_csv()).unwrap();
    let mut methods: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut start: BTreeMap<(String, String, String), Vec<String>> = BTreeMap::new();
    let (mut rows, mut steps_made) = (0, 0u64);
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        rows += 1;
        steps_made += u64::from(f[4] != "0");
        let of_split = methods.entry(f[1].to_string()).or_default();
        if !of_split.iter().any(|m| m == f[2]) {
            of_split.push(f[2].to_string());
        }
        if f[4] == "0" {
            start
                .entry((f[0].to_string(), f[1].to_string(), f[3].to_string()))
                .or_default()
                .push(f[5].to_string());
        }
    }
    let expected = [
        "fqi-thesis-it1",
        "fqi-thesis",
        "fqi-residual-it1",
        "fqi-residual",
        "fixed(1)",
        "fixed(2)",
        "fixed(5)",
        "fixed(8)",
        "8/t",
        "kl(0.01)",
        "kl(1)",
        "ls(0.01)",
        "ls(1)",
        "kl-adaptive(0.01)",
        "hoof(0.1)",
        "hoof(1)",
        "oracle",
        "fqi[theta-grad]",
        "fqi[theta-context]",
        "fqi[gamma=0.5]",
        "fqi[reward=level]",
        "fqi[explore=epsilon-greedy:0.3]",
        "fqi-residual[explore=epsilon-greedy:0.3]",
        // `eval.fit_both_runs`: the residual fit on both runs' tuples.
        "fqi-residual[data=both]",
    ];
    assert_eq!(methods["test"], expected);
    // The validation contexts score every choice, and the oracle is none.
    let validation: Vec<&str> = expected
        .iter()
        .copied()
        .filter(|m| *m != "oracle")
        .collect();
    assert_eq!(methods["validation"], validation);
    // The shifted contexts score the same methods as validation.
    assert_eq!(methods["shift"], validation);
    assert_eq!(
        rows,
        2 * (expected.len() * 4 + validation.len() * (3 + 2)) * 6
    );
    // Common random numbers: within a seed, split and context every method starts from the
    // same scored J(θ₀); the splits are different contexts.
    assert_eq!(start.len(), 2 * (4 + 3 + 2));
    for (key, js) in &start {
        assert!(js.iter().all(|j| j == &js[0]), "{key:?}: {js:?}");
    }
    let first =
        |split: &str| start[&("0".to_string(), split.to_string(), "0".to_string())][0].clone();
    assert_ne!(first("test"), first("validation"));
    assert_ne!(first("test"), first("shift"));

    // The budget: the jobs' steps are the generation's, every scored meta-step drew a
    // training and a scoring batch, and the report sets the whole against its floor.
    let budget = &info.budget;
    let phase = |name: &str| budget.phases[name];
    assert_eq!(phase("generation").env_steps, generation_steps);
    let cfg = dir.config().unwrap();
    let per_step = (cfg.npg.batch_size + cfg.eval.score_batch) as u64;
    assert!(phase("scoring").env_steps >= steps_made * per_step);
    assert!(phase("refits").seconds > 0.0 && phase("refits").env_steps == 0);
    assert_eq!(
        budget.env_steps,
        budget.phases.values().map(|p| p.env_steps).sum::<u64>()
    );
    assert!(budget.cores >= 1 && budget.env_steps_per_s.is_some_and(|s| s > 0.0));
    assert!(phase("reports").seconds > 0.0);
    let report = std::fs::read_to_string(root.join("report.md")).unwrap();
    assert!(report.contains("## Where the time went"), "{report}");
    assert!(report.contains("× its floor"), "{report}");
    assert!(report.contains("2 of 2 seeds scored"), "{report}");
    assert!(
        report.contains("## Chosen on validation, reported on test"),
        "{report}"
    );
    assert!(report.contains("beat the best fixed α"), "{report}");
    assert!(report.contains("beat the best trust region δ"), "{report}");
    assert!(report.contains("beat the best line search δ"), "{report}");
    assert!(
        report.contains("beat the best KL-adaptive target"),
        "{report}"
    );
    assert!(report.contains("## Shifted contexts"), "{report}");
    assert!(report.contains("## What a step did"), "{report}");
    for f in ["summary.csv", "curves.csv", "regret.csv", "step_sizes.csv"] {
        assert!(root.join(f).is_file(), "{f}");
    }
    assert!(root.join("plots/baselines.png").is_file());
    // Resuming the finished experiment changes nothing.
    let before = snapshot(&root);
    let out = metastep_ok(&["run", "--resume", root.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("is complete: nothing to resume"));
    assert_eq!(snapshot(&root), before, "a file of the experiment changed");
    // `metastep report` rebuilds the same report from the CSVs.
    std::fs::remove_file(root.join("report.md")).unwrap();
    metastep_ok(&["report", "--run", root.to_str().unwrap()]);
    assert_eq!(
        std::fs::read_to_string(root.join("report.md")).unwrap(),
        report
    );
}

#[test]
fn an_unknown_preset_is_a_config_error_naming_the_presets() {
    let out = metastep()
        .args(["run", "--preset", "thesis-mars"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--preset") && err.contains("thesis-nav2d, thesis-minigolf, thesis-cartpole"),
        "{err}"
    );
}

#[test]
fn an_interrupted_experiment_resumes_keeping_what_it_scored() {
    use metastep_common::run::read_json;
    let base = scratch("experiment-resume");
    // Batches of 150 trajectories: a run works for a second or two, long enough to be
    // interrupted in the middle.
    let config = write_config(&base, 150, "[run]\nrefit_every = 100000");
    let mut launch = Launch::with_config(&base, &config, 1500, &["--seeds", "2"]);
    let root = wait_until("the experiment folder", || {
        let entry = std::fs::read_dir(base.join("runs"))
            .ok()?
            .flatten()
            .next()?;
        ExperimentDir::is_experiment(&entry.path()).then(|| entry.path())
    });
    let dir = ExperimentDir::open(&root).unwrap();
    // The launcher dies while seed 1's main run is sampling, after seed 0 was scored.
    let interrupted = wait_until("seed 1's main run to be sampling", || {
        let info = dir.info().ok()?;
        let run = RunDir::open(&root.join(&info.runs.get(1)?.main)).ok()?;
        let s = sampler_stats(&run, 0)?;
        (info.scored == [0] && s.tuples_acked > 0 && !s.finished).then_some(run)
    });
    signal(launch.pid(), libc::SIGKILL);
    launch.wait();
    let seed0 = dir.info().unwrap().runs[0].clone();
    let seed0_summary = std::fs::read_to_string(root.join(&seed0.main).join("summary.json"))
        .expect("seed 0's main run completed");

    let out = metastep_ok(&["run", "--resume", root.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("1 of 2 seeds scored"), "{err}");
    let info = dir.info().unwrap();
    assert_eq!(info.scored, [0, 1]);
    assert_eq!(info.runs.len(), 2);
    assert_eq!(info.runs[0], seed0, "seed 0's runs are kept");
    assert_eq!(
        std::fs::read_to_string(root.join(&seed0.main).join("summary.json")).unwrap(),
        seed0_summary,
        "seed 0's main run is not run again"
    );
    // Seed 1's main run was resumed, not made anew: four run folders in all.
    assert_eq!(root.join(&info.runs[1].main), interrupted.root());
    let run_folders = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .filter(|e| RunDir::open(&e.path()).is_ok())
        .count();
    assert_eq!(run_folders, 4);
    let resumed: metastep_common::run::Summary = read_json(&interrupted.summary_path()).unwrap();
    assert_eq!(
        resumed.learner.restarts, 1,
        "the learner reloaded the run's log"
    );
    assert!(resumed.learner.finished && resumed.evaluator.finished);
    for seed_runs in &info.runs {
        for path in [&seed_runs.main, seed_runs.explore.as_ref().unwrap()] {
            assert_no_leftovers(&RunDir::open(&root.join(path)).unwrap());
        }
    }

    // Each seed's rows once: seed 0's from before the interruption, seed 1's after.
    let csv = std::fs::read_to_string(dir.evaluations_csv()).unwrap();
    let mut rows_by_seed = BTreeMap::new();
    for line in csv.lines().skip(1) {
        *rows_by_seed
            .entry(line.split(',').next().unwrap().to_string())
            .or_insert(0) += 1;
    }
    let seeds: Vec<&String> = rows_by_seed.keys().collect();
    assert_eq!(seeds, ["0", "1"]);
    assert_eq!(rows_by_seed["0"], rows_by_seed["1"]);
    let report = std::fs::read_to_string(root.join("report.md")).unwrap();
    assert!(report.contains("2 of 2 seeds scored"), "{report}");
}

#[test]
fn a_pretrained_experiment_meta_trains_nothing_and_scores_the_shipped_rule_beside_the_defaults() {
    use metastep_common::pretrained::Shipped;
    let base = scratch("experiment-pretrained");
    let config = write_config(
        &base,
        8,
        "validation_contexts = 2\ntrust_region_deltas = [0.01]\nhoof_kl_bounds = [1.0]\n\
         line_search_deltas = [0.01]\nkl_targets = [0.01]\nfixed_alphas = [2.0, 8.0]",
    );
    let mut launch =
        Launch::with_config(&base, &config, 1, &["--rule", "pretrained", "--seeds", "2"]);
    let status = launch.wait();
    assert!(status.success(), "launcher failed: {}", launch.log());
    let root = made_folder(&base);
    let dir = ExperimentDir::open(&root).unwrap();
    let info = dir.info().unwrap();
    // No seed ran a job: no run folder, no generation, and the shipped rule's card recorded.
    assert!(info.runs.is_empty());
    assert_eq!(info.scored, vec![0, 1]);
    assert!(!info.budget.phases.contains_key("generation"));
    let shipped = Shipped::load("suite").unwrap();
    let used = info.pretrained.as_ref().expect("the shipped rule recorded");
    assert_eq!((used.name.as_str(), &used.card), ("suite", &shipped.card));
    let dirs = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .filter(|e| e.path().is_dir() && e.file_name() != "plots")
        .count();
    assert_eq!(
        dirs, 0,
        "an experiment of the shipped rule makes no run folder"
    );
    // Scored in the rule's meta-MDP; the user's step-size range and grids stay.
    let cfg = dir.config().unwrap();
    assert_eq!(cfg.meta.meta_state.to_string(), "task-free");
    assert!(cfg.meta.kl_action.is_some());
    assert_eq!(cfg.meta.h_max, 8.0);

    let csv = std::fs::read_to_string(dir.evaluations_csv()).unwrap();
    let mut test: Vec<String> = Vec::new();
    let mut pretrained_h = Vec::new();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f[1] == "test" && !test.iter().any(|m| m == f[2]) {
            test.push(f[2].to_string());
        }
        if f[2] == "pretrained" && f[4] != "0" {
            pretrained_h.push(f[6].parse::<f64>().unwrap());
        }
    }
    // The card's κ, then the other κs validation may choose instead, then the baselines.
    let mut expected: Vec<String> = vec!["pretrained".into()];
    expected.extend(
        metastep_method::suite::leave_one_out::CAUTION
            .iter()
            .filter(|&&k| k != shipped.card.kappa)
            .map(|&k| metastep_common::pretrained::variant(k)),
    );
    assert_eq!(expected.len(), 4);
    expected.extend(
        [
            "fixed(2)",
            "fixed(8)",
            "8/t",
            "kl(0.01)",
            "ls(0.01)",
            "kl-adaptive(0.01)",
            "hoof(1)",
            "oracle",
            "default:kl(0.01)",
            "default:ls(0.01)",
            "default:kl-adaptive(0.008)",
            "default:hoof(0.5)",
            "default:fixed(8)",
            "default:fixed(2)",
        ]
        .map(String::from),
    );
    assert_eq!(test, expected);
    // The rule's steps are the meta-episode's steps of its KL budgets: finite, in range.
    assert_eq!(pretrained_h.len(), 2 * (4 + 2) * 5);
    assert!(
        pretrained_h
            .iter()
            .all(|h| h.is_finite() && (0.0..=8.0).contains(h)),
        "{pretrained_h:?}"
    );
    let report = std::fs::read_to_string(root.join("report.md")).unwrap();
    assert!(report.contains("shipped rule `suite`"), "{report}");
    assert!(report.contains("beat the best fixed α"), "{report}");
    assert!(
        report.contains("kl(0.01) at its library's default"),
        "{report}"
    );
    // The rule against the defaults is plotted; the shipped model has one iteration and no
    // ablation was scored, so no plot shows the rule alone.
    assert!(root.join("plots/defaults.png").is_file());
    for alone in ["fqi_iterations", "meta_states", "ablations"] {
        assert!(!root.join(format!("plots/{alone}.png")).exists(), "{alone}");
    }
}
