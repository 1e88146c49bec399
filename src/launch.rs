//! `metastep run` and `metastep attach`.
//!
//! The launcher creates the run folder and every IPC service of the run (with headroom for 64
//! samplers), starts the learner, the evaluator and the samplers, shows progress, and ends the
//! run in order: when every sampler (attached ones included) has ended, the learner is asked
//! to finish (a last refit), then the evaluator to score the final model. It then writes
//! `summary.json` and removes every shared-memory file of the run.

use crate::children::{self, Proc};
use anyhow::{bail, Context};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use metastep_common::config::{self, Config, Explore};
use metastep_common::env::EnvKind;
use metastep_common::experiment::ExperimentDir;
use metastep_common::ipc::{self, Bus, Role};
use metastep_common::run::{
    read_json, write_json, EvaluatorStats, LearnerStats, Rejects, RunDir, SamplerStats, Summary,
    Who,
};
use metastep_common::wire::{self, Control, Message};
use metastep_common::Error;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Longest wait for the learner's last refit and the evaluator's last score.
const FINISH_TIMEOUT: Duration = Duration::from_secs(900);

/// `metastep run`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Environment: nav2d, minigolf or cartpole (default nav2d, or the config file's).
    #[arg(long)]
    pub env: Option<EnvKind>,
    /// Number of samplers (default 2).
    #[arg(long)]
    pub samplers: Option<usize>,
    /// Root seed of every random stream (default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// A TOML file setting any fields of the configuration; flags win over it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where run folders are made.
    #[arg(long, default_value = "runs")]
    pub out: PathBuf,
    /// Experiment name, part of the run folder's name.
    #[arg(long, default_value = "default")]
    pub exp: String,
    /// How samplers pick h: `uniform` or `epsilon-greedy:EPS`.
    #[arg(long)]
    pub explore: Option<Explore>,
    /// Meta-episodes in all, split among the samplers.
    #[arg(long)]
    pub meta_episodes: Option<usize>,
    /// Refit whenever the dataset has grown by this many tuples.
    #[arg(long)]
    pub refit_every: Option<usize>,
    /// Continue the run in this folder (its launcher died): the learner reloads the tuple
    /// log, unfinished samplers continue their sequences. Other settings come from the run.
    /// An experiment's folder continues the experiment: scored seeds are kept, complete
    /// runs reused, the interrupted one resumed.
    #[arg(long, conflicts_with_all = ["env", "samplers", "seed", "config", "explore", "meta_episodes", "refit_every", "preset", "seeds"])]
    pub resume: Option<PathBuf>,
    /// Run an experiment from a built-in preset: thesis-nav2d, thesis-minigolf or
    /// thesis-cartpole (the config file and flags are laid over it).
    #[arg(long, conflicts_with = "env")]
    pub preset: Option<String>,
    /// Run an experiment of this many independent runs (root seeds seed, seed+1, …) and
    /// report means with 95% confidence intervals; 5 with a preset, else a single run.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub seeds: Option<u32>,
}

/// `metastep attach`.
#[derive(Debug, Clone, Args)]
pub struct AttachArgs {
    /// The running job's folder.
    #[arg(long)]
    pub run: PathBuf,
    /// How many samplers to add.
    #[arg(long, default_value_t = 1)]
    pub samplers: usize,
    /// Meta-episodes each added sampler runs (default: the run's per-sampler share).
    #[arg(long)]
    pub meta_episodes: Option<u64>,
}

