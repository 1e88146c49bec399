//! `metastep-learner`: keeps the run's dataset, refits double-clipped FQI as it grows, and
//! publishes each new Q-model.
//!
//! The loop is [`learner::run`] (the per-sampler dedup is the receiver half of
//! `metastep_common::delivery`); this file is the process's command line.

pub mod learner;

use clap::Parser;
use metastep_common::process::RunArgs;

/// Runs the learner of a run.
#[derive(Debug, Clone, Parser)]
#[command(
    name = "metastep-learner",
    version,
    about = "Fit Q-models from a metastep run's tuples"
)]
pub struct Args {
    /// The run this process serves.
    #[command(flatten)]
    pub run: RunArgs,
}

/// Runs the learner.
pub fn run(args: Args) -> anyhow::Result<()> {
    learner::run(&args.run.open()?)?;
    Ok(())
}
