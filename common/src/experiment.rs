//! Experiments: every method of a comparison on the same held-out contexts and seeds, and
//! the ablations of the learned rule, written as raw CSVs from which
//! [`crate::report::write_experiment_report`] derives every table and plot.
//!
//! One seed of an experiment is one run of the process system (its tuples and final model)
//! plus, for the exploration ablation, a second run that sampled with the other
//! exploration. [`score_seed`] fits the ablation models on exactly the run's tuples (features
//! dropped, another γ̃, the level reward), evaluates every rule with the same streams
//! (common random numbers, J from an independent scoring batch), and [`ExperimentDir`]
//! appends the rows, a seed at a time, so that a crash loses at most the seed in progress.

use crate::config::{Config, MetaReward, MetaStateKind};
use crate::fqi::FqiModel;
use crate::npg::Task;
use crate::pipeline::{self, Curve};
use crate::rng::{self, purpose, Rng};
use crate::run::{
    io_err, read_config, read_json, read_tuple_log, write_atomic, write_json, RunDir, Summary,
};
use crate::schedule::{
    self, Decreasing, Fixed, Greedy, Hoof, MetaStateRule, Oracle, StepChoice, StepSizeRule,
};
use crate::tuple::Dataset;
use crate::wire;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The name of the learned rule of the run's own model (its last FQI iteration).
pub const FQI: &str = "fqi";
/// The name of the lookahead oracle.
pub const ORACLE: &str = "oracle";
/// The name of the HOOF-style rule.
pub const HOOF: &str = "hoof";

/// The name of FQI iteration `k` (1-based) of the run's own model.
pub fn fqi_iteration(k: usize) -> String {
    format!("fqi-it{k}")
}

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

/// Header of `evaluations.csv`: one row per seed, method, held-out context and meta-step.
pub const EVALUATIONS_HEADER: &str = "seed,method,context,t,j,h,extra_trajectories";
/// Header of `importances.csv`.
pub const IMPORTANCES_HEADER: &str = "seed,model,feature,importance";

