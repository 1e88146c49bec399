//! How one refit of the learner grows with the data: at each dataset size, the wall time of
//! one double-clipped FQI refit (split into fitting the ensembles and the exact max over h
//! of the targets), the peak memory while the refit holds the dataset, and the model's size;
//! then the growth exponent of each (the slope of log cost against log tuples) and a plot.
//!
//! ```text
//! cargo run --release --example scale -- --sizes 10000,100000,300000,1000000 --out scale
//! ```
//!
//! The tuples are Nav2D meta-tuples of the default configuration, made by uniform
//! exploration as the samplers make them (in parallel), and the refit uses the default
//! configuration's FQI (5 iterations, 2 × 50 trees). Each size runs in a child process of its
//! own, so that its peak memory is its own: the child resets its high-water mark after making
//! the tuples, so the figure is the refit's (the dataset, its canonical copy, the trees).
//! `--bound N` fits each refit on at most N tuples, as the learner does with
//! `run.refit_max_tuples`. `RAYON_NUM_THREADS` sets the threads, as for the learner.

use clap::Parser;
use metastep::report::plot::{self, Series};
use metastep_common::wire;
use metastep_method::config::Config;
use metastep_method::env::EnvKind;
use metastep_method::fqi::FqiModel;
use metastep_method::pipeline;
use metastep_method::tuple::Dataset;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// Dataset sizes in tuples, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "10000,100000,300000,1000000"
    )]
    sizes: Vec<usize>,
    /// Folder for `scale.csv` and `scale.png`.
    #[arg(long, default_value = "scale")]
    out: PathBuf,
    /// Bound each refit as the learner does with `run.refit_max_tuples` (0: every tuple).
    #[arg(long, default_value_t = 0)]
    bound: usize,
    /// Report (table, exponents, plot) from a `scale.csv` written before, measuring nothing.
    #[arg(long)]
    from: Option<PathBuf>,
    /// Run one size and print its JSON line (what the parent runs in each child).
    #[arg(long, hide = true)]
    one: Option<usize>,
}

/// One size's measurements.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Point {
    tuples: usize,
    tuples_fit: usize,
    make_seconds: f64,
    refit_seconds: f64,
    fit_seconds: f64,
    max_over_h_seconds: f64,
    peak_rss_mib: f64,
    model_mib: f64,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if let Some(n) = args.one {
        println!("{}", serde_json::to_string(&measure(n, args.bound)?)?);
        return Ok(());
    }
    std::fs::create_dir_all(&args.out)?;
    if let Some(csv) = &args.from {
        let points: Vec<Point> = csv::Reader::from_path(csv)?
            .deserialize()
            .collect::<Result<_, _>>()?;
        return report(&points, &args.out);
    }
    let mut points = Vec::new();
    for &n in &args.sizes {
        let out = std::process::Command::new(std::env::current_exe()?)
            .args(["--one", &n.to_string(), "--bound", &args.bound.to_string()])
            .output()?;
        anyhow::ensure!(
            out.status.success(),
            "size {n}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let p: Point = serde_json::from_slice(&out.stdout)?;
        eprintln!("{p:?}");
        points.push(p);
    }
    report(&points, &args.out)
}

/// Makes `n` Nav2D tuples, then refits once (on at most `bound` of them), measuring.
fn measure(n: usize, bound: usize) -> anyhow::Result<Point> {
    let config = Config::for_env(EnvKind::Nav2d).check()?;
    let started = Instant::now();
    let episodes = n.div_ceil(config.data.meta_horizon) as u64;
    let mut tuples = pipeline::generate(&config, 0, 0..episodes).tuples;
    tuples.truncate(n);
    let data = Dataset::from_tuples(&tuples)?;
    drop(tuples);
    let make_seconds = started.elapsed().as_secs_f64();
    // From here on the high-water mark is the refit's: what the learner holds while it fits.
    std::fs::write("/proc/self/clear_refs", "5")?;
    let started = Instant::now();
    let canonical = data.canonical_bounded(bound);
    let range = config.meta.action_range();
    let tuples_fit = canonical.len();
    let (model, report) = FqiModel::fit_reporting(&canonical, &config.fqi, range, 1)?;
    let refit_seconds = started.elapsed().as_secs_f64();
    let bytes = wire::encode_model(&wire::ModelBlob {
        version: 1,
        dataset_size: n as u64,
        model,
    });
    Ok(Point {
        tuples: data.len(),
        tuples_fit,
        make_seconds,
        refit_seconds,
        fit_seconds: report.iter().map(|r| r.fit_seconds).sum(),
        max_over_h_seconds: report.iter().map(|r| r.backup_seconds).sum(),
        peak_rss_mib: peak_rss_kib()? / 1024.0,
        model_mib: bytes.len() as f64 / (1024.0 * 1024.0),
    })
}

