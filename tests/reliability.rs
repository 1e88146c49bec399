//! Crashes, restarts, bad input and isolation: nothing acknowledged is lost, every bad payload
//! is counted, nothing is left in shared memory.

mod support;

use metastep_common::ipc::Bus;
use metastep_common::run::read_tuple_log;
use metastep_common::wire;
use metastep_method::config::Durability;
use std::time::{Duration, Instant};
use support::*;

/// Waits until the run is flowing: sampler 0 has acknowledged tuples.
fn flowing(run: &metastep_common::run::RunDir) {
    wait_until("acknowledged tuples", || {
        sampler_stats(run, 0).filter(|s| s.tuples_acked > 0)
    });
}

fn assert_exact_accounting(s: &metastep_common::run::Summary) {
    assert!(s.samplers.iter().all(|x| x.finished), "{:?}", s.samplers);
    assert_eq!(
        s.learner.tuples_accepted, s.tuples_acked,
        "accepted vs acknowledged"
    );
    assert_eq!(s.tuples_acked, s.tuples_sent, "acknowledged vs sent");
}

/// Kills the run's learner (`kill -9`) and waits for the run to complete: the learner was
/// restarted once and the accounting is exact.
fn kill_the_learner_once(
    launch: &mut Launch,
    run: &metastep_common::run::RunDir,
) -> metastep_common::run::Summary {
    let pid = wait_until("the learner's pid", || pid_of("learner", run));
    signal(pid, libc::SIGKILL);
    assert!(launch.wait().success(), "{}", launch.log());
    let s = summary(run);
    assert_eq!(s.learner.restarts, 1);
    assert_exact_accounting(&s);
    s
}

#[test]
fn a_killed_learner_is_restarted_and_resumes_from_its_log() {
    let (mut launch, run) = start_heavy("learner-kill", "[run]\nrefit_every = 100000", 4000);
    flowing(&run);
    let s = kill_the_learner_once(&mut launch, &run);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert_eq!(logged.tuples.len() as u64, s.learner.tuples_accepted);
    assert_eq!(s.learner.tuples_accepted, 4000 * 5);
    assert!(s.evaluator.finished && s.evaluator.versions_scored >= 1);
    assert_no_leftovers(&run);
}

