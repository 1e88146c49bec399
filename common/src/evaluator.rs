//! The evaluator process: scores each new model version's greedy rule on the held-out
//! contexts, and the fixed-α and α/t baselines once, all with the same seeds (common random
//! numbers), into `scores.csv`.

use crate::config::Config;
use crate::ipc::{Bus, Receiver, Role, Sender, Waker};
use crate::pipeline::{self, Curve};
use crate::run::{read_json, write_json, EvaluatorStats, RunDir, Who};
use crate::schedule::{Decreasing, Fixed, Greedy, StepSizeRule};
use crate::wire::{self, Control, Message, ModelBlob, ScoreReport};
use crate::{Error, Result};
use std::io::Write;
use std::sync::Arc;
use std::time::{Duration, Instant};

struct Evaluator<'a> {
    run: &'a RunDir,
    config: &'a Config,
    bus: Bus,
    models: Receiver,
    control: Receiver,
    scores: Sender,
    waker: Waker,
    csv: std::io::BufWriter<std::fs::File>,
    stats: EvaluatorStats,
    last_version: Option<u64>,
    started: Instant,
}

/// Mean Ĵ over contexts at each meta-step, its mean over steps 1..T, and its last value.
fn summarize(curve: &Curve) -> (Vec<f64>, f64, f64) {
    let m = curve.mean_returns();
    let mean = pipeline::mean_after_start(&m);
    let last = m.last().copied().unwrap_or(f64::NAN);
    (m, mean, last)
}

/// Runs the evaluator of `run` until it has scored the final version the launcher names,
/// or a signal arrives.
pub fn run_evaluator(run: &RunDir) -> Result<EvaluatorStats> {
    let config = run.config()?;
    let _span = tracing::info_span!("evaluator").entered();
    let bus = Bus::join(run.run_id(), "evaluator")?;
    // A restarted evaluator continues the CSV and the counters of the one before it.
    let path = run.scores_csv();
    // The header and one row per baseline come first: a CSV shorter than that is redone.
    let baseline_rows = config.eval.fixed_alphas.len() + 1;
    let lines = std::fs::read_to_string(&path)
        .map(|t| t.lines().count())
        .unwrap_or(0);
    let fresh = lines < 1 + baseline_rows;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(!fresh)
        .truncate(fresh)
        .open(&path)
        .map_err(|source| Error::Io { path, source })?;
    let mut stats: EvaluatorStats = read_json(&run.stats_path(Who::Evaluator)).unwrap_or_default();
    if lines > 0 {
        stats.restarts += 1;
        stats.finished = false;
    }
    let last_version = stats.latest.as_ref().map(|l| l.version);
    let mut e = Evaluator {
        run,
        config: &config,
        models: bus.model_receiver()?,
        control: bus.control_receiver()?,
        scores: bus.score_sender()?,
        waker: bus.waker(Role::Evaluator)?,
        bus,
        csv: std::io::BufWriter::new(file),
        stats,
        last_version,
        started: Instant::now(),
    };
    let outcome = if fresh { e.baselines() } else { Ok(()) }.and_then(|()| e.serve());
    if let Err(err) = &outcome {
        tracing::error!(%err, "evaluator stopped");
    }
    e.stats.finished = outcome.is_ok();
    e.stats.seconds = e.started.elapsed().as_secs_f64();
    write_json(&run.stats_path(Who::Evaluator), &e.stats)?;
    outcome.map(|()| e.stats)
}

