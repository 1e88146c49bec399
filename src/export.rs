//! `metastep export --run DIR`: a run's data as plain CSV for pandas, R or a spreadsheet.
//!
//! - `tuples.csv`: every accepted meta-tuple in the columns `episode,x0..,h,L,xn0..` (the
//!   format the `fqi_csv` example and the side-by-side scripts read), in the learner's
//!   canonical order, so that a fit on it is the learner's fit;
//! - `scores.csv`: the evaluator's scores in long format, one row a method (or model
//!   version) and meta-step: `method,version,dataset_size,t,j`.
//!
//! `metrics.csv` is long already. An experiment folder exports each of its runs.

use crate::experiment::{csv_bytes, ExperimentDir};
use anyhow::Context;
use clap::Args;
use metastep_common::run::{private_dir, read_scores, read_tuple_log, write_atomic, RunDir};
use metastep_method::tuple::Dataset;
use std::path::{Path, PathBuf};

/// `metastep export`.
#[derive(Debug, Clone, Args)]
pub struct ExportArgs {
    /// The run folder (or an experiment folder: each of its runs).
    #[arg(long)]
    pub run: PathBuf,
    /// Where the CSVs go (default: `export/` in the run folder).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// What one export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Exported {
    /// The folder written.
    pub folder: PathBuf,
    /// Tuples in `tuples.csv`.
    pub tuples: usize,
    /// Rows in `scores.csv`.
    pub score_rows: usize,
}

/// `metastep export`: writes the CSVs and says where.
pub fn export(args: ExportArgs) -> anyhow::Result<()> {
    if ExperimentDir::is_experiment(&args.run) {
        let info = ExperimentDir::open(&args.run)?.info()?;
        for path in info
            .runs
            .iter()
            .flat_map(|r| std::iter::once(&r.main).chain(&r.explore))
        {
            let out = args.out.as_ref().map(|o| o.join(path));
            report(&export_run(&args.run.join(path), out)?);
        }
        return Ok(());
    }
    report(&export_run(&args.run, args.out)?);
    Ok(())
}

fn report(e: &Exported) {
    println!(
        "{}: {} tuples, {} score rows",
        e.folder.display(),
        e.tuples,
        e.score_rows
    );
}

/// Exports the run at `root` into `out` (default `{root}/export`).
pub fn export_run(root: &Path, out: Option<PathBuf>) -> anyhow::Result<Exported> {
    let run = RunDir::open(root)?;
    let folder = out.unwrap_or_else(|| root.join("export"));
    private_dir(&folder)?;
    let log = read_tuple_log(&run.tuple_log())?;
    let data = if log.tuples.is_empty() {
        Dataset::new(run.config()?.meta_state_dim())
    } else {
        Dataset::from_tuples(&log.tuples)?.canonical()
    };
    let mut bytes = Vec::new();
    data.write_csv(&mut bytes).context("writing tuples.csv")?;
    write_atomic(&folder.join("tuples.csv"), &bytes)?;
    let mut rows = vec![["method", "version", "dataset_size", "t", "j"]
        .map(String::from)
        .to_vec()];
    let opt = |v: Option<u64>| v.map_or(String::new(), |v| v.to_string());
    for r in read_scores(&run.scores_csv())? {
        for (t, j) in r.curve.iter().enumerate() {
            rows.push(vec![
                r.method.clone(),
                opt(r.version),
                opt(r.dataset_size),
                t.to_string(),
                j.to_string(),
            ]);
        }
    }
    write_atomic(&folder.join("scores.csv"), &csv_bytes(&rows))?;
    Ok(Exported {
        folder,
        tuples: data.len(),
        score_rows: rows.len() - 1,
    })
}
