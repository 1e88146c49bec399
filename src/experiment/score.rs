//! Scoring one seed of an experiment: every method of a comparison on the same held-out
//! contexts and seeds, and the ablations of the learned rule, as curves that
//! [`super::ExperimentDir::append`] writes to the raw CSVs and from which
//! the experiment's report derives every table and plot.
//!
//! One seed of an experiment is one run of the process system (its tuples) plus, for the
//! exploration ablation, a second run that sampled with the other exploration.
//! [`score_seed`] fits every FQI variant on exactly the run's tuples (the thesis's target and
//! the residual one, features dropped, another γ̃, the level reward), evaluates every rule
//! with the same streams on the validation and the test contexts (common random numbers, J
//! from an independent scoring batch), and the experiment folder (`ExperimentDir`) appends
//! the rows, a seed at a time, so that a crash loses at most the seed in progress.

use super::Meter;
use metastep_common::experiment::DEFAULT_PREFIX;
use metastep_common::experiment::{
    fqi_iteration, SeedScores, FQI_IS, FQI_IS_RESIDUAL, FQI_RESIDUAL, FQI_THESIS, HINDSIGHT, ORACLE,
};
use metastep_common::pretrained::{variant, Shipped, METHOD};
use metastep_common::run::{read_json, read_tuple_log, RunDir, Summary};
use metastep_common::Result;
use metastep_method::config::{Config, FqiTarget, MetaReward, MetaStateKind, ValidConfig};
use metastep_method::fqi::FqiModel;
use metastep_method::hindsight;
use metastep_method::pipeline::{self, Curve, Split};
use metastep_method::rng::{self, purpose, Rng};
use metastep_method::schedule::{self, Greedy, MetaStateRule, Oracle, StepChoice, StepSizeRule};
use metastep_method::suite::leave_one_out::{self, CAUTION};
use metastep_method::tuple::Dataset;
use std::sync::Arc;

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
    fn deterministic(&self) -> bool {
        MetaStateRule::deterministic(&self.greedy)
    }
    fn chooses_meta_action(&self) -> bool {
        true
    }
}

/// What [`score_seed`] gets from the runs of one seed.
pub struct SeedInputs {
    /// The seed index.
    pub seed: usize,
    /// The configuration of the main run (its root seed included).
    pub config: ValidConfig,
    /// The main run's tuples, in canonical order.
    pub data: Dataset,
    /// The run that sampled with the other exploration.
    pub explore: Option<ExploreRun>,
}

/// The run of a seed that sampled with the other exploration, at the same tuple budget.
pub struct ExploreRun {
    /// The exploration's name, e.g. `epsilon-greedy:0.3`.
    pub name: String,
    /// Its tuples, in canonical order.
    pub data: Dataset,
    /// Its final model (what its samplers' model became).
    pub model: FqiModel,
}

/// What an experiment takes from a finished run.
pub struct LoadedRun {
    /// The tuples, in canonical order.
    pub data: Dataset,
    /// The final model and its version; `None` for a run that fit none (`run.fit_models`).
    pub model: Option<(FqiModel, u64)>,
}

