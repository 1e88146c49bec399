//! `metastep run --preset P --seeds K`: an experiment of K independent runs.
//!
//! Each seed is two jobs of the process system (samplers → learner → evaluator): one with
//! the configuration's exploration, one with the other (uniform ↔ ε-greedy), at the same
//! tuple budget, run side by side (their evaluators score nothing, and a uniform main run
//! goes without rounds, its learner fitting no model: see `job_config`). The thesis's
//! tuples and final models are then scored in this process, every method and ablation on
//! the same held-out contexts, and appended to the experiment's raw CSVs before the next
//! seed starts. The report is derived from those
//! CSVs at the end (and by `metastep report --run DIR` at any time, from the seeds scored so
//! far).
//!
//! The experiment folder's layout is `metastep_common::experiment` (the report reads it
//! too); `budget` measures the phases, `score` scores one seed.

mod budget;
mod score;

pub use budget::{cores, env_speed, Meter};
/// The experiment folder's format, which the report reads too.
pub use metastep_common::experiment::{
    csv_bytes, fqi_iteration, Budget, ExperimentDir, ExperimentInfo, PhaseCost, SeedRuns,
    SeedScores, EVALUATIONS_HEADER, EVALUATIONS_HEADER_V1, EVALUATIONS_HEADER_V2, FQI_IS,
    FQI_IS_RESIDUAL, FQI_RESIDUAL, FQI_THESIS, HINDSIGHT, IMPORTANCES_HEADER, ORACLE,
};
pub use score::{load_run, score_seed, ExploreRun, LoadedRun, SeedInputs};

use crate::job;
use anyhow::Context;
use metastep_common::experiment::PretrainedUse;
use metastep_common::pretrained::Shipped;
use metastep_common::run::{read_json, RunDir, Summary};
use metastep_method::config::{EvalConfig, Explore, OptimumConfig, ValidConfig};
use metastep_method::optimum;
use metastep_method::pipeline::{self, Split};
use metastep_method::suite::leave_one_out;
use std::path::Path;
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

fn relative(root: &Path, run: &RunDir) -> String {
    run.root()
        .strip_prefix(root)
        .unwrap_or(run.root())
        .display()
        .to_string()
}

/// Runs an experiment of `seeds` seeds in a new folder under `out` named after `name`, and
/// returns the folder once every seed is scored (the report is the caller's). With a
/// shipped rule (`--rule pretrained`) no seed meta-trains: each scores that rule beside
/// every baseline, on `config` in the rule's meta-MDP ([`Shipped::configure`]) and with
/// validation contexts to tune the baselines on.
pub fn create(
    out: &Path,
    name: &str,
    preset: Option<String>,
    config: ValidConfig,
    seeds: usize,
    shipped: Option<&Shipped>,
) -> anyhow::Result<ExperimentDir> {
    let started = Instant::now();
    let config = match shipped {
        Some(rule) => {
            let mut c = config.as_config().clone();
            tune_every_family(&mut c.eval);
            rule.configure(c)?
        }
        None => config,
    };
    let pretrained = shipped.map(|rule| PretrainedUse {
        name: rule.name.to_string(),
        card: rule.card.clone(),
    });
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs();
    let root = metastep_common::run::unused_path(out, &format!("{}__{name}__{stamp}", config.env));
    let info = ExperimentInfo {
        preset,
        seeds,
        base_seed: config.seed,
        runs: Vec::new(),
        scored: Vec::new(),
        seed_seconds: Vec::new(),
        budget: Budget::default(),
        pretrained,
    };
    let dir = ExperimentDir::create(&root, &config, &info)?;
    eprintln!(
        "metastep: experiment folder {} ({seeds} seeds)",
        root.display()
    );
    run_seeds(&dir, &config, info, started)?;
    Ok(dir)
}

/// Continues the experiment in `root` (`metastep run --resume`): the seeds scored stay,
/// a seed's complete runs are reused, an interrupted run is resumed, the rest is run.
pub fn resume(root: &Path) -> anyhow::Result<ExperimentDir> {
    let started = Instant::now();
    job::ensure_not_running(root)?;
    let dir = ExperimentDir::open(root)?;
    let config = dir.config()?;
    let info = dir.info()?;
    dir.keep_seeds(&info.scored)?;
    eprintln!(
        "metastep: resuming experiment {} ({} of {} seeds scored)",
        root.display(),
        info.scored.len(),
        info.seeds
    );
    run_seeds(&dir, &config, info, started)?;
    Ok(dir)
}

