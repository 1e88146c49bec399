//! `metastep-learner`: keeps the run's dataset, refits double-clipped FQI as it grows, and
//! publishes each new Q-model.
//!
//! The loop is [`learner::run`] (the per-sampler dedup is the receiver half of
//! `metastep_common::delivery`); this file is the process's command line.

pub mod learner;

use clap::Parser;
use metastep_common::run::RunDir;
use std::path::PathBuf;

/// Runs the learner of a run.
#[derive(Debug, Clone, Parser)]
#[command(
    name = "metastep-learner",
    version,
    about = "Fit Q-models from a metastep run's tuples"
)]
pub struct Args {
    /// The run folder (made by `metastep run`).
    #[arg(long)]
    pub run: PathBuf,
}

/// Runs the learner.
pub fn run(args: Args) -> anyhow::Result<()> {
    learner::run(&RunDir::open(&args.run)?)?;
    Ok(())
}