/// The tuples (in canonical order) and the final model, if any, of a finished run.
pub fn load_run(run: &RunDir) -> Result<LoadedRun> {
    let summary: Summary = read_json(&run.summary_path())?;
    let log = read_tuple_log(&run.tuple_log())?;
    let data = Dataset::from_tuples(&log.tuples)?.canonical();
    let version = summary.learner.model_versions;
    if version == 0 {
        return Ok(LoadedRun { data, model: None });
    }
    let blob = run.load_model(version)?;
    if blob.dataset_size != data.len() as u64 {
        return Err(metastep_method::Error::Shape(format!(
            "{}: the final model was fit on {} tuples, the log holds {}",
            run.root().display(),
            blob.dataset_size,
            data.len()
        ))
        .into());
    }
    Ok(LoadedRun {
        data,
        model: Some((blob.model, version)),
    })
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

/// Scores every method of the comparison and every ablation for one seed, on the test
/// contexts and (but the oracle) on the validation contexts.
///
/// Methods: FQI's greedy rule for each iteration of the thesis's method fit on the run's
/// tuples (the last is [`FQI_THESIS`]) and of the residual-target fit ([`FQI_RESIDUAL`]), with
/// and without the importance-sampling features where the run's meta state has them,
/// fixed α over `eval.fixed_alphas`, α/t, the trust-region step over
/// `eval.trust_region_deltas`, the HOOF-style rule over its bounds, and the lookahead
/// [`ORACLE`], the last two over `eval.candidates` step sizes. Ablations, all on the same
/// tuples unless said: the meta states ⟨θ, ∇J⟩ and ⟨θ, c⟩ (features dropped), the other γ̃
/// of {0.5, 0.9}, the other meta reward, and the other exploration (its own run's model, at
/// the same tuple budget).
pub fn score_seed(inputs: SeedInputs) -> Result<SeedScores> {
    let SeedInputs {
        seed,
        config,
        data,
        explore,
    } = inputs;
    let _span = tracing::info_span!("score_seed", seed, tuples = data.len()).entered();
    let meter = Meter::start();
    let ablations = Ablations {
        config: &config,
        data: &data,
    };
    let (rules, importances) = ablations.rules(explore)?;
    let refits = meter.stop(0);
    let mut scores = score_rules(seed, &config, &rules)?;
    scores.importances = importances;
    scores.phases.insert(0, ("refits", refits));
    Ok(scores)
}

/// `rules` on the validation and shift contexts (but the oracle: it is no choice) and on
/// the test contexts, with the best schedule in hindsight where configured; the phases
/// `scoring` and `hindsight`, and no importances.
fn score_rules(seed: usize, config: &ValidConfig, rules: &Rules) -> Result<SeedScores> {
    let meter = Meter::start();
    let validation = evaluate(config, Split::Validation, rules, |name| name != ORACLE);
    let shift = evaluate(config, Split::Shift, rules, |name| name != ORACLE);
    let mut curves = evaluate(config, Split::Test, rules, |_| true);
    let mut phases = vec![("scoring", meter.stop(0))];
    if config.eval.hindsight.is_some() {
        let meter = Meter::start();
        curves.extend(hindsight_curve(config)?);
        phases.push(("hindsight", meter.stop(0)));
    }
    Ok(SeedScores {
        seed,
        curves,
        validation,
        shift,
        importances: Vec::new(),
        phases,
    })
}

/// Scores a seed of an experiment of the shipped rule `rule` (`--rule pretrained`): the
/// rule as [`METHOD`], the same model at every other caution κ of [`CAUTION`]
/// ([`variant`]: the report chooses among them on validation, as it chooses a meta-trained
/// rule's variant), every baseline over the configuration's grids and the oracle (the
/// report chooses each family's member on validation, as it does for an experiment that
/// meta-trains), and the baselines at the defaults their libraries ship
/// ([`leave_one_out::defaults`], each named `default:` and its rule), on the validation,
/// shift and test contexts. Nothing is meta-trained: the rule's cost is its card's.
pub fn score_pretrained(seed: usize, config: &ValidConfig, rule: &Shipped) -> Result<SeedScores> {
    let _span = tracing::info_span!("score_pretrained", seed, rule = rule.name).entered();
    let mut rules: Rules = vec![(METHOD.to_string(), rule.rule())];
    for &kappa in CAUTION.iter().filter(|&&k| k != rule.card.kappa) {
        rules.push((variant(kappa), rule.rule_with(kappa)));
    }
    rules.extend(baseline_rules(config));
    rules.extend(
        leave_one_out::defaults(config)
            .into_iter()
            .map(|d| (format!("{DEFAULT_PREFIX}{}", d.rule.name()), d.rule)),
    );
    score_rules(seed, config, &rules)
}

/// Every rule of `rules` that `keep` names, on the held-out contexts of `split` (none when
/// the configuration has no such contexts).
fn evaluate(
    config: &ValidConfig,
    split: Split,
    rules: &Rules,
    keep: fn(&str) -> bool,
) -> Vec<Curve> {
    let chosen: Vec<&(String, Box<dyn StepSizeRule>)> =
        rules.iter().filter(|(name, _)| keep(name)).collect();
    if split.contexts(config) == 0 || chosen.is_empty() {
        return Vec::new();
    }
    let refs: Vec<&dyn StepSizeRule> = chosen.iter().map(|(_, r)| r.as_ref()).collect();
    let mut eval = pipeline::evaluate_in(config, split, &refs);
    for (curve, (name, _)) in eval.curves.iter_mut().zip(&chosen) {
        curve.method = name.clone();
    }
    eval.curves
}

/// The best schedule in hindsight on every test context, as a curve (when configured).
fn hindsight_curve(config: &ValidConfig) -> Result<Option<Curve>> {
    let Some(found) = hindsight::on_held_out(config, Split::Test) else {
        return Ok(None);
    };
    let found = found?;
    // The search's whole cost, beyond what one meta-episode's own batches draw.
    let own = (config.eval.meta_horizon * config.npg.batch_size) as u64;
    Ok(Some(Curve {
        method: HINDSIGHT.into(),
        returns: found.iter().map(|f| f.scores.clone()).collect(),
        step_sizes: found.iter().map(|f| f.step_sizes.clone()).collect(),
        effects: found.iter().map(|f| f.effects.clone()).collect(),
        extra_trajectories: found
            .iter()
            .map(|f| vec![f.trajectories.saturating_sub(own); f.step_sizes.len()])
            .collect(),
        failed: 0,
    }))
}

/// The greedy rule of every iteration of `model`, named after `base` (the last is `base`);
/// a model fit on `columns` of the meta state sees only those.
fn iteration_rules(base: &str, model: &Arc<FqiModel>, columns: Option<Vec<usize>>) -> Rules {
    let k = model.iterations().len();
    (0..k)
        .map(|it| {
            let name = if it + 1 == k {
                base.to_string()
            } else {
                fqi_iteration(base, it + 1)
            };
            let greedy = Greedy {
                model: model.clone(),
                iteration: it,
                version: None,
            };
            let rule: Box<dyn StepSizeRule> = match &columns {
                Some(columns) => Box::new(Projected {
                    columns: columns.clone(),
                    greedy,
                }),
                None => Box::new(greedy),
            };
            (name, rule)
        })
        .collect()
}

/// The baselines ([`schedule::baselines`]) and the lookahead oracle, the ceiling of
/// one-step choice within the learned rule's range.
fn baseline_rules(config: &Config) -> Rules {
    let mut rules: Rules = schedule::baselines(config)
        .into_iter()
        .map(|rule| (rule.name(), rule))
        .collect();
    let grid = schedule::grid(config.meta.h_min, config.meta.h_max, config.eval.candidates);
    rules.push((ORACLE.into(), Box::new(Oracle { grid })));
    rules
}

/// The ablations of the learned rule that refit FQI on the main run's tuples.
struct Ablations<'a> {
    config: &'a Config,
    data: &'a Dataset,
}

