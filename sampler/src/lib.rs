//! `metastep-sampler`: runs meta-episodes on tasks of the CMDP and publishes each meta-tuple
//! to the run's learner as soon as it is made, keeping it in an outbox until acknowledged.
//!
//! The loop is [`sampler::run`]; this file is the process's command line.

pub mod sampler;

pub use sampler::SamplerOptions;

use clap::Parser;
use metastep_common::process::RunArgs;
use metastep_method::config::Explore;

/// Runs one sampler of a run.
#[derive(Debug, Clone, Parser)]
#[command(
    name = "metastep-sampler",
    version,
    about = "Collect meta-tuples for a metastep run"
)]
pub struct Args {
    /// The run this process serves.
    #[command(flatten)]
    pub run: RunArgs,
    /// This sampler's id; by default the next free one is claimed in the run folder.
    #[arg(long)]
    pub id: Option<u32>,
    /// How to pick h: `uniform` or `epsilon-greedy:EPS` (default: the run's setting).
    #[arg(long)]
    pub explore: Option<Explore>,
    /// Meta-episodes to run (default: the run's per-sampler share).
    #[arg(long)]
    pub meta_episodes: Option<u64>,
    /// Continue where a previous sampler of this id stopped (the learner says where).
    #[arg(long, requires = "id")]
    pub resume: bool,
}

/// Runs the sampler.
pub fn run(args: Args) -> anyhow::Result<()> {
    let run = args.run.open()?;
    let id = match args.id {
        Some(id) => id,
        None => {
            let id = run.claim_sampler_id()?;
            run.record_sampler_pid(id, std::process::id())?;
            id
        }
    };
    sampler::run(
        &run,
        &SamplerOptions {
            id,
            explore: args.explore,
            meta_episodes: args.meta_episodes,
            resume: args.resume,
        },
    )?;
    Ok(())
}