/// Runs and scores every seed of `info` not scored yet; after a stop by a signal, says how
/// to continue.
fn run_seeds(
    dir: &ExperimentDir,
    config: &ValidConfig,
    info: ExperimentInfo,
    started: Instant,
) -> anyhow::Result<()> {
    score_every_seed(dir, config, info, started).inspect_err(|e| {
        if job::is_stop(e) {
            job::say_how_to_resume(dir.root());
        }
    })
}

fn score_every_seed(
    dir: &ExperimentDir,
    config: &ValidConfig,
    mut info: ExperimentInfo,
    started: Instant,
) -> anyhow::Result<()> {
    job::record_launcher(dir.root())?;
    info.budget.cores = budget::cores();
    if let Some(search) = &config.eval.optimum {
        if !dir.optimum_csv().exists() {
            let meter = Meter::start();
            find_optima(dir, config, search)?;
            info.budget.add("optimum", meter.stop(0));
            dir.write_info(&info)?;
        }
    }
    let seeds = info.seeds;
    let shipped = info.pretrained.as_ref().map(shipped_rule).transpose()?;
    let todo: Vec<usize> = (0..seeds).filter(|s| !info.scored.contains(s)).collect();
    for s in todo {
        let seed_started = Instant::now();
        let mut cfg = config.as_config().clone();
        cfg.seed = config.seed + s as u64;
        // Every seed is scored on the same held-out contexts (its batches are its own).
        cfg.eval.context_seed = Some(config.eval.context_seed.unwrap_or(config.seed));
        let cfg = cfg.check()?;
        let scored = match &shipped {
            Some(rule) => {
                eprintln!(
                    "metastep: seed {}/{seeds} (root seed {}): scoring the shipped rule `{}` and every baseline",
                    s + 1,
                    cfg.seed,
                    rule.name
                );
                score::score_pretrained(s, &cfg, rule)?
            }
            None => meta_train_and_score(dir, &mut info, s, cfg)?,
        };
        dir.append(&scored)?;
        info.scored.push(s);
        info.seed_seconds.push(seed_started.elapsed().as_secs_f64());
        for (phase, cost) in &scored.phases {
            info.budget.add(phase, *cost);
        }
        dir.write_info(&info)?;
        eprintln!(
            "metastep: seed {}/{seeds} scored ({:.0} s so far; {} left, ETA {})",
            s + 1,
            started.elapsed().as_secs_f64(),
            info.seeds_left(),
            info.eta_seconds()
                .map_or("unknown".into(), crate::progress::clock)
        );
    }
    info.budget.env_steps_per_s = Some(budget::env_speed(
        config,
        std::time::Duration::from_millis(500),
    ));
    dir.write_info(&info)?;
    eprintln!(
        "metastep: every seed scored in {:.0} s",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Seed `s`'s two jobs (the configuration's exploration and the other), then every method
/// and ablation scored on their tuples; the jobs' cost is the `generation` phase.
fn meta_train_and_score(
    dir: &ExperimentDir,
    info: &mut ExperimentInfo,
    s: usize,
    cfg: ValidConfig,
) -> anyhow::Result<SeedScores> {
    let seeds = info.seeds;
    let other = other_exploration(cfg.run.explore);
    eprintln!(
        "metastep: seed {}/{seeds} (root seed {}): run with {} exploration",
        s + 1,
        cfg.seed,
        cfg.run.explore
    );
    let meter = Meter::start();
    let mut alt = cfg.as_config().clone();
    alt.run.explore = other;
    let alt = alt.check()?;
    eprintln!(
        "metastep: seed {}/{seeds}: beside it, the exploration ablation run with {other}",
        s + 1
    );
    let main = seed_run(dir, info, s, Arm::Main, &job_config(&cfg, Arm::Main)?)?;
    let alt_run = seed_run(dir, info, s, Arm::Explore, &job_config(&alt, Arm::Explore)?)?;
    let ([main, alt_run], steps) = complete_side_by_side([main, alt_run])?;
    info.budget.add("generation", meter.stop(steps));
    eprintln!(
        "metastep: seed {}/{seeds}: fitting the ablations and scoring every method",
        s + 1
    );
    let main = load_run(&main).with_context(|| format!("loading {}", main.root().display()))?;
    let alt =
        load_run(&alt_run).with_context(|| format!("loading {}", alt_run.root().display()))?;
    let (alt_model, _) = alt.model.with_context(|| {
        format!(
            "{}: the exploration run fit no model",
            alt_run.root().display()
        )
    })?;
    Ok(score_seed(SeedInputs {
        seed: s,
        config: cfg,
        data: main.data,
        explore: Some(ExploreRun {
            name: other.to_string(),
            data: alt.data,
            model: alt_model,
        }),
    })?)
}

/// An experiment of the shipped rule sets it against every baseline family tuned, as
/// leave one family out does: on validation contexts (as many as the test's where the
/// configuration has none), over leave one family out's KL bounds for each KL family and
/// HOOF's bounds where the configuration gives no grid of its own.
fn tune_every_family(eval: &mut EvalConfig) {
    if eval.validation_contexts == 0 {
        eval.validation_contexts = eval.contexts;
    }
    for grid in [
        &mut eval.trust_region_deltas,
        &mut eval.line_search_deltas,
        &mut eval.kl_targets,
    ] {
        if grid.is_empty() {
            *grid = leave_one_out::KL_GRID.to_vec();
        }
    }
    if eval.hoof_kl_bounds.is_empty() {
        eval.hoof_kl_bounds = leave_one_out::HOOF_GRID.to_vec();
    }
}

/// The shipped rule an experiment names, refused when this binary ships another rule by
/// that name than the one the experiment began with (a resume must score the same rule).
fn shipped_rule(used: &PretrainedUse) -> anyhow::Result<Shipped> {
    let rule = Shipped::load(&used.name)?;
    anyhow::ensure!(
        rule.card == used.card,
        "the experiment scored the shipped rule `{}` as experiment.json records it; this \
         metastep ships a different `{}` (trained on {:?}, κ = {}): resume it with the \
         metastep that began it",
        used.name,
        used.name,
        rule.card.families,
        rule.card.kappa
    );
    Ok(rule)
}

/// The best linear policy of every test context (which every seed shares), for the
/// report's regret to the per-context optimum.
fn find_optima(
    dir: &ExperimentDir,
    config: &ValidConfig,
    search: &OptimumConfig,
) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut cfg = config.as_config().clone();
    cfg.eval.context_seed = Some(config.eval.context_seed.unwrap_or(config.seed));
    let cfg = cfg.check()?;
    let optima = (0..cfg.eval.contexts)
        .map(|k| {
            let context = pipeline::held_out_context_in(&cfg, Split::Test, k);
            optimum::best_linear_policy(&cfg, search, &context, k as u64)
        })
        .collect::<metastep_method::Result<Vec<_>>>()?;
    dir.write_optimum(&optima)?;
    eprintln!(
        "metastep: best linear policy of each of {} test contexts found in {:.0} s (mean J {:.3})",
        optima.len(),
        started.elapsed().as_secs_f64(),
        optima.iter().map(|o| o.j).sum::<f64>() / optima.len().max(1) as f64
    );
    Ok(())
}

