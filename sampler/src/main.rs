use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    metastep_common::process::start();
    let result = metastep_sampler::run(metastep_sampler::Args::parse());
    metastep_common::process::finish("metastep-sampler", result)
}