/// The defaults of the environment (or a preset, itself laid over them), then the config
/// file, then the flags.
pub fn resolve_config(args: &RunArgs) -> anyhow::Result<Config> {
    let file: Option<toml::Table> = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            Some(toml::from_str(&text).map_err(|e| {
                Error::config(format!("{} (config file)", path.display()), e.to_string())
            })?)
        }
        None => None,
    };
    let file_env = match file.as_ref().and_then(|f| f.get("env")) {
        Some(v) => Some(
            v.as_str()
                .ok_or_else(|| Error::config("env", "must be a string"))?
                .parse::<EnvKind>()?,
        ),
        None => None,
    };
    let base = match &args.preset {
        Some(name) => {
            let preset = config::preset_config(name)?;
            if let Some(env) = args.env.or(file_env).filter(|e| *e != preset.env) {
                return Err(Error::config(
                    "env",
                    format!("preset {name} is for {}, not {env}", preset.env),
                )
                .into());
            }
            preset
        }
        None => Config::for_env(args.env.or(file_env).unwrap_or(EnvKind::Nav2d)),
    };
    let env = base.env;
    let mut table = toml::Table::try_from(base).expect("a config serializes");
    if let Some(f) = file {
        config::merge_tables(&mut table, f);
    }
    table.insert("env".into(), toml::Value::String(env.name().into()));
    let mut config: Config = table
        .try_into()
        .map_err(|e: toml::de::Error| Error::config("config file", e.message().to_string()))?;
    if let Some(s) = args.seed {
        config.seed = s;
    }
    if let Some(n) = args.samplers {
        config.run.samplers = n;
    }
    if let Some(e) = args.explore {
        config.run.explore = e;
    }
    if let Some(n) = args.meta_episodes {
        config.data.meta_episodes = n;
    }
    if let Some(n) = args.refit_every {
        config.run.refit_every = n;
    }
    config.validate()?;
    Ok(config)
}

fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

/// Starts sampler `id` of `run` as a child.
fn spawn_sampler(
    run: &RunDir,
    id: u32,
    meta_episodes: Option<u64>,
    resume: bool,
) -> anyhow::Result<Proc> {
    let id_s = id.to_string();
    let n_s = meta_episodes.map(|n| n.to_string());
    let mut args = vec![
        os("sampler"),
        os("--run"),
        run.root().as_os_str(),
        os("--id"),
        os(&id_s),
    ];
    if let Some(n) = &n_s {
        args.extend([os("--meta-episodes"), os(n)]);
    }
    if resume {
        args.push(os("--resume"));
    }
    let p = Proc::spawn(
        &format!("sampler-{id}"),
        &args,
        &run.log_path(&format!("sampler-{id}")),
    )?;
    run.record_sampler_pid(id, p.pid())?;
    Ok(p)
}

/// What the launcher shows while a run goes on.
struct Progress {
    bar: ProgressBar,
    acked: u64,
    dataset: u64,
    model: Option<u64>,
    score: Option<wire::ScoreReport>,
    rejected: Rejects,
}

impl Progress {
    fn new(expected: u64) -> Self {
        let bar = ProgressBar::new(expected);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} tuples ({per_sec}) {msg}",
            )
            .expect("template")
            .progress_chars("=> "),
        );
        Progress {
            bar,
            acked: 0,
            dataset: 0,
            model: None,
            score: None,
            rejected: Rejects::default(),
        }
    }

    fn read(&mut self, acks: &ipc::Receiver, scores: &ipc::Receiver) -> anyhow::Result<()> {
        acks.drain_messages("acks", &mut self.rejected, |m| match m {
            Message::Acks(t) => {
                self.acked = t.entries.iter().map(|e| e.accepted).sum();
                self.dataset = t.dataset_size;
                self.model = t.model_version;
                true
            }
            _ => false,
        })?;
        scores.drain_messages("scores", &mut self.rejected, |m| match m {
            Message::Score(s) => {
                self.score = Some(s);
                true
            }
            _ => false,
        })?;
        self.bar.set_position(self.acked);
        let score = self
            .score
            .as_ref()
            .map(|s| format!(" | v{} mean J {:.3}", s.version, s.mean_j))
            .unwrap_or_default();
        self.bar.set_message(format!(
            "| dataset {} | models {}{score}",
            self.dataset,
            self.model.unwrap_or(0)
        ));
        Ok(())
    }
}

/// `metastep run`.
pub fn run(args: RunArgs) -> anyhow::Result<()> {
    if args.preset.is_some() || args.seeds.is_some() {
        let config = resolve_config(&args)?;
        let seeds = args.seeds.unwrap_or(5) as usize;
        return crate::experiment::run(&args, config, seeds);
    }
    let (run, config, resume) = match &args.resume {
        Some(dir) if ExperimentDir::is_experiment(dir) => {
            return crate::experiment::resume(dir);
        }
        Some(dir) => {
            let run = RunDir::open(dir)?;
            let config = prepare_resume(&run)?;
            (run, config, true)
        }
        None => {
            let config = resolve_config(&args)?;
            std::fs::create_dir_all(&args.out)
                .with_context(|| format!("creating {}", args.out.display()))?;
            (
                RunDir::create(&args.out, &args.exp, &config)?,
                config,
                false,
            )
        }
    };
    run_job(&run, &config, resume).map(|_| ())
}

