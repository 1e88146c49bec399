use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    metastep_common::process::start();
    let result = metastep_evaluator::run(metastep_evaluator::Args::parse());
    metastep_common::process::finish("metastep-evaluator", result)
}
