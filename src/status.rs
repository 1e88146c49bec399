//! `metastep status`: what a run (or an experiment) is doing, read from its folder by any
//! shell while it runs: every process's stats file, the latest of its metrics, and the
//! launcher's liveness. Nothing here talks to the processes; the folder is the record.

use crate::experiment::ExperimentDir;
use crate::job;
use crate::progress::clock;
use clap::Args;
use metastep_common::ipc;
use metastep_common::process::program_name;
use metastep_common::run::{
    read_json, read_metrics, unix_now, EvaluatorStats, LearnerStats, MetricRow, RunDir,
    SamplerStats, Summary, Who,
};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::{IsTerminal, Write as _};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// `metastep status`.
#[derive(Debug, Clone, Args)]
pub struct StatusArgs {
    /// The run or experiment folder.
    #[arg(long)]
    pub run: PathBuf,
    /// Refresh every this many seconds until the run ends (Ctrl-C to stop watching).
    #[arg(long, num_args = 0..=1, default_missing_value = "2", value_name = "SECONDS")]
    pub watch: Option<f64>,
}

/// `metastep status`: prints the status once, or refreshes it with `--watch`.
pub fn status(args: StatusArgs) -> anyhow::Result<()> {
    let Some(every) = args.watch else {
        print!("{}", describe(&args.run)?.0);
        return Ok(());
    };
    if !(every.is_finite() && every > 0.0) {
        anyhow::bail!(
            "--watch: the refresh interval must be a positive number of seconds, got {every}"
        );
    }
    let terminal = std::io::stdout().is_terminal();
    loop {
        let (text, running) = describe(&args.run)?;
        if terminal {
            // Clear the screen and go home, as `watch` does.
            print!("\x1b[2J\x1b[H");
        }
        print!("{text}");
        std::io::stdout().flush()?;
        let until = Instant::now() + Duration::from_secs_f64(every);
        while running && Instant::now() < until {
            if ipc::termination_requested() {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        if !running {
            return Ok(());
        }
    }
}

/// The status of the run or experiment folder at `root`, as text, and whether its launcher
/// still runs.
pub fn describe(root: &Path) -> anyhow::Result<(String, bool)> {
    let running = job::live_launcher(root).is_some();
    if ExperimentDir::is_experiment(root) {
        return Ok((describe_experiment(root)?, running));
    }
    let run = RunDir::open(root)?;
    Ok((RunStatus::read(&run)?.render(), running))
}

/// Everything `status` shows of one run.
pub struct RunStatus {
    root: PathBuf,
    env: String,
    state: String,
    seconds: f64,
    expected_tuples: u64,
    samplers: Vec<SamplerStats>,
    learner: Option<LearnerStats>,
    evaluator: Option<EvaluatorStats>,
    /// The newest value of each `(process, name)` in `metrics.csv`.
    latest: BTreeMap<(String, String), MetricRow>,
    metrics_skipped: usize,
    /// The newest model in `models/` (the files are the record; stats lag by a second).
    newest_model: u64,
}

impl RunStatus {
    /// Reads the status of `run` from its folder.
    pub fn read(run: &RunDir) -> anyhow::Result<RunStatus> {
        let config = run.config()?;
        let summary: Option<Summary> = read_json(&run.summary_path()).ok();
        let segments = run.segments();
        let launcher = job::live_launcher(run.root());
        let state = match (&launcher, &summary, segments.last()) {
            (Some(pid), _, _) => format!("running (launcher pid {pid})"),
            (None, Some(s), _) if s.learner.finished && s.evaluator.finished => {
                "completed".to_string()
            }
            (None, _, Some(seg)) if seg.ended.as_deref() == Some("stopped") => {
                format!(
                    "stopped: continue it with `{} run --resume`",
                    program_name()
                )
            }
            _ => format!(
                "not running and not complete: continue it with `{} run --resume`",
                program_name()
            ),
        };
        let mut seconds: f64 = segments.iter().map(|s| s.seconds).sum();
        if let (Some(_), Some(last)) = (launcher, segments.last()) {
            // The running segment, to now (its file is updated only now and then).
            seconds += (unix_now() - last.started_unix_s - last.seconds).max(0.0);
        }
        let mut samplers: Vec<SamplerStats> = Vec::new();
        for (id, _) in run.claimed_samplers()? {
            if let Ok(s) = read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id))) {
                samplers.push(s);
            }
        }
        let (rows, metrics_skipped) = read_metrics(&run.metrics_path()).unwrap_or_default();
        let mut latest = BTreeMap::new();
        for r in rows {
            latest.insert((r.process.clone(), r.name.clone()), r);
        }
        // Each sampler's own budget where its stats say it (an attached sampler's may differ
        // from the share); the share for the launcher's samplers not started yet.
        let share = config.run.episodes_per_sampler(config.data.meta_episodes);
        let budgets: u64 = samplers
            .iter()
            .map(|s| {
                Some(s.meta_episodes_budget)
                    .filter(|&b| b > 0)
                    .unwrap_or(share)
            })
            .sum();
        let not_started = (config.run.samplers as u64).saturating_sub(samplers.len() as u64);
        let expected_episodes = budgets + not_started * share;
        Ok(RunStatus {
            root: run.root().to_path_buf(),
            env: config.env.to_string(),
            state,
            seconds,
            expected_tuples: expected_episodes * config.data.meta_horizon as u64,
            samplers,
            learner: read_json(&run.stats_path(Who::Learner)).ok(),
            evaluator: read_json(&run.stats_path(Who::Evaluator)).ok(),
            latest,
            metrics_skipped,
            newest_model: run.latest_model_version().unwrap_or(0),
        })
    }

    /// The newest value of `name` written by `process`.
    fn metric(&self, process: &str, name: &str) -> Option<f64> {
        self.latest
            .get(&(process.to_string(), name.to_string()))
            .map(|r| r.value)
    }

    /// The run's status as text: a header, one row a sampler, the learner, the evaluator,
    /// progress and ETA.
    pub fn render(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "run {} ({})\n  state: {}, {} of wall time",
            self.root.display(),
            self.env,
            self.state,
            clock(self.seconds)
        );
        let newest = self.newest_model;
        let _ = writeln!(
            out,
            "  {:<8} {:>9} {:>9} {:>9} {:>10} {:>6} {:>4}  state",
            "sampler", "sent", "acked", "episodes", "tuples/s", "model", "lag"
        );
        let mut rate = 0.0;
        for s in &self.samplers {
            let process = format!("sampler/{}", s.id);
            let now = self
                .metric(&process, "tuples_per_s")
                .filter(|_| !s.finished);
            rate += now.unwrap_or(0.0);
            let (model, lag) = match s.acting_model_version {
                Some(v) => (format!("v{v}"), newest.saturating_sub(v).to_string()),
                None => ("-".into(), "-".into()),
            };
            let state = match (&s.error, s.finished) {
                (Some(e), _) => format!("ended: {e}"),
                (None, true) => "finished".into(),
                (None, false) => "sampling".into(),
            };
            let _ = writeln!(
                out,
                "  {:<8} {:>9} {:>9} {:>9} {:>10.0} {:>6} {:>4}  {state}",
                s.id,
                s.tuples_sent,
                s.tuples_acked,
                s.meta_episodes,
                now.unwrap_or(s.tuples_per_s),
                model,
                lag
            );
        }
        self.render_learner(&mut out);
        self.render_evaluator(&mut out, newest);
        let acked: u64 = self.samplers.iter().map(|s| s.tuples_acked).sum();
        let left = self.expected_tuples.saturating_sub(acked);
        let eta = if self.state == "completed" {
            "done".to_string()
        } else if left == 0 {
            "ETA the final refit and score".to_string()
        } else if rate > 0.0 {
            format!("ETA {}", clock(left as f64 / rate))
        } else {
            "ETA unknown".into()
        };
        let _ = writeln!(
            out,
            "  progress: {acked}/{} tuples ({:.0}%), {eta}",
            self.expected_tuples,
            100.0 * acked as f64 / self.expected_tuples.max(1) as f64
        );
        if self.metrics_skipped > 0 {
            let _ = writeln!(
                out,
                "  metrics.csv: {} unreadable lines skipped",
                self.metrics_skipped
            );
        }
        out
    }

    fn render_learner(&self, out: &mut String) {
        let Some(l) = &self.learner else {
            let _ = writeln!(out, "  learner: no stats yet");
            return;
        };
        let refit = self
            .metric("learner", "refit_seconds")
            .map(|s| format!(", last refit {s:.1} s"))
            .unwrap_or_default();
        let _ = writeln!(
            out,
            "  learner: dataset {} tuples, {} refits, model v{}{refit}, {:.0} tuples/s, peak memory {:.0} MiB",
            l.tuples_accepted,
            l.refits,
            l.model_versions,
            self.metric("learner", "tuples_per_s").unwrap_or(l.tuples_per_s),
            l.peak_rss_bytes as f64 / (1024.0 * 1024.0)
        );
    }

    fn render_evaluator(&self, out: &mut String, newest: u64) {
        let Some(e) = &self.evaluator else {
            let _ = writeln!(out, "  evaluator: no score yet");
            return;
        };
        let show = |r: &Option<metastep_common::wire::ScoreReport>| {
            r.as_ref().map_or("none".to_string(), |r| {
                format!("v{} mean J {:.3}", r.version, r.mean_j)
            })
        };
        let lag = e
            .latest
            .as_ref()
            .map_or(newest, |r| newest.saturating_sub(r.version));
        let _ = writeln!(
            out,
            "  evaluator: latest {}, best {}; {} versions scored, {} skipped, {lag} behind the learner",
            show(&e.latest),
            show(&e.best),
            e.versions_scored,
            e.versions_skipped
        );
    }
}