/// The configuration of a seed's job of `arm`, `cfg` but for what the experiment does not
/// read.
///
/// The experiment scores every rule itself, on its own splits, so no job's evaluator scores
/// (`run.evaluate`), and reads none of a job's metrics, so no refit reports its iterations
/// (`run.fit_stats`): the same tuples and models, without the baselines and model versions
/// scored on contexts no table reads, and without a prediction at every tuple each
/// iteration for a residual nobody plots.
///
/// It takes the main job's tuples and none of its models (its learned rules are fit on
/// those tuples here, with seeds of their own). When that job explores uniformly, its
/// tuples depend on no model either, so it collects without rounds and its learner fits no
/// model (`run.fit_models`): the same tuples, without fits nothing reads and without
/// samplers that wait at each round for a model they do not act with. Under ε-greedy the
/// rounds' models shape the tuples, and the job runs with them. The exploration arm's final
/// model is one of the ablation's rules: its learner fits as configured.
fn job_config(cfg: &ValidConfig, arm: Arm) -> anyhow::Result<ValidConfig> {
    let mut job = cfg.as_config().clone();
    job.run.evaluate = false;
    job.run.fit_stats = false;
    if matches!(arm, Arm::Main) && job.run.explore == Explore::Uniform {
        job.run.rounds = 0;
        job.run.fit_models = false;
    }
    Ok(job.check()?)
}

/// The two runs of a seed.
#[derive(Clone, Copy)]
enum Arm {
    /// With the configuration's exploration.
    Main,
    /// With the other exploration, for the ablation.
    Explore,
}