/// Records this process as the launcher of the run or experiment folder `root`.
pub fn record_launcher(root: &Path) -> anyhow::Result<()> {
    Ok(write_json(
        &root.join("launcher.json"),
        &std::process::id(),
    )?)
}

/// The launcher recorded in the folder at `root`, if it still runs.
fn live_launcher(root: &Path) -> Option<u32> {
    read_json::<u32>(&root.join("launcher.json"))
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

/// Makes an interrupted run ready for [`run_job`] with `resume`: its launcher gone, its
/// processes ended, what they left in shared memory removed. Returns the run's config.
pub fn prepare_resume(run: &RunDir) -> anyhow::Result<Config> {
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
    let _ = std::fs::remove_file(run.root().join("finishing"));
    let _ = std::fs::remove_file(run.summary_path());
    Ok(config)
}

/// Runs the job of `run` to its end: every process started, supervised and reaped, the
/// run's shared memory removed, `summary.json` and `report.md` written.
pub fn run_job(run: &RunDir, config: &Config, resume: bool) -> anyhow::Result<Summary> {
    record_launcher(run.root())?;
    for stale in ipc::reap_dead_runs() {
        tracing::info!(run_id = %stale, "removed what a killed run left in shared memory");
    }
    ipc::register_run(run.run_id()).context("registering the run")?;
    eprintln!("metastep: run folder {}", run.root().display());
    let started = Instant::now();
    let per_sampler = config.run.episodes_per_sampler(config.data.meta_episodes);
    let mut progress =
        Progress::new(per_sampler * config.data.meta_horizon as u64 * config.run.samplers as u64);
    let result = supervise(run, config, resume, &mut progress);
    // Every child has been reaped by now (Proc's drop): nothing of the run is alive.
    let removed = ipc::remove_run_files(run.run_id());
    ipc::unregister_run(run.run_id());
    tracing::debug!(removed, "shared-memory files of the run removed");
    let summary = summarize(
        run,
        config,
        started.elapsed().as_secs_f64(),
        progress.rejected,
    );
    write_json(&run.summary_path(), &summary)?;
    result?;
    metastep_common::report::write_report(run)?;
    print_summary(run, &summary);
    // A sampler that ended early (killed, say) costs only its unsent tuples: the run
    // completes and says so. The learner and the evaluator must finish.
    for p in &summary.problems {
        eprintln!("metastep: warning: {p}");
    }
    if !(summary.learner.finished && summary.evaluator.finished) {
        bail!("the run did not complete: {}", summary.problems.join("; "));
    }
    Ok(summary)
}

fn supervise(
    run: &RunDir,
    config: &Config,
    resume: bool,
    progress: &mut Progress,
) -> anyhow::Result<()> {
    ipc::check_shm_space(config.run.samplers)?;
    let bus = Bus::join(run.run_id(), "launcher")?;
    bus.cleanup_dead_nodes();
    let _services = bus.create_services()?;
    let control = bus.control_sender()?;
    let acks = bus.ack_receiver()?;
    let scores = bus.score_receiver()?;
    let waker = bus.waker(Role::Launcher)?;
    let mut learner = Supervised::start(run, "learner")?;
    let mut evaluator = Supervised::start(run, "evaluator")?;
    let mut samplers: Vec<OwnSampler> = Vec::new();
    let mut claimed = 0;
    if resume {
        // Every sampler of the run that had not finished continues where it stopped.
        for (id, _) in run.claimed_samplers()? {
            claimed += 1;
            let done = read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id)))
                .is_ok_and(|s| s.finished);
            if !done {
                samplers.push(OwnSampler::resume(run, id)?);
            }
        }
    }
    // A fresh run's samplers, or those an interrupted launcher had not started yet.
    for _ in claimed..config.run.samplers {
        let id = run.claim_sampler_id()?;
        samplers.push(OwnSampler::start(run, id, None)?);
    }
    // Phase 1: until every sampler of the run, attached ones too, has ended.
    loop {
        waker.wait(Duration::from_millis(200));
        progress.read(&acks, &scores)?;
        if bus.termination_requested() {
            progress.bar.abandon_with_message("stopping");
            return stop(
                learner.proc,
                evaluator.proc,
                samplers.into_iter().map(|s| s.proc).collect(),
            );
        }
        learner.keep_alive(run)?;
        evaluator.keep_alive(run)?;
        for p in &mut samplers {
            p.restart_if_crashed(run, config.run.sampler_restarts)?;
        }
        let own_done = samplers.iter_mut().all(|p| p.proc.poll().is_some());
        if own_done && attached_done(run)? {
            break;
        }
    }
    for p in &mut samplers {
        if let Some(status) = p.proc.poll().filter(|s| !s.success()) {
            tracing::warn!(sampler = p.id, status = %children::describe(status), "sampler did not finish");
        }
    }
    // Phase 2: the learner's last refit, then the evaluator's last score.
    std::fs::write(run.root().join("finishing"), b"").context("marking the run as finishing")?;
    progress.bar.set_message("final refit");
    control.send(&wire::encode_message(&Message::Control(
        Control::LearnerFinish,
    )))?;
    control.wake();
    let status = wait_for(&mut learner, run, &bus, progress, &acks, &scores)?;
    if !status.success() {
        bail!(
            "the learner {}; see {}",
            children::describe(status),
            run.log_path("learner").display()
        );
    }
    let learner_stats: LearnerStats = read_json(&run.stats_path(Who::Learner))?;
    let final_version = (learner_stats.model_versions > 0).then_some(learner_stats.model_versions);
    progress.bar.set_message("final score");
    control.send(&wire::encode_message(&Message::Control(
        Control::EvaluatorFinish { final_version },
    )))?;
    control.wake();
    let status = wait_for(&mut evaluator, run, &bus, progress, &acks, &scores)?;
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

