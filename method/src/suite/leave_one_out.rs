//! Leave one family out: meta-train the task-free rule on every family of the suite but
//! one, then score it on the held-out family's test contexts against every baseline family
//! at its library default and tuned on that family's validation contexts.
//!
//! One seed runs each family's meta-training once (uniform exploration, its own
//! configuration) and pools the tuples of all but the held-out family for each fold, so
//! that a fold's model has seen nothing of the family it is scored on. Every rule of a fold
//! is scored on the same test contexts under common random numbers; the tuned baselines
//! are chosen on validation contexts that the test never reuses, and the environment steps
//! that choice spent are the tuned rows' cost.
//!
//! The learned rule has one setting of its own, its caution κ ([`Cautious`]): each fold's κ
//! is the one that did best on the *other* families' validation contexts (each scored by
//! a model that had not seen that family), so that neither the held-out family's test nor
//! its validation contexts choose it; those scores' environment steps are added to the
//! learned row's cost.

use super::Family;
use crate::config::ValidConfig;
use crate::fqi::FqiModel;
use crate::npg::env_steps;
use crate::pipeline::{self, Split};
use crate::schedule::{
    grid, Cautious, Decreasing, Fixed, Greedy, Hoof, KlAdaptive, LineSearch, StepSizeRule,
    TrustRegion, KL_ADAPTIVE_FACTOR,
};
use crate::tuple::{Dataset, MetaTuple};
use crate::Result;
use std::sync::Arc;

/// How a row of a fold came to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// The task-free rule meta-trained on the other families.
    Learned,
    /// A baseline at the default its library ships.
    Default,
    /// A baseline family's best member on the held-out family's validation contexts.
    Tuned,
    /// The learned rule at a setting validation did not choose (the greedy rule, κ = 0),
    /// scored beside it to show what the choice did.
    Lever,
}

impl Origin {
    /// `learned`, `default` or `tuned`.
    pub fn name(self) -> &'static str {
        match self {
            Origin::Learned => "learned",
            Origin::Default => "default",
            Origin::Tuned => "tuned",
            Origin::Lever => "lever",
        }
    }
}

/// A baseline rule with the family it belongs to.
pub struct Candidate {
    /// The baseline family: `fixed`, `decreasing`, `trust region`, `line search`,
    /// `kl-adaptive` or `hoof`.
    pub family: &'static str,
    /// The rule.
    pub rule: Box<dyn StepSizeRule>,
}

fn candidate(family: &'static str, rule: impl StepSizeRule + 'static) -> Candidate {
    Candidate {
        family,
        rule: Box::new(rule),
    }
}

/// The baselines at the defaults their libraries ship: the trust region's and TRPO line
/// search's δ = 0.01, the KL-adaptive target 0.008 (rl_games), HOOF's bound 0.5 and the
/// fixed steps h_max and h_max / 4 a user who set h_max would try first.
pub fn defaults(c: &ValidConfig) -> Vec<Candidate> {
    let (h_min, h_max) = (c.meta.h_min, c.meta.h_max);
    let hoof_grid = grid(h_min, h_max, c.eval.candidates);
    vec![
        candidate(
            "trust region",
            TrustRegion {
                delta: 0.01,
                h_min,
                h_max,
            },
        ),
        candidate("line search", LineSearch::trpo(0.01, h_max)),
        candidate(
            "kl-adaptive",
            KlAdaptive {
                target: 0.008,
                factor: KL_ADAPTIVE_FACTOR,
                h_min,
                h_max,
            },
        ),
        candidate(
            "hoof",
            Hoof {
                grid: hoof_grid,
                kl_bound: 0.5,
            },
        ),
        candidate("fixed", Fixed(h_max)),
        candidate("fixed", Fixed(h_max / 4.0)),
    ]
}

/// The KL bounds tuning chooses the trust region's, the line search's and the KL-adaptive
/// step's from: four decades.
pub const KL_GRID: [f64; 8] = [1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0];

/// HOOF's KL bounds tuning chooses from.
pub const HOOF_GRID: [f64; 6] = [0.01, 0.1, 0.5, 1.0, 10.0, 100.0];

