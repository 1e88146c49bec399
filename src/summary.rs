//! The run's accounting (`summary.json`), gathered from every process's stats file, and
//! the lines the launcher prints of it.

use metastep_common::ipc::Rejects;
use metastep_common::run::{
    read_json, EvaluatorStats, LearnerStats, RunDir, SamplerStats, Summary, Who,
};
use metastep_method::config::Config;

/// The accounting of `run` from its processes' stats files; what is missing or unfinished
/// is listed under `problems`.
pub fn summarize(run: &RunDir, config: &Config, launcher_rejected: Rejects) -> Summary {
    let mut problems = Vec::new();
    let mut samplers = Vec::new();
    for (id, _) in run.claimed_samplers().unwrap_or_default() {
        match read_json::<SamplerStats>(&run.stats_path(Who::Sampler(id))) {
            Ok(s) => {
                if !s.finished {
                    problems.push(format!(
                        "sampler {id} did not finish{}",
                        s.error
                            .as_ref()
                            .map(|e| format!(": {e}"))
                            .unwrap_or_default()
                    ));
                }
                if s.steps_not_made > 0 {
                    problems.push(format!(
                        "sampler {id}: {} meta-steps of an interrupted meta-episode were not made \
                         again (an ε-greedy sampler without rounds cannot replay one)",
                        s.steps_not_made
                    ));
                }
                samplers.push(s);
            }
            Err(e) => problems.push(format!("sampler {id}: no stats ({e})")),
        }
    }
    let learner: LearnerStats = read_json(&run.stats_path(Who::Learner)).unwrap_or_else(|e| {
        problems.push(format!("learner: no stats ({e})"));
        LearnerStats::default()
    });
    let evaluator: EvaluatorStats =
        read_json(&run.stats_path(Who::Evaluator)).unwrap_or_else(|e| {
            problems.push(format!("evaluator: no stats ({e})"));
            EvaluatorStats::default()
        });
    if !learner.finished {
        problems.push("the learner did not finish".into());
    }
    if !evaluator.finished {
        problems.push("the evaluator did not finish".into());
    }
    let segments = run.segments();
    let mut rejected = launcher_rejected.clone();
    rejected.add(&learner.rejected);
    rejected.add(&evaluator.rejected);
    for s in &samplers {
        rejected.add(&s.rejected);
    }
    Summary {
        run_id: run.run_id().to_string(),
        env: config.env.to_string(),
        launcher_rejected,
        rejected,
        tuples_sent: samplers.iter().map(|s| s.tuples_sent).sum(),
        tuples_acked: samplers.iter().map(|s| s.tuples_acked).sum(),
        samplers,
        learner,
        evaluator,
        wall_seconds: segments.iter().map(|s| s.seconds).sum(),
        segments,
        problems,
    }
}

/// Prints the accounting of a finished run.
pub fn print_summary(run: &RunDir, s: &Summary) {
    println!(
        "run {} ({}) in {:.1} s",
        run.root().display(),
        s.env,
        s.wall_seconds
    );
    println!(
        "  tuples: {} sent, {} acknowledged, {} accepted ({} duplicates, {} rejected)",
        s.tuples_sent,
        s.tuples_acked,
        s.learner.tuples_accepted,
        s.learner.duplicates,
        s.rejected.total()
    );
    println!(
        "  learner: {} refits, {} model versions, last model {} bytes, peak memory {:.0} MiB",
        s.learner.refits,
        s.learner.model_versions,
        s.learner.model_bytes,
        s.learner.peak_rss_bytes as f64 / (1024.0 * 1024.0)
    );
    if let Some(l) = &s.evaluator.latest {
        println!(
            "  evaluator: {} versions scored; v{}: mean J {:.3}, final J {:.3}",
            s.evaluator.versions_scored, l.version, l.mean_j, l.final_j
        );
    }
    println!("  report: {}", run.report_path().display());
}

/// What the command line does once a run's job has returned: the run's `report.md`, then
/// the accounting on standard output.
pub fn report_and_print(run: &RunDir, summary: &Summary) -> anyhow::Result<()> {
    crate::report::write_run_report(run)?;
    print_summary(run, summary);
    Ok(())
}
