//! Remote hosts and bridges that die, drop frames or come back, and heads that resume: nothing acknowledged is lost and the budget holds.

use super::*;

#[test]
fn a_killed_remote_bridge_and_dropped_frames_lose_nothing_acknowledged() {
    let base = scratch("remote-kill");
    // Heavy batches keep the remote samplers busy for seconds; every third frame is
    // dropped on its way out, and the bridge is killed once tuples flow.
    let (mut launch, run, endpoint) = head(&base, 150, 60, 2, &[]);
    let mut remote = Remote::start(
        &base,
        &endpoint,
        2,
        60,
        &[],
        &[("METASTEP_BRIDGE_DROP_EVERY", "3")],
    );
    let mirror = remote.mirror(&base);
    wait_until("remote tuples acknowledged on the head", || {
        let s: SamplerStats = read_json(&run.stats_path(Who::Sampler(1))).ok()?;
        (s.tuples_acked > 0 && !s.finished).then_some(())
    });
    let pid: u32 = std::fs::read_to_string(mirror.root().join("bridge.pid"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    signal(pid, libc::SIGKILL);
    assert!(remote.wait().success(), "{}", remote.log());
    assert!(launch.wait().success(), "{}", launch.log());
    assert!(
        remote.log().contains("restarting the bridge"),
        "{}",
        remote.log()
    );
    assert_exact(&run, &[1, 2], 60 * 5);
    let resends: u64 = [1, 2]
        .iter()
        .map(|&id| {
            read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id)))
                .unwrap()
                .resends
        })
        .sum();
    assert!(resends > 0, "dropped frames must have been resent");
    assert_no_leftovers(&run);
    remote.assert_no_leftovers(&base);
}

#[test]
fn a_remote_host_that_dies_is_marked_lost_and_the_job_completes() {
    let base = scratch("remote-lost");
    let config = write_config(&base, 150, "[run]\nrefit_every = 200\nack_timeout_s = 10");
    let (mut launch, run, endpoint) = head_waiting_for_one(&base, &config);
    let remote = Remote::start(&base, &endpoint, 1, 100_000, &[], &[]);
    wait_until("the remote sampler's stats on the head", || {
        let s: SamplerStats = read_json(&run.stats_path(Who::Sampler(1))).ok()?;
        (s.tuples_acked > 0).then_some(())
    });
    drop(remote); // the whole remote host, bridge and samplers, killed
    assert!(launch.wait().success(), "{}", launch.log());
    assert_eq!(run.remote_sampler(1), Some(("far".to_string(), true)));
    let s = summary(&run);
    // What the lost sampler had acknowledged is in the dataset; nothing more is claimed.
    let lost = s.samplers.iter().find(|x| x.id == 1).unwrap();
    assert!(!lost.finished && lost.tuples_acked > 0, "{lost:?}");
    assert!(
        s.learner.tuples_accepted >= 10 * 5 + lost.tuples_acked,
        "{s:?}"
    );
    assert_no_leftovers(&run);
}

#[test]
fn a_remote_host_that_comes_back_resumes_its_samplers_and_the_budget_holds() {
    let base = scratch("remote-back");
    let (mut launch, run, endpoint) = head(&base, 150, 40, 2, &[]);
    let first = Remote::start(&base, &endpoint, 2, 400, &[], &[]);
    // Sampler 2 well short of its budget when the host goes, so it is resumed. Sampler 1 may
    // have finished by then on busy cores (it starts first): a finished id is not run again,
    // and the host gets a new id in its place.
    wait_until("remote tuples acknowledged on the head", || {
        let s: SamplerStats = read_json(&run.stats_path(Who::Sampler(2))).ok()?;
        (s.tuples_acked > 0 && s.tuples_acked < 1000 && !s.finished).then_some(())
    });
    drop(first); // the whole host: attach, bridge and samplers
                 // Its bridge's liveliness token is gone before the host joins again.
    wait_until("the head to see the host gone", || {
        let b: serde_json::Value = read_json(&run.root().join("bridge.json")).ok()?;
        let alive = b["alive"].as_array()?;
        alive.is_empty().then_some(())
    });
    let again = base.join("again");
    std::fs::create_dir_all(&again).unwrap();
    let mut second = Remote::start(&again, &endpoint, 2, 400, &[], &[]);
    assert!(second.wait().success(), "{}", second.log());
    let resumed = resumed_ids(&second.log());
    assert!(
        resumed.contains(&2) && resumed.iter().all(|id| [1, 2].contains(id)),
        "{}",
        second.log()
    );
    assert!(launch.wait().success(), "{}", launch.log());
    // Every remote id made exactly its budget across both hosts' lives.
    let ids: Vec<u32> = (1..=4 - resumed.len() as u32).collect();
    assert_exact(&run, &ids, 400 * 5);
    assert_eq!(run.claimed_samplers().unwrap().len(), 1 + ids.len());
    for id in ids {
        assert_dense(&run, id, 2000);
    }
    assert_no_leftovers(&run);
    second.assert_no_leftovers(&again);
}

