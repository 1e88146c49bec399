//! The evaluator process: scores each new model version's greedy rule on the held-out
//! contexts, and the fixed-α and α/t baselines once, all with the same seeds (common random
//! numbers), into `scores.csv`.

use metastep_common::ipc::{Bus, Listener, Receiver, Role, Sender};
use metastep_common::run::{
    read_json, write_json, EvaluatorStats, GreedyModel, Metrics, RunDir, ScoreRow, ScoresCsv, Who,
};
use metastep_common::wire::{self, Control, ScoreReport};
use metastep_common::Result;
use metastep_method::config::ValidConfig;
use metastep_method::pipeline::{self, Curve};
use metastep_method::schedule::{Decreasing, Fixed, StepSizeRule};
use std::time::{Duration, Instant};

/// What the launcher's finish request said, once it came.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Finish {
    /// Not asked to finish yet.
    NotAsked,
    /// Asked to finish once it has scored this final version (none: no model was made).
    After(Option<u64>),
}

struct Evaluator<'a> {
    run: &'a RunDir,
    config: &'a ValidConfig,
    bus: Bus,
    models: Receiver,
    control: Receiver,
    scores: Sender,
    listener: Listener,
    csv: ScoresCsv,
    stats: EvaluatorStats,
    last_version: Option<u64>,
    started: Instant,
    metrics: Metrics,
}

/// The `scores.csv` row of `curve`: mean Ĵ over contexts at each meta-step, its mean over
/// steps 1..T, and its last value.
fn score_row(
    method: &str,
    version: Option<u64>,
    dataset_size: Option<u64>,
    curve: &Curve,
) -> ScoreRow {
    let m = curve.mean_returns();
    ScoreRow {
        method: method.to_string(),
        version,
        dataset_size,
        mean_j: pipeline::mean_after_start(&m),
        final_j: m.last().copied().unwrap_or(f64::NAN),
        curve: m,
    }
}

/// Runs the evaluator of `run` until it has scored the final version the launcher names,
/// or a signal arrives.
pub fn run(run: &RunDir) -> Result<EvaluatorStats> {
    let config = run.config()?;
    let _span = tracing::info_span!("evaluator").entered();
    let bus = Bus::join(run.run_id(), "evaluator")?;
    // A restarted evaluator continues the CSV and the counters of the one before it. The
    // header and one row per baseline come first: a CSV shorter than that is redone.
    let path = run.scores_csv();
    let restarted = ScoresCsv::started(&path);
    let baseline_rows = if config.run.evaluate {
        config.eval.fixed_alphas.len() + 1
    } else {
        0
    };
    let (csv, fresh) = ScoresCsv::open(&path, config.eval.meta_horizon, baseline_rows)?;
    let mut stats: EvaluatorStats = read_json(&run.stats_path(Who::Evaluator)).unwrap_or_default();
    if restarted {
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
        listener: bus.listener(Role::Evaluator)?,
        bus,
        csv,
        stats,
        last_version,
        started: Instant::now(),
        metrics: Metrics::open(run, "evaluator"),
    };
    let baselines = fresh && config.run.evaluate;
    let outcome = if baselines { e.baselines() } else { Ok(()) }.and_then(|()| e.serve());
    if let Err(err) = &outcome {
        tracing::error!(%err, "evaluator stopped");
    }
    e.stats.finished = outcome.is_ok();
    e.stats.seconds = e.started.elapsed().as_secs_f64();
    e.stats.env_steps = metastep_method::npg::env_steps();
    write_json(&run.stats_path(Who::Evaluator), &e.stats)?;
    outcome.map(|()| e.stats)
}

impl Evaluator<'_> {
    fn baselines(&mut self) -> Result<()> {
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
            let row = score_row(&c.method, None, None, c);
            self.csv.append(&row)?;
            // `α/t` is named `10/t`: its slash would split a TensorBoard tag.
            let name = format!("baseline/{}/mean_j", c.method.replace('/', " over "));
            self.metrics.scalar(&name, 0, row.mean_j);
        }
        self.metrics.flush();
        tracing::info!(rules = rules.len(), "baselines scored");
        Ok(())
    }

    fn serve(&mut self) -> Result<()> {
        let mut finish = Finish::NotAsked;
        loop {
            self.bus.wait(&self.listener, Duration::from_millis(200))?;
            self.control
                .drain_messages("control", &mut self.stats.rejected, |c: Control| {
                    if let Control::EvaluatorFinish { final_version } = c {
                        finish = Finish::After(final_version);
                    }
                })?;
            if matches!(finish, Finish::After(_)) {
                metastep_common::process::hold_at(self.run.root(), "final-score");
            }
            let newest = self
                .models
                .newest_model(self.last_version, &mut self.stats.rejected)?;
            self.stats.versions_skipped += newest.skipped;
            if let Some(version) = newest.version.filter(|&v| !self.skip(v)) {
                match self.run.greedy_rule(version) {
                    Ok(model) => self.score(model)?,
                    // A forged notice, or a file damaged since: counted, not scored.
                    Err(e) => {
                        let source = "the models/ folder";
                        self.stats
                            .rejected
                            .record("models", "unreadable_model", &source, &e);
                    }
                }
            }
            if let Finish::After(final_version) = finish {
                let unscored = final_version.filter(|&v| Some(v) > self.last_version);
                if let Some(version) = unscored.filter(|&v| !self.skip(v)) {
                    // The launcher names the final version: scored even if its notice was
                    // lost (the learner has exited).
                    tracing::info!(version, "final model named by the launcher");
                    self.score(self.run.greedy_rule(version)?)?;
                }
                return Ok(());
            }
        }
    }

    /// In a job that scores nothing (`run.evaluate = false`), counts `version` as skipped
    /// and returns true; otherwise false, for the caller to score it.
    fn skip(&mut self, version: u64) -> bool {
        if self.config.run.evaluate {
            return false;
        }
        self.stats.versions_skipped += 1;
        self.last_version = Some(version);
        true
    }

    fn score(&mut self, model: GreedyModel) -> Result<()> {
        let started = Instant::now();
        let eval = pipeline::evaluate(self.config, &[&model.rule]);
        let (version, dataset_size) = (model.version(), model.dataset_size);
        let row = score_row("fqi", Some(version), Some(dataset_size), &eval.curves[0]);
        self.csv.append(&row)?;
        let report = ScoreReport {
            version,
            dataset_size,
            mean_j: row.mean_j,
            final_j: row.final_j,
        };
        tracing::info!(version, row.mean_j, row.final_j, "model scored");
        self.scores.send(&wire::encode_message(&report))?;
        self.scores.wake();
        self.stats.versions_scored += 1;
        let (m, v) = (&mut self.metrics, version);
        m.scalar("mean_j", v, row.mean_j);
        m.scalar("final_j", v, row.final_j);
        m.scalar("dataset_size", v, dataset_size as f64);
        m.scalar("score_seconds", v, started.elapsed().as_secs_f64());
        m.scalar("versions_skipped", v, self.stats.versions_skipped as f64);
        m.flush();
        if self
            .stats
            .best
            .as_ref()
            .is_none_or(|b| report.mean_j > b.mean_j)
        {
            self.stats.best = Some(report.clone());
        }
        self.stats.latest = Some(report);
        self.last_version = Some(version);
        self.stats.seconds = self.started.elapsed().as_secs_f64();
        self.stats.env_steps = metastep_method::npg::env_steps();
        write_json(&self.run.stats_path(Who::Evaluator), &self.stats)
    }
}