#[test]
fn a_learner_killed_during_the_final_refit_is_restarted_and_the_run_completes() {
    // A final refit that lasts seconds (5 iterations of 2 × 40 trees on 12 000 tuples), so
    // that the kill lands inside it on a busy machine too.
    let base = scratch("learner-final-kill");
    let config = base.join("final.toml");
    std::fs::write(
        &config,
        "env = \"nav2d\"\n[npg]\nbatch_size = 10\n[data]\nmeta_horizon = 5\n\
         [fqi]\niterations = 5\n[fqi.trees]\nn_trees = 40\n\
         [eval]\ncontexts = 4\nmeta_horizon = 5\n[run]\nrefit_every = 5000\n",
    )
    .unwrap();
    let mut launch = Launch::with_config(&base, &config, 2400, &[]);
    let run = launch.run_dir();
    // The samplers have ended and the learner has taken the finish request: its last refit.
    wait_until("the final refit", || {
        let log = std::fs::read_to_string(run.log_path("learner")).ok()?;
        log.contains("finish requested").then_some(())
    });
    // What a learner killed while writing a model leaves: the start of a model in a
    // temporary file beside the published ones (the rename never happened).
    let torn = run.model_path(9).with_extension("tmp999999");
    std::fs::write(&torn, b"MSTM\x03\x00 half a model").unwrap();
    let s = kill_the_learner_once(&mut launch, &run);
    assert!(
        !torn.exists(),
        "the restarted learner removed the torn temporary model"
    );
    // Every version was published once: models/v1..vK, each file its own version, each
    // fit on more tuples than the one before, the last on all of them.
    let k = s.learner.model_versions;
    let mut sizes = Vec::new();
    for v in 1..=k {
        let blob = run.load_model(v).unwrap();
        assert_eq!(blob.version, v);
        sizes.push(blob.dataset_size);
    }
    assert!(sizes.windows(2).all(|w| w[0] < w[1]), "{sizes:?}");
    assert_eq!(sizes.last(), Some(&s.learner.tuples_accepted));
    assert_eq!(run.latest_model_version(), Some(k));
    assert_eq!(s.evaluator.latest.as_ref().map(|l| l.version), Some(k));
    // A completed run keeps its record, not its running state.
    for f in ["finishing", "learner.pid", "evaluator.pid"] {
        assert!(!run.root().join(f).exists(), "{f} left in a finished run");
    }
    assert_no_leftovers(&run);
}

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
fn a_killed_evaluator_is_restarted_and_the_run_completes() {
    let (mut launch, run) = start_heavy("evaluator-kill", "[run]\nrefit_every = 100000", 3000);
    flowing(&run);
    // Once the baselines are scored the evaluator has something to continue.
    wait_until("the baselines in scores.csv", || {
        let text = std::fs::read_to_string(run.scores_csv()).ok()?;
        text.lines()
            .any(|l| l.starts_with("fixed(2)"))
            .then_some(())
    });
    let pid = wait_until("the evaluator's pid", || pid_of("evaluator", &run));
    signal(pid, libc::SIGKILL);
    assert!(launch.wait().success(), "{}", launch.log());
    let s = summary(&run);
    assert_eq!(s.evaluator.restarts, 1);
    assert!(s.evaluator.finished);
    assert_eq!(
        s.evaluator.latest.as_ref().unwrap().version,
        s.learner.model_versions
    );
    assert_exact_accounting(&s);
    let scores = std::fs::read_to_string(run.scores_csv()).unwrap();
    assert_eq!(
        scores.lines().filter(|l| l.starts_with("method,")).count(),
        1,
        "{scores}"
    );
    assert_eq!(
        scores.lines().filter(|l| l.starts_with("fixed(2)")).count(),
        1,
        "{scores}"
    );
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

/// Whether `pid` is still a live process (not a zombie).
fn children_alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit_once(')')
                .is_some_and(|(_, r)| !r.trim_start().starts_with('Z'))
        })
        .unwrap_or(false)
}

