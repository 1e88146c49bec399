//! `metastep`: runs a whole job — learner, evaluator and samplers as child processes over
//! shared memory — adds samplers to a running job, and is each of those processes itself
//! (`metastep sampler|learner|evaluator …`), so that one built binary is all a run needs.

use clap::{Parser, Subcommand};
use metastep::{attach, cli, compare, export, status};
use metastep_common::process;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "metastep",
    version,
    about = "Learn the step size of policy gradient methods by meta reinforcement learning"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run a job: the learner, the evaluator and N samplers (the default command).
    Run(cli::RunArgs),
    /// Launch extra samplers into a running job.
    Attach(attach::AttachArgs),
    /// Show what a run or an experiment is doing, from its folder (from any shell).
    Status(status::StatusArgs),
    /// Compare experiments (paired by seed where they share seeds) or runs.
    Compare(compare::CompareArgs),
    /// Write a run's tuples and scores as plain CSV.
    Export(export::ExportArgs),
    /// Rebuild the report of a run (or of an experiment, with its plots) from its CSVs.
    Report(cli::ReportArgs),
    /// Be a sampler process of a run.
    Sampler(metastep_sampler::Args),
    /// Be the learner process of a run.
    Learner(metastep_learner::Args),
    /// Be the evaluator process of a run.
    Evaluator(metastep_evaluator::Args),
    /// Be the remote half of the zenoh bridge (`attach --connect` starts it; feature `remote`).
    Bridge(metastep::bridge::BridgeArgs),
}

fn main() -> ExitCode {
    process::start();
    let cli = Cli::parse();
    // No subcommand: `metastep run` with its defaults (as `cargo run --release` does).
    let command = cli.command.unwrap_or_else(|| {
        Cli::parse_from(["metastep", "run"])
            .command
            .expect("`run` parses")
    });
    let (name, result) = match command {
        Command::Run(args) => ("metastep run", cli::run(args)),
        Command::Attach(args) => ("metastep attach", attach::run(args)),
        Command::Report(args) => ("metastep report", cli::report(args)),
        Command::Status(args) => ("metastep status", status::status(args)),
        Command::Compare(args) => ("metastep compare", compare::compare(args)),
        Command::Export(args) => ("metastep export", export::export(args)),
        Command::Sampler(args) => ("metastep sampler", metastep_sampler::run(args)),
        Command::Learner(args) => ("metastep learner", metastep_learner::run(args)),
        Command::Evaluator(args) => ("metastep evaluator", metastep_evaluator::run(args)),
        Command::Bridge(args) => ("metastep bridge", metastep::bridge::bridge(args)),
    };
    process::finish(name, result)
}