impl Evaluator<'_> {
    fn write_row(
        &mut self,
        method: &str,
        version: Option<u64>,
        dataset_size: Option<u64>,
        curve: &Curve,
    ) -> Result<(f64, f64)> {
        let (m, mean, last) = summarize(curve);
        let opt = |v: Option<u64>| v.map(|v| v.to_string()).unwrap_or_default();
        let mut row = format!(
            "{method},{},{},{mean},{last}",
            opt(version),
            opt(dataset_size)
        );
        for j in &m {
            row += &format!(",{j}");
        }
        let path = self.run.scores_csv();
        let io = |source| Error::Io {
            path: path.clone(),
            source,
        };
        writeln!(self.csv, "{row}").map_err(io)?;
        self.csv.flush().map_err(io)?;
        Ok((mean, last))
    }

    fn baselines(&mut self) -> Result<()> {
        let t = self.config.eval.meta_horizon;
        let header: String = (0..=t).map(|k| format!(",j{k}")).collect();
        let path = self.run.scores_csv();
        writeln!(
            self.csv,
            "method,version,dataset_size,mean_j,final_j{header}"
        )
        .map_err(|source| Error::Io { path, source })?;
        let fixed: Vec<Fixed> = self
            .config
            .eval
            .fixed_alphas
            .iter()
            .map(|&a| Fixed(a))
            .collect();
        let decreasing = Decreasing(self.config.eval.decreasing_alpha);
        let mut rules: Vec<&dyn StepSizeRule> =
            fixed.iter().map(|f| f as &dyn StepSizeRule).collect();
        rules.push(&decreasing);
        let eval = pipeline::evaluate(self.config, &rules);
        for c in &eval.curves {
            self.write_row(&c.method, None, None, c)?;
        }
        tracing::info!(rules = rules.len(), "baselines scored");
        Ok(())
    }

    fn serve(&mut self) -> Result<()> {
        let mut final_version: Option<Option<u64>> = None;
        loop {
            self.waker.wait(Duration::from_millis(200));
            if self.bus.termination_requested() {
                return Err(Error::Stopped);
            }
            self.control
                .drain_messages("control", &mut self.stats.rejected, |m| match m {
                    Message::Control(Control::EvaluatorFinish { final_version: v }) => {
                        final_version = Some(v);
                        true
                    }
                    Message::Control(_) => true,
                    _ => false,
                })?;
            let mut newest: Option<ModelBlob> = None;
            let mut skipped = 0;
            let last = self.last_version;
            let rejected = &mut self.stats.rejected;
            self.models
                .drain(|bytes, source| match wire::decode_model(bytes) {
                    Ok(b) if Some(b.version) > last => {
                        if newest.replace(b).is_some() {
                            skipped += 1;
                        }
                    }
                    Ok(_) => {}
                    Err(e) => rejected.record("models", e.kind(), &source, &e),
                })?;
            self.stats.versions_skipped += skipped;
            if let Some(blob) = newest {
                self.score(blob)?;
            }
            if let Some(v) = final_version {
                if v > self.last_version {
                    // The learner has exited, and iceoryx2 loses a sample whose publisher
                    // reallocated its segment and ended before we mapped it: the final
                    // model is read from the run folder instead (written before it was sent).
                    let version = v.expect("greater than some version");
                    tracing::info!(version, "final model read from the run folder");
                    let path = self.run.model_path(version);
                    let bytes = std::fs::read(&path).map_err(|source| Error::Io {
                        path: path.clone(),
                        source,
                    })?;
                    let blob = wire::decode_model(&bytes).map_err(|e| Error::Parse {
                        path,
                        line: 0,
                        message: e.to_string(),
                    })?;
                    self.score(blob)?;
                }
                return Ok(());
            }
        }
    }

    fn score(&mut self, blob: ModelBlob) -> Result<()> {
        let greedy = Greedy {
            model: Arc::new(blob.model),
            iteration: self.config.fqi.iterations - 1,
            version: Some(blob.version),
        };
        let eval = pipeline::evaluate(self.config, &[&greedy]);
        let (mean_j, final_j) = self.write_row(
            "fqi",
            Some(blob.version),
            Some(blob.dataset_size),
            &eval.curves[0],
        )?;
        let report = ScoreReport {
            version: blob.version,
            dataset_size: blob.dataset_size,
            mean_j,
            final_j,
        };
        tracing::info!(version = blob.version, mean_j, final_j, "model scored");
        self.scores
            .send(&wire::encode_message(&Message::Score(report.clone())))?;
        self.scores.wake();
        self.stats.versions_scored += 1;
        if self
            .stats
            .best
            .as_ref()
            .is_none_or(|b| report.mean_j > b.mean_j)
        {
            self.stats.best = Some(report.clone());
        }
        self.stats.latest = Some(report);
        self.last_version = Some(blob.version);
        self.stats.seconds = self.started.elapsed().as_secs_f64();
        write_json(&self.run.stats_path(Who::Evaluator), &self.stats)
    }
}