/// The grids tuning chooses from, the same on every family relative to its h_max: fixed α
/// and α/t over a factor of 32 below h_max, the KL bounds of the trust region, the line
/// search and the KL-adaptive step over four decades, HOOF's bound over four.
pub fn tuning_grid(c: &ValidConfig) -> Vec<Candidate> {
    let (h_min, h_max) = (c.meta.h_min, c.meta.h_max);
    let kl = KL_GRID;
    let mut out = Vec::new();
    for share in [
        1.0 / 32.0,
        1.0 / 16.0,
        1.0 / 8.0,
        1.0 / 4.0,
        1.0 / 2.0,
        3.0 / 4.0,
        1.0,
    ] {
        out.push(candidate("fixed", Fixed(h_max * share)));
    }
    for share in [1.0 / 4.0, 1.0 / 2.0, 1.0] {
        out.push(candidate("decreasing", Decreasing(h_max * share)));
    }
    for delta in kl {
        out.push(candidate(
            "trust region",
            TrustRegion {
                delta,
                h_min,
                h_max,
            },
        ));
        out.push(candidate("line search", LineSearch::trpo(delta, h_max)));
        let adaptive = KlAdaptive {
            target: delta,
            factor: KL_ADAPTIVE_FACTOR,
            h_min,
            h_max,
        };
        out.push(candidate("kl-adaptive", adaptive));
    }
    let hoof_grid = grid(h_min, h_max, c.eval.candidates);
    for kl_bound in HOOF_GRID {
        out.push(candidate(
            "hoof",
            Hoof {
                grid: hoof_grid.clone(),
                kl_bound,
            },
        ));
    }
    out
}

/// One scored row of a fold.
#[derive(Debug, Clone)]
pub struct Row {
    /// The rule's name (`fixed(2)`, `kl(0.01)`, …; `task-free learned` for ours).
    pub rule: String,
    /// The baseline family (`learned` for ours).
    pub family: &'static str,
    /// Learned, at its default, or tuned.
    pub origin: Origin,
    /// Mean J over meta-steps 1..T on each test context.
    pub per_context: Vec<f64>,
    /// Environment steps spent before the row was scored: meta-training and the choice of
    /// κ for the learned rule, scoring the grid on validation for a tuned one (shared by a
    /// fold's tuned rows), none for a default.
    pub cost: u64,
}

