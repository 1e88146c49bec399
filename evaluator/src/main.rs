use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    metastep_common::init_logging();
    match metastep_evaluator::run(metastep_evaluator::Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("metastep-evaluator: {e:#}");
            ExitCode::from(metastep_common::exit_code(&e))
        }
    }
}