/// The ids an attach says it resumes: `… (resuming [2, 3])` in its log.
fn resumed_ids(log: &str) -> Vec<u32> {
    let start = log
        .find("(resuming [")
        .expect("the attach says what it resumes")
        + 11;
    let end = start + log[start..].find(']').expect("a closed list");
    log[start..end]
        .split(", ")
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().expect("an id"))
        .collect()
}

/// A head of one local sampler and a remote host of one sampler ([`REMOTE_SHARE`]
/// meta-episodes of heavy batches), stopped by Ctrl-C while the remote is well short of its budget, its host
/// killed with it. Returns the run and the scratch folder.
/// Long enough (about 8 s on 2 idle cores) that the stop finds it well short of its end.
const REMOTE_SHARE: u64 = 2000;

fn stopped_with_a_remote_share(name: &str, ack_timeout_s: u32) -> (RunDir, Scratch) {
    let base = scratch(name);
    let config = write_config(
        &base,
        150,
        &format!("[run]\nrefit_every = 200\nack_timeout_s = {ack_timeout_s}"),
    );
    let (mut launch, run, endpoint) = head_waiting_for_one(&base, &config);
    let first = Remote::start(&base, &endpoint, 1, REMOTE_SHARE, &[], &[]);
    wait_until("remote tuples acknowledged on the head", || {
        let s: SamplerStats = read_json(&run.stats_path(Who::Sampler(1))).ok()?;
        // Well short: under half of its tuples (the stats come every 500 ms).
        (s.tuples_acked > 0 && s.tuples_acked < REMOTE_SHARE * 5 / 2).then_some(())
    });
    signal(launch.pid(), libc::SIGINT);
    assert_eq!(launch.wait().code(), Some(130), "{}", launch.log());
    drop(first); // the whole host
    (run, base)
}

/// The resume of `run` listening on a fresh port, its launcher's files under `base/name`.
fn resume_listening(run: &RunDir, base: &Path, name: &str) -> (Launch, String) {
    let dir = base.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let root = run.root().to_str().unwrap();
    let launch = Launch::start(&dir, &["--resume", root, "--listen", &endpoint]);
    (launch, endpoint)
}

/// Sampler `id` made exactly `n` tuples, sequences 0..n, each logged once.
fn assert_dense(run: &RunDir, id: u32, n: u64) {
    let logged = metastep_common::run::read_tuple_log(&run.tuple_log()).unwrap();
    let mut seqs: Vec<u64> = logged
        .tuples
        .iter()
        .filter(|t| t.provenance.sampler_id == id)
        .map(|t| t.provenance.seq)
        .collect();
    seqs.sort();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "sampler {id}");
}

#[test]
fn a_resumed_head_waits_for_its_remote_host_which_resumes_its_sampler() {
    let (run, base) = stopped_with_a_remote_share("remote-resume-back", 120);
    let (mut resumed, endpoint) = resume_listening(&run, &base, "resume");
    wait_until("the resumed head to wait for the host", || {
        resumed.log().contains("waiting up to 120 s").then_some(())
    });
    let again = base.join("again");
    std::fs::create_dir_all(&again).unwrap();
    let mut host = Remote::start(&again, &endpoint, 1, REMOTE_SHARE, &[], &[]);
    assert!(host.wait().success(), "{}", host.log());
    assert_eq!(resumed_ids(&host.log()), [1], "{}", host.log());
    assert!(resumed.wait().success(), "{}", resumed.log());
    assert!(
        !resumed.log().contains("did not rejoin"),
        "{}",
        resumed.log()
    );
    assert_exact(&run, &[1], REMOTE_SHARE * 5);
    assert_dense(&run, 1, REMOTE_SHARE * 5);
    assert_eq!(run.claimed_samplers().unwrap().len(), 2);
    assert_no_leftovers(&run);
    host.assert_no_leftovers(&again);
}

#[test]
fn a_resumed_head_runs_the_samplers_of_a_host_that_does_not_come_back() {
    let (run, base) = stopped_with_a_remote_share("remote-resume-gone", 10);
    let (mut resumed, _) = resume_listening(&run, &base, "resume");
    assert!(resumed.wait().success(), "{}", resumed.log());
    let log = resumed.log();
    assert!(log.contains("waiting up to 10 s"), "{log}");
    assert!(
        log.contains("host far did not rejoin within 10 s of the resume: its sampler 1 runs here"),
        "{log}"
    );
    // Its own budget (the attach's meta-episodes, not the run's share), every tuple once.
    let stats: SamplerStats = read_json(&run.stats_path(Who::Sampler(1))).unwrap();
    assert!(stats.finished, "{stats:?}");
    assert_eq!(stats.meta_episodes_budget, REMOTE_SHARE);
    assert_dense(&run, 1, REMOTE_SHARE * 5);
    let s = summary(&run);
    assert_eq!(
        s.learner.tuples_accepted,
        10 * 5 + REMOTE_SHARE * 5,
        "{s:?}"
    );
    assert_eq!(run.remote_sampler(1), None, "the sampler ran here");
    assert_no_leftovers(&run);
}
