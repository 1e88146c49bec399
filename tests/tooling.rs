//! The tools around a run, as a user meets them: `status` from another shell while a job
//! runs, `export`, `compare`, and the messages bad input gets.

mod support;

use metastep::experiment::ExperimentDir;
use metastep_common::run::{read_scores, read_tuple_log, RunDir};
use metastep_method::tuple::Dataset;
use support::*;

fn stdout(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stdout).to_string()
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).to_string()
}

#[test]
fn status_shows_a_running_job_from_another_process_then_its_stop() {
    // A budget it will not reach: the test stops it.
    let (mut launch, run) = start_heavy(
        "status",
        "[run]\nrefit_every = 20\nexplore = \"epsilon-greedy:0.5\"",
        100_000,
    );
    // Real events: the learner's stats are written and the evaluator scored a model.
    wait_until("learner stats and a scored model", || {
        let text = std::fs::read_to_string(run.root().join("evaluator.json")).ok()?;
        (text.contains("\"latest\": {") && run.root().join("learner.json").exists()).then_some(())
    });
    let root = run.root().to_str().unwrap();
    let live = stdout(&metastep_ok(&["status", "--run", root]));
    assert!(live.contains("state: running (launcher pid"), "{live}");
    for want in [
        "\n  0 ",
        "\n  1 ",
        "learner: dataset ",
        "evaluator: latest v",
        "ETA ",
    ] {
        assert!(live.contains(want), "no {want:?} in\n{live}");
    }
    signal(launch.pid(), libc::SIGINT);
    assert_eq!(launch.wait().code(), Some(130), "{}", launch.log());
    // --watch on a run that is not running prints once and returns.
    let stopped = stdout(&metastep_ok(&["status", "--run", root, "--watch", "1"]));
    assert!(stopped.contains("state: stopped"), "{stopped}");
    assert!(stopped.contains("metastep run --resume"), "{stopped}");
    assert_eq!(stopped.matches("state:").count(), 1, "{stopped}");
    assert_no_leftovers(&run);
}

#[test]
fn status_of_a_completed_run_shows_every_tuple() {
    let base = scratch("status-done");
    let config = write_config(&base, 5, "");
    let mut launch = Launch::with_config(&base, &config, 8, &[]);
    let run = launch.run_dir();
    assert!(launch.wait().success(), "{}", launch.log());
    let done = stdout(&metastep_ok(&[
        "status",
        "--run",
        run.root().to_str().unwrap(),
    ]));
    assert!(done.contains("state: completed"), "{done}");
    let acked = summary(&run).tuples_acked;
    assert_eq!(acked, 40);
    assert!(
        done.contains("progress: 40/40 tuples (100%), done"),
        "{done}"
    );
    assert!(
        !done.contains("ETA"),
        "a completed run waits for nothing: {done}"
    );
    assert_eq!(done.matches(" finished\n").count(), 2, "{done}");
}

