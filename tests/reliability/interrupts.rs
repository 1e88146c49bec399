//! Ctrl-C, SIGINT and a dead launcher: a stop keeps the data, and a resume completes the run exactly.

use super::*;

#[test]
fn resuming_a_finished_run_changes_no_file() {
    let base = scratch("resume-finished");
    let config = write_config(&base, 10, "[run]\nrefit_every = 100");
    let mut launch = Launch::with_config(&base, &config, 20, &[]);
    let run = launch.run_dir();
    assert!(launch.wait().success(), "{}", launch.log());
    let before = snapshot(run.root());
    let out = metastep_ok(&["run", "--resume", run.root().to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("is complete: nothing to resume"), "{err}");
    assert_eq!(snapshot(run.root()), before, "a file changed");
    assert_no_leftovers(&run);
}

#[test]
fn sigint_stops_every_process_and_keeps_the_data() {
    let (mut launch, run) = start_heavy("sigint", "[run]\nrefit_every = 100000", 100000);
    flowing(&run);
    let processes: Vec<(String, u32)> = run
        .recorded_pids()
        .unwrap()
        .into_iter()
        .map(|(role, pid)| (role.to_string(), pid))
        .collect();
    assert!(
        ["learner", "evaluator", "sampler"]
            .iter()
            .all(|r| processes.iter().any(|(role, _)| role.starts_with(r))),
        "{processes:?}"
    );
    let sent = Instant::now();
    signal(launch.pid(), libc::SIGINT);
    let status = launch.wait();
    // A bound, not a timing (each child flushes within a few seconds on an idle machine):
    // generous, so that two busy cores cannot fail it.
    let took = sent.elapsed();
    assert!(took < Duration::from_secs(60), "stopping took {took:?}");
    // As shells report Ctrl-C, and with the way to continue.
    assert_eq!(status.code(), Some(130), "{}", launch.log());
    let resume = format!("metastep run --resume {}", run.root().display());
    assert!(launch.log().contains(&resume), "{}", launch.log());
    // Every process of the run has ended, not only the launcher.
    for (role, pid) in &processes {
        assert!(!children_alive(*pid), "{role} {pid} is still alive");
    }
    // What was accepted is in the log, intact, and the summary says what happened.
    let s = summary(&run);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert_eq!(logged.torn_tail_at, None);
    assert_eq!(logged.tuples.len() as u64, s.learner.tuples_accepted);
    assert!(s.learner.tuples_accepted > 0);
    for x in &s.samplers {
        assert!(
            x.tuples_acked
                <= s.learner
                    .accepted_by_sampler
                    .get(&x.id)
                    .copied()
                    .unwrap_or(0)
        );
    }
    assert_no_leftovers(&run);
}

#[test]
fn a_run_whose_launcher_was_killed_resumes() {
    let (mut launch, run) = start_heavy("resume", "[run]\nrefit_every = 100000", 3000);
    flowing(&run);
    let learner = wait_until("the learner's pid", || pid_of("learner", &run));
    signal(launch.pid(), libc::SIGKILL);
    launch.wait();
    // Its children end with it (they are told when the launcher dies).
    wait_until("the learner to end", || {
        (!children_alive(learner)).then_some(())
    });
    let before = read_tuple_log(&run.tuple_log()).unwrap().tuples.len();
    metastep_ok(&["run", "--resume", run.root().to_str().unwrap()]);
    let s = summary(&run);
    assert_eq!(s.learner.restarts, 1);
    assert_per_sampler_accounting(&s);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert!(logged.tuples.len() >= before);
    assert_eq!(logged.tuples.len() as u64, s.learner.tuples_accepted);
    assert!(s.evaluator.finished);
    assert_the_budget_holds_exactly(&logged.tuples, 3000 * 5);
    assert_no_leftovers(&run);
}

/// Ctrl-C in the middle of a job, then `--resume`: the run ends with exactly the configured
/// number of tuples, and nothing is listed under `problems`.
#[test]
fn ctrl_c_then_resume_ends_with_exactly_the_configured_tuples() {
    let (mut launch, run) = start_heavy("sigint-resume", "[run]\nrefit_every = 100000", 3000);
    flowing(&run);
    signal(launch.pid(), libc::SIGINT);
    assert_eq!(launch.wait().code(), Some(130), "{}", launch.log());
    let stopped = read_tuple_log(&run.tuple_log()).unwrap().tuples.len();
    assert!(stopped < 15_000, "the job had ended before Ctrl-C");
    let base = scratch("sigint-resume-again");
    let mut resumed = Launch::start(&base, &["--resume", run.root().to_str().unwrap()]);
    assert!(resumed.wait().success(), "{}", resumed.log());
    let s = summary(&run);
    assert!(s.problems.is_empty(), "{:?}", s.problems);
    assert_eq!(s.tuples_sent, 15_000);
    assert_eq!(
        s.samplers.iter().map(|x| x.meta_episodes).sum::<u64>(),
        3000
    );
    // Both launches are accounted for, in order, and the wall time is theirs together.
    let how: Vec<_> = s
        .segments
        .iter()
        .map(|g| (g.how.as_str(), g.ended.as_deref()))
        .collect();
    assert_eq!(
        how,
        [("start", Some("stopped")), ("resume", Some("completed"))]
    );
    assert!(s.segments.iter().all(|g| g.seconds > 0.0));
    let total: f64 = s.segments.iter().map(|g| g.seconds).sum();
    assert!((s.wall_seconds - total).abs() < 1e-9);
    assert_the_budget_holds_exactly(&read_tuple_log(&run.tuple_log()).unwrap().tuples, 15_000);
    assert_no_leftovers(&run);
}

/// Ctrl-C at any moment is a stop, never a crash: sent to the launcher alone or, as a
/// terminal sends it, to the whole process group (every child gets it too), the launcher
/// exits with 130 and the resume command, restarts nothing, and the resume ends with exactly
/// the budget.
#[test]
fn ctrl_c_at_any_moment_to_the_launcher_or_its_group_is_a_stop_and_resumes_exactly() {
    let moments = [
        Moment::AtStart,
        Moment::Sampling,
        Moment::FinalRefit,
        Moment::FinalScore,
        Moment::Summary,
    ];
    for moment in moments {
        for group in [false, true] {
            let name = format!(
                "ctrl-c-{moment:?}-{}",
                if group { "group" } else { "launcher" }
            );
            // One final refit of every tuple (refit_every above the budget), long enough to
            // be caught in.
            let base = scratch(&name);
            let config = write_config(&base, 150, "[run]\nrefit_every = 100000");
            let env: Vec<_> = moment
                .hold()
                .map(|h| ("METASTEP_HOLD_AT", h))
                .into_iter()
                .collect();
            let mut launch = Launch::with_config_env(&base, &config, 1200, &[], &env);
            let run = launch.run_dir();
            match moment {
                Moment::AtStart => {}
                Moment::FinalScore | Moment::Summary => {
                    let mark = run.root().join(format!("hold.{}", moment.hold().unwrap()));
                    wait_until("the run to reach the moment", || {
                        mark.exists().then_some(())
                    });
                }
                Moment::Sampling => flowing(&run),
                Moment::FinalRefit => wait_until("the final refit", || {
                    let log = std::fs::read_to_string(run.log_path("learner")).ok()?;
                    log.contains("finish requested").then_some(())
                }),
            }
            if group {
                // SAFETY: killpg on the process group the test made for this launcher.
                let sent = unsafe { libc::killpg(launch.pid() as libc::pid_t, libc::SIGINT) };
                assert_eq!(sent, 0, "killpg");
            } else {
                signal(launch.pid(), libc::SIGINT);
            }
            let status = launch.wait();
            let log = launch.log();
            let at = format!("{moment:?}, group {group}");
            assert_eq!(status.code(), Some(130), "{at}: {log}");
            let resume = format!("metastep run --resume {}", run.root().display());
            assert!(log.contains(&resume), "{at}: no resume hint: {log}");
            assert!(
                !log.contains("restarting"),
                "{at}: a stopped child was restarted: {log}"
            );
            assert_no_leftovers(&run);
            let base = scratch(&format!("{name}-again"));
            let mut resumed = Launch::start(&base, &["--resume", run.root().to_str().unwrap()]);
            assert!(resumed.wait().success(), "{at}: {}", resumed.log());
            let s = summary(&run);
            assert!(s.problems.is_empty(), "{at}: {:?}", s.problems);
            assert_the_budget_holds_exactly(
                &read_tuple_log(&run.tuple_log()).unwrap().tuples,
                6_000,
            );
        }
    }
}

#[test]
fn a_resume_waits_for_the_interrupted_runs_processes_to_end() {
    let (mut launch, run) = start_heavy("resume-wait", "[run]\nrefit_every = 100000", 3000);
    flowing(&run);
    // A sampler that outlives the launcher: an attached one, which keeps working (and then
    // waits up to `run.ack_timeout_s` for a learner) when the job's launcher dies. (A stopped
    // sampler would not do: when the launcher dies its process group is orphaned, and the
    // kernel sends a stopped member SIGHUP and SIGCONT.)
    let (mut attach, sampler) = attach_one(&run);
    signal(launch.pid(), libc::SIGKILL);
    launch.wait();
    let base = scratch("resume-wait-again");
    let mut resumed = Launch::start(&base, &["--resume", run.root().to_str().unwrap()]);
    wait_until("the resume to wait for the sampler", || {
        let log = resumed.log();
        (log.contains("waiting for the processes of the interrupted run to end")
            && log.contains(&format!("sampler {sampler}")))
        .then_some(())
    });
    assert!(
        children_alive(sampler),
        "the resume waited for a live sampler"
    );
    // Let it go: with `attach` gone the sampler is told (its parent died) and ends.
    attach.0.kill().unwrap();
    let status = resumed.wait();
    assert!(status.success(), "{}", resumed.log());
    let s = summary(&run);
    assert_per_sampler_accounting(&s);
    assert!(s.evaluator.finished);
    assert_no_leftovers(&run);
}

#[test]
fn a_run_whose_launcher_died_before_starting_samplers_resumes_with_all_of_them() {
    use metastep_common::run::RunDir;
    use metastep_method::config::Config;
    use metastep_method::env::EnvKind;
    // A run folder as a launcher leaves it when it dies right after making it: no sampler
    // has claimed an id yet.
    let base = scratch("resume-unstarted");
    let mut config = Config::for_env(EnvKind::Nav2d);
    config.npg.batch_size = 8;
    config.data.meta_episodes = 24;
    config.data.meta_horizon = 5;
    config.fqi.iterations = 2;
    config.fqi.trees.n_trees = 8;
    config.eval.contexts = 4;
    config.eval.meta_horizon = 5;
    let run = RunDir::create(&base, "t", &config).unwrap();
    metastep_ok(&["run", "--resume", run.root().to_str().unwrap()]);
    let s = summary(&run);
    assert_eq!(s.samplers.len(), config.run.samplers);
    assert_per_sampler_accounting(&s);
    assert_eq!(s.learner.tuples_accepted, 24 * 5);
    assert!(s.evaluator.finished);
    assert_no_leftovers(&run);
}

#[test]
fn what_a_killed_run_left_is_cleaned_by_the_next_start() {
    let base = scratch("leftovers");
    let config = write_config(&base, 150, "[run]\nrefit_every = 100000");
    let (a, b) = (base.join("a"), base.join("b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    let mut first = Launch::with_config(&a, &config, 100000, &[]);
    let killed = first.run_dir();
    flowing(&killed);
    let learner = wait_until("the learner's pid", || pid_of("learner", &killed));
    // Kill the launcher alone: its children end with it, its files stay.
    signal(first.pid(), libc::SIGKILL);
    first.wait();
    wait_until("the learner to end", || {
        (!children_alive(learner)).then_some(())
    });
    let samplers: Vec<u32> = killed
        .claimed_samplers()
        .unwrap()
        .into_iter()
        .filter_map(|c| c.1)
        .collect();
    wait_until("the samplers to end", || {
        samplers.iter().all(|&p| !children_alive(p)).then_some(())
    });
    // (Whether its files are still there now depends on other tests' launchers, which reap
    // dead runs too when they start: only the state after the next start is asserted.)
    // The next run's start removes them.
    let mut second = Launch::with_config(&b, &config, 20, &[]);
    let run = second.run_dir();
    assert!(second.wait().success(), "{}", second.log());
    assert_no_leftovers(&killed);
    assert_no_leftovers(&run);
}
