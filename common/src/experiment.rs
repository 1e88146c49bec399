//! The experiment folder's format: `config.toml` (the base configuration), `experiment.json`,
//! one run folder per seed and exploration, the raw CSVs (`evaluations.csv`,
//! `importances.csv`) and the names of the methods in them. The launcher writes it, the
//! report reads it; neither reaches into the other.

use crate::run::{private_dir, read_config, read_json, write_atomic, write_config, write_json};
use crate::{Error, Result};
use metastep_method::config::{Config, ValidConfig};
use metastep_method::optimum::Optimum;
use metastep_method::pipeline::{Curve, Split};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What an experiment folder records about itself (`experiment.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExperimentInfo {
    /// The preset it was made from, if any.
    pub preset: Option<String>,
    /// Independent runs asked for.
    pub seeds: usize,
    /// Root seed of run `s` is `base_seed + s`.
    pub base_seed: u64,
    /// The run folders of each seed, relative to the experiment folder: the main run and
    /// the exploration ablation's run, each recorded as it is made.
    pub runs: Vec<SeedRuns>,
    /// The seeds whose rows are in the raw CSVs, recorded once their rows are on disk;
    /// rows of any other seed are what a crash left behind and go on resume.
    #[serde(default)]
    pub scored: Vec<usize>,
    /// The wall seconds each seed took, runs and scoring, in the order scored (the ETA of
    /// `metastep status` and of the launcher).
    #[serde(default)]
    pub seed_seconds: Vec<f64>,
    /// Where the time went: each phase's wall and CPU seconds and environment steps, and
    /// the environment's own speed (empty in folders written before it was recorded).
    #[serde(default)]
    pub budget: Budget,
    /// The shipped rule an experiment of `--rule pretrained` scores in place of meta-training
    /// a rule of its own (none for an experiment that meta-trains).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pretrained: Option<PretrainedUse>,
}

/// The shipped rule an experiment scored: its name and its card.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainedUse {
    /// The shipped rule's name (`suite`).
    pub name: String,
    /// What it was trained on, its κ and what building it cost.
    pub card: metastep_method::suite::pretrain::Card,
}

impl ExperimentInfo {
    /// Seeds not scored yet.
    pub fn seeds_left(&self) -> usize {
        self.seeds.saturating_sub(self.scored.len())
    }

    /// The seeds left times the mean time of the seeds scored so far (none before the first).
    pub fn eta_seconds(&self) -> Option<f64> {
        let n = self.seed_seconds.len();
        (n > 0).then(|| self.seed_seconds.iter().sum::<f64>() / n as f64 * self.seeds_left() as f64)
    }
}

/// The two runs of one seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedRuns {
    /// The seed index.
    pub seed: usize,
    /// The main run (the preset's exploration).
    pub main: String,
    /// The run with the other exploration (none until it is made).
    pub explore: Option<String>,
}

/// An experiment folder: `config.toml` (the base configuration), `experiment.json`, one run
/// folder per seed and exploration, the raw CSVs, and what the report derives from them.
pub struct ExperimentDir {
    root: PathBuf,
}

/// Header of `evaluations.csv`: one row per seed, split (validation, test or shifted
/// contexts), method, held-out context and meta-step; `kl` and `step_norm` are what the step
/// into θ_t did (its exact KL on the batch that chose it, ‖θ_t − θ_{t−1}‖).
pub const EVALUATIONS_HEADER: &str =
    "seed,split,method,context,t,j,h,extra_trajectories,kl,step_norm";
/// The header before steps recorded their KL and length.
pub const EVALUATIONS_HEADER_V2: &str = "seed,split,method,context,t,j,h,extra_trajectories";
/// The header before there were validation contexts: every row is a test row.
pub const EVALUATIONS_HEADER_V1: &str = "seed,method,context,t,j,h,extra_trajectories";
/// Header of `importances.csv`.
pub const IMPORTANCES_HEADER: &str = "seed,model,feature,importance";

impl ExperimentDir {
    /// Makes `root` with its base configuration and a fresh `experiment.json`.
    pub fn create(root: &Path, config: &Config, info: &ExperimentInfo) -> Result<Self> {
        private_dir(root)?;
        let dir = ExperimentDir {
            root: root.to_path_buf(),
        };
        write_config(&dir.config_path(), config)?;
        dir.write_info(info)?;
        for (path, header) in [
            (dir.evaluations_csv(), EVALUATIONS_HEADER),
            (dir.importances_csv(), IMPORTANCES_HEADER),
        ] {
            write_atomic(&path, format!("{header}\n").as_bytes())?;
        }
        Ok(dir)
    }

    /// Opens an existing experiment folder.
    pub fn open(root: &Path) -> Result<Self> {
        let dir = ExperimentDir {
            root: root.to_path_buf(),
        };
        dir.info()?;
        Ok(dir)
    }

    /// Whether `root` is an experiment folder (and not a single run's).
    pub fn is_experiment(root: &Path) -> bool {
        root.join("experiment.json").is_file()
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `config.toml`: the base configuration (run `s` has root seed `base_seed + s`).
    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    /// The base configuration.
    pub fn config(&self) -> Result<ValidConfig> {
        read_config(&self.config_path())
    }

    /// `experiment.json`.
    pub fn info(&self) -> Result<ExperimentInfo> {
        read_json(&self.root.join("experiment.json"))
    }

    /// Rewrites `experiment.json`.
    pub fn write_info(&self, info: &ExperimentInfo) -> Result<()> {
        write_json(&self.root.join("experiment.json"), info)
    }

    /// Whether every seed is scored and the report written: there is nothing to resume.
    pub fn is_complete(&self) -> Result<bool> {
        let info = self.info()?;
        let all = (0..info.seeds).all(|s| info.scored.contains(&s));
        Ok(all && self.root.join(crate::run::REPORT_FILE).is_file())
    }

    /// `evaluations.csv`.
    pub fn evaluations_csv(&self) -> PathBuf {
        self.root.join("evaluations.csv")
    }

    /// `importances.csv`.
    pub fn importances_csv(&self) -> PathBuf {
        self.root.join("importances.csv")
    }

    /// `optimum.csv`: the best linear policy found on each test context (`context,j,theta…`).
    pub fn optimum_csv(&self) -> PathBuf {
        self.root.join("optimum.csv")
    }

    /// Writes `optimum.csv` (atomically).
    pub fn write_optimum(&self, optima: &[Optimum]) -> Result<()> {
        let p = optima.first().map_or(0, |o| o.theta.len());
        let mut header = vec!["context".to_string(), "j".to_string()];
        header.extend((0..p).map(|i| format!("theta{i}")));
        let mut rows = vec![header];
        for (k, o) in optima.iter().enumerate() {
            let mut r = vec![k.to_string(), o.j.to_string()];
            r.extend(o.theta.iter().map(f64::to_string));
            rows.push(r);
        }
        write_atomic(&self.optimum_csv(), &csv_bytes(&rows))
    }

    /// Appends one seed's rows to both raw CSVs (flushed before it returns).
    pub fn append(&self, scored: &SeedScores) -> Result<()> {
        let mut rows = Vec::new();
        for (split, curves) in [
            (Split::Validation, &scored.validation),
            (Split::Test, &scored.curves),
            (Split::Shift, &scored.shift),
        ] {
            for c in curves {
                evaluation_rows(&mut rows, scored.seed, split, c);
            }
        }
        append(&self.evaluations_csv(), &csv_bytes(&rows))?;
        let mut rows = Vec::new();
        for (model, features) in &scored.importances {
            for (name, v) in features {
                rows.push(vec![
                    scored.seed.to_string(),
                    model.clone(),
                    name.clone(),
                    v.to_string(),
                ]);
            }
        }
        append(&self.importances_csv(), &csv_bytes(&rows))
    }
}

impl ExperimentDir {
    /// Rewrites both raw CSVs with the complete rows of `seeds` only, the header kept: the
    /// rows of a seed whose append a crash interrupted go, a torn last line with them.
    pub fn keep_seeds(&self, seeds: &[usize]) -> Result<()> {
        for path in [self.evaluations_csv(), self.importances_csv()] {
            let text = std::fs::read_to_string(&path).map_err(Error::io(&path))?;
            let mut lines = text.split_inclusive('\n').filter(|l| l.ends_with('\n'));
            let mut kept: String = lines.next().unwrap_or_default().to_string();
            for line in lines {
                let seed = line.split(',').next().and_then(|f| f.parse::<usize>().ok());
                if seed.is_some_and(|s| seeds.contains(&s)) {
                    kept += line;
                }
            }
            write_atomic(&path, kept.as_bytes())?;
        }
        Ok(())
    }
}

/// The `evaluations.csv` rows of one curve.
fn evaluation_rows(rows: &mut Vec<Vec<String>>, seed: usize, split: Split, c: &Curve) {
    for (k, returns) in c.returns.iter().enumerate() {
        for (t, j) in returns.iter().enumerate() {
            let mut row = vec![
                seed.to_string(),
                split.name().to_string(),
                c.method.clone(),
                k.to_string(),
                t.to_string(),
                j.to_string(),
            ];
            match t {
                0 => row.extend(["", "0", "", ""].map(String::from)),
                t => {
                    let effect = c.effects[k][t - 1];
                    row.extend([
                        c.step_sizes[k][t - 1].to_string(),
                        c.extra_trajectories[k][t - 1].to_string(),
                        effect.kl.to_string(),
                        effect.step_norm.to_string(),
                    ]);
                }
            }
            rows.push(row);
        }
    }
}

/// `rows` as CSV (quoted where a field needs it).
pub fn csv_bytes(rows: &[Vec<String>]) -> Vec<u8> {
    let mut w = csv::WriterBuilder::new()
        .flexible(true)
        .from_writer(Vec::new());
    for r in rows {
        // Writing into memory cannot fail.
        let _ = w.write_record(r);
    }
    w.into_inner().unwrap_or_default()
}

fn append(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(Error::io(path))?;
    f.write_all(bytes).map_err(Error::io(path))?;
    f.sync_data().map_err(Error::io(path))
}

/// The thesis's method: the greedy rule of FQI fit on the run's tuples with the thesis's
/// meta state and target (its last iteration).
pub const FQI_THESIS: &str = "fqi-thesis";
/// The same tuples fit with the residual target ([`metastep_method::config::FqiTarget::Residual`]), last iteration.
pub const FQI_RESIDUAL: &str = "fqi-residual";
/// FQI on the run's whole meta state when it carries more than the thesis's: the
/// importance-sampling features (`meta.importance_steps`) or the progress features
/// (`meta.progress_features`), last iteration.
pub const FQI_IS: &str = "fqi-is";
/// The same tuples and features fit with the residual target.
pub const FQI_IS_RESIDUAL: &str = "fqi-is-residual";
/// What the names of the baselines at their libraries' defaults start with, in an
/// experiment of a shipped rule (`default:kl(0.01)`): apart from the grids the report
/// chooses from on validation.
pub const DEFAULT_PREFIX: &str = "default:";
/// The name of the lookahead oracle.
pub const ORACLE: &str = "oracle";
/// The name of the best schedule in hindsight (a ceiling row, test contexts only).
pub const HINDSIGHT: &str = "hindsight";

/// The name of FQI iteration `k` (1-based) of the model named `base` (`fqi-thesis`, …).
pub fn fqi_iteration(base: &str, k: usize) -> String {
    format!("{base}-it{k}")
}

/// One seed's scores: every method's curves on each split and the feature importances of
/// the models.
#[derive(Debug, Clone)]
pub struct SeedScores {
    /// The seed index.
    pub seed: usize,
    /// One curve per method on the test contexts, named as the report expects.
    pub curves: Vec<Curve>,
    /// The same methods on the validation contexts (the oracle left out: it is no choice).
    pub validation: Vec<Curve>,
    /// The same methods as on validation on the shifted contexts (none without `eval.shift`).
    pub shift: Vec<Curve>,
    /// (model, [(feature, importance)]) for the run's model and the meta-state ablations.
    pub importances: Vec<(String, Vec<(String, f64)>)>,
    /// What each phase of the scoring cost: `refits`, `scoring`, `hindsight`.
    pub phases: Vec<(&'static str, PhaseCost)>,
}

/// What one phase cost.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PhaseCost {
    /// Wall seconds.
    pub seconds: f64,
    /// CPU seconds of this process and of the job processes it started (user and system).
    pub cpu_seconds: f64,
    /// Environment steps made, in this process and in the jobs' samplers and evaluators.
    pub env_steps: u64,
}

impl PhaseCost {
    /// Adds `other` to this cost.
    pub fn add(&mut self, other: PhaseCost) {
        self.seconds += other.seconds;
        self.cpu_seconds += other.cpu_seconds;
        self.env_steps += other.env_steps;
    }

    /// CPU seconds per wall second and core: 1 when every core was busy throughout.
    pub fn utilisation(&self, cores: usize) -> f64 {
        self.cpu_seconds / (self.seconds * cores.max(1) as f64)
    }
}

/// An experiment's budget as `experiment.json` records it, summed over its seeds (and over
/// the launches of a resumed experiment).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// Environment steps in all.
    pub env_steps: u64,
    /// Each phase's cost, by name.
    pub phases: BTreeMap<String, PhaseCost>,
    /// The cores the experiment ran on.
    pub cores: usize,
    /// The environment's own speed on one core of this machine, in steps per second
    /// (uniformly random actions through the environment's interface, measured when the
    /// last seed was scored).
    pub env_steps_per_s: Option<f64>,
}

impl Budget {
    /// Adds `cost` to phase `phase`.
    pub fn add(&mut self, phase: &str, cost: PhaseCost) {
        self.env_steps += cost.env_steps;
        self.phases.entry(phase.to_string()).or_default().add(cost);
    }

    /// The floor of `env_steps`: each at the environment's own speed, on every core.
    pub fn floor_seconds(&self, env_steps: u64) -> Option<f64> {
        let speed = self.env_steps_per_s?;
        (speed > 0.0).then(|| env_steps as f64 / (speed * self.cores.max(1) as f64))
    }
}
