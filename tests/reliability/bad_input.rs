//! Bad input and isolation: garbage, forged messages, corrupt files and failing writes are counted or named, and runs never see each other.

use super::*;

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
