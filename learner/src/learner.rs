//! The learner process: the dataset of every sampler's tuples, FQI refits, versioned models.
//!
//! A tuple is accepted once: deduplicated by (sampler id, sequence number), appended to the
//! run's tuple log and flushed before it is acknowledged, so that everything acknowledged
//! survives a crash of the learner. Refits run on a worker thread while the loop keeps
//! receiving and acknowledging.

use metastep_common::delivery::{Intake, Taken};
use metastep_common::ipc::{Bus, Listener, Receiver, Role, Sender};
use metastep_common::run::{
    read_json, read_tuple_log, write_json, LearnerStats, Metrics, RateMeter, RunDir, TupleLog, Who,
};
use metastep_common::wire::{self, AckTable, Control, DecodedLog, ModelBlob, ModelNotice};
use metastep_common::{Error, Result};
use metastep_method::config::ValidConfig;
use metastep_method::fqi::{FqiModel, IterationStats};
use metastep_method::rng;
use metastep_method::tuple::Dataset;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Acknowledgements are re-published at least this often (for samplers that missed one).
const ACK_EVERY: Duration = Duration::from_millis(250);
/// Dead nodes of the run are cleaned this often.
const CLEANUP_EVERY: Duration = Duration::from_secs(2);
/// Bytes in a MiB.
const MIB: f64 = 1024.0 * 1024.0;
/// Stats are written at least this often.
const STATS_EVERY: Duration = Duration::from_secs(1);

/// A refit running on its worker thread, while the loop keeps receiving and acknowledging.
struct Fit {
    handle: JoinHandle<metastep_method::Result<(FqiModel, Vec<IterationStats>)>>,
    dataset_size: usize,
    started: Instant,
}

impl Fit {
    /// Waits for the worker: the fit's own outcome (a fit can fail for want of data), or an
    /// error if the worker panicked (a bug, reported as such).
    fn join(self) -> Result<metastep_method::Result<(FqiModel, Vec<IterationStats>)>> {
        self.handle
            .join()
            .map_err(|_| Error::Panicked("the refit worker"))
    }
}

struct Learner<'a> {
    run: &'a RunDir,
    config: &'a ValidConfig,
    bus: Bus,
    tuples: Receiver,
    acks: Sender,
    models: Sender,
    control: Receiver,
    listener: Listener,
    log: TupleLog,
    dataset: Dataset,
    /// Every sampler's sequence and the rounds they said they finished.
    intake: Intake,
    stats: LearnerStats,
    fit: Option<Fit>,
    last_fit_size: usize,
    finishing: bool,
    started: Instant,
    metrics: Metrics,
    rate: RateMeter,
}

/// Runs the learner of `run` until the launcher asks it to finish (then it refits once more
/// if the dataset grew, publishes, and returns) or a signal arrives.
pub fn run(run: &RunDir) -> Result<LearnerStats> {
    let config = run.config()?;
    let _span = tracing::info_span!("learner").entered();
    // The log is judged before anything is allocated: a damaged one is an error naming it.
    let contents = read_tuple_log(&run.tuple_log())?;
    let bus = Bus::join(run.run_id(), "learner")?;
    bus.cleanup_dead_nodes();
    let meta_state_dim = config.meta_state_dim();
    let mut l = Learner {
        run,
        config: &config,
        tuples: bus.tuple_receiver()?,
        acks: bus.ack_sender()?,
        models: bus.model_sender()?,
        control: bus.control_receiver()?,
        listener: bus.listener(Role::Learner)?,
        bus,
        log: TupleLog::open(&run.tuple_log(), config.run.durability)?,
        dataset: Dataset::new(meta_state_dim),
        intake: Intake::new(meta_state_dim),
        stats: LearnerStats::default(),
        fit: None,
        last_fit_size: 0,
        // Set again by a learner restarted while the run finishes.
        finishing: run.is_finishing(),
        started: Instant::now(),
        metrics: Metrics::open(run, "learner"),
        rate: RateMeter::new(0),
    };
    l.resume(contents)?;
    l.rate = RateMeter::new(l.stats.tuples_accepted);
    let outcome = l.serve();
    if let Err(e) = &outcome {
        tracing::error!(%e, "learner stopped");
    }
    l.log.flush()?;
    l.stats.finished = outcome.is_ok();
    l.write_stats()?;
    outcome.map(|()| l.stats)
}