/// A held-out family's rows: the learned rule's, the greedy rule's (κ = 0, a lever), the
/// defaults' in [`defaults`]' order, then the tuned baseline families' in [`tuning_grid`]'s
/// order.
#[derive(Debug, Clone)]
pub struct Fold {
    /// The held-out family.
    pub held_out: &'static str,
    /// The rows.
    pub rows: Vec<Row>,
    /// The row of the tuned rule best on validation over the whole grid: the rule a user
    /// who tunes every baseline would deploy.
    pub best_tuned: usize,
    /// The learned rule's caution κ, chosen on the other families' validation contexts.
    pub kappa: f64,
    /// J of the initial policy on each test context (meta-step 0, the same for every rule).
    pub start: Vec<f64>,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// What tuning on a family's validation contexts chose.
struct Tuning {
    /// Each baseline family's best member of the grid, in the order the families first
    /// appear in it (the same on every seed).
    chosen: Vec<Candidate>,
    /// The index in `chosen` of the best of all.
    best: usize,
    /// The best rule's mean J on validation, and the initial policy's.
    best_j: f64,
    start_j: f64,
    /// The environment steps the choice spent.
    cost: u64,
}

/// Each baseline family's best member of `grid` on `c`'s validation contexts.
fn tune(c: &ValidConfig, grid: Vec<Candidate>) -> Tuning {
    let before = env_steps();
    let rules: Vec<&dyn StepSizeRule> = grid.iter().map(|g| g.rule.as_ref()).collect();
    let eval = pipeline::evaluate_in(c, Split::Validation, &rules);
    let cost = env_steps() - before;
    let scores: Vec<f64> = eval.curves.iter().map(|c| mean(&c.scores())).collect();
    let mut best: Vec<(usize, f64)> = Vec::new();
    for (i, g) in grid.iter().enumerate() {
        match best.iter_mut().find(|(j, _)| grid[*j].family == g.family) {
            Some(b) if scores[i] > b.1 => *b = (i, scores[i]),
            Some(_) => {}
            None => best.push((i, scores[i])),
        }
    }
    let overall = (0..best.len())
        .max_by(|&a, &b| best[a].1.total_cmp(&best[b].1))
        .unwrap_or(0);
    let start_j = mean(
        &eval.curves[0]
            .returns
            .iter()
            .map(|r| r[0])
            .collect::<Vec<_>>(),
    );
    let mut grid: Vec<Option<Candidate>> = grid.into_iter().map(Some).collect();
    Tuning {
        chosen: best.iter().filter_map(|b| grid[b.0].take()).collect(),
        best: overall,
        best_j: best[overall].1,
        start_j,
        cost,
    }
}

/// The tuples of one family's meta-training and the environment steps they cost.
pub struct Training {
    /// The family.
    pub family: Family,
    /// Its meta-tuples.
    pub tuples: Vec<MetaTuple>,
    /// The environment steps of their meta-episodes.
    pub steps: u64,
}

/// Meta-trains on `family` for `episodes` meta-episodes of seed `seed` (uniform
/// exploration of the log-KL action); the tuples carry the family's index `tag` as their
/// sampler, so that a pooled dataset keeps each tuple's family.
pub fn train(family: &Family, tag: u32, episodes: usize, seed: u64) -> Result<Training> {
    let c = family.config(episodes, seed)?;
    let before = env_steps();
    let tuples = pipeline::generate(&c, tag, 0..episodes as u64).tuples;
    Ok(Training {
        family: family.clone(),
        tuples,
        steps: env_steps() - before,
    })
}

/// The values of κ the learned rule may take ([`Cautious`]); 0 is the greedy rule.
pub const CAUTION: [f64; 4] = [0.0, 0.5, 1.0, 2.0];

/// The learned rule of `model` with caution κ: the exact greedy rule for κ = 0.
pub fn learned(model: &Arc<FqiModel>, kappa: f64) -> Box<dyn StepSizeRule> {
    if kappa == 0.0 {
        Box::new(Greedy::last(Arc::clone(model)))
    } else {
        Box::new(Cautious::new(Arc::clone(model), kappa))
    }
}

/// A fold before its test: the model fitted without the held-out family, the baselines
/// tuned on the held-out family's validation contexts, and how each κ of [`CAUTION`] did
/// there (which the other folds' choice of κ reads, never this fold's own).
pub struct Prepared {
    family: Family,
    config: ValidConfig,
    model: Arc<FqiModel>,
    tuning: Tuning,
    meta_training: u64,
    /// Per κ: the lead over the best tuned rule on validation, in shares of that rule's
    /// progress from the initial policy.
    caution: Vec<f64>,
    /// The environment steps scoring the κs on validation spent.
    caution_cost: u64,
}

impl Prepared {
    /// The environment steps tuning the baselines on the held-out family's validation
    /// contexts spent (the yardstick of the κ scores).
    pub fn tuning_cost(&self) -> u64 {
        self.tuning.cost
    }