#[test]
fn a_folder_that_is_not_a_run_is_named_as_such_once() {
    let base = scratch("not-a-run");
    let missing = base.join("missing");
    for cmd in ["status", "report"] {
        let out = metastep()
            .args([cmd, "--run", missing.to_str().unwrap()])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{cmd}");
        let err = stderr(&out);
        assert!(err.contains("is not a run folder"), "{cmd}: {err}");
        assert_eq!(err.matches("No such file").count(), 0, "{cmd}: {err}");
    }
    // A folder that exists but holds no run says what is missing.
    let out = metastep()
        .args(["status", "--run", base.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(stderr(&out).contains("no run.json"), "{}", stderr(&out));
    assert!(RunDir::open(&base).is_err());
}

#[test]
fn a_config_file_error_names_the_field_the_file_and_the_line() {
    let base = scratch("config-errors");
    let cases = [
        (
            "[npg]\nbatch_size = -5\n",
            "`npg.batch_size`",
            "line 2",
            "whole number",
        ),
        (
            "env = \"nav2d\"\n[fqi]\niterashuns = 3\n",
            "`fqi.iterashuns`",
            "line 3",
            "unknown field",
        ),
        (
            "[fqi.trees]\nn_trees = \"many\"\n",
            "`fqi.trees.n_trees`",
            "line 2",
            "string",
        ),
        (
            "[npg]\n\nbatch_size = 0\n",
            "`npg.batch_size`",
            "line 3",
            ">= 1",
        ),
        (
            "[npg\nbatch_size = 5\n",
            "bad.toml`",
            "line 1",
            "unclosed table",
        ),
    ];
    for (text, field, line, what) in cases {
        let path = base.join("bad.toml");
        std::fs::write(&path, text).unwrap();
        let out = metastep()
            .args(["run", "--config", path.to_str().unwrap(), "--out"])
            .arg(base.join("runs"))
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{text}");
        let err = stderr(&out);
        for want in [field, line, what, path.to_str().unwrap()] {
            assert!(err.contains(want), "{text:?}: no {want:?} in {err}");
        }
        assert_eq!(err.lines().count(), 1, "{err}");
    }
    assert!(
        !base.join("runs").exists(),
        "nothing is made for a bad config"
    );
}

#[test]
fn a_run_records_its_provenance() {
    let base = scratch("provenance");
    let config = write_config(&base, 5, "");
    let mut launch = Launch::with_config(&base, &config, 4, &["--seed", "3"]);
    let run = launch.run_dir();
    assert!(launch.wait().success(), "{}", launch.log());
    let info = run.info().unwrap();
    assert_eq!(info.metastep_version, env!("CARGO_PKG_VERSION"));
    // The commit this checkout is at (the binary was built from it), or `unknown` outside one.
    let head = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map_or("unknown".to_string(), |o| {
            String::from_utf8_lossy(&o.stdout).trim().to_string()
        });
    // CI runs in a clone: there the comparison must not be `unknown` against `unknown`.
    if std::env::var_os("CI").is_some_and(|v| v == "true") {
        assert_ne!(head, "unknown", "CI runs in a git checkout");
    }
    assert_eq!(info.git_commit, head);
    assert!(
        info.command_line.iter().any(|a| a == "--seed"),
        "{:?}",
        info.command_line
    );
    assert!(
        info.command_line.iter().any(|a| a == "run"),
        "{:?}",
        info.command_line
    );
}

/// A small experiment of 2 seeds from root seed 3 in `base/runs`; its folder.
fn small_experiment(base: &std::path::Path) -> std::path::PathBuf {
    let config = write_config(
        base,
        8,
        "validation_contexts = 3\ntrust_region_deltas = [0.01, 1.0]",
    );
    let mut launch = Launch::with_config(base, &config, 24, &["--seeds", "2", "--seed", "3"]);
    assert!(launch.wait().success(), "launcher failed: {}", launch.log());
    std::fs::read_dir(base.join("runs"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| ExperimentDir::is_experiment(p))
        .unwrap()
}

#[test]
fn compare_pairs_experiments_by_seed_and_says_when_it_cannot() {
    let (base_a, base_b) = (scratch("compare-a"), scratch("compare-b"));
    let (a, b) = (small_experiment(&base_a), small_experiment(&base_b));
    let out = scratch("compare-out");
    let read = |dirs: &[&std::path::Path]| {
        let mut args = vec!["compare".to_string()];
        args.extend(dirs.iter().map(|d| d.to_str().unwrap().to_string()));
        args.extend(["--out".to_string(), out.to_str().unwrap().to_string()]);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let md = std::path::PathBuf::from(stdout(&metastep_ok(&args)).trim());
        let folder = md.parent().unwrap().to_path_buf();
        assert!(folder.join("compare.png").is_file());
        let csv = std::fs::read_to_string(folder.join("compare.csv")).unwrap();
        (std::fs::read_to_string(&md).unwrap(), csv)
    };
    // Two experiments of one configuration: the same seeds, so paired, and the same numbers.
    let (md, csv) = read(&[&a, &b]);
    assert!(md.contains("paired by seed"), "{md}");
    let rows: Vec<Vec<String>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    let families: Vec<&str> = rows.iter().map(|r| r[0].as_str()).collect();
    assert_eq!(
        families,
        ["fqi", "fqi", "fixed", "fixed", "kl", "kl", "hoof", "hoof"]
    );
    for pair in rows.chunks(2) {
        assert_eq!(pair[0][2], pair[1][2], "the same choice on the same data");
        assert_eq!(pair[0][4], pair[1][4]);
        assert_eq!(
            (pair[0][6].as_str(), pair[1][6].as_str()),
            ("", "0"),
            "{pair:?}"
        );
    }
    // The same data under other root seeds: nothing to pair.
    let base_c = scratch("compare-c");
    let c = base_c.join("other-seeds");
    assert!(std::process::Command::new("cp")
        .args(["-r", a.to_str().unwrap(), c.to_str().unwrap()])
        .status()
        .unwrap()
        .success());
    let info_path = c.join("experiment.json");
    let info = std::fs::read_to_string(&info_path).unwrap();
    std::fs::write(
        &info_path,
        info.replace("\"base_seed\": 3", "\"base_seed\": 5"),
    )
    .unwrap();
    let (md, csv) = read(&[&a, &c]);
    assert!(md.contains("do not share their seeds"), "{md}");
    assert!(csv.lines().skip(1).all(|l| l.ends_with(",,")), "{csv}");
    // Runs and experiments do not mix.
    let run = a.join(
        std::fs::read_dir(&a)
            .unwrap()
            .flatten()
            .find(|e| e.path().join("run.json").exists())
            .unwrap()
            .file_name(),
    );
    let mixed = metastep()
        .args([
            "compare",
            a.to_str().unwrap(),
            run.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!mixed.status.success());
    assert!(
        stderr(&mixed).contains("either experiments or runs"),
        "{}",
        stderr(&mixed)
    );
    // An experiment's own jobs score nothing: comparing them says so and points at the
    // experiments, rather than writing a table of empty rows.
    let jobs: Vec<std::path::PathBuf> = std::fs::read_dir(&a)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("run.json").exists())
        .collect();
    assert!(jobs.len() >= 2, "{jobs:?}");
    let unscored = metastep()
        .args([
            "compare",
            jobs[0].to_str().unwrap(),
            jobs[1].to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!unscored.status.success());
    let err = stderr(&unscored);
    assert!(
        err.contains("run.evaluate = false") && err.contains(jobs[0].to_str().unwrap()),
        "{err}"
    );
    // Neither refusal left a folder beside the comparisons that were written.
    let folders = std::fs::read_dir(&out).unwrap().flatten().count();
    assert_eq!(folders, 2, "one folder for each comparison made");
}

#[test]
fn export_writes_the_tuples_fqi_reads_and_the_scores_in_long_format() {
    let base = scratch("export");
    let config = write_config(&base, 5, "");
    let mut launch = Launch::with_config(&base, &config, 12, &[]);
    let run = launch.run_dir();
    assert!(launch.wait().success(), "{}", launch.log());
    let root = run.root().to_str().unwrap();
    let said = stdout(&metastep_ok(&["export", "--run", root]));
    assert!(said.contains("60 tuples"), "{said}");
    // The tuples: what the learner fit, in its order, as the fqi_csv example reads them.
    let exported = Dataset::read_csv(&run.root().join("export/tuples.csv")).unwrap();
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    let data = Dataset::from_tuples(&logged.tuples).unwrap().canonical();
    assert_eq!(exported.len(), 60);
    assert_eq!(exported.x, data.x);
    assert_eq!(exported.x_next, data.x_next);
    assert_eq!(exported.h, data.h);
    assert_eq!(exported.reward, data.reward);
    assert_eq!(exported.episode, data.episode);
    // The scores: one row a method (or version) and meta-step, the numbers of scores.csv.
    let wide = read_scores(&run.scores_csv()).unwrap();
    let long = std::fs::read_to_string(run.root().join("export/scores.csv")).unwrap();
    let mut lines = long.lines();
    assert_eq!(lines.next(), Some("method,version,dataset_size,t,j"));
    let expected: Vec<String> = wide
        .iter()
        .flat_map(|r| {
            let opt = |v: Option<u64>| v.map_or(String::new(), |v| v.to_string());
            r.curve.iter().enumerate().map(move |(t, j)| {
                format!(
                    "{},{},{},{t},{j}",
                    r.method,
                    opt(r.version),
                    opt(r.dataset_size)
                )
            })
        })
        .collect();
    assert_eq!(lines.map(String::from).collect::<Vec<_>>(), expected);
    // A run that is not there is named as such.
    let out = metastep()
        .args(["export", "--run", "/nonexistent-run"])
        .output()
        .unwrap();
    assert!(
        stderr(&out).contains("is not a run folder"),
        "{}",
        stderr(&out)
    );
}

/// A build without the feature `remote` says how to get it, instead of "unexpected argument".
#[cfg(not(feature = "remote"))]
#[test]
fn the_remote_flags_name_the_feature_they_need() {
    let base = scratch("no-remote");
    for args in [
        vec![
            "run",
            "--listen",
            "tcp/127.0.0.1:1",
            "--out",
            base.to_str().unwrap(),
        ],
        vec!["attach", "--connect", "tcp/127.0.0.1:1"],
    ] {
        let out = metastep().args(&args).output().unwrap();
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--features remote"), "{args:?}: {err}");
    }
    assert!(
        std::fs::read_dir(&base).unwrap().next().is_none(),
        "no run folder made"
    );
}