impl Learner<'_> {
    /// Picks up where a previous learner of the run stopped: the dataset from the tuple log
    /// (a torn last record is cut off and counted), the counters from its stats, the model
    /// versions from `models/`.
    fn resume(&mut self, contents: DecodedLog) -> Result<()> {
        let path = self.run.tuple_log();
        if let Some(at) = contents.torn_tail_at {
            tracing::warn!(offset = at, "torn last record of the tuple log dropped");
            let f = std::fs::OpenOptions::new()
                .write(true)
                .open(&path)
                .map_err(Error::io(&path))?;
            f.set_len(at).map_err(Error::io(&path))?;
        }
        for torn in self.run.remove_torn_models() {
            tracing::warn!(file = %torn.display(), "removed a model a killed learner had half written");
        }
        let previous: Option<LearnerStats> = read_json(&self.run.stats_path(Who::Learner)).ok();
        if previous.is_none() && contents.tuples.is_empty() {
            return Ok(());
        }
        let mut stats = previous.unwrap_or_default();
        stats.restarts += 1;
        stats.torn_records_dropped += u64::from(contents.torn_tail_at.is_some());
        stats.tuples_accepted = 0;
        stats.accepted_by_sampler.clear();
        stats.finished = false;
        for t in &contents.tuples {
            let p = t.provenance;
            if self.dataset.push(t).is_err() || !self.intake.accept(t) {
                return Err(Error::corrupt(
                    &path,
                    None,
                    format!(
                        "tuple of sampler {} seq {} cannot be in this run's log",
                        p.sampler_id, p.seq
                    ),
                ));
            }
            *stats.accepted_by_sampler.entry(p.sampler_id).or_default() += 1;
            stats.tuples_accepted += 1;
        }
        // The versions on disk are the record (stats lag by up to a second): a restarted
        // learner never reuses a number, so never overwrites a model file.
        stats.model_versions = stats
            .model_versions
            .max(self.run.latest_model_version().unwrap_or(0));
        if stats.model_versions > 0 {
            let bytes = self
                .run
                .model_bytes(stats.model_versions)
                .unwrap_or_default();
            self.last_fit_size = wire::model_header(&bytes).map_or(0, |h| h.1 as usize);
        }
        tracing::info!(
            tuples = stats.tuples_accepted,
            models = stats.model_versions,
            restarts = stats.restarts,
            "resumed"
        );
        self.stats = stats;
        Ok(())
    }

    fn serve(&mut self) -> Result<()> {
        let (mut last_ack, mut last_cleanup, mut last_stats) =
            (Instant::now(), Instant::now(), Instant::now());
        loop {
            self.bus.wait(&self.listener, Duration::from_millis(100))?;
            if self.receive()? > 0 || last_ack.elapsed() >= ACK_EVERY {
                self.publish_acks()?;
                last_ack = Instant::now();
            }
            self.read_control()?;
            self.collect_fit()?;
            if self.fit.is_none() && !self.finishing && self.refit_due() {
                self.start_fit();
            }
            if self.finishing && self.fit.is_none() {
                if self.config.run.fit_models && self.dataset.len() > self.last_fit_size {
                    self.start_fit();
                    let fit = self.fit.take().expect("just started");
                    self.finish_fit(fit)?;
                }
                self.receive()?;
                self.publish_acks()?;
                return Ok(());
            }
            if last_cleanup.elapsed() >= CLEANUP_EVERY {
                self.bus.cleanup_dead_nodes();
                self.tuples.update_connections();
                last_cleanup = Instant::now();
            }
            if last_stats.elapsed() >= STATS_EVERY {
                self.write_stats()?;
                last_stats = Instant::now();
            }
        }
    }

    /// Without rounds, when the dataset has grown by `refit_every`; under rounds, when every
    /// sampler of the job has finished the next round and the learner holds all its tuples
    /// (the last round's model is the final refit). Never in a run that fits no models.
    fn refit_due(&self) -> bool {
        let run = &self.config.run;
        if !run.fit_models {
            return false;
        }
        if run.rounds == 0 {
            return self.dataset.len() - self.last_fit_size >= run.refit_every;
        }
        let round = self.stats.model_versions + 1;
        round < run.round_count(self.config.data.meta_episodes)
            && (0..run.samplers as u32).all(|id| {
                self.intake.round_done(id).is_some_and(|(done, next_seq)| {
                    done >= round && self.intake.contiguous(id) >= next_seq
                })
            })
    }

    /// Takes every waiting tuple; returns how many were accepted.
    fn receive(&mut self) -> Result<usize> {
        let mut accepted = 0;
        let mut failure: Option<Error> = None;
        let (dataset, intake, stats, log) = (
            &mut self.dataset,
            &mut self.intake,
            &mut self.stats,
            &mut self.log,
        );
        self.tuples.drain(|bytes, source| {
            if failure.is_some() {
                return;
            }
            let tuple = match intake.take(bytes) {
                Taken::Tuple(tuple) => tuple,
                Taken::Duplicate => return stats.duplicates += 1,
                Taken::Notice => return,
                Taken::Rejected { kind, detail } => {
                    return stats.rejected.record("tuples", kind, &source, &detail)
                }
            };
            if let Err(e) = log.append(bytes).and_then(|()| Ok(dataset.push(&tuple)?)) {
                failure = Some(e);
                return;
            }
            let p = tuple.provenance;
            *stats.accepted_by_sampler.entry(p.sampler_id).or_default() += 1;
            stats.tuples_accepted += 1;
            accepted += 1;
        })?;
        if let Some(e) = failure {
            return Err(e);
        }
        if accepted > 0 {
            // On disk (with the operating system) before it is acknowledged.
            self.log.flush()?;
        }
        Ok(accepted)
    }

    fn publish_acks(&mut self) -> Result<()> {
        self.stats.acks_before_sync += u64::from(self.log.unsynced());
        self.stats.log_syncs = self.log.syncs();
        let table = AckTable {
            entries: self.intake.acks(),
            dataset_size: self.dataset.len() as u64,
            model_version: (self.stats.model_versions > 0).then_some(self.stats.model_versions),
        };
        self.acks.send(&wire::encode_message(&table))?;
        self.acks.wake();
        Ok(())
    }

    fn read_control(&mut self) -> Result<()> {
        let mut finish = false;
        self.control
            .drain_messages("control", &mut self.stats.rejected, |c: Control| {
                finish |= c == Control::LearnerFinish;
            })?;
        if finish && !self.finishing {
            tracing::info!(tuples = self.dataset.len(), "finish requested");
            self.finishing = true;
        }
        Ok(())
    }

    fn start_fit(&mut self) {
        let data = self
            .dataset
            .canonical_bounded(self.config.run.refit_max_tuples);
        let fqi = self.config.fqi.clone();
        let range = self.config.meta.action_range();
        let seed = rng::model_seed(self.config.seed, self.stats.model_versions + 1);
        // The model's dataset size is what the learner held; past the bound the fit used
        // `data.len()` of those tuples (the metrics say both).
        let dataset_size = self.dataset.len();
        tracing::info!(tuples = dataset_size, fit_on = data.len(), "refit started");
        self.last_fit_size = dataset_size;
        self.metrics.scalar(
            "refit_tuples_fit",
            self.stats.model_versions + 1,
            data.len() as f64,
        );
        let stats = self.config.run.fit_stats;
        let fit = move || {
            if stats {
                FqiModel::fit_reporting(&data, &fqi, range, seed)
            } else {
                FqiModel::fit(&data, &fqi, range, seed).map(|model| (model, Vec::new()))
            }
        };
        self.fit = Some(Fit {
            handle: std::thread::spawn(fit),
            dataset_size,
            started: Instant::now(),
        });
    }

    fn collect_fit(&mut self) -> Result<()> {
        if !self.fit.as_ref().is_some_and(|f| f.handle.is_finished()) {
            return Ok(());
        }
        let fit = self.fit.take().expect("checked");
        self.finish_fit(fit)
    }

    /// Waits for `fit`, records it and publishes its model.
    fn finish_fit(&mut self, fit: Fit) -> Result<()> {
        let (size, started) = (fit.dataset_size, fit.started);
        let fitted = fit.join()?;
        // Started to fitted, also for the final refit, which is waited for right away.
        let seconds = started.elapsed().as_secs_f64();
        if let Ok((_, report)) = &fitted {
            self.record_fit(self.stats.model_versions + 1, size, seconds, report);
        }
        self.publish_model(fitted.map(|(model, _)| model).map_err(Error::from), size)
    }

    /// The metrics of refit `version`: how long it took, and each FQI iteration's Bellman
    /// residual and target statistics (TensorBoard shows one series per iteration), when it
    /// reported them (`run.fit_stats`).
    fn record_fit(&mut self, version: u64, size: usize, seconds: f64, report: &[IterationStats]) {
        let m = &mut self.metrics;
        m.scalar("refit_seconds", version, seconds);
        m.scalar("refit_dataset_size", version, size as f64);
        if report.is_empty() {
            return;
        }
        let (fit, max): (f64, f64) = report.iter().fold((0.0, 0.0), |(f, b), it| {
            (f + it.fit_seconds, b + it.backup_seconds)
        });
        m.scalar("refit_fit_seconds", version, fit);
        m.scalar("refit_max_over_h_seconds", version, max);
        for (k, it) in report.iter().enumerate() {
            let k = k + 1;
            m.scalar(
                &format!("fqi/bellman_residual/it{k}"),
                version,
                it.bellman_residual,
            );
            m.scalar(&format!("fqi/target_mean/it{k}"), version, it.target_mean);
            m.scalar(&format!("fqi/target_std/it{k}"), version, it.target_std);
            m.scalar(&format!("fqi/target_min/it{k}"), version, it.target_min);
            m.scalar(&format!("fqi/target_max/it{k}"), version, it.target_max);
        }
    }

    fn publish_model(&mut self, model: Result<FqiModel>, dataset_size: usize) -> Result<()> {
        let model = match model {
            Ok(m) => m,
            // A round's samplers wait for its model: without it the run cannot go on.
            Err(e) if self.config.run.rounds > 0 && !self.finishing => {
                let round = self.stats.model_versions + 2;
                tracing::error!(round, %e, "the model a round acts with could not be fit");
                return Err(e);
            }
            Err(e) => {
                // Too few meta-episodes yet, say: keep collecting.
                tracing::warn!(%e, "refit failed");
                return Ok(());
            }
        };
        self.stats.refits += 1;
        let version = self.stats.model_versions + 1;
        let bytes = self.run.save_model(&ModelBlob {
            version,
            dataset_size: dataset_size as u64,
            model,
        })?;
        self.models.send(&wire::encode_message(&ModelNotice {
            version,
            dataset_size: dataset_size as u64,
        }))?;
        self.models.wake();
        self.stats.model_versions = version;
        self.stats.model_bytes = bytes.len() as u64;
        self.metrics
            .scalar("model_version", dataset_size as u64, version as f64);
        self.metrics.flush();
        tracing::info!(
            version,
            tuples = dataset_size,
            bytes = bytes.len(),
            "model published"
        );
        Ok(())
    }

    fn write_stats(&mut self) -> Result<()> {
        self.stats.seconds = self.started.elapsed().as_secs_f64();
        self.stats.tuples_per_s = self.stats.tuples_accepted as f64 / self.stats.seconds.max(1e-9);
        self.stats.peak_rss_bytes = peak_rss_bytes();
        let accepted = self.stats.tuples_accepted;
        let rate = self.rate.per_s(accepted);
        self.metrics
            .scalar("dataset_size", accepted, self.dataset.len() as f64);
        self.metrics.scalar("tuples_per_s", accepted, rate);
        self.metrics.scalar(
            "peak_rss_mib",
            accepted,
            self.stats.peak_rss_bytes as f64 / MIB,
        );
        self.metrics.flush();
        write_json(&self.run.stats_path(Who::Learner), &self.stats)
    }
}

/// The process's peak resident set size so far (Linux reports it in KiB), 0 if unknown.
fn peak_rss_bytes() -> u64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } == 0 {
        usage.ru_maxrss.max(0) as u64 * 1024
    } else {
        0
    }
}