#[test]
fn garbage_from_a_foreign_publisher_is_counted_by_kind_and_source() {
    let (mut launch, run) = start_heavy("garbage", "[run]\nrefit_every = 100000", 3000);
    flowing(&run);
    let intruder = Bus::join(run.run_id(), "intruder").unwrap();
    let tx = intruder.tuple_sender(512).unwrap();
    let good = wire::encode_tuple(&nav2d_tuple(99, 0));
    let mut nan = wire::decode_tuple(&good).unwrap();
    nan.reward = f64::NAN;
    let mut wrong_version = good.clone();
    wrong_version[4] = 77;
    // The 18-byte header (magic, format, sampler, sequence), then a vector length far past the bytes.
    let mut oversized_prefix = good[..18].to_vec();
    oversized_prefix.extend_from_slice(&[0xfd, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x7f]);
    let payloads: Vec<(&str, Vec<u8>)> = vec![
        ("bad_magic", b"random bytes, not ours".to_vec()),
        ("truncated", good[..4].to_vec()),
        ("undecodable", good[..good.len() - 3].to_vec()),
        ("bad_version", wrong_version),
        ("invalid_content", wire::encode_tuple(&nan)),
        ("undecodable", oversized_prefix),
        ("oversized", vec![0u8; wire::MAX_TUPLE_BYTES + 1]),
        ("out_of_window", {
            let mut forged = wire::decode_tuple(&good).unwrap();
            forged.provenance.sampler_id = 0;
            forged.provenance.seq = 1 << 40;
            wire::encode_tuple(&forged)
        }),
    ];
    // Count only what reached the learner: a new publisher's first samples are dropped
    // until the learner has connected to it.
    let mut delivered: std::collections::BTreeMap<&str, u64> = Default::default();
    for round in 0..20 {
        for (kind, bytes) in &payloads {
            if tx.send(bytes).unwrap() > 0 {
                *delivered.entry(kind).or_default() += 1;
            }
        }
        tx.wake();
        if round > 2 && delivered.values().sum::<u64>() >= 3 * payloads.len() as u64 {
            break;
        }
        tx.update_connections();
    }
    assert!(!delivered.is_empty(), "nothing reached the learner");
    // The publisher stays until the learner has taken everything: iceoryx2 loses samples of
    // a reallocated segment whose publisher is gone before the subscriber mapped it.
    let total: u64 = delivered.values().sum();
    let snapshot = wait_until("the learner to count every delivered payload", || {
        let l: metastep_common::run::LearnerStats =
            metastep_common::run::read_json(&run.stats_path(metastep_common::run::Who::Learner))
                .ok()?;
        (l.rejected.total() >= total).then_some(l)
    });
    let counted: std::collections::BTreeMap<&str, u64> = snapshot
        .rejected
        .by_kind
        .iter()
        .map(|(k, v)| (k.as_str(), *v))
        .collect();
    assert_eq!(counted, delivered);
    let sources = &snapshot.rejected.by_source;
    assert_eq!(sources.len(), 1, "one foreign source: {sources:?}");
    assert_eq!(sources.values().sum::<u64>(), total);
    // Garbage on every other service too; each reader counts what reached its buffer, so a
    // service's total over all processes is what send() reported delivered.
    let others = [
        ("acks", intruder.ack_sender().unwrap()),
        ("models", intruder.model_sender().unwrap()),
        ("control", intruder.control_sender().unwrap()),
        ("scores", intruder.score_sender().unwrap()),
    ];
    let mut reached: std::collections::BTreeMap<&str, u64> = Default::default();
    for (service, sender) in &others {
        for (_, bytes) in payloads
            .iter()
            .filter(|(k, _)| *k != "oversized" && *k != "out_of_window")
        {
            *reached.entry(service).or_default() += sender.send(bytes).unwrap() as u64;
        }
        sender.wake();
    }
    assert!(launch.wait().success(), "{}", launch.log());
    drop(others);
    drop(tx);
    drop(intruder);
    let s = summary(&run);
    assert_eq!(s.rejected.by_service.get("tuples").copied(), Some(total));
    for (service, n) in &reached {
        assert_eq!(
            s.rejected.by_service.get(*service).copied().unwrap_or(0),
            *n,
            "{service}: {:?}",
            s.rejected
        );
    }
    assert!(
        reached.values().sum::<u64>() > 0,
        "no garbage reached the other services"
    );
    assert!(!s.learner.accepted_by_sampler.contains_key(&99));
    assert_exact_accounting(&s);
    assert_no_leftovers(&run);
}