impl Ablations<'_> {
    /// Every rule of the comparison, in report order: the learned rule's variants, the
    /// baselines, then the ablations, with the models' importances.
    ///
    /// The fits run side by side: each has its own seed and only reads the tuples, so each
    /// model is the same bits whichever runs first, and a fit alone leaves a core idle in
    /// its serial parts (the target states, each iteration's set-up) and at the tail of its
    /// trees, which another fit's trees then fill.
    fn rules(&self, explore: Option<ExploreRun>) -> Result<(Rules, Importances)> {
        let sub_states = self.config.meta.meta_state == MetaStateKind::ThetaGradContext;
        let ((learned, sub), (gamma, (reward, other))) = rayon::join(
            || {
                rayon::join(
                    || self.learned_rules(),
                    || sub_states.then(|| self.meta_states()).transpose(),
                )
            },
            || {
                rayon::join(
                    || self.gamma(),
                    || {
                        rayon::join(
                            || self.reward(),
                            || explore.map(|run| self.exploration(run)).transpose(),
                        )
                    },
                )
            },
        );
        let (mut rules, mut importances) = learned?;
        rules.extend(baseline_rules(self.config));
        if let Some((sub_rules, sub_importances)) = sub? {
            rules.extend(sub_rules);
            importances.extend(sub_importances);
        }
        rules.push(gamma?);
        rules.push(reward?);
        rules.extend(other?.into_iter().flatten());
        Ok((rules, importances))
    }

    /// The learned rule's variants, every iteration: the thesis's meta state and target
    /// (`fqi-thesis`, always the thesis's method: fit on exactly the thesis's meta state),
    /// the residual target; and, where the run's meta state also carries the
    /// importance-sampling features, both again with them. With their models' importances.
    fn learned_rules(&self) -> Result<(Rules, Importances)> {
        let (mut rules, mut importances): (Rules, Importances) = (Vec::new(), Vec::new());
        let thesis_columns = self.thesis_columns();
        let mut names = self.config.meta_state_names(self.config.meta.meta_state);
        names.push("h".into());
        // Both pairs side by side, as the fits of [`Ablations::rules`].
        let targets = [FqiTarget::Thesis, FqiTarget::Residual];
        let (models, with_features) = rayon::join(
            || self.fit_targets(&targets, thesis_columns.as_deref()),
            || {
                let all = thesis_columns.is_some();
                all.then(|| self.fit_targets(&targets, None)).transpose()
            },
        );
        for (name, model) in [FQI_THESIS, FQI_RESIDUAL].into_iter().zip(models?) {
            let model = Arc::new(model);
            importances.push((name.to_string(), self::importances(&model, &names)));
            rules.extend(iteration_rules(name, &model, thesis_columns.clone()));
        }
        if let Some(models) = with_features? {
            let names = self.config.feature_names();
            for (name, model) in [FQI_IS, FQI_IS_RESIDUAL].into_iter().zip(models) {
                let model = Arc::new(model);
                importances.push((name.to_string(), self::importances(&model, &names)));
                rules.extend(iteration_rules(name, &model, None));
            }
        }
        Ok((rules, importances))
    }

    /// The exploration ablation: the other run's own model, and its tuples refit with the
    /// residual target (on the run's whole meta state, features included); with
    /// `eval.fit_both_runs`, the same fit on both runs' tuples too.
    fn exploration(&self, run: ExploreRun) -> Result<Rules> {
        let other = Ablations {
            config: self.config,
            data: &run.data,
        };
        let base = if self.thesis_columns().is_some() {
            FQI_IS_RESIDUAL
        } else {
            FQI_RESIDUAL
        };
        let refit = Arc::new(other.fit(FqiTarget::Residual)?);
        let mut rules: Rules = vec![
            (
                format!("fqi[explore={}]", run.name),
                Box::new(Greedy::last(Arc::new(run.model))),
            ),
            (
                format!("{base}[explore={}]", run.name),
                Box::new(Greedy::last(refit)),
            ),
        ];
        if self.config.eval.fit_both_runs {
            let both = self.data.concat(&run.data)?;
            let union = Ablations {
                config: self.config,
                data: &both,
            };
            let model = Arc::new(union.fit(FqiTarget::Residual)?);
            rules.push((format!("{base}[data=both]"), Box::new(Greedy::last(model))));
        }
        Ok(rules)
    }

    /// The same tuples fit with `target`, with the seed every variant shares (see
    /// [`Ablations::fit_targets`]).
    fn fit(&self, target: FqiTarget) -> Result<FqiModel> {
        let mut models = self.fit_targets(&[target], None)?;
        Ok(models.remove(0))
    }

    /// The same tuples (on `columns` of the meta state, or all) fit with each of `targets`,
    /// every variant with one seed: the same trees at iteration 1 where the columns are the
    /// same, so that variants differ only by what they change (and that iteration is fit
    /// once for them all). The seed is not the run's final model's, which (without rounds)
    /// depends on how many refits the run's timing allowed: the scores of a seed depend on
    /// its tuples alone.
    fn fit_targets(
        &self,
        targets: &[FqiTarget],
        columns: Option<&[usize]>,
    ) -> Result<Vec<FqiModel>> {
        let projected;
        let data = match columns {
            Some(c) => {
                projected = self.data.select_features(c)?;
                &projected
            }
            None => self.data,
        };
        let (fqi, range, seed) = (&self.config.fqi, self.range(), self.fit_seed(12));
        Ok(FqiModel::fit_targets(data, fqi, targets, range, seed)?)
    }

    /// The columns of the thesis's meta state within the run's, when the run's carries
    /// more (the importance-sampling or progress features); `None` when they are the same.
    fn thesis_columns(&self) -> Option<Vec<usize>> {
        let n = self
            .config
            .meta_state_names(self.config.meta.meta_state)
            .len();
        (n < self.config.meta_state_dim()).then(|| (0..n).collect())
    }

    fn range(&self) -> (f64, f64) {
        self.config.meta.action_range()
    }

    /// The seed of ablation fit `tag`: apart from every model version's.
    fn fit_seed(&self, tag: u64) -> u64 {
        rng::derive_seed(self.config.seed, &[purpose::MODEL, u64::MAX - tag])
    }

    /// The meta states ⟨θ, ∇J⟩ and ⟨θ, c⟩: the same tuples, features dropped.
    fn meta_states(&self) -> Result<(Rules, Importances)> {
        let (mut rules, mut importances): (Rules, Importances) = (Vec::new(), Vec::new());
        let full_names = self.config.meta_state_features();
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
        Ok((rules, importances))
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

#[cfg(test)]
mod tests {
    use super::*;
    use metastep_method::env::EnvKind;

    /// A seed small enough to score in a test: Navigation2D, its uniform run's tuples and an
    /// exploration run of other tuples with a model of its own.
    fn small_seed() -> SeedInputs {
        let mut config = Config::for_env(EnvKind::Nav2d);
        config.data.meta_episodes = 12;
        config.data.meta_horizon = 4;
        config.npg.batch_size = 6;
        config.fqi.iterations = 2;
        config.fqi.trees.n_trees = 8;
        config.eval.contexts = 3;
        config.eval.validation_contexts = 2;
        config.eval.meta_horizon = 3;
        config.eval.fit_both_runs = true;
        let episodes = 0..config.data.meta_episodes as u64;
        let config = config.check().unwrap();
        let tuples = |sampler| pipeline::generate(&config, sampler, episodes.clone()).tuples;
        let data = Dataset::from_tuples(&tuples(0)).unwrap().canonical();
        let other = Dataset::from_tuples(&tuples(1)).unwrap().canonical();
        let model = FqiModel::fit(&other, &config.fqi, config.meta.action_range(), 7).unwrap();
        SeedInputs {
            seed: 0,
            config,
            data,
            explore: Some(ExploreRun {
                name: "other".into(),
                data: other,
                model,
            }),
        }
    }

    /// Every curve, choice and importance of a seed, with every number as its bits (the
    /// shortest decimal that reads back as the same double).
    fn fingerprint(scores: &SeedScores) -> String {
        format!(
            "{:?}\n{:?}\n{:?}\n{:?}",
            scores.curves, scores.validation, scores.shift, scores.importances
        )
    }

    #[test]
    fn the_fits_side_by_side_score_as_the_fits_one_after_another() {
        let on = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| score_seed(small_seed()).unwrap())
        };
        // One thread runs each join's two sides in turn: the fits one after another.
        let (alone, side_by_side) = (on(1), on(3));
        let methods: Vec<&str> = side_by_side
            .curves
            .iter()
            .map(|c| c.method.as_str())
            .collect();
        assert!(methods.contains(&"fqi-residual[data=both]"), "{methods:?}");
        assert!(methods.contains(&"fqi[gamma=0.5]"), "{methods:?}");
        assert!(!side_by_side.validation.is_empty());
        assert_eq!(fingerprint(&alone), fingerprint(&side_by_side));
    }
}
