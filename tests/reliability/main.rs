//! Crashes, restarts, bad input and isolation: nothing acknowledged is lost, every bad payload
//! is counted, nothing is left in shared memory.

#[path = "../support/mod.rs"]
mod support;

use metastep_common::ipc::Bus;
use metastep_common::run::read_tuple_log;
use metastep_common::wire;
use metastep_method::config::Durability;
use std::time::{Duration, Instant};
use support::*;

mod bad_input;
mod crashes;
mod interrupts;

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

/// Whether `pid` is still a live process (not a zombie).
fn children_alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit_once(')')
                .is_some_and(|(_, r)| !r.trim_start().starts_with('Z'))
        })
        .unwrap_or(false)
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