    /// Per κ of [`CAUTION`]: the lead over the best tuned rule on the held-out family's
    /// validation contexts, in shares of that rule's progress from the initial policy.
    pub fn caution(&self) -> &[f64] {
        &self.caution
    }
}

/// Fits the model on every family of `trained` but `held_out`, tunes the baselines on the
/// held-out family's validation contexts and scores each κ there.
pub fn prepare(trained: &[Training], held_out: &Family, seed: u64) -> Result<Prepared> {
    let _span = tracing::info_span!("prepare", held_out = held_out.name).entered();
    let config = held_out.config(1, seed)?;
    let others: Vec<&Training> = trained.iter().filter(|t| t.family != *held_out).collect();
    let data = Dataset::from_tuples(others.iter().flat_map(|t| &t.tuples))?;
    let model = Arc::new(FqiModel::fit(
        &data,
        &config.fqi,
        config.meta.action_range(),
        seed,
    )?);
    let tuning = tune(&config, tuning_grid(&config));
    let before = env_steps();
    let variants: Vec<Box<dyn StepSizeRule>> =
        CAUTION.iter().map(|&k| learned(&model, k)).collect();
    let rules: Vec<&dyn StepSizeRule> = variants.iter().map(|v| v.as_ref()).collect();
    let eval = pipeline::evaluate_in(&config, Split::Validation, &rules);
    let progress = (tuning.best_j - tuning.start_j).abs().max(1e-12);
    let caution = eval
        .curves
        .iter()
        .map(|c| (mean(&c.scores()) - tuning.best_j) / progress)
        .collect();
    Ok(Prepared {
        family: held_out.clone(),
        config,
        model,
        tuning,
        meta_training: others.iter().map(|t| t.steps).sum(),
        caution,
        caution_cost: env_steps() - before,
    })
}

/// The κ for the fold of `held_out`: the one with the best mean validation lead over the
/// other folds (the smaller on a tie), and the environment steps those scores cost.
pub fn choose_caution(prepared: &[Prepared], held_out: &Family) -> (f64, u64) {
    let others: Vec<&Prepared> = prepared.iter().filter(|p| p.family != *held_out).collect();
    best_caution(&others)
}

/// The κ of [`CAUTION`] with the best mean validation lead over `folds` (the smaller on a
/// tie), and the environment steps those scores cost.
pub fn best_caution(folds: &[&Prepared]) -> (f64, u64) {
    let score = |k: usize| mean(&folds.iter().map(|p| p.caution[k]).collect::<Vec<_>>());
    let mut best = 0;
    for k in 1..CAUTION.len() {
        if score(k) > score(best) {
            best = k;
        }
    }
    (CAUTION[best], folds.iter().map(|p| p.caution_cost).sum())
}

/// The test of a prepared fold: the learned rule with caution `kappa` (whose choice cost
/// `choice_cost` environment steps), every default and every tuned baseline on the
/// held-out family's test contexts under common random numbers.
pub fn score(p: &Prepared, kappa: f64, choice_cost: u64) -> Fold {
    let _span = tracing::info_span!("score", held_out = p.family.name).entered();
    let c = &p.config;
    let ours = learned(&p.model, kappa);
    let greedy = learned(&p.model, 0.0);
    let defaults = defaults(c);
    let mut rules: Vec<&dyn StepSizeRule> = vec![ours.as_ref(), greedy.as_ref()];
    rules.extend(
        defaults
            .iter()
            .chain(&p.tuning.chosen)
            .map(|d| d.rule.as_ref()),
    );
    let eval = pipeline::evaluate_in(c, Split::Test, &rules);
    let tuned_cost = p.tuning.cost;
    let labels = std::iter::once(("learned", Origin::Learned, p.meta_training + choice_cost))
        .chain(std::iter::once(("learned", Origin::Lever, p.meta_training)))
        .chain(defaults.iter().map(|d| (d.family, Origin::Default, 0)))
        .chain(
            p.tuning
                .chosen
                .iter()
                .map(|t| (t.family, Origin::Tuned, tuned_cost)),
        );
    let rows = eval
        .curves
        .iter()
        .zip(labels)
        .map(|(curve, (family, origin, cost))| Row {
            rule: match origin {
                Origin::Learned => format!("task-free learned, κ = {kappa}"),
                Origin::Lever => "task-free learned, κ = 0".into(),
                _ => curve.method.clone(),
            },
            family,
            origin,
            per_context: curve.scores(),
            cost,
        })
        .collect();
    Fold {
        held_out: p.family.name,
        best_tuned: 2 + defaults.len() + p.tuning.best,
        kappa,
        start: eval.curves[0].returns.iter().map(|r| r[0]).collect(),
        rows,
    }
}

/// One seed of the protocol on `families`: each family meta-trained once, every fold
/// prepared, then each fold's κ chosen on the other folds' validation scores and its test
/// scored. `progress` hears of each stage as it starts.
pub fn run_seed(
    families: &[Family],
    episodes: usize,
    seed: u64,
    progress: &mut dyn FnMut(&str),
) -> Result<Vec<Fold>> {
    let mut trained = Vec::with_capacity(families.len());
    for (i, f) in families.iter().enumerate() {
        progress(&format!(
            "seed {seed}: meta-training on {} ({episodes} meta-episodes)",
            f.name
        ));
        trained.push(train(f, i as u32, episodes, seed)?);
    }
    let mut prepared = Vec::with_capacity(families.len());
    for f in families {
        progress(&format!("seed {seed}: tuning on {} (held out)", f.name));
        prepared.push(prepare(&trained, f, seed)?);
    }
    let mut folds = Vec::with_capacity(families.len());
    for p in &prepared {
        progress(&format!(
            "seed {seed}: testing on {} (held out)",
            p.family.name
        ));
        let (kappa, cost) = choose_caution(&prepared, &p.family);
        folds.push(score(p, kappa, cost));
    }
    Ok(folds)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::suite;

    fn two_families() -> Vec<Family> {
        crate::registry::install(suite::registry().unwrap());
        suite::families()
            .into_iter()
            .filter(|f| f.name == "lqr-1" || f.name == "sparse-reach")
            .collect()
    }

    #[test]
    fn a_fold_scores_the_learned_rule_then_the_defaults_then_one_tuned_rule_per_family() {
        let families = two_families();
        let trained: Vec<Training> = families
            .iter()
            .enumerate()
            .map(|(i, f)| train(f, i as u32, 4, 7).unwrap())
            .collect();
        let held_out = &families[0];
        let prepared: Vec<Prepared> = families
            .iter()
            .map(|f| prepare(&trained, f, 7).unwrap())
            .collect();
        let (kappa, choice_cost) = choose_caution(&prepared, held_out);
        // The other family's validation scores alone choose κ.
        let other = &prepared[1].caution;
        let best = (0..CAUTION.len()).fold(0, |b, k| if other[k] > other[b] { k } else { b });
        assert_eq!(kappa, CAUTION[best]);
        assert_eq!(choice_cost, prepared[1].caution_cost);
        assert!(choice_cost > 0);
        let fold = score(&prepared[0], kappa, choice_cost);
        assert_eq!(fold.kappa, kappa);
        let c = held_out.config(1, 7).unwrap();
        let kinds: Vec<(Origin, &str)> = fold.rows.iter().map(|r| (r.origin, r.family)).collect();
        let mut expected = vec![(Origin::Learned, "learned"), (Origin::Lever, "learned")];
        expected.extend(defaults(&c).iter().map(|d| (Origin::Default, d.family)));
        for family in [
            "fixed",
            "decreasing",
            "trust region",
            "line search",
            "kl-adaptive",
            "hoof",
        ] {
            expected.push((Origin::Tuned, family));
        }
        assert_eq!(kinds, expected);
        // The learned rule's cost is the other family's meta-training and validation scores,
        // none of the held-out family's.
        assert_eq!(fold.rows[0].cost, trained[1].steps + choice_cost);
        assert!(trained[1].steps > 0 && trained[0].steps > 0);
        let tuned_cost = fold.rows[fold.rows.len() - 1].cost;
        assert!(tuned_cost > 0);
        for r in &fold.rows {
            let want = match r.origin {
                Origin::Learned => trained[1].steps + choice_cost,
                Origin::Lever => trained[1].steps,
                Origin::Default => 0,
                Origin::Tuned => tuned_cost,
            };
            assert_eq!(r.cost, want, "{}", r.rule);
            assert_eq!(r.per_context.len(), c.eval.contexts, "{}", r.rule);
            assert!(r.per_context.iter().all(|j| j.is_finite()), "{}", r.rule);
        }
        assert!(fold.rows[fold.best_tuned].origin == Origin::Tuned);
        assert_eq!(fold.start.len(), c.eval.contexts);
    }

    #[test]
    fn a_fold_never_sees_the_held_out_familys_tuples() {
        let families = two_families();
        let mut trained: Vec<Training> = families
            .iter()
            .enumerate()
            .map(|(i, f)| train(f, i as u32, 4, 3).unwrap())
            .collect();
        let scores = |t: &[Training]| -> Vec<Vec<f64>> {
            let p = prepare(t, &families[1], 3).unwrap();
            let mut out = vec![p.caution.clone()];
            for kappa in CAUTION {
                out.extend(score(&p, kappa, 0).rows.into_iter().map(|r| r.per_context));
            }
            out
        };
        let with = scores(&trained);
        // The held-out family's own tuples replaced by another seed's: nothing may change.
        trained[1] = train(&families[1], 1, 4, 99).unwrap();
        assert_eq!(scores(&trained), with);
    }
}
