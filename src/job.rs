//! A job of the process system: the launcher creates the run's IPC services (with headroom
//! for every sampler a run admits), starts the learner, the evaluator and the samplers,
//! shows progress, and ends the run in order: when every sampler (attached ones included) has
//! ended, the learner is asked to finish (a last refit), then the evaluator to score the final
//! model. It then writes `summary.json` and removes every shared-memory file of the run.

use crate::children::{self, OwnSampler, Proc, Supervised, MAX_RESTARTS};
use crate::progress::Progress;
use crate::summary::summarize;
use anyhow::{bail, Context};
use metastep_common::ipc::{self, Bus, Listener, Receiver, Role, Sender};
use metastep_common::run::tfevents::SessionStatus;
use metastep_common::run::{
    read_json, write_json, write_session, LearnerStats, RunDir, SamplerStats, Summary, Who,
};
use metastep_common::wire::{self, Control};
use metastep_common::Error;
use metastep_method::config::{Config, ValidConfig};
use std::path::Path;
use std::time::{Duration, Instant};

/// Longest wait for the learner's last refit and the evaluator's last score.
const FINISH_TIMEOUT: Duration = Duration::from_secs(900);

/// Records this process as the launcher of the run or experiment folder `root`.
pub fn record_launcher(root: &Path) -> anyhow::Result<()> {
    Ok(write_json(
        &root.join(metastep_common::run::LAUNCHER_FILE),
        &std::process::id(),
    )?)
}

/// The launcher recorded in the folder at `root`, if it still runs.
pub fn live_launcher(root: &Path) -> Option<u32> {
    read_json::<u32>(&root.join(metastep_common::run::LAUNCHER_FILE))
        .ok()
        .filter(|&p| children::alive(p))
}

/// Bails if the launcher of the folder at `root` still runs.
pub fn ensure_not_running(root: &Path) -> anyhow::Result<()> {
    if let Some(pid) = live_launcher(root) {
        bail!("{} is still running (launcher {pid})", root.display());
    }
    Ok(())
}

/// Whether the run in `run` completed (its learner and evaluator finished, as its
/// `summary.json` says): there is nothing to resume.
pub fn is_complete(run: &RunDir) -> bool {
    read_json::<Summary>(&run.summary_path())
        .is_ok_and(|s| s.learner.finished && s.evaluator.finished)
}

/// Whether `error` is the stop that SIGINT or SIGTERM asked for.
pub fn is_stop(error: &anyhow::Error) -> bool {
    matches!(error.downcast_ref::<Error>(), Some(Error::Stopped))
}

/// Says how to continue the folder at `root` after a stop by a signal.
pub fn say_how_to_resume(root: &Path) {
    eprintln!(
        "metastep: stopped; continue with `{} run --resume {}`",
        metastep_common::process::program_name(),
        root.display()
    );
}

/// Makes an interrupted run ready for [`run_job`] with `resume`: its launcher gone, its
/// processes ended, what they left in shared memory removed. Returns the run's config.
pub fn prepare_resume(run: &RunDir) -> anyhow::Result<ValidConfig> {
    ensure_not_running(run.root())?;
    let config = run.config()?;
    // Its children are told when it dies, but a sampler may be inside a meta-step:
    // removing the run's shared memory under it would let its exit remove the
    // services this launcher is about to create.
    // Children end within a meta-step; an attached sampler gives up once the learner
    // has been silent for `run.ack_timeout_s`.
    let patience = Duration::from_secs_f64(config.run.ack_timeout_s + 30.0);
    children::wait_for_run_processes(run, patience)?;
    // Nothing of the run is alive: what its processes left in shared memory goes.
    ipc::remove_run_files(run.run_id());
    run.clear_finishing();
    let _ = std::fs::remove_file(run.summary_path());
    // The session goes on: its end is written again when it ends.
    write_session(run, &config, None)?;
    Ok(config)
}

