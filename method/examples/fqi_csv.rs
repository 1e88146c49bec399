//! Runs double-clipped FQI on a tuples CSV, for `fqi_vs_sklearn.py`.
//!
//! ```text
//! cargo run --release -q -p metastep-method --example fqi_csv -- --data TUPLES.csv \
//!     --iterations 5 --trees 100 --min-split 0.01 --lam 0.75 --gamma 0.9 --h-max 8 \
//!     --grid 30 --seed 0 --out V.csv
//! ```
//! TUPLES.csv has the columns `episode,x0..,h,L,xn0..` (as `Dataset::write_csv` writes them).
//! Writes max_h Q(x, h) of the final iteration for every row and prints
//! `{"seconds": …}` for the K iterations. The max over h is exact over [0, h_max]; `--grid`
//! is accepted for the protocol's sake and not used.

use clap::Parser;
use metastep_method::config::{FqiConfig, FqiTarget, MetaReward};
use metastep_method::fqi::FqiModel;
use metastep_method::trees::{ExtraTreesParams, MinSamplesSplit};
use metastep_method::tuple::Dataset;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// Tuples CSV.
    #[arg(long)]
    data: PathBuf,
    /// FQI iterations K.
    #[arg(long, default_value_t = 5)]
    iterations: usize,
    /// Trees per ensemble.
    #[arg(long, default_value_t = 100)]
    trees: usize,
    /// Minimum samples to split: a fraction in (0, 1) or a count ≥ 2.
    #[arg(long, default_value_t = 0.01)]
    min_split: f64,
    /// λ of the double clipping.
    #[arg(long, default_value_t = 0.75)]
    lam: f64,
    /// Meta discount γ̃.
    #[arg(long, default_value_t = 0.9)]
    gamma: f64,
    /// Largest step size (the range is [0, h_max]).
    #[arg(long, default_value_t = 8.0)]
    h_max: f64,
    /// Grid size of the reference implementation (unused: our max is exact).
    #[arg(long, default_value_t = 30)]
    grid: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where to write V.
    #[arg(long)]
    out: PathBuf,
    /// Threads (default: `RAYON_NUM_THREADS`, which the side-by-side script sets to its
    /// `--jobs`, else all cores).
    #[arg(long)]
    threads: Option<usize>,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    if let Some(n) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()?;
    }
    let data = Dataset::read_csv(&args.data)?;
    let config = FqiConfig {
        iterations: args.iterations,
        lambda: args.lam,
        gamma: args.gamma,
        // A tuples CSV carries the gain L only.
        reward: MetaReward::Gain,
        target: FqiTarget::Thesis,
        trees: ExtraTreesParams {
            n_trees: args.trees,
            min_samples_split: if args.min_split < 1.0 {
                MinSamplesSplit::Fraction(args.min_split)
            } else {
                MinSamplesSplit::Count(args.min_split as usize)
            },
            max_features: None,
        },
    };
    let t = Instant::now();
    let model = FqiModel::fit(&data, &config, (0.0, args.h_max), args.seed)?;
    let seconds = t.elapsed().as_secs_f64();
    let values = model.values(&data.x);
    let mut out = std::io::BufWriter::new(std::fs::File::create(&args.out)?);
    for v in values {
        writeln!(out, "{v}")?;
    }
    out.flush()?;
    println!(
        "{}",
        serde_json::json!({
            "seconds": seconds,
            "rows": data.len(),
            "max_over_h": "exact",
            "threads": rayon::current_num_threads(),
        })
    );
    Ok(())
}