/// Waits for `p` to exit, bounded, showing progress; a signal to the launcher stops it.
fn wait_for(
    p: &mut Supervised,
    run: &RunDir,
    bus: &Bus,
    progress: &mut Progress,
    acks: &ipc::Receiver,
    scores: &ipc::Receiver,
) -> anyhow::Result<std::process::ExitStatus> {
    let waker = bus.waker(Role::Launcher)?;
    let deadline = Instant::now() + FINISH_TIMEOUT;
    loop {
        match p.proc.poll() {
            Some(s) if s.success() || p.restarts >= MAX_RESTARTS => return Ok(s),
            // It died finishing: a new one reads the finish request from the history.
            Some(_) => p.keep_alive(run)?,
            None => {}
        }
        if bus.termination_requested() {
            p.proc.terminate();
            return Ok(p.proc.wait_or_kill(Duration::from_secs(4)));
        }
        if Instant::now() > deadline {
            p.proc.terminate();
            p.proc.wait_or_kill(Duration::from_secs(4));
            bail!("{} did not finish within {:?}", p.role, FINISH_TIMEOUT);
        }
        waker.wait(Duration::from_millis(100));
        progress.read(acks, scores)?;
    }
}

/// A sampler this process (the launcher or `metastep attach`) started, restarted with its id
/// (continuing its sequence) when it dies of a signal, up to the configured number of times.
struct OwnSampler {
    id: u32,
    proc: Proc,
    restarts: u32,
    meta_episodes: Option<u64>,
}

impl OwnSampler {
    fn start(run: &RunDir, id: u32, meta_episodes: Option<u64>) -> anyhow::Result<Self> {
        Ok(OwnSampler {
            id,
            proc: spawn_sampler(run, id, meta_episodes, false)?,
            restarts: 0,
            meta_episodes,
        })
    }

    fn resume(run: &RunDir, id: u32) -> anyhow::Result<Self> {
        Ok(OwnSampler {
            id,
            proc: spawn_sampler(run, id, None, true)?,
            restarts: 0,
            meta_episodes: None,
        })
    }

