//! The one entry point of every metastep binary: the stock `metastep` and a user's own, which
//! registers its environments first ([`main_with`]).
//!
//! The launcher starts its own executable for each process of a job (samplers, learner,
//! evaluator, the remote bridge), so a binary made with [`main_with`] is the whole system on
//! its environments: `run`, `attach`, `status`, `report`, experiments with `--seeds K`.

use crate::{attach, bridge, cli, compare, export, status};
use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use metastep_common::process::{self, program_name};
use metastep_method::registry::{self, Registry};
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
    Bridge(bridge::BridgeArgs),
}

/// The stock `metastep`: the built-in environments.
pub fn main() -> ExitCode {
    main_with(Registry::builtin())
}

/// A metastep binary whose environments are `registry`'s: installs it for this process (and,
/// since every process of a job is this executable, for the whole job), then parses the
/// command line and runs the command.
///
/// ```no_run
/// use metastep::{EnvKind, EnvSpec, MethodDefaults, Registry};
/// # fn my_env() -> metastep::EnvSpec { EnvSpec::builtin(EnvKind::Nav2d) }
/// fn main() -> std::process::ExitCode {
///     let registry = Registry::builtin().with(my_env()).expect("a usable environment");
///     metastep::main_with(registry)
/// }
/// ```
pub fn main_with(registry: Registry) -> ExitCode {
    process::start();
    registry::install(registry);
    let cli = parse(std::env::args_os().collect());
    // No subcommand: `metastep run` with its defaults (as `cargo run --release` does).
    let command = cli.command.unwrap_or_else(|| {
        parse(vec![program_name().into(), "run".into()])
            .command
            .expect("`run` parses")
    });
    let (name, result) = match command {
        Command::Run(args) => ("run", cli::run(args)),
        Command::Attach(args) => ("attach", attach::run(args)),
        Command::Report(args) => ("report", cli::report(args)),
        Command::Status(args) => ("status", status::status(args)),
        Command::Compare(args) => ("compare", compare::compare(args)),
        Command::Export(args) => ("export", export::export(args)),
        Command::Sampler(args) => ("sampler", metastep_sampler::run(args)),
        Command::Learner(args) => ("learner", metastep_learner::run(args)),
        Command::Evaluator(args) => ("evaluator", metastep_evaluator::run(args)),
        Command::Bridge(args) => ("bridge", bridge::bridge(args)),
    };
    process::finish(&format!("{} {name}", program_name()), result)
}

/// The command line, with usage and errors naming the executable as it was called.
fn parse(args: Vec<std::ffi::OsString>) -> Cli {
    let matches = Cli::command()
        .name(program_name())
        .bin_name(program_name())
        .get_matches_from(args);
    Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit())
}