/// The status of an experiment: seeds scored, the run in progress, and an ETA from the
/// seeds done so far.
fn describe_experiment(root: &Path) -> anyhow::Result<String> {
    let dir = ExperimentDir::open(root)?;
    let info = dir.info()?;
    let mut out = String::new();
    let running = job::live_launcher(root);
    let state = match running {
        Some(pid) => format!("running (launcher pid {pid})"),
        None if info.scored.len() == info.seeds => "completed".into(),
        None => format!(
            "not running: continue it with `{} run --resume`",
            program_name()
        ),
    };
    let eta = match (info.eta_seconds(), running.is_some()) {
        (_, false) => String::new(),
        (None, true) => ", ETA after the first seed".into(),
        (Some(eta), true) => format!(", ETA {}", clock(eta)),
    };
    let _ = writeln!(
        out,
        "experiment {} ({})\n  state: {state}\n  seeds: {} of {} scored{eta}",
        root.display(),
        info.preset.as_deref().unwrap_or("no preset"),
        info.scored.len(),
        info.seeds
    );
    // The newest run of a seed not scored yet is the one in progress.
    let current = info
        .runs
        .iter()
        .filter(|r| !info.scored.contains(&r.seed))
        .flat_map(|r| std::iter::once(&r.main).chain(r.explore.as_ref()))
        .next_back();
    if let (Some(path), true) = (current, running.is_some()) {
        let run = RunDir::open(&root.join(path))?;
        for line in RunStatus::read(&run)?.render().lines() {
            let _ = writeln!(out, "  {line}");
        }
    }
    Ok(out)
}
