//! Fits our ExtraTrees on a CSV and predicts another, for `extratrees_vs_sklearn.py`.
//!
//! ```text
//! cargo run --release -q -p metastep-method --example extratrees_csv -- \
//!     --train TRAIN.csv --test TEST.csv --trees 100 --min-split 0.01 --seed 0 --out PRED.csv
//! ```
//! TRAIN.csv: header, feature columns, target last. TEST.csv: the feature columns. Writes one
//! prediction a line and prints `{"fit_s": …, "predict_s": …}` (CSV parsing excluded).

use clap::Parser;
use metastep_method::matrix::Matrix;
use metastep_method::trees::{ExtraTrees, ExtraTreesParams, MinSamplesSplit};
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// Training CSV (features then target).
    #[arg(long)]
    train: PathBuf,
    /// Test CSV (features).
    #[arg(long)]
    test: PathBuf,
    /// Number of trees.
    #[arg(long, default_value_t = 100)]
    trees: usize,
    /// Minimum samples to split: a fraction in (0, 1) or a count ≥ 2.
    #[arg(long, default_value_t = 2.0)]
    min_split: f64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where to write the predictions.
    #[arg(long)]
    out: PathBuf,
    /// Threads (default: `RAYON_NUM_THREADS`, which the side-by-side script sets to its
    /// `--jobs`, else 1, the benchmark's single-thread protocol).
    #[arg(long)]
    threads: Option<usize>,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    let from_env = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok());
    rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.or(from_env).unwrap_or(1))
        .build_global()?;
    let (_, train) = Matrix::read_csv(&args.train)?;
    let (_, test) = Matrix::read_csv(&args.test)?;
    let d = train.cols() - 1;
    let x = train.select_cols(0..d);
    let y = train.col(d);
    let min_samples_split = if args.min_split < 1.0 {
        MinSamplesSplit::Fraction(args.min_split)
    } else {
        MinSamplesSplit::Count(args.min_split as usize)
    };
    let params = ExtraTreesParams {
        n_trees: args.trees,
        min_samples_split,
        max_features: None,
    };
    let t = Instant::now();
    let model = ExtraTrees::fit(&x, &y, &params, args.seed)?;
    let fit_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let pred = model.predict_many(&test);
    let predict_s = t.elapsed().as_secs_f64();
    let mut out = std::io::BufWriter::new(std::fs::File::create(&args.out)?);
    for p in pred {
        writeln!(out, "{p}")?;
    }
    out.flush()?;
    println!(
        "{}",
        serde_json::json!({ "fit_s": fit_s, "predict_s": predict_s, "trees": args.trees })
    );
    Ok(())
}
