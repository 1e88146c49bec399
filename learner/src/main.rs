use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    metastep_common::init_logging();
    match metastep_learner::run(metastep_learner::Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("metastep-learner: {e:#}");
            ExitCode::from(metastep_common::exit_code(&e))
        }
    }
}