    fn restart_if_crashed(&mut self, run: &RunDir, max: u32) -> anyhow::Result<()> {
        use std::os::unix::process::ExitStatusExt;
        let Some(status) = self.proc.poll() else {
            return Ok(());
        };
        // A sampler that exited on its own (done, or given up with a message) stays ended.
        if status.signal().is_none() || self.restarts >= max {
            return Ok(());
        }
        tracing::warn!(sampler = self.id, status = %children::describe(status), "restarting sampler");
        self.restarts += 1;
        self.proc = spawn_sampler(run, self.id, self.meta_episodes, true)?;
        Ok(())
    }
}

/// Times the learner or the evaluator is started again after it died, before the run fails.
const MAX_RESTARTS: u32 = 3;

/// The learner or the evaluator, started again when it dies (a bounded number of times):
/// the learner resumes from the tuple log, the evaluator continues its scores.
struct Supervised {
    proc: Proc,
    role: &'static str,
    restarts: u32,
}

impl Supervised {
    fn spawn(run: &RunDir, role: &'static str) -> anyhow::Result<Proc> {
        let p = Proc::spawn(
            role,
            &[os(role), os("--run"), run.root().as_os_str()],
            &run.log_path(role),
        )?;
        run.record_pid(role, p.pid())?;
        Ok(p)
    }

    fn start(run: &RunDir, role: &'static str) -> anyhow::Result<Self> {
        Ok(Supervised {
            proc: Self::spawn(run, role)?,
            role,
            restarts: 0,
        })
    }

    /// Starts it again if it has ended; fails the run after [`MAX_RESTARTS`].
    fn keep_alive(&mut self, run: &RunDir) -> anyhow::Result<()> {
        let Some(status) = self.proc.poll() else {
            return Ok(());
        };
        if self.restarts >= MAX_RESTARTS {
            bail!(
                "the {} ended ({}) and was restarted {} times already; see {}",
                self.role,
                children::describe(status),
                self.restarts,
                run.log_path(self.role).display()
            );
        }
        tracing::warn!(role = self.role, status = %children::describe(status), "restarting");
        self.restarts += 1;
        self.proc = Self::spawn(run, self.role)?;
        Ok(())
    }
}

/// SIGINT/SIGTERM: every child flushes and exits within a few seconds.
fn stop(mut learner: Proc, mut evaluator: Proc, mut samplers: Vec<Proc>) -> anyhow::Result<()> {
    for p in samplers.iter_mut().chain([&mut learner, &mut evaluator]) {
        p.terminate();
    }
    for p in samplers.iter_mut().chain([&mut learner, &mut evaluator]) {
        p.wait_or_kill(Duration::from_secs(4));
    }
    bail!("stopped by a signal")
}

/// Whether every sampler claimed by another process (`metastep attach`) has ended.
fn attached_done(run: &RunDir) -> anyhow::Result<bool> {
    for (id, pid) in run.claimed_samplers()? {
        let stats: Option<SamplerStats> = read_json(&run.stats_path(Who::Sampler(id))).ok();
        if stats.as_ref().is_some_and(|s| s.finished) {
            continue;
        }
        match pid {
            Some(pid) if children::alive(pid) => return Ok(false),
            Some(_) => continue,
            None => return Ok(false), // claimed a moment ago, not started yet
        }
    }
    Ok(true)
}

