//! One FQI refit on a stored run's tuples, timed, with a fingerprint of the models it fits:
//! the learner's speed measured on the data an experiment fits (the criterion benches fit
//! synthetic rows, whose trees and maxima weigh differently), and a change to the learner
//! shown to grow the same trees to the last bit.
//!
//! ```text
//! metastep run --preset thesis-nav2d --seeds 1 --out nav2d
//! cargo run --release --example refit -- nav2d/*/nav2d__seed0__0__*
//! cargo run --release --example refit -- <run> --targets thesis,residual --columns thesis
//! ```
//!
//! The run is a job's folder (one with `config.toml` and `tuples.log`; an experiment keeps a
//! seed's uniform run as `<env>__seed<k>__0__…`). The refit takes the run's FQI settings and
//! action range, the tuples in canonical order as the experiment's ablations take them, and
//! fits every target of `--targets` at once as [`FqiModel::fit_targets`] does (two targets
//! share their first iteration). `--columns thesis` fits the thesis's meta state within the
//! run's, as the `fqi-thesis` ablation does. `RAYON_NUM_THREADS` sets the threads.
//!
//! It prints each repetition's seconds, their minimum and median, and per model a 64-bit
//! FNV-1a hash of its encoding (every node's feature, threshold and value): two builds that
//! print the same hashes fit the same models.

use anyhow::Context;
use clap::{Parser, ValueEnum};
use metastep::experiment::load_run;
use metastep_common::run::RunDir;
use metastep_common::wire;
use metastep_method::config::FqiTarget;
use metastep_method::fqi::FqiModel;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// A job's run folder (with `config.toml` and `tuples.log`).
    run: PathBuf,
    /// Refits to time.
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Targets fit at once, comma-separated; default the run's.
    #[arg(long, value_delimiter = ',')]
    targets: Vec<Target>,
    /// The meta state's columns the refit sees.
    #[arg(long, value_enum, default_value_t = Columns::All)]
    columns: Columns,
    /// Seed of the fit.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Clone, Copy, ValueEnum)]
enum Target {
    Thesis,
    Residual,
}

#[derive(Clone, Copy, ValueEnum)]
enum Columns {
    /// The run's whole meta state.
    All,
    /// The thesis's meta state within the run's, as the `fqi-thesis` ablation fits it.
    Thesis,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(args.reps >= 1, "--reps: at least one refit");
    let run = RunDir::open(&args.run).with_context(|| format!("opening {}", args.run.display()))?;
    let config = run.config()?;
    let data = load_run(&run)?.data;
    let data = match args.columns {
        Columns::All => data,
        Columns::Thesis => {
            let n = config.meta_state_names(config.meta.meta_state).len();
            data.select_features(&(0..n).collect::<Vec<_>>())?
        }
    };
    let targets = if args.targets.is_empty() {
        vec![config.fqi.target]
    } else {
        args.targets
            .iter()
            .map(|t| match t {
                Target::Thesis => FqiTarget::Thesis,
                Target::Residual => FqiTarget::Residual,
            })
            .collect()
    };
    let range = config.meta.action_range();
    println!(
        "{} tuples, {} features, {} iterations, 2 x {} trees, targets {:?}, threads {}",
        data.len(),
        data.dim(),
        config.fqi.iterations,
        config.fqi.trees.n_trees,
        targets.iter().map(|t| t.name()).collect::<Vec<_>>(),
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "as cores".into())
    );
    let mut seconds = Vec::with_capacity(args.reps);
    let mut hashes = Vec::new();
    for rep in 0..args.reps {
        let started = Instant::now();
        let models = FqiModel::fit_targets(&data, &config.fqi, &targets, range, args.seed)?;
        seconds.push(started.elapsed().as_secs_f64());
        println!("refit {}: {:.3} s", rep + 1, seconds[rep]);
        hashes = models
            .into_iter()
            .map(|m| fingerprint(m, data.len()))
            .collect();
    }
    seconds.sort_by(f64::total_cmp);
    println!(
        "min {:.3} s, median {:.3} s",
        seconds[0],
        seconds[seconds.len() / 2]
    );
    for (target, hash) in targets.iter().zip(hashes) {
        println!("model {}: {hash:016x}", target.name());
    }
    Ok(())
}

/// FNV-1a over the model's encoding: the same trees give the same hash.
fn fingerprint(model: FqiModel, tuples: usize) -> u64 {
    let bytes = wire::encode_model(&wire::ModelBlob {
        version: 0,
        dataset_size: tuples as u64,
        model,
    });
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}