/// Runs the job of `run` to its end: every process started, supervised and reaped, the
/// run's shared memory removed, `summary.json` written. The caller writes the run's report
/// and prints the summary ([`crate::summary::report_and_print`]).
pub fn run_job(run: &RunDir, config: &Config, resume: bool) -> anyhow::Result<Summary> {
    run_job_with(run, config, resume, &Extras::default())
}

/// What a job may do beyond its own processes.
#[derive(Debug, Clone, Default)]
pub struct Extras {
    /// Listen for samplers on other hosts (`metastep run --listen`).
    pub listen: crate::bridge::ListenArgs,
    /// The job runs beside another of this launcher, which draws the terminal's progress
    /// bar: this one draws none, and its plain progress lines carry this name.
    pub beside: Option<String>,
}

/// [`run_job`] with the [`Extras`] of the command line.
pub fn run_job_with(
    run: &RunDir,
    config: &Config,
    resume: bool,
    extras: &Extras,
) -> anyhow::Result<Summary> {
    record_launcher(run.root())?;
    for stale in ipc::reap_dead_runs() {
        tracing::info!(run_id = %stale, "removed what a killed run left in shared memory");
    }
    ipc::register_run(run.run_id()).context("registering the run")?;
    eprintln!("metastep: run folder {}", run.root().display());
    let started = Instant::now();
    let clock = SegmentClock::start(run, if resume { "resume" } else { "start" })?;
    let per_sampler = config.run.episodes_per_sampler(config.data.meta_episodes);
    let mut progress =
        Progress::new(per_sampler * config.data.meta_horizon as u64 * config.run.samplers as u64);
    if let Some(name) = &extras.beside {
        progress = progress.beside(name);
    }
    let result = supervise(run, config, resume, extras, &mut progress);
    // A stop that came after the job's work but before its summary is a stop too: the
    // resume finds nothing left to do but the finish.
    metastep_common::process::hold_at(run.root(), "summary");
    let result = result.and_then(|()| children::stopping());
    // Every child has been reaped by now (Proc's drop): nothing of the run is alive.
    let removed = ipc::remove_run_files(run.run_id());
    ipc::unregister_run(run.run_id());
    tracing::debug!(removed, "shared-memory files of the run removed");
    let ended = match &result {
        Ok(()) => "completed",
        Err(e) if matches!(e.downcast_ref::<Error>(), Some(Error::Stopped)) => "stopped",
        Err(_) => "failed",
    };
    clock.end(started.elapsed().as_secs_f64(), ended)?;
    let summary = summarize(run, config, progress.rejected);
    write_json(&run.summary_path(), &summary)?;
    let finished = summary.learner.finished && summary.evaluator.finished;
    let status = match ended {
        "stopped" => None,
        "completed" if finished => Some(SessionStatus::Success),
        _ => Some(SessionStatus::Failure),
    };
    if let Err(e) = write_session(run, config, status) {
        tracing::warn!(%e, "the run's TensorBoard hyperparameters could not be written");
    }
    result?;
    // A sampler that ended early (killed, say) costs only its unsent tuples: the run
    // completes and says so. The learner and the evaluator must finish.
    for p in &summary.problems {
        eprintln!("metastep: warning: {p}");
    }
    if !(summary.learner.finished && summary.evaluator.finished) {
        bail!("the run did not complete: {}", summary.problems.join("; "));
    }
    run.clear_run_state();
    Ok(summary)
}

/// The launcher's side of a running job: its ports and its children.
struct Job<'a> {
    run: &'a RunDir,
    config: &'a Config,
    bus: &'a Bus,
    control: Sender,
    acks: Receiver,
    scores: Receiver,
    listener: Listener,
    learner: Supervised,
    evaluator: Supervised,
    samplers: Vec<OwnSampler>,
    /// Remote samplers to wait for before the sampling phase may end.
    wait_for_remote: usize,
    /// Remote samplers of a resumed run that run here because their host did not come back.
    taken_over: usize,
}