fn summarize(
    run: &RunDir,
    config: &Config,
    wall_seconds: f64,
    launcher_rejected: Rejects,
) -> Summary {
    let mut problems = Vec::new();
    let mut samplers = Vec::new();
    for (id, _) in run.claimed_samplers().unwrap_or_default() {
        match read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id))) {
            Ok(s) => {
                if !s.finished {
                    problems.push(format!(
                        "sampler {id} did not finish{}",
                        s.error
                            .as_ref()
                            .map(|e| format!(": {e}"))
                            .unwrap_or_default()
                    ));
                }
                samplers.push(s);
            }
            Err(e) => problems.push(format!("sampler {id}: no stats ({e})")),
        }
    }
    let learner: LearnerStats = read_json(&run.stats_path(Who::Learner)).unwrap_or_else(|e| {
        problems.push(format!("learner: no stats ({e})"));
        LearnerStats::default()
    });
    let evaluator: EvaluatorStats =
        read_json(&run.stats_path(Who::Evaluator)).unwrap_or_else(|e| {
            problems.push(format!("evaluator: no stats ({e})"));
            EvaluatorStats::default()
        });
    if !learner.finished {
        problems.push("the learner did not finish".into());
    }
    if !evaluator.finished {
        problems.push("the evaluator did not finish".into());
    }
    let mut rejected = launcher_rejected.clone();
    rejected.add(&learner.rejected);
    rejected.add(&evaluator.rejected);
    for s in &samplers {
        rejected.add(&s.rejected);
    }
    Summary {
        run_id: run.run_id().to_string(),
        env: config.env.to_string(),
        launcher_rejected,
        rejected,
        tuples_sent: samplers.iter().map(|s| s.tuples_sent).sum(),
        tuples_acked: samplers.iter().map(|s| s.tuples_acked).sum(),
        samplers,
        learner,
        evaluator,
        wall_seconds,
        problems,
    }
}

fn print_summary(run: &RunDir, s: &Summary) {
    println!(
        "run {} ({}) in {:.1} s",
        run.root().display(),
        s.env,
        s.wall_seconds
    );
    println!(
        "  tuples: {} sent, {} acknowledged, {} accepted ({} duplicates, {} rejected)",
        s.tuples_sent,
        s.tuples_acked,
        s.learner.tuples_accepted,
        s.learner.duplicates,
        s.rejected.total()
    );
    println!(
        "  learner: {} refits, {} model versions, last model {} bytes, peak memory {:.0} MiB",
        s.learner.refits,
        s.learner.model_versions,
        s.learner.model_bytes,
        s.learner.peak_rss_bytes as f64 / (1024.0 * 1024.0)
    );
    if let Some(l) = &s.evaluator.latest {
        println!(
            "  evaluator: {} versions scored; v{}: mean J {:.3}, final J {:.3}",
            s.evaluator.versions_scored, l.version, l.mean_j, l.final_j
        );
    }
    println!("  report: {}", run.root().join("report.md").display());
}

/// `metastep attach`.
pub fn attach(args: AttachArgs) -> anyhow::Result<()> {
    let run = RunDir::open(&args.run)?;
    if run.summary_path().exists()
        || run.root().join("finishing").exists()
        || live_launcher(run.root()).is_none()
    {
        bail!(
            "{} is not a running job (its launcher has ended or is finishing)",
            run.root().display()
        );
    }
    let config = run.config()?;
    let mut samplers = Vec::new();
    for _ in 0..args.samplers {
        let id = run.claim_sampler_id()?;
        eprintln!("metastep attach: sampler {id}");
        samplers.push(OwnSampler::start(&run, id, args.meta_episodes)?);
    }
    // Supervised as the launcher supervises its own: restarted when killed, never cut off
    // (each sampler bounds its own waits). A signal to attach reaches them too: they are
    // told when their parent dies.
    loop {
        for p in &mut samplers {
            p.restart_if_crashed(&run, config.run.sampler_restarts)?;
        }
        if samplers.iter_mut().all(|p| p.proc.poll().is_some()) {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let failed: Vec<String> = samplers
        .iter_mut()
        .filter_map(|p| {
            p.proc
                .poll()
                .filter(|s| !s.success())
                .map(|s| format!("sampler {} {}", p.id, children::describe(s)))
        })
        .collect();
    if !failed.is_empty() {
        bail!("{}", failed.join("; "));
    }
    Ok(())
}

/// `metastep report`.
#[derive(Debug, Clone, Args)]
pub struct ReportArgs {
    /// The run folder.
    #[arg(long)]
    pub run: PathBuf,
}

/// `metastep report`: rebuilds `report.md` from the run's CSV and summary, or an
/// experiment's report, metric CSVs and plots from its raw CSVs.
pub fn report(args: ReportArgs) -> anyhow::Result<()> {
    if ExperimentDir::is_experiment(&args.run) {
        metastep_common::report::write_experiment_report(&args.run)?;
    } else {
        let run = RunDir::open(&args.run)?;
        metastep_common::report::write_report(&run)?;
    }
    println!("{}", args.run.join("report.md").display());
    Ok(())
}
