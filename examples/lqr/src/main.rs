//! `lqr-metastep`: metastep with the contextual LQR registered beside the built-in tasks.
//! `lqr-metastep run --env lqr --samplers 4` runs the whole multi-process job on it.

use std::process::ExitCode;

fn main() -> ExitCode {
    let registry = metastep::Registry::builtin()
        .with(metastep_example_lqr::spec())
        .expect("the LQR spec is usable");
    metastep::main_with(registry)
}