/// `VmHWM` of this process, in KiB.
fn peak_rss_kib() -> anyhow::Result<f64> {
    let status = std::fs::read_to_string("/proc/self/status")?;
    let line = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .ok_or_else(|| anyhow::anyhow!("no VmHWM in /proc/self/status"))?;
    Ok(line.split_whitespace().nth(1).unwrap_or("0").parse()?)
}

/// The least-squares slope of log y against log x.
fn growth_exponent(points: &[Point], y: impl Fn(&Point) -> f64) -> f64 {
    let xy: Vec<(f64, f64)> = points
        .iter()
        .map(|p| ((p.tuples as f64).ln(), y(p).max(1e-12).ln()))
        .collect();
    let n = xy.len() as f64;
    let (mx, my) = (
        xy.iter().map(|p| p.0).sum::<f64>() / n,
        xy.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let cov: f64 = xy.iter().map(|(x, y)| (x - mx) * (y - my)).sum();
    let var: f64 = xy.iter().map(|(x, _)| (x - mx).powi(2)).sum();
    cov / var
}

type Measure = fn(&Point) -> f64;

const MEASURES: [(&str, Measure); 5] = [
    ("refit_seconds", |p| p.refit_seconds),
    ("fit_seconds", |p| p.fit_seconds),
    ("max_over_h_seconds", |p| p.max_over_h_seconds),
    ("peak_rss_mib", |p| p.peak_rss_mib),
    ("model_mib", |p| p.model_mib),
];

fn report(points: &[Point], out: &std::path::Path) -> anyhow::Result<()> {
    let mut csv = csv::Writer::from_path(out.join("scale.csv"))?;
    for p in points {
        csv.serialize(p)?;
    }
    csv.flush()?;
    println!("| tuples | refit s | fit s | max over h s | peak RSS MiB | model MiB |\n|---:|---:|---:|---:|---:|---:|");
    for p in points {
        println!(
            "| {} | {:.2} | {:.2} | {:.2} | {:.0} | {:.2} |",
            p.tuples,
            p.refit_seconds,
            p.fit_seconds,
            p.max_over_h_seconds,
            p.peak_rss_mib,
            p.model_mib
        );
    }
    if points.len() >= 2 {
        let exps: Vec<String> = MEASURES
            .iter()
            .map(|(name, f)| format!("{name} {:.2}", growth_exponent(points, f)))
            .collect();
        println!(
            "growth exponents (slope of log cost on log tuples): {}",
            exps.join(", ")
        );
    }
    // Log against log: a growth exponent is a slope.
    let log_points = |f: Measure| -> Vec<(f64, f64)> {
        points
            .iter()
            .map(|p| ((p.tuples as f64).log10(), f(p).max(1e-9).log10()))
            .collect()
    };
    let panels = [
        (
            "one refit (5 iterations), log10 seconds".to_string(),
            vec![
                Series::line("refit", log_points(MEASURES[0].1), 0),
                Series::line("fit", log_points(MEASURES[1].1), 1),
                Series::line("max over h", log_points(MEASURES[2].1), 2),
            ],
        ),
        (
            "learner memory in the refit, log10 MiB".to_string(),
            vec![
                Series::line("peak RSS", log_points(MEASURES[3].1), 3),
                Series::line("model", log_points(MEASURES[4].1), 4),
            ],
        ),
    ];
    plot::line_panels(&out.join("scale.png"), &panels, "log10 tuples", "")?;
    Ok(())
}
