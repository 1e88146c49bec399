//! `report.md` of a single run, rebuilt from its `scores.csv` and `summary.json` alone, so
//! that `metastep report --run DIR` gives the same file long after the run.

use metastep_common::run::{read_json, read_scores, write_atomic, RunDir, Summary};
use metastep_common::Result;
use std::fmt::Write as _;

/// The meta-steps a report's tables show: 1, 5, 10, 20 (those up to `t_max`) and `t_max`.
pub fn checkpoints(t_max: usize) -> Vec<usize> {
    [1, 5, 10, 20]
        .into_iter()
        .filter(|&t| t <= t_max)
        .chain([t_max])
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect()
}

/// Where the run came from (`run.json`), and where its metrics are; empty for a run made
/// before `run.json` recorded it.
fn provenance(run: &RunDir) -> String {
    match run.info() {
        Ok(info) if !info.metastep_version.is_empty() => format!(
            "Made by metastep {} (commit {}) as `{}`. Its scalars over time are in \
             `metrics.csv` and `tb/` (`tensorboard --logdir` on this folder).\n\n",
            info.metastep_version,
            info.git_commit.get(..12).unwrap_or(&info.git_commit),
            info.command_line.join(" ")
        ),
        _ => String::new(),
    }
}

/// Writes `report.md` of `run`.
pub fn write_report(run: &RunDir) -> Result<()> {
    let rows = read_scores(&run.scores_csv())?;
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
    md += &provenance(run);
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