fn supervise(
    run: &RunDir,
    config: &Config,
    resume: bool,
    extras: &Extras,
    progress: &mut Progress,
) -> anyhow::Result<()> {
    let tuple_bytes = wire::max_tuple_bytes(config.meta_state_dim());
    // The head's bridge publishes remote tuples as one more sampler would.
    let publishers = config.run.samplers + usize::from(extras.listen.listens());
    let (reserved, free) = ipc::check_shm_space(publishers, tuple_bytes)?;
    eprintln!(
        "metastep: shared memory: the run reserves {:.1} MiB of /dev/shm ({} MiB free)",
        reserved as f64 / f64::from(1 << 20),
        free >> 20
    );
    let bus = Bus::join(run.run_id(), "launcher")?;
    bus.cleanup_dead_nodes();
    let _services = bus.create_services()?;
    // Ended (and its thread joined) before the run's shared memory is removed.
    let _bridge = extras
        .listen
        .listens()
        .then(|| crate::bridge::HeadBridge::start(run, &extras.listen))
        .transpose()?;
    let mut job = Job::start(run, config, &bus, resume, extras.listen.listens())?;
    job.wait_for_remote = extras.listen.wait_for_remote();
    // A stop signal at any moment, sampling or finishing, is a stop: every child is told
    // to end and the run can be resumed.
    match job.sample(progress).and_then(|()| job.finish(progress)) {
        Err(e) if is_stop(&e) => {
            progress.bar.abandon_with_message("stopping");
            job.stop()
        }
        r => r,
    }
}

