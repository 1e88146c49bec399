//! Reports, rebuilt from a folder's CSVs alone (so that `metastep report --run DIR` gives
//! the same files long after the run): `report.md` of a single run from its `scores.csv` and
//! `summary.json`, and the report of an experiment ([`write_experiment_report`]).

mod experiment;
pub mod plot;

pub use experiment::{write_experiment_report, Estimate};

use crate::run::{read_json, write_atomic, RunDir, Summary};
use crate::{Error, Result};
use std::fmt::Write as _;

/// One row of `scores.csv`: a method (or a model version) and its mean Ĵ per meta-step.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreRow {
    /// `fixed(α)`, `α/t` or `fqi`.
    pub method: String,
    /// The model version, for `fqi` rows.
    pub version: Option<u64>,
    /// Tuples the model was fit on, for `fqi` rows.
    pub dataset_size: Option<u64>,
    /// Mean Ĵ over meta-steps 1..T.
    pub mean_j: f64,
    /// Mean Ĵ at meta-step t = 0..T.
    pub curve: Vec<f64>,
}

/// Reads `scores.csv`.
pub fn read_scores(run: &RunDir) -> Result<Vec<ScoreRow>> {
    let path = run.scores_csv();
    let text = std::fs::read_to_string(&path).map_err(|source| Error::Io {
        path: path.clone(),
        source,
    })?;
    let mut rows = Vec::new();
    for (k, line) in text
        .lines()
        .enumerate()
        .skip(1)
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let bad = |m: &str| Error::Parse {
            path: path.clone(),
            line: k + 1,
            message: m.to_string(),
        };
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 6 {
            return Err(bad("too few fields"));
        }
        let num = |s: &str| s.parse::<f64>().map_err(|_| bad("not a number"));
        let opt = |s: &str| {
            if s.is_empty() {
                Ok(None)
            } else {
                s.parse::<u64>().map(Some).map_err(|_| bad("not a count"))
            }
        };
        rows.push(ScoreRow {
            method: f[0].to_string(),
            version: opt(f[1])?,
            dataset_size: opt(f[2])?,
            mean_j: num(f[3])?,
            curve: f[5..].iter().map(|s| num(s)).collect::<Result<_>>()?,
        });
    }
    Ok(rows)
}

/// The meta-steps a report's tables show: 1, 5, 10, 20 (those up to `t_max`) and `t_max`.
fn checkpoints(t_max: usize) -> Vec<usize> {
    [1, 5, 10, 20]
        .into_iter()
        .filter(|&t| t <= t_max)
        .chain([t_max])
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect()
}

/// Writes `report.md` of `run`.
pub fn write_report(run: &RunDir) -> Result<()> {
    let rows = read_scores(run)?;
    let summary: Summary = read_json(&run.summary_path())?;
    let config = run.config()?;
    let t_max = rows.iter().map(|r| r.curve.len()).max().unwrap_or(1) - 1;
    let steps = checkpoints(t_max);
    let best_fixed = rows
        .iter()
        .filter(|r| r.method.starts_with("fixed("))
        .max_by(|a, b| a.mean_j.total_cmp(&b.mean_j))
        .map(|r| r.method.clone());
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# metastep run `{}`\n",
        run.root()
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default()
    );
    let _ = writeln!(
        md,
        "{} — {} samplers, {} tuples accepted ({} duplicates, {} rejected), {} model versions, {:.1} s.\n",
        config.env,
        summary.samplers.len(),
        summary.learner.tuples_accepted,
        summary.learner.duplicates,
        summary.rejected.total(),
        summary.learner.model_versions,
        summary.wall_seconds
    );
    let _ = writeln!(
        md,
        "Mean Ĵ over {} held-out contexts (the same contexts and seeds for every method), at \
         meta-steps and over meta-steps 1..{t_max}. Ĵ is scored at each meta-step on an \
         independent batch of {} trajectories (not the training batch). Higher is better.\n",
        config.eval.contexts, config.eval.score_batch
    );
    let mut header = "| method | tuples |".to_string();
    let mut rule = "| --- | ---: |".to_string();
    for t in &steps {
        let _ = write!(header, " J@{t} |");
        rule += " ---: |";
    }
    let _ = writeln!(md, "{header} mean J@1..{t_max} |\n{rule} ---: |");
    for r in &rows {
        let name = match (r.version, &best_fixed) {
            (Some(v), _) => format!("FQI greedy, model v{v}"),
            (None, Some(b)) if *b == r.method => format!("{} (best fixed)", r.method),
            _ => r.method.clone(),
        };
        let mut line = format!(
            "| {name} | {} |",
            r.dataset_size.map(|d| d.to_string()).unwrap_or_default()
        );
        for &t in &steps {
            let _ = write!(
                line,
                " {:.3} |",
                r.curve.get(t).copied().unwrap_or(f64::NAN)
            );
        }
        let _ = writeln!(md, "{line} {:.3} |", r.mean_j);
    }
    if !summary.problems.is_empty() {
        let _ = writeln!(md, "\nProblems:\n");
        for p in &summary.problems {
            let _ = writeln!(md, "- {p}");
        }
    }
    write_atomic(&run.root().join("report.md"), md.as_bytes())
}
