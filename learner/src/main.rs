use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    metastep_common::process::start();
    let result = metastep_learner::run(metastep_learner::Args::parse());
    metastep_common::process::finish("metastep-learner", result)
}