impl<'a> Job<'a> {
    /// Starts the learner, the evaluator and the samplers: on a resume, every sampler of the
    /// run that had not finished continues where it stopped, and those an interrupted
    /// launcher had not started yet start. A remote host's unfinished samplers wait for it
    /// to rejoin when the resumed run `listens` (its bridge hands them over after the
    /// acknowledgement timeout: [`Job::take_over`]), and run here at once when it does not.
    fn start(
        run: &'a RunDir,
        config: &'a Config,
        bus: &'a Bus,
        resume: bool,
        listens: bool,
    ) -> anyhow::Result<Self> {
        let mut job = Job {
            run,
            config,
            bus,
            control: bus.control_sender()?,
            acks: bus.ack_receiver()?,
            scores: bus.score_receiver()?,
            listener: bus.listener(Role::Launcher)?,
            learner: Supervised::start(run, "learner")?,
            evaluator: Supervised::start(run, "evaluator")?,
            samplers: Vec::new(),
            wait_for_remote: 0,
            taken_over: 0,
        };
        let mut claimed = 0;
        if resume {
            for (id, _) in run.claimed_samplers()? {
                claimed += 1;
                let done = read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id)))
                    .is_ok_and(|s| s.finished);
                match run.remote_sampler(id) {
                    _ if done => {}
                    Some((host, _)) if listens => eprintln!(
                        "metastep: sampler {id} ran on host {host}: waiting up to {} s \
                         (`run.ack_timeout_s`) for the host to rejoin and resume it, then it \
                         runs here",
                        config.run.ack_timeout_s
                    ),
                    Some((host, _)) => {
                        eprintln!(
                            "metastep: sampler {id} ran on host {host}; this resume does not \
                             listen for it (--listen), so it runs here"
                        );
                        job.samplers.push(OwnSampler::resume(run, id)?);
                    }
                    None => job.samplers.push(OwnSampler::resume(run, id)?),
                }
            }
        }
        for _ in claimed..config.run.samplers {
            let id = run.claim_sampler_id()?;
            job.samplers.push(OwnSampler::start(run, id, None)?);
        }
        Ok(job)
    }

    /// Phase 1: keeps every process alive until every sampler of the run, attached ones
    /// too, has ended. Fails with [`Error::Stopped`] on SIGINT or SIGTERM.
    fn sample(&mut self, progress: &mut Progress) -> anyhow::Result<()> {
        loop {
            let woken = self.bus.wait(&self.listener, Duration::from_millis(200));
            progress.read(&self.acks, &self.scores)?;
            woken?;
            self.learner.keep_alive(self.run)?;
            self.evaluator.keep_alive(self.run)?;
            self.take_over()?;
            for p in &mut self.samplers {
                p.restart_if_crashed(self.run, self.config.run.sampler_restarts)?;
                check_rounds_can_go_on(self.run, self.config, p)?;
            }
            let own_done = self.samplers.iter_mut().all(|p| p.proc.poll().is_some());
            if own_done && attached_done(self.run)? && self.remote_joined()? {
                break;
            }
        }
        for p in &mut self.samplers {
            if let Some(status) = p.proc.poll().filter(|s| !s.success()) {
                tracing::warn!(sampler = p.id, status = %children::describe(status), "sampler did not finish");
            }
        }
        Ok(())
    }

    /// Runs here the samplers of a resumed run whose host did not come back for them (the
    /// head's bridge hands them over: [`RunDir::record_takeover`]), with their own budget.
    fn take_over(&mut self) -> anyhow::Result<()> {
        for (id, _) in self.run.claimed_samplers()? {
            let Some(host) = self.run.taken_over(id) else {
                continue;
            };
            if self.samplers.iter().any(|p| p.id == id) {
                continue;
            }
            eprintln!(
                "metastep: host {host} did not rejoin within {} s of the resume: its sampler \
                 {id} runs here",
                self.config.run.ack_timeout_s
            );
            self.samplers.push(OwnSampler::resume(self.run, id)?);
            self.taken_over += 1;
        }
        Ok(())
    }

    /// Whether as many remote samplers as the job waits for have joined.
    fn remote_joined(&self) -> anyhow::Result<bool> {
        if self.wait_for_remote == 0 {
            return Ok(true);
        }
        let joined = self
            .run
            .claimed_samplers()?
            .iter()
            .filter(|(id, _)| self.run.remote_sampler(*id).is_some())
            .count();
        Ok(joined + self.taken_over >= self.wait_for_remote)
    }

    /// Phase 2: the learner's last refit, then the evaluator's last score.
    fn finish(&mut self, progress: &mut Progress) -> anyhow::Result<()> {
        let run = self.run;
        run.mark_finishing()?;
        progress.bar.set_message("final refit");
        self.send(Control::LearnerFinish)?;
        let status = self.wait_for(Role::Learner, progress)?;
        if !status.success() {
            bail!(
                "the learner {}; see {}",
                children::describe(status),
                run.log_path("learner").display()
            );
        }
        let learner_stats: LearnerStats = read_json(&run.stats_path(Who::Learner))?;
        let final_version =
            (learner_stats.model_versions > 0).then_some(learner_stats.model_versions);
        progress.bar.set_message("final score");
        self.send(Control::EvaluatorFinish { final_version })?;
        let status = self.wait_for(Role::Evaluator, progress)?;
        progress.bar.finish_and_clear();
        if !status.success() {
            bail!(
                "the evaluator {}; see {}",
                children::describe(status),
                run.log_path("evaluator").display()
            );
        }
        Ok(())
    }

    fn send(&self, control: Control) -> anyhow::Result<()> {
        self.control.send(&wire::encode_message(&control))?;
        self.control.wake();
        Ok(())
    }

    /// Waits for the learner or the evaluator to exit, bounded, showing progress; one that
    /// dies finishing is started again (it reads the finish request from the history); a
    /// signal to the launcher stops it.
    fn wait_for(
        &mut self,
        role: Role,
        progress: &mut Progress,
    ) -> anyhow::Result<std::process::ExitStatus> {
        let p = match role {
            Role::Learner => &mut self.learner,
            _ => &mut self.evaluator,
        };
        let deadline = Instant::now() + FINISH_TIMEOUT;
        loop {
            // Asked first: a child that a terminal's Ctrl-C stopped with the launcher has
            // exited by the stop, not died.
            if ipc::termination_requested() {
                return Err(Error::Stopped.into());
            }
            match p.proc.poll() {
                Some(s) if s.success() || p.restarts >= MAX_RESTARTS => return Ok(s),
                Some(_) => p.keep_alive(self.run)?,
                None => {}
            }
            if Instant::now() > deadline {
                p.proc.terminate();
                p.proc.wait_or_kill(Duration::from_secs(4));
                bail!("{} did not finish within {:?}", p.role, FINISH_TIMEOUT);
            }
            if let Err(Error::Stopped) = self.bus.wait(&self.listener, Duration::from_millis(100)) {
                return Err(Error::Stopped.into());
            }
            progress.read(&self.acks, &self.scores)?;
        }
    }

    /// SIGINT/SIGTERM: every child flushes and exits within a few seconds.
    fn stop(self) -> anyhow::Result<()> {
        let mut procs: Vec<Proc> = self.samplers.into_iter().map(|s| s.proc).collect();
        procs.extend([self.learner.proc, self.evaluator.proc]);
        for p in &mut procs {
            p.terminate();
        }
        for p in &mut procs {
            p.wait_or_kill(Duration::from_secs(4));
        }
        Err(Error::Stopped.into())
    }
}

