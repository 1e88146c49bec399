//! Writes the shipped rule: the task-free rule meta-trained on every family of the
//! cross-task suite, its κ chosen on their validation contexts
//! (`metastep_method::suite::pretrain`), as `pretrained/suite.bin` and `suite.json`.
//!
//! ```sh
//! cargo run --release -p metastep-common --example pretrain -- [meta-episodes per family] [seed] [out dir]
//! ```
//!
//! Defaults: 1000 meta-episodes, seed 0, `common/pretrained` (the files the crate compiles
//! in). Leave one family out's seed 0 meta-trains on the same tuples.

use metastep_method::{registry, suite};
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let episodes: usize = args.next().map_or(Ok(1000), |a| a.parse())?;
    let seed: u64 = args.next().map_or(Ok(0), |a| a.parse())?;
    let out = args.next().map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("pretrained"),
        PathBuf::from,
    );
    std::fs::create_dir_all(&out)?;
    registry::install(suite::registry()?);
    let started = std::time::Instant::now();
    let rule = suite::pretrain::pretrain(&suite::families(), episodes, seed, &mut |stage| {
        eprintln!("[{:>5.0} s] {stage}", started.elapsed().as_secs_f64())
    })?;
    metastep_common::pretrained::write(&out, "suite", &rule)?;
    eprintln!(
        "wrote {} (κ = {}, {} tuples) in {:.0} s",
        out.join("suite.bin").display(),
        rule.card.kappa,
        rule.card.tuples,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
