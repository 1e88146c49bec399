//! `metastep attach`: more samplers for a running job, supervised as the launcher
//! supervises its own.

use crate::children::{self, OwnSampler};
use crate::job::live_launcher;
use anyhow::bail;
use clap::Args;
use metastep_common::run::RunDir;
use metastep_method::config::Config;
use std::path::PathBuf;
use std::time::Duration;

/// `metastep attach`.
#[derive(Debug, Clone, Args)]
pub struct AttachArgs {
    /// The running job's folder (on this machine; see `--connect` for a job on another).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// How many samplers to add.
    #[arg(long, default_value_t = 1)]
    pub samplers: usize,
    /// Meta-episodes each added sampler runs (default: the run's per-sampler share).
    #[arg(long)]
    pub meta_episodes: Option<u64>,
    #[command(flatten)]
    pub link: crate::bridge::ConnectArgs,
    #[command(flatten)]
    pub remote: crate::bridge::RemoteAttachArgs,
}

/// Why a sampler may not join a run that collects in rounds, or `None` when it may: round k
/// acts with the model fit on exactly rounds 1 … k − 1 of the job's own samplers, which a
/// sampler that joins (and whose tuples arrive when they arrive) would change.
pub fn refusal_under_rounds(config: &Config) -> Option<String> {
    (config.run.rounds > 0).then(|| {
        format!(
            "the run collects in rounds (`run.rounds` = {}), so no sampler \
             can join it: each round's model is fit on exactly the rounds of the job's own \
             samplers; start a run with more `--samplers`, or one without rounds",
            config.run.rounds
        )
    })
}

/// Claims ids for the samplers, starts them and restarts any a signal kills, until all
/// have ended.
pub fn run(args: AttachArgs) -> anyhow::Result<()> {
    if args.link.connect.is_some() {
        if args.run.is_some() {
            bail!("--run and --connect: give one (a local folder, or a head's endpoint)");
        }
        return crate::bridge::attach_remote(
            &args.remote,
            &args.link,
            args.samplers,
            args.meta_episodes,
        );
    }
    let Some(dir) = &args.run else {
        bail!("--run DIR is needed: the running job's folder");
    };
    let run = RunDir::open(dir)?;
    if run.summary_path().exists() || run.is_finishing() || live_launcher(run.root()).is_none() {
        bail!(
            "{} is not a running job (its launcher has ended or is finishing)",
            run.root().display()
        );
    }
    let config = run.config()?;
    if let Some(why) = refusal_under_rounds(&config) {
        bail!("{}: {why}", run.root().display());
    }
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
    children::check_samplers_ended_well(&mut samplers)
}