/// Whether every sampler claimed by another process (`metastep attach`) has ended.
fn attached_done(run: &RunDir) -> anyhow::Result<bool> {
    for (id, pid) in run.claimed_samplers()? {
        let stats: Option<SamplerStats> = read_json(&run.stats_path(Who::Sampler(id))).ok();
        if stats.as_ref().is_some_and(|s| s.finished) {
            continue;
        }
        // A remote sampler has ended when its stats say so, or when its host is lost.
        if let Some((_, lost)) = run.remote_sampler(id) {
            if lost {
                continue;
            }
            return Ok(false);
        }
        match pid {
            Some(pid) if children::alive(pid) => return Ok(false),
            Some(_) => continue,
            None => return Ok(false), // claimed a moment ago, not started yet
        }
    }
    Ok(true)
}

/// Under rounds every sampler of the job must finish each round before any goes on: one that
/// ended without finishing (and is not restarted) would hold the others forever.
fn check_rounds_can_go_on(run: &RunDir, config: &Config, p: &mut OwnSampler) -> anyhow::Result<()> {
    if config.run.rounds == 0 {
        return Ok(());
    }
    match p.proc.poll().filter(|s| !s.success()) {
        Some(status) => bail!(
            "sampler {} {} and the run collects in rounds (`run.rounds`), so the other \
             samplers cannot go on without its tuples; see {}",
            p.id,
            children::describe(status),
            run.log_path(&format!("sampler-{}", p.id)).display()
        ),
        None => Ok(()),
    }
}

/// The launch of a run in `segments.json`: its wall time written every few seconds from a
/// thread of its own (so a killed launcher leaves a figure close to the truth), and how it
/// ended at the end.
struct SegmentClock {
    run: RunDir,
    index: usize,
    stop: std::sync::mpsc::Sender<()>,
    ticker: std::thread::JoinHandle<()>,
}

impl SegmentClock {
    const EVERY: Duration = Duration::from_secs(2);

    fn start(run: &RunDir, how: &str) -> anyhow::Result<SegmentClock> {
        let index = run.begin_segment(how)?;
        let (stop, stopped) = std::sync::mpsc::channel::<()>();
        let (dir, started) = (run.clone(), Instant::now());
        let ticker = std::thread::spawn(move || {
            while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                stopped.recv_timeout(Self::EVERY)
            {
                let seconds = started.elapsed().as_secs_f64();
                if let Err(e) = dir.update_segment(index, seconds, None) {
                    tracing::warn!(%e, "could not record the run's wall time");
                }
            }
        });
        Ok(SegmentClock {
            run: run.clone(),
            index,
            stop,
            ticker,
        })
    }

    fn end(self, seconds: f64, ended: &str) -> anyhow::Result<()> {
        drop(self.stop);
        let _ = self.ticker.join();
        Ok(self.run.update_segment(self.index, seconds, Some(ended))?)
    }
}
