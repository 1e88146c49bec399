use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    metastep_common::init_logging();
    match metastep_sampler::run(metastep_sampler::Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("metastep-sampler: {e:#}");
            ExitCode::from(metastep_common::exit_code(&e))
        }
    }
}
