//! `metastep run --preset P --seeds K`: an experiment of K independent runs.
//!
//! Each seed is two jobs of the process system (samplers → learner → evaluator): one with
//! the configuration's exploration, one with the other (uniform ↔ ε-greedy), at the same
//! tuple budget. The seed's tuples and final models are then scored in this process, every
//! method and ablation on the same held-out contexts, and appended to the experiment's raw
//! CSVs before the next seed starts. The report is derived from those CSVs at the end (and
//! by `metastep report --run DIR` at any time, from the seeds scored so far).

use crate::launch::{self, RunArgs};
use anyhow::Context;
use metastep_common::config::{Config, Explore};
use metastep_common::experiment::{self, ExperimentDir, ExperimentInfo, SeedInputs, SeedRuns};
use metastep_common::run::RunDir;
use std::time::Instant;

/// The ε of the ε-greedy arm of the exploration ablation.
const ABLATION_EPSILON: f64 = 0.3;

/// The exploration the ablation compares with `explore`.
fn other_exploration(explore: Explore) -> Explore {
    match explore {
        Explore::Uniform => Explore::EpsilonGreedy(ABLATION_EPSILON),
        Explore::EpsilonGreedy(_) => Explore::Uniform,
    }
}

fn relative(root: &std::path::Path, run: &RunDir) -> String {
    run.root()
        .strip_prefix(root)
        .unwrap_or(run.root())
        .display()
        .to_string()
}

/// Runs the experiment and writes its report.
pub fn run(args: &RunArgs, config: Config, seeds: usize) -> anyhow::Result<()> {
    let started = Instant::now();
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs();
    let name = args.preset.as_deref().unwrap_or(&args.exp);
    let mut root = args.out.join(format!("{}__{name}__{stamp}", config.env));
    for k in 2.. {
        if !root.exists() {
            break;
        }
        root = args
            .out
            .join(format!("{}__{name}__{stamp}_{k}", config.env));
    }
    let mut info = ExperimentInfo {
        preset: args.preset.clone(),
        seeds,
        base_seed: config.seed,
        runs: Vec::new(),
    };
    let dir = ExperimentDir::create(&root, &config, &info)?;
    eprintln!(
        "metastep: experiment folder {} ({seeds} seeds)",
        root.display()
    );
    let other = other_exploration(config.run.explore);
    for s in 0..seeds {
        let mut cfg = config.clone();
        cfg.seed = config.seed + s as u64;
        // Every seed is scored on the same held-out contexts (its batches are its own).
        cfg.eval.context_seed = Some(config.eval.context_seed.unwrap_or(config.seed));
        eprintln!(
            "metastep: seed {}/{seeds} (root seed {}): run with {} exploration",
            s + 1,
            cfg.seed,
            cfg.run.explore
        );
        let main = RunDir::create(&root, &format!("seed{s}"), &cfg)?;
        launch::run_job(&main, &cfg, false)?;
        let mut alt = cfg.clone();
        alt.run.explore = other;
        eprintln!(
            "metastep: seed {}/{seeds}: exploration ablation run with {other}",
            s + 1
        );
        let alt_run = RunDir::create(&root, &format!("seed{s}-explore"), &alt)?;
        launch::run_job(&alt_run, &alt, false)?;
        info.runs.push(SeedRuns {
            seed: s,
            main: relative(&root, &main),
            explore: Some(relative(&root, &alt_run)),
        });
        dir.write_info(&info)?;
        eprintln!(
            "metastep: seed {}/{seeds}: fitting the ablations and scoring every method",
            s + 1
        );
        let (data, model) = experiment::load_run(&main)
            .with_context(|| format!("loading {}", main.root().display()))?;
        let (_, alt_model) = experiment::load_run(&alt_run)
            .with_context(|| format!("loading {}", alt_run.root().display()))?;
        let scored = experiment::score_seed(SeedInputs {
            seed: s,
            config: cfg,
            data,
            model,
            explore: Some((other.to_string(), alt_model)),
        })?;
        dir.append(&scored)?;
        eprintln!(
            "metastep: seed {}/{seeds} scored ({:.0} s so far)",
            s + 1,
            started.elapsed().as_secs_f64()
        );
    }
    metastep_common::report::write_experiment_report(&root)?;
    println!(
        "experiment {} done in {:.0} s\n  report: {}",
        root.display(),
        started.elapsed().as_secs_f64(),
        root.join("report.md").display()
    );
    Ok(())
}