/// A seed's run of one arm and what is left of it.
struct SeedRun {
    /// `seed{s}` or `seed{s}-explore`, what its run folder's name starts with.
    name: String,
    run: RunDir,
    config: ValidConfig,
    state: RunState,
}

/// How far a recorded run got.
#[derive(Clone, Copy, PartialEq)]
enum RunState {
    /// Made now: to run from its start.
    New,
    /// Recorded and interrupted: to resume.
    Interrupted,
    /// Recorded and complete: kept as it is.
    Complete,
}

/// Seed `s`'s run of `arm`: the one `info` records (complete, or interrupted), else a new
/// one, recorded in `experiment.json` before it starts so that a resume finds it.
fn seed_run(
    dir: &ExperimentDir,
    info: &mut ExperimentInfo,
    s: usize,
    arm: Arm,
    cfg: &ValidConfig,
) -> anyhow::Result<SeedRun> {
    let name = match arm {
        Arm::Main => format!("seed{s}"),
        Arm::Explore => format!("seed{s}-explore"),
    };
    let entry = info.runs.iter().position(|r| r.seed == s);
    let recorded = entry.and_then(|i| match arm {
        Arm::Main => Some(info.runs[i].main.clone()),
        Arm::Explore => info.runs[i].explore.clone(),
    });
    if let Some(path) = recorded {
        let run = RunDir::open(&dir.root().join(path))?;
        let done = read_json::<Summary>(&run.summary_path())
            .is_ok_and(|s| s.learner.finished && s.evaluator.finished);
        let (config, state) = if done {
            eprintln!("metastep: {} is complete: kept", run.root().display());
            (cfg.clone(), RunState::Complete)
        } else {
            (job::prepare_resume(&run)?, RunState::Interrupted)
        };
        return Ok(SeedRun {
            name,
            run,
            config,
            state,
        });
    }
    let run = RunDir::create(dir.root(), &name, cfg)?;
    let path = relative(dir.root(), &run);
    match (arm, entry) {
        (Arm::Main, _) => info.runs.push(SeedRuns {
            seed: s,
            main: path,
            explore: None,
        }),
        (Arm::Explore, Some(i)) => info.runs[i].explore = Some(path),
        (Arm::Explore, None) => unreachable!("a seed's main run is recorded first"),
    }
    dir.write_info(info)?;
    Ok(SeedRun {
        name,
        run,
        config: cfg.clone(),
        state: RunState::New,
    })
}

/// Runs a seed's two runs to their ends at once, each job in a thread of its own: the two
/// are independent (their tuples are functions of their configurations), and side by side
/// one job's processes use the core the other's leave idle while its samplers wait for a
/// round's model or its learner finishes. With the environment steps their processes made
/// now (none for a run kept as it was). A run that fails fails the seed, after both ended.
fn complete_side_by_side(runs: [SeedRun; 2]) -> anyhow::Result<([RunDir; 2], u64)> {
    let complete = |r: &SeedRun, extras: &job::Extras| -> anyhow::Result<u64> {
        let summary = match r.state {
            RunState::Complete => return Ok(0),
            RunState::Interrupted => {
                eprintln!("metastep: resuming {}", r.run.root().display());
                job::run_job_with(&r.run, &r.config, true, extras)?
            }
            RunState::New => job::run_job_with(&r.run, &r.config, false, extras)?,
        };
        crate::summary::report_and_print(&r.run, &summary)?;
        Ok(job_env_steps(&summary))
    };
    let [a, b] = &runs;
    let beside = job::Extras {
        beside: Some(b.name.clone()),
        ..job::Extras::default()
    };
    // A child's parent-death signal follows the thread that spawned it, not the process:
    // each job's thread lives until `run_job` has reaped that job's children.
    let (steps_a, steps_b) = std::thread::scope(|scope| {
        let other = scope.spawn(|| complete(b, &beside));
        let mine = complete(a, &job::Extras::default());
        let theirs = other
            .join()
            .unwrap_or_else(|_| Err(anyhow::anyhow!("the exploration run's thread panicked")));
        (mine, theirs)
    });
    let steps = steps_a? + steps_b?;
    let [a, b] = runs;
    Ok(([a.run, b.run], steps))
}

/// The environment steps a job's processes reported: its samplers' and its evaluator's.
fn job_env_steps(summary: &Summary) -> u64 {
    summary.samplers.iter().map(|s| s.env_steps).sum::<u64>() + summary.evaluator.env_steps
}
