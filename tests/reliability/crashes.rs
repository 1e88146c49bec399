//! Processes killed mid-run: each is restarted and the run completes with nothing acknowledged lost.

use super::*;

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