#[test]
fn two_runs_side_by_side_never_exchange_data() {
    let base = scratch("two-runs");
    let config = write_config(&base, 30, "[run]\nrefit_every = 100000");
    let (a, b) = (base.join("a"), base.join("b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    let mut la = Launch::with_config(&a, &config, 400, &["--seed", "1"]);
    let mut lb = Launch::with_config(&b, &config, 600, &["--samplers", "3", "--seed", "2"]);
    let (ra, rb) = (la.run_dir(), lb.run_dir());
    assert_ne!(ra.run_id(), rb.run_id());
    assert!(la.wait().success(), "{}", la.log());
    assert!(lb.wait().success(), "{}", lb.log());
    let (sa, sb) = (summary(&ra), summary(&rb));
    assert_exact_accounting(&sa);
    assert_exact_accounting(&sb);
    assert_eq!(sa.learner.tuples_accepted, 400 * 5);
    assert_eq!(sb.learner.tuples_accepted, 600 * 5);
    assert_eq!(sa.learner.accepted_by_sampler.len(), 2);
    assert_eq!(sb.learner.accepted_by_sampler.len(), 3);
    assert_eq!(sa.rejected.total() + sb.rejected.total(), 0);
    assert_no_leftovers(&ra);
    assert_no_leftovers(&rb);
}

/// The pid a claimed sampler runs under now (the launcher records each restart's).
fn sampler_pid(run: &metastep_common::run::RunDir, id: u32) -> Option<u32> {
    run.claimed_samplers()
        .ok()?
        .into_iter()
        .find(|c| c.0 == id)?
        .1
        .filter(|&p| children_alive(p))
}

/// The id of the first sampler attached to a job of two.
const ATTACHED: u32 = 2;

/// `metastep attach` of one sampler (600 meta-episodes) to the running job `run`, once that
/// sampler's tuples are acknowledged: the attach process and the sampler's pid.
fn attach_one(run: &metastep_common::run::RunDir) -> (Reaped, u32) {
    attach_one_as(run, ATTACHED)
}

/// As [`attach_one`], for the sampler that will claim id `id`.
fn attach_one_as(run: &metastep_common::run::RunDir, id: u32) -> (Reaped, u32) {
    let attach = Reaped(
        attach_one_sampler(run, 600)
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_until("the attached sampler to be acknowledged", || {
        sampler_stats(run, id).filter(|s| s.tuples_acked > 0)
    });
    let pid = wait_until("the attached sampler's pid", || sampler_pid(run, id));
    (attach, pid)
}

fn assert_per_sampler_accounting(s: &metastep_common::run::Summary) {
    for x in &s.samplers {
        assert!(x.finished, "sampler {} did not finish: {:?}", x.id, x.error);
        assert_eq!(
            s.learner
                .accepted_by_sampler
                .get(&x.id)
                .copied()
                .unwrap_or(0),
            x.tuples_acked,
            "sampler {}",
            x.id
        );
        assert!(
            x.tuples_sent >= x.tuples_acked,
            "sampler {}: {} sent, {} acknowledged",
            x.id,
            x.tuples_sent,
            x.tuples_acked
        );
    }
    assert_eq!(s.learner.tuples_accepted, s.tuples_acked);
}

#[test]
fn a_killed_sampler_is_restarted_with_its_id_and_continues_its_sequence() {
    let (mut launch, run) = start_heavy("sampler-restart", "[run]\nrefit_every = 100000", 3000);
    flowing(&run);
    let first = wait_until("sampler 0's pid", || sampler_pid(&run, 0));
    signal(first, libc::SIGKILL);
    assert!(launch.wait().success(), "{}", launch.log());
    let s = summary(&run);
    assert_eq!(s.samplers.len(), 2, "the same id, not a new sampler");
    assert_per_sampler_accounting(&s);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert_eq!(logged.tuples.len() as u64, s.learner.tuples_accepted);
    // Sampler 0's sequence numbers are distinct and its meta-episodes run to the budget.
    let mine: Vec<_> = logged
        .tuples
        .iter()
        .filter(|t| t.provenance.sampler_id == 0)
        .collect();
    let mut seqs: Vec<u64> = mine.iter().map(|t| t.provenance.seq).collect();
    seqs.sort_unstable();
    seqs.dedup();
    assert_eq!(seqs.len(), mine.len());
    assert_eq!(
        mine.iter().map(|t| t.provenance.meta_episode).max(),
        Some(1499)
    );
    assert_no_leftovers(&run);
}

#[test]
fn chaos_ten_sampler_kills_and_a_learner_kill_keep_the_accounting_exact() {
    use rand::Rng;
    // Enough meta-episodes that both samplers are still at work when the last kill comes
    // (the eleven kills take about a third of the samplers' time here).
    let (mut launch, run) = start_heavy(
        "chaos",
        "[run]\nrefit_every = 3000\nsampler_restarts = 10",
        18000,
    );
    flowing(&run);
    let mut rng = metastep_method::rng::derive(2026, &[]);
    for k in 0..11 {
        if k == 6 {
            let learner = wait_until("the learner's pid", || pid_of("learner", &run));
            signal(learner, libc::SIGKILL);
        }
        // The victim is a sampler still at work: one that has finished its share would never
        // come back to be killed.
        let (id, pid) = wait_until("a live sampler that has not finished", || {
            let working: Vec<(u32, u32)> = (0..2u32)
                .filter(|&i| !sampler_stats(&run, i).is_some_and(|s| s.finished))
                .filter_map(|i| Some((i, sampler_pid(&run, i)?)))
                .collect();
            (!working.is_empty()).then(|| working[rng.random_range(0..working.len())])
        });
        let acked_before = sampler_stats(&run, id).map_or(0, |s| s.tuples_acked);
        signal(pid, libc::SIGKILL);
        // The next kill waits until the restarted sampler has made progress.
        wait_until("the restarted sampler to make progress", || {
            let s = sampler_stats(&run, id)?;
            let restarted = sampler_pid(&run, id).is_some_and(|p| p != pid);
            (restarted && s.tuples_acked > acked_before || s.finished).then_some(())
        });
    }
    assert!(launch.wait().success(), "{}", launch.log());
    let s = summary(&run);
    assert_eq!(s.learner.restarts, 1);
    assert_per_sampler_accounting(&s);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert_eq!(logged.tuples.len() as u64, s.learner.tuples_accepted);
    assert!(s.problems.is_empty(), "{:?}", s.problems);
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

/// The run made exactly `budget` tuples (3000 meta-episodes of 5 meta-steps in the heavy
/// config), each (sampler, meta-episode, meta-step) once, and each sampler's sequence numbers
/// dense from 0: an interrupted meta-episode was made again without sending a step twice.
fn assert_the_budget_holds_exactly(tuples: &[metastep_method::tuple::MetaTuple], budget: usize) {
    assert_eq!(tuples.len(), budget, "tuples in the log");
    let steps: std::collections::BTreeSet<_> = tuples
        .iter()
        .map(|t| {
            (
                t.provenance.sampler_id,
                t.provenance.meta_episode,
                t.provenance.step,
            )
        })
        .collect();
    assert_eq!(steps.len(), budget, "a meta-step was sent twice");
    let mut seqs: std::collections::BTreeMap<u32, Vec<u64>> = Default::default();
    for t in tuples {
        seqs.entry(t.provenance.sampler_id)
            .or_default()
            .push(t.provenance.seq);
    }
    for (id, mut s) in seqs {
        s.sort_unstable();
        assert!(
            s.iter().copied().eq(0..s.len() as u64),
            "sampler {id}: gaps in its sequence"
        );
    }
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

/// When a stop signal reaches a run, relative to its phases.
#[derive(Debug, Clone, Copy)]
enum Moment {
    /// As soon as the run folder exists: the children are starting.
    AtStart,
    /// While the samplers' tuples flow.
    Sampling,
    /// While the learner makes its final refit (the samplers have ended).
    FinalRefit,
    /// While the evaluator scores the final model (held there by `METASTEP_HOLD_AT`).
    FinalScore,
    /// After every process has ended, before the summary is written (held there too).
    Summary,
}

impl Moment {
    /// Where the run is held for this moment, if it is.
    fn hold(self) -> Option<&'static str> {
        match self {
            Moment::FinalScore => Some("final-score"),
            Moment::Summary => Some("summary"),
            _ => None,
        }
    }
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
fn corrupt_files_and_bad_config_are_errors_that_name_them() {
    use metastep_common::run::{RunDir, TupleLog};
    use metastep_method::config::Config;
    use metastep_method::env::EnvKind;
    let base = scratch("corrupt");
    let config = Config::for_env(EnvKind::Nav2d);
    let run = RunDir::create(&base, "t", &config).unwrap();

    let mut log = TupleLog::open(&run.tuple_log(), Durability::Os).unwrap();
    for seq in 0..3 {
        log.append(&wire::encode_tuple(&nav2d_tuple(0, seq)))
            .unwrap();
    }
    log.flush().unwrap();
    drop(log);
    let mut bytes = std::fs::read(run.tuple_log()).unwrap();
    bytes[20] ^= 0x40; // inside the first record: damage, not a torn tail
    std::fs::write(run.tuple_log(), &bytes).unwrap();
    let out = metastep()
        .args(["learner", "--run", run.root().to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("tuples.log") && err.contains("record at byte 0"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert_no_leftovers(&run);

    // An out-of-range value in a run's config: exit 2, naming the field and its range.
    let text = std::fs::read_to_string(run.config_path()).unwrap();
    std::fs::write(
        run.config_path(),
        text.replace("lambda = 0.75", "lambda = 0.25"),
    )
    .unwrap();
    let out = metastep()
        .args([
            "sampler",
            "--run",
            run.root().to_str().unwrap(),
            "--id",
            "0",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("fqi.lambda") && err.contains("(0.5, 1]"),
        "{err}"
    );

    // A config that is not TOML: an error naming the file.
    std::fs::write(run.config_path(), "this is [not toml").unwrap();
    let out = metastep()
        .args(["evaluator", "--run", run.root().to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("config.toml") && !err.contains("panicked"),
        "{err}"
    );

    // Not a run folder at all.
    let out = metastep()
        .args(["attach", "--run", base.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("run.json"), "{err}");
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

#[test]
fn a_killed_attached_sampler_is_restarted_by_attach() {
    let (mut launch, run) = start_heavy("attach-kill", "[run]\nrefit_every = 100000", 6000);
    flowing(&run);
    let (mut attach, pid) = attach_one(&run);
    signal(pid, libc::SIGKILL);
    let attached = wait_until("attach to end", || attach.0.try_wait().unwrap());
    assert!(attached.success(), "attach failed");
    assert!(launch.wait().success(), "{}", launch.log());
    let s = summary(&run);
    assert_eq!(s.samplers.len(), 3);
    assert_per_sampler_accounting(&s);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    let episodes = logged
        .tuples
        .iter()
        .filter(|t| t.provenance.sampler_id == ATTACHED)
        .map(|t| t.provenance.meta_episode);
    assert_eq!(
        episodes.max(),
        Some(599),
        "the restarted sampler ran to its budget"
    );
    assert_no_leftovers(&run);
}

#[test]
fn a_torn_last_record_is_cut_off_and_counted_when_the_learner_starts() {
    use metastep_common::run::{LearnerStats, RunDir, TupleLog, Who};
    use metastep_method::config::Config;
    use metastep_method::env::EnvKind;
    let base = scratch("torn");
    let run = RunDir::create(&base, "t", &Config::for_env(EnvKind::Nav2d)).unwrap();
    let mut log = TupleLog::open(&run.tuple_log(), Durability::Os).unwrap();
    for seq in 0..3 {
        log.append(&wire::encode_tuple(&nav2d_tuple(0, seq)))
            .unwrap();
    }
    log.flush().unwrap();
    drop(log);
    let whole = std::fs::read(run.tuple_log()).unwrap();
    let record = whole.len() / 3;
    // A crash in the middle of writing the third record.
    std::fs::write(run.tuple_log(), &whole[..2 * record + 11]).unwrap();
    let learner = Reaped(
        metastep()
            .args(["learner", "--run", run.root().to_str().unwrap()])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let stats: LearnerStats = wait_until("the learner's stats", || {
        metastep_common::run::read_json::<LearnerStats>(&run.stats_path(Who::Learner)).ok()
    });
    signal(learner.0.id(), libc::SIGTERM);
    drop(learner);
    assert_eq!(stats.torn_records_dropped, 1);
    assert_eq!(stats.tuples_accepted, 2);
    assert_eq!(
        std::fs::read(run.tuple_log()).unwrap(),
        whole[..2 * record],
        "the log is cut at the last whole record"
    );
    assert_eq!(read_tuple_log(&run.tuple_log()).unwrap().tuples.len(), 2);
    metastep_common::ipc::remove_run_files(run.run_id());
}

/// A forged model notice names a version the learner never wrote: the evaluator and the
/// ε-greedy samplers count it and carry on, nothing acts with it, and the run completes.
#[test]
fn a_forged_model_notice_is_counted_and_acts_on_nothing() {
    let (mut launch, run) = start_heavy(
        "forged-notice",
        "[run]\nrefit_every = 400\nexplore = \"epsilon-greedy:0.5\"",
        600,
    );
    flowing(&run);
    let intruder = Bus::join(run.run_id(), "intruder").unwrap();
    let models = intruder.model_sender().unwrap();
    let notice = wire::encode_message(&wire::ModelNotice {
        version: 999,
        dataset_size: 1,
    });
    // A new publisher's first samples are lost until its subscribers have connected.
    wait_until("the forged notice to reach a reader", || {
        models.wake();
        (models.send(&notice).unwrap() > 0).then_some(())
    });
    models.wake();
    assert!(launch.wait().success(), "{}", launch.log());
    drop(models);
    drop(intruder);
    let s = summary(&run);
    assert_exact_accounting(&s);
    let unreadable = s.rejected.by_kind.get("unreadable_model").copied();
    assert!(unreadable >= Some(1), "{:?}", s.rejected);
    let last = s.learner.model_versions;
    assert_eq!(s.evaluator.latest.as_ref().unwrap().version, last);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert!(logged
        .tuples
        .iter()
        .all(|t| t.provenance.model_version.is_none_or(|v| v <= last)));
    assert_no_leftovers(&run);
}

/// The learner's writes start to fail (its file-size limit is lowered to just past the
/// tuple log's current size, `prlimit --pid`): it stops acknowledging, says which file and
/// why, and ends; the launcher restarts it (without the limit) and the run completes with
/// every acknowledged tuple in the log and exactly the configured budget.
#[test]
fn a_learner_whose_writes_fail_reports_it_and_the_run_completes_with_nothing_lost() {
    let (mut launch, run) = start_heavy("fsize", "[run]\nrefit_every = 100000", 3000);
    flowing(&run);
    let learner = wait_until("the learner's pid", || pid_of("learner", &run));
    let size = std::fs::metadata(run.tuple_log()).unwrap().len();
    let limit = format!("--fsize={}", size + 16 * 1024);
    let out = std::process::Command::new("prlimit")
        .args(["--pid", &learner.to_string(), &limit])
        .output();
    match out {
        Ok(o) if o.status.success() => {}
        other => {
            skip_unless_ci(&format!(
                "prlimit could not lower the learner's file-size limit ({other:?})"
            ));
            return;
        }
    }
    assert!(launch.wait().success(), "{}", launch.log());
    let s = summary(&run);
    assert_eq!(
        s.learner.restarts, 1,
        "the learner ended once and was restarted"
    );
    let log = std::fs::read_to_string(run.log_path("learner")).unwrap();
    assert!(
        log.contains("tuples.log") && log.contains("File too large"),
        "the learner's log names the file and the error"
    );
    assert_exact_accounting(&s);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert_eq!(logged.tuples.len() as u64, s.learner.tuples_accepted);
    assert_the_budget_holds_exactly(&logged.tuples, 3000 * 5);
    assert_no_leftovers(&run);
}

/// Eight samplers on two cores, and twenty cycles of a sampler attached and killed (first
/// the sampler, which `attach` restarts, then `attach` itself, which takes its sampler with
/// it): the job completes, its own samplers make exactly their budget, and no sampler has a
/// tuple acknowledged that the learner's log does not hold.
#[test]
fn eight_samplers_and_twenty_attach_kill_cycles_keep_the_accounting_exact() {
    let base = scratch("attach-cycles");
    let config = write_config(&base, 150, "[run]\nrefit_every = 100000\nsamplers = 8");
    let mut launch = Launch::with_config(&base, &config, 48_000, &[]);
    let run = launch.run_dir();
    flowing(&run);
    for k in 0..20 {
        let id = 8 + k;
        let (attach, pid) = attach_one_as(&run, id);
        signal(pid, libc::SIGKILL);
        wait_until("attach to restart its sampler", || {
            sampler_pid(&run, id).filter(|&p| p != pid).map(|_| ())
        });
        drop(attach);
    }
    let own_done = (0..8).all(|i| sampler_stats(&run, i).is_some_and(|s| s.finished));
    assert!(
        !own_done,
        "the job's samplers finished before the cycles did: make it longer"
    );
    assert!(launch.wait().success(), "{}", launch.log());
    let s = summary(&run);
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert_eq!(logged.tuples.len() as u64, s.learner.tuples_accepted);
    for x in &s.samplers {
        let held = s
            .learner
            .accepted_by_sampler
            .get(&x.id)
            .copied()
            .unwrap_or(0);
        assert!(
            x.tuples_acked <= held,
            "sampler {}: {} acknowledged, {held} held",
            x.id,
            x.tuples_acked
        );
        if x.id < 8 {
            assert!(x.finished, "sampler {}", x.id);
            assert_eq!(
                (x.tuples_sent, x.tuples_acked, held),
                (30_000, 30_000, 30_000),
                "sampler {}",
                x.id
            );
        }
    }
    assert_eq!(s.samplers.len(), 28);
    assert_no_leftovers(&run);
}
