//! The tools around a run, as a user meets them: `status` from another shell while a job
//! runs, `export`, `compare`, and the messages bad input gets.

mod support;

use metastep_common::run::RunDir;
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
    assert!(done.contains("progress: 40/40 tuples (100%)"), "{done}");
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
