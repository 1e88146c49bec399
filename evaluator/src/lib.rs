//! `metastep-evaluator`: scores each new Q-model's greedy step sizes on held-out contexts,
//! next to fixed-α and α/t baselines on the same seeds.
//!
//! The loop is [`evaluator::run`]; this file is the process's command line.

pub mod evaluator;

use clap::Parser;
use metastep_common::process::RunArgs;

/// Runs the evaluator of a run.
#[derive(Debug, Clone, Parser)]
#[command(
    name = "metastep-evaluator",
    version,
    about = "Score a metastep run's Q-models"
)]
pub struct Args {
    /// The run this process serves.
    #[command(flatten)]
    pub run: RunArgs,
}

/// Runs the evaluator.
pub fn run(args: Args) -> anyhow::Result<()> {
    evaluator::run(&args.run.open()?)?;
    Ok(())
}
