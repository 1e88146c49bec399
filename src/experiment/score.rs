//! Scoring one seed of an experiment: every method of a comparison on the same held-out
//! contexts and seeds, and the ablations of the learned rule, as curves that
//! [`super::ExperimentDir::append`] writes to the raw CSVs and from which
//! the experiment's report derives every table and plot.
//!
//! One seed of an experiment is one run of the process system (its tuples and final model)
//! plus, for the exploration ablation, a second run that sampled with the other
//! exploration. [`score_seed`] fits the ablation models on exactly the run's tuples (features
//! dropped, another γ̃, the level reward), evaluates every rule with the same streams
//! (common random numbers, J from an independent scoring batch), and the experiment folder
//! (`ExperimentDir`) appends the rows, a seed at a time, so that a crash loses at most the seed in progress.

use metastep_common::config::{Config, MetaReward, MetaStateKind};
use metastep_common::fqi::FqiModel;
use metastep_common::pipeline::{self, Curve};
use metastep_common::rng::{self, purpose, Rng};
use metastep_common::run::{read_json, read_model, read_tuple_log, RunDir, Summary};
use metastep_common::schedule::{
    self, Decreasing, Fixed, Greedy, Hoof, MetaStateRule, Oracle, StepChoice, StepSizeRule,
};
use metastep_common::tuple::Dataset;
use metastep_common::{Error, Result};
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
    /// The thesis index.
    pub seed: usize,
    /// One curve per method, named as the report expects.
    pub curves: Vec<Curve>,
    /// (model, [(feature, importance)]) for the run's model and the meta-state ablations.
    pub importances: Vec<(String, Vec<(String, f64)>)>,
}

/// What [`score_seed`] gets from the runs of one seed.
pub struct SeedInputs {
    /// The thesis index.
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
    let blob = read_model(&run.model_path(version))?;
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
    let last = model.iterations().len() - 1;
    names
        .iter()
        .cloned()
        .zip(model.feature_importances(last))
        .collect()
}

/// `(name, rule)` of every method, in report order.
type Rules = Vec<(String, Box<dyn StepSizeRule>)>;

/// `(model, [(feature, importance)])`, as [`SeedScores::importances`] holds them.
type Importances = Vec<(String, Vec<(String, f64)>)>;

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
    let model = Arc::new(model);
    let mut importances = vec![(
        FQI.to_string(),
        importances(&model, &config.feature_names()),
    )];
    let mut rules = method_rules(&config, &model);
    let ablations = Ablations {
        config: &config,
        data: &data,
    };
    if config.meta.meta_state == MetaStateKind::ThetaGradContext {
        ablations.meta_states(&mut rules, &mut importances)?;
    }
    rules.push(ablations.gamma()?);
    rules.push(ablations.reward()?);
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

/// The comparison: FQI's greedy rule of every iteration of `model`, every fixed α, α/t,
/// the lookahead oracle and the HOOF-style rule.
fn method_rules(config: &Config, model: &Arc<FqiModel>) -> Rules {
    let mut rules: Rules = Vec::new();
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
    let candidates = schedule::grid(config.meta.h_min, config.meta.h_max, config.eval.candidates);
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
    rules
}

/// The ablations of the learned rule that refit FQI on the main run's tuples.
struct Ablations<'a> {
    config: &'a Config,
    data: &'a Dataset,
}

impl Ablations<'_> {
    fn range(&self) -> (f64, f64) {
        (self.config.meta.h_min, self.config.meta.h_max)
    }

    /// The seed of ablation fit `tag`: apart from every model version's.
    fn fit_seed(&self, tag: u64) -> u64 {
        rng::derive_seed(self.config.seed, &[purpose::MODEL, u64::MAX - tag])
    }

    /// The meta states ⟨θ, ∇J⟩ and ⟨θ, c⟩: the same tuples, features dropped.
    fn meta_states(&self, rules: &mut Rules, importances: &mut Importances) -> Result<()> {
        let full_names = self.config.meta_state_names(self.config.meta.meta_state);
        for (tag, kind) in [MetaStateKind::ThetaGrad, MetaStateKind::ThetaContext]
            .into_iter()
            .enumerate()
        {
            let mut names = self.config.meta_state_names(kind);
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
                &self.data.select_features(&columns)?,
                &self.config.fqi,
                self.range(),
                self.fit_seed(tag as u64),
            )?);
            let name = format!("fqi[{}]", kind.name());
            names.push("h".into());
            importances.push((name.clone(), self::importances(&sub, &names)));
            rules.push((
                name,
                Box::new(Projected {
                    columns,
                    greedy: Greedy::last(sub),
                }),
            ));
        }
        Ok(())
    }

    /// The other meta discount γ̃ of {0.5, 0.9}.
    fn gamma(&self) -> Result<(String, Box<dyn StepSizeRule>)> {
        let mut fqi = self.config.fqi.clone();
        fqi.gamma = if (self.config.fqi.gamma - 0.9).abs() < 1e-12 {
            0.5
        } else {
            0.9
        };
        let model = FqiModel::fit(self.data, &fqi, self.range(), self.fit_seed(10))?;
        Ok((
            format!("fqi[gamma={}]", fqi.gamma),
            Box::new(Greedy::last(Arc::new(model))),
        ))
    }

    /// The other meta reward (gain ↔ level).
    fn reward(&self) -> Result<(String, Box<dyn StepSizeRule>)> {
        let mut fqi = self.config.fqi.clone();
        fqi.reward = match self.config.fqi.reward {
            MetaReward::Gain => MetaReward::Level,
            MetaReward::Level => MetaReward::Gain,
        };
        let model = FqiModel::fit(self.data, &fqi, self.range(), self.fit_seed(11))?;
        Ok((
            format!("fqi[reward={}]", fqi.reward.name()),
            Box::new(Greedy::last(Arc::new(model))),
        ))
    }
}
