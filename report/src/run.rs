//! `report.md` of a single run, rebuilt from its `scores.csv` and `summary.json` alone, so
//! that `metastep report --run DIR` gives the same file long after the run.

use super::plot::{self, Series};
use super::Result;
use metastep_common::run::{
    private_dir, read_json, read_metrics, read_scores, write_atomic, MetricRow, RunDir, ScoreRow,
    Summary,
};
use metastep_method::config::Config;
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
pub fn write_run_report(run: &RunDir) -> Result<()> {
    let rows = read_scores(&run.scores_csv())?;
    let summary: Summary = read_json(&run.summary_path())?;
    let config = run.config()?;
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
    if config.run.evaluate {
        write_scores_table(&mut md, &config, &rows);
    } else {
        md += "This job scored nothing (`run.evaluate = false`): its rules are scored by what \
               ran it, as an experiment scores its seeds' rules on its own splits.\n";
    }
    if !summary.problems.is_empty() {
        let _ = writeln!(md, "\nProblems:\n");
        for p in &summary.problems {
            let _ = writeln!(md, "- {p}");
        }
    }
    if write_metrics_plot(run)? {
        md += "\n![refit latency, policy lag and throughput over the run](plots/metrics.png)\n";
    }
    Ok(write_atomic(&run.report_path(), md.as_bytes())?)
}

/// The job's scores: every row of `scores.csv`, at the checkpoints and over meta-steps 1..T.
fn write_scores_table(md: &mut String, config: &Config, rows: &[ScoreRow]) {
    let t_max = rows.iter().map(|r| r.curve.len()).max().unwrap_or(1) - 1;
    let steps = checkpoints(t_max);
    let best_fixed = rows
        .iter()
        .filter(|r| r.method.starts_with("fixed("))
        .max_by(|a, b| a.mean_j.total_cmp(&b.mean_j))
        .map(|r| r.method.clone());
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
    for r in rows {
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
}

/// `plots/metrics.png` from `metrics.csv`, over the run's wall time: each refit's latency
/// (started to published) and the tuples it was fit on, each sampler's policy lag, and the
/// tuples per second of each sampler and of the learner. False when the run has no metrics.
pub fn write_metrics_plot(run: &RunDir) -> Result<bool> {
    let Ok((rows, _)) = read_metrics(&run.metrics_path()) else {
        return Ok(false);
    };
    let Some(t0) = rows.iter().map(|r| r.wall_time).reduce(f64::min) else {
        return Ok(false);
    };
    let mut processes: Vec<&str> = rows.iter().map(|r| r.process.as_str()).collect();
    processes.sort_unstable();
    processes.dedup();
    let series = |name: &str, label: &dyn Fn(&str) -> String| -> Vec<Series> {
        processes
            .iter()
            .enumerate()
            .filter_map(|(k, p)| {
                let mut points: Vec<(f64, f64)> = rows
                    .iter()
                    .filter(|r: &&MetricRow| r.process == *p && r.name == name)
                    .map(|r| (r.wall_time - t0, r.value))
                    .collect();
                points.sort_by(|a, b| a.0.total_cmp(&b.0));
                (!points.is_empty()).then(|| Series::line(label(p), points, k))
            })
            .collect()
    };
    let same = |p: &str| p.to_string();
    let panels = [
        (
            "refit latency, s".to_string(),
            series("refit_seconds", &same),
        ),
        (
            "policy lag: tuples its model has not seen".to_string(),
            series("policy_lag_tuples", &same),
        ),
        (
            "tuples per second".to_string(),
            series("tuples_per_s", &same),
        ),
    ];
    if panels.iter().all(|(_, s)| s.is_empty()) {
        return Ok(false);
    }
    let dir = run.root().join("plots");
    private_dir(&dir)?;
    plot::line_panels(
        &dir.join("metrics.png"),
        &panels,
        "seconds since the run began",
        "",
    )?;
    Ok(true)
}
