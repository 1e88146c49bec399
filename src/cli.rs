//! The command line of `metastep`: `run` (a single run, an experiment, or the resume of
//! either), `attach` and `report`; the process subcommands are the process crates' own.

use crate::experiment::{self, ExperimentDir};
use crate::{job, report};
use anyhow::bail;
use clap::Args;
use metastep_common::pretrained::Shipped;
use metastep_common::run::RunDir;
use metastep_common::Error;
use metastep_method::config::{self, Config, ConfigFile, Explore, ValidConfig};
use metastep_method::env::EnvKind;
use metastep_method::registry;
use std::path::PathBuf;
use std::time::Instant;

/// Independent runs of an experiment when `--seeds` is not given: enough for 95% intervals
/// of paired differences that separate the methods.
pub const DEFAULT_SEEDS: u32 = 10;

/// `metastep run`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Environment (default nav2d, or the config file's).
    #[arg(long, value_parser = env_values())]
    pub env: Option<String>,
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
    /// Collect in this many rounds: round k acts with the model fit on the rounds before it,
    /// so ε-greedy tuples do not depend on timing (0: no rounds).
    #[arg(long)]
    pub rounds: Option<usize>,
    /// Continue the run in this folder (its launcher died): the learner reloads the tuple
    /// log, unfinished samplers continue their sequences. Other settings come from the run.
    /// An experiment's folder continues the experiment: scored seeds are kept, complete
    /// runs reused, the interrupted one resumed.
    #[arg(long, conflicts_with_all = ["env", "samplers", "seed", "config", "explore", "meta_episodes", "refit_every", "rounds", "preset", "seeds", "rule"])]
    pub resume: Option<PathBuf>,
    /// Run an experiment from a built-in preset: thesis-nav2d, thesis-minigolf or
    /// thesis-cartpole (the config file and flags are laid over it).
    #[arg(long, conflicts_with = "env")]
    pub preset: Option<String>,
    /// Run an experiment of this many independent runs (root seeds seed, seed+1, …) and
    /// report means with 95% confidence intervals; 10 with a preset, else a single run.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub seeds: Option<u32>,
    /// The learned rule of an experiment: `learned` meta-trains one on this task (each seed
    /// runs the job), `pretrained` scores the rule shipped with metastep, meta-trained once
    /// on the cross-task suite, with no meta-training here (an experiment of `--seeds`,
    /// 10 by default).
    #[arg(long, value_enum, default_value_t = Rule::Learned)]
    pub rule: Rule,
    #[command(flatten)]
    pub listen: crate::bridge::ListenArgs,
}

/// Where an experiment's learned rule comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Rule {
    /// Meta-trained on the experiment's own task, a job per seed.
    Learned,
    /// The rule shipped with metastep (`metastep_common::pretrained`), no meta-training.
    Pretrained,
}

/// `--env` as the registered environments (the built-in ones and any the binary's `main`
/// registered): `--help` lists them, and a typo gets clap's "possible values" message.
fn env_values() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(registry::installed().names())
}

/// The defaults of the environment (or a preset, itself laid over them), then the config
/// file, then the flags.
pub fn resolve_config(args: &RunArgs) -> anyhow::Result<ValidConfig> {
    let file = args.config.as_deref().map(ConfigFile::read).transpose()?;
    let file_env = file.as_ref().map(ConfigFile::env).transpose()?.flatten();
    let base = match &args.preset {
        Some(name) => {
            let preset = config::preset_config(name)?;
            if let Some(env) = args.env.clone().or(file_env).filter(|e| *e != preset.env) {
                return Err(Error::config(
                    "env",
                    format!("preset {name} is for {}, not {env}", preset.env),
                )
                .into());
            }
            preset
        }
        None => match args.env.clone().or(file_env) {
            Some(name) => Config::for_registered(&name)?,
            None => Config::for_env(EnvKind::Nav2d),
        },
    };
    let mut config = match &file {
        Some(file) => base.layered_file(file)?,
        None => base,
    };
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
    if let Some(n) = args.rounds {
        config.run.rounds = n;
    }
    // A field out of range that the file set is named with the file and its line.
    let config = config.check().map_err(|e| match &file {
        Some(f) => f.locate(e),
        None => e,
    })?;
    Ok(config)
}