impl ExperimentDir {
    /// Makes `root` with its base configuration and a fresh `experiment.json`.
    pub fn create(root: &Path, config: &Config, info: &ExperimentInfo) -> Result<Self> {
        std::fs::create_dir_all(root).map_err(io_err(root))?;
        let dir = ExperimentDir {
            root: root.to_path_buf(),
        };
        let text =
            toml::to_string_pretty(config).map_err(|e| Error::config("config", e.to_string()))?;
        write_atomic(&dir.config_path(), text.as_bytes())?;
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
    pub fn config(&self) -> Result<Config> {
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

    /// `evaluations.csv`.
    pub fn evaluations_csv(&self) -> PathBuf {
        self.root.join("evaluations.csv")
    }

    /// `importances.csv`.
    pub fn importances_csv(&self) -> PathBuf {
        self.root.join("importances.csv")
    }

    /// Appends one seed's rows to both raw CSVs (flushed before it returns).
    pub fn append(&self, scored: &SeedScores) -> Result<()> {
        let mut rows = String::new();
        for c in &scored.curves {
            for (k, returns) in c.returns.iter().enumerate() {
                for (t, j) in returns.iter().enumerate() {
                    let (h, extra) = match t {
                        0 => (String::new(), 0),
                        t => (
                            c.step_sizes[k][t - 1].to_string(),
                            c.extra_trajectories[k][t - 1],
                        ),
                    };
                    rows += &format!("{},{},{k},{t},{j},{h},{extra}\n", scored.seed, c.method);
                }
            }
        }
        append(&self.evaluations_csv(), &rows)?;
        let mut rows = String::new();
        for (model, features) in &scored.importances {
            for (name, v) in features {
                rows += &format!("{},{model},{name},{v}\n", scored.seed);
            }
        }
        append(&self.importances_csv(), &rows)
    }
}

impl ExperimentDir {
    /// Rewrites both raw CSVs with the complete rows of `seeds` only, the header kept: the
    /// rows of a seed whose append a crash interrupted go, a torn last line with them.
    pub fn keep_seeds(&self, seeds: &[usize]) -> Result<()> {
        for path in [self.evaluations_csv(), self.importances_csv()] {
            let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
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

fn append(path: &Path, text: &str) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(io_err(path))?;
    f.write_all(text.as_bytes()).map_err(io_err(path))?;
    f.sync_data().map_err(io_err(path))
}

/// The greedy rule of a model fit on some features of the meta state only.
struct Projected {
    columns: Vec<usize>,
    greedy: Greedy,
}

impl MetaStateRule for Projected {
    fn name(&self) -> String {
        MetaStateRule::name(&self.greedy)
    }
    fn choose(&self, t: usize, x: &[f64], rng: &mut Rng) -> StepChoice {
        let x: Vec<f64> = self.columns.iter().map(|&c| x[c]).collect();
        self.greedy.choose(t, &x, rng)
    }
}

/// One seed's scores: every method's curves and the feature importances of the models.
#[derive(Debug, Clone)]
pub struct SeedScores {
    /// The seed index.
    pub seed: usize,
    /// One curve per method, named as the report expects.
    pub curves: Vec<Curve>,
    /// (model, [(feature, importance)]) for the run's model and the meta-state ablations.
    pub importances: Vec<(String, Vec<(String, f64)>)>,
}

/// What [`score_seed`] gets from the runs of one seed.
pub struct SeedInputs {
    /// The seed index.
    pub seed: usize,
    /// The configuration of the main run (its root seed included).
    pub config: Config,
    /// The main run's tuples, in canonical order.
    pub data: Dataset,
    /// The main run's final model.
    pub model: FqiModel,
    /// The final model of the run that sampled with the other exploration, with that
    /// exploration's name.
    pub explore: Option<(String, FqiModel)>,
}

/// The tuples (in canonical order) and the final model of a finished run.
pub fn load_run(run: &RunDir) -> Result<(Dataset, FqiModel)> {
    let summary: Summary = read_json(&run.summary_path())?;
    let version = summary.learner.model_versions;
    let path = run.model_path(version);
    let bytes = std::fs::read(&path).map_err(io_err(&path))?;
    let blob = wire::decode_model(&bytes).map_err(|e| Error::Parse {
        path: path.clone(),
        line: 0,
        message: e.to_string(),
    })?;
    let log = read_tuple_log(&run.tuple_log())?;
    let data = Dataset::from_tuples(&log.tuples)?.canonical();
    if blob.dataset_size != data.len() as u64 {
        return Err(Error::Shape(format!(
            "{}: the final model was fit on {} tuples, the log holds {}",
            run.root().display(),
            blob.dataset_size,
            data.len()
        )));
    }
    Ok((data, blob.model))
}

/// The feature importances of a model's last iteration (the mean over both ensembles),
/// named.
fn importances(model: &FqiModel, names: &[String]) -> Vec<(String, f64)> {
    let last = model.iterations().last().expect("a model has an iteration");
    let (a, b) = (last.q1.feature_importances(), last.q2.feature_importances());
    names
        .iter()
        .zip(a.iter().zip(&b))
        .map(|(n, (a, b))| (n.clone(), 0.5 * (a + b)))
        .collect()
}

/// Scores every method of the comparison and every ablation for one seed.
///
/// Methods: FQI's greedy rule for each iteration (the last is [`FQI`]), fixed α over
/// `eval.fixed_alphas`, α/t, the lookahead [`ORACLE`] and the [`HOOF`]-style rule over
/// `eval.candidates` step sizes. Ablations, all on the same tuples unless said: the meta
/// states ⟨θ, ∇J⟩ and ⟨θ, c⟩ (features dropped), the other γ̃ of {0.5, 0.9}, the other meta
/// reward, and the other exploration (its own run's model, at the same tuple budget).
pub fn score_seed(inputs: SeedInputs) -> Result<SeedScores> {
    let SeedInputs {
        seed,
        config,
        data,
        model,
        explore,
    } = inputs;
    let _span = tracing::info_span!("score_seed", seed, tuples = data.len()).entered();
    let range = (config.meta.h_min, config.meta.h_max);
    let fit_seed = |tag: u64| rng::derive_seed(config.seed, &[purpose::MODEL, u64::MAX - tag]);
    let model = Arc::new(model);
    let task = Task::new(&config);
    let (p, dc) = (task.policy.n_params(), task.env.context_space().dim());
    let full_names = config.meta.meta_state.feature_names(p, dc);
    let with_h = |mut names: Vec<String>| {
        names.push("h".into());
        names
    };
    let mut importances = vec![(
        FQI.to_string(),
        importances(&model, &with_h(full_names.clone())),
    )];

    // (name, rule) of every method, in report order.
    let mut rules: Vec<(String, Box<dyn StepSizeRule>)> = Vec::new();
    let k = model.iterations().len();
    for it in 0..k {
        let name = if it + 1 == k {
            FQI.to_string()
        } else {
            fqi_iteration(it + 1)
        };
        let greedy = Greedy {
            model: model.clone(),
            iteration: it,
            version: None,
        };
        rules.push((name, Box::new(greedy)));
    }
    for &a in &config.eval.fixed_alphas {
        let f = Fixed(a);
        rules.push((MetaStateRule::name(&f), Box::new(f)));
    }
    let d = Decreasing(config.eval.decreasing_alpha);
    rules.push((MetaStateRule::name(&d), Box::new(d)));
    let candidates = schedule::grid(range.0, range.1, config.eval.candidates);
    rules.push((
        ORACLE.into(),
        Box::new(Oracle {
            grid: candidates.clone(),
        }),
    ));
    rules.push((
        HOOF.into(),
        Box::new(Hoof {
            grid: candidates,
            kl_bound: config.eval.hoof_kl,
        }),
    ));

    // Meta-state ablations: the same tuples, features dropped.
    if config.meta.meta_state == MetaStateKind::ThetaGradContext {
        for (tag, kind) in [MetaStateKind::ThetaGrad, MetaStateKind::ThetaContext]
            .into_iter()
            .enumerate()
        {
            let names = kind.feature_names(p, dc);
            let columns: Vec<usize> = names
                .iter()
                .map(|n| {
                    full_names
                        .iter()
                        .position(|f| f == n)
                        .expect("a sub-layout")
                })
                .collect();
            let sub = Arc::new(FqiModel::fit(
                &data.select_features(&columns)?,
                &config.fqi,
                range,
                fit_seed(tag as u64),
            )?);
            let name = format!("fqi[{}]", kind.name());
            importances.push((name.clone(), self::importances(&sub, &with_h(names))));
            rules.push((
                name,
                Box::new(Projected {
                    columns,
                    greedy: Greedy::last(sub),
                }),
            ));
        }
    }
    // γ̃ ablation.
    let mut fqi = config.fqi.clone();
    fqi.gamma = if (config.fqi.gamma - 0.9).abs() < 1e-12 {
        0.5
    } else {
        0.9
    };
    let gamma_model = FqiModel::fit(&data, &fqi, range, fit_seed(10))?;
    rules.push((
        format!("fqi[gamma={}]", fqi.gamma),
        Box::new(Greedy::last(Arc::new(gamma_model))),
    ));
    // Meta-reward ablation.
    let mut fqi = config.fqi.clone();
    fqi.reward = match config.fqi.reward {
        MetaReward::Gain => MetaReward::Level,
        MetaReward::Level => MetaReward::Gain,
    };
    let reward_model = FqiModel::fit(&data, &fqi, range, fit_seed(11))?;
    rules.push((
        format!("fqi[reward={}]", fqi.reward.name()),
        Box::new(Greedy::last(Arc::new(reward_model))),
    ));
    // Exploration ablation: the other run's model.
    if let Some((explore, m)) = explore {
        rules.push((
            format!("fqi[explore={explore}]"),
            Box::new(Greedy::last(Arc::new(m))),
        ));
    }

    let refs: Vec<&dyn StepSizeRule> = rules.iter().map(|(_, r)| r.as_ref()).collect();
    let mut eval = pipeline::evaluate(&config, &refs);
    for (curve, (name, _)) in eval.curves.iter_mut().zip(&rules) {
        curve.method = name.clone();
    }
    Ok(SeedScores {
        seed,
        curves: eval.curves,
        importances,
    })
}