/// Remote samplers join a running job as more samplers, which a run in rounds cannot take.
fn check_listen(args: &RunArgs, config: &Config) -> anyhow::Result<()> {
    match crate::attach::refusal_under_rounds(config) {
        Some(why) if args.listen.listens() => bail!("--listen: {why}"),
        _ => Ok(()),
    }
}

/// `metastep run`: a single run, an experiment, or the resume of either.
pub fn run(args: RunArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let pretrained = args.rule == Rule::Pretrained;
    args.listen
        .check(args.preset.is_some() || args.seeds.is_some() || pretrained)?;
    if args.preset.is_some() || args.seeds.is_some() || pretrained {
        let config = resolve_config(&args)?;
        let seeds = args.seeds.unwrap_or(DEFAULT_SEEDS) as usize;
        let name = args.preset.as_deref().unwrap_or(&args.exp);
        let shipped = pretrained
            .then(|| Shipped::load(metastep_common::pretrained::DEFAULT))
            .transpose()?;
        let dir = experiment::create(
            &args.out,
            name,
            args.preset.clone(),
            config,
            seeds,
            shipped.as_ref(),
        )?;
        return finish_experiment(&dir, started);
    }
    let (run, config, resume) = match &args.resume {
        Some(dir) if ExperimentDir::is_experiment(dir) => {
            if ExperimentDir::open(dir)?.is_complete()? {
                eprintln!("metastep: {} is complete: nothing to resume", dir.display());
                return Ok(());
            }
            let dir = experiment::resume(dir)?;
            return finish_experiment(&dir, started);
        }
        Some(dir) => {
            let run = RunDir::open(dir)?;
            if job::is_complete(&run) {
                // Resuming is idempotent: a finished run is left as it is.
                eprintln!("metastep: {} is complete: nothing to resume", dir.display());
                return Ok(());
            }
            let config = job::prepare_resume(&run)?;
            check_listen(&args, &config)?;
            (run, config, true)
        }
        None => {
            let config = resolve_config(&args)?;
            check_listen(&args, &config)?;
            metastep_common::run::private_dir(&args.out)?;
            (
                RunDir::create(&args.out, &args.exp, &config)?,
                config,
                false,
            )
        }
    };
    let extras = job::Extras {
        listen: args.listen.clone(),
        beside: None,
    };
    let summary = job::run_job_with(&run, &config, resume, &extras).inspect_err(|e| {
        if job::is_stop(e) {
            job::say_how_to_resume(run.root());
        }
    })?;
    crate::summary::report_and_print(&run, &summary)
}

/// Writes the report of an experiment whose seeds are all scored, and says where it is.
fn finish_experiment(dir: &ExperimentDir, started: Instant) -> anyhow::Result<()> {
    let meter = experiment::Meter::start();
    report::write_experiment_report(dir.root())?;
    // The report's own time is in the next report (`metastep report --run DIR`).
    let mut info = dir.info()?;
    info.budget.add("reports", meter.stop(0));
    dir.write_info(&info)?;
    println!(
        "experiment {} done in {:.0} s\n  report: {}",
        dir.root().display(),
        started.elapsed().as_secs_f64(),
        dir.root().join(metastep_common::run::REPORT_FILE).display()
    );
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
        report::write_experiment_report(&args.run)?;
    } else {
        let run = RunDir::open(&args.run)?;
        report::write_run_report(&run)?;
    }
    println!(
        "{}",
        args.run.join(metastep_common::run::REPORT_FILE).display()
    );
    Ok(())
}
