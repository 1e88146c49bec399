//! The report of an experiment, derived from its raw CSVs alone (`evaluations.csv`,
//! `importances.csv`) with its `config.toml` and `experiment.json`: the metric CSVs, the
//! PNG plots and `report.md`. `metastep report --run DIR` reruns exactly this.
//!
//! Definitions (also written into the report):
//! - J(θ_t) is scored on an independent batch at every meta-step, with common random
//!   numbers across methods; a seed's curve is the mean over its held-out contexts.
//! - Confidence intervals are 95% Student-t intervals over seeds (independent runs).
//! - Regret at t on a context: the best J seen on that context (any method, any step, same
//!   seed) minus J(θ_t); it separates methods better than the spread across contexts, which
//!   mostly measures how hard each context is.
//! - A drop: J falling by more than `eval.drop` in one meta-step.
//! - Steps to 90% of the oracle: the first t whose mean J reaches J₀ + 0.9·(J_oracle(T) − J₀).
//! - Oracle gain fraction: (mean J@1..T − J₀) / (oracle's mean J@1..T − J₀).

mod figures;
mod markdown;

use super::choice::{self, Choice};
use super::method_stats::at;
use super::method_stats::{method_stats, MethodStats};
use super::plot::Series;
use super::read::Episode;
use super::read::{read_evaluations, read_importances, read_optimum, Evaluations};
use super::stats::Estimate;
use super::Result;

use metastep_common::experiment::{csv_bytes, ExperimentDir, ExperimentInfo, FQI_THESIS, ORACLE};
use metastep_common::run::write_atomic;
use metastep_common::Error;
use metastep_method::config::Config;
use std::collections::BTreeMap;
use std::path::Path;

fn write_curve_csv(
    path: &Path,
    stats: &[MethodStats],
    pick: fn(&MethodStats) -> &[Estimate],
    first_t: usize,
) -> Result<()> {
    let mut rows = vec![["method", "t", "mean", "ci_low", "ci_high"]
        .map(String::from)
        .to_vec()];
    for s in stats {
        for (i, e) in pick(s).iter().enumerate() {
            let (t, m, lo, hi) = (i + first_t, e.mean, e.low(), e.high());
            rows.push(vec![
                s.name.clone(),
                t.to_string(),
                m.to_string(),
                lo.to_string(),
                hi.to_string(),
            ]);
        }
    }
    Ok(write_atomic(path, &csv_bytes(&rows))?)
}

/// `step_sizes.csv`: per method and meta-step, the mean h, the mean exact KL of the step
/// and the mean ‖Δθ‖, each with its 95% interval over seeds (KL and ‖Δθ‖ empty for
/// experiments scored before they were recorded).
fn write_step_sizes_csv(path: &Path, stats: &[MethodStats]) -> Result<()> {
    let mut rows = vec![[
        "method",
        "t",
        "mean",
        "ci_low",
        "ci_high",
        "kl",
        "kl_ci_low",
        "kl_ci_high",
        "step_norm",
        "step_norm_ci_low",
        "step_norm_ci_high",
    ]
    .map(String::from)
    .to_vec()];
    let cells = |e: Option<&Estimate>| match e {
        Some(e) => [e.mean, e.low(), e.high()].map(|v| v.to_string()),
        None => [String::new(), String::new(), String::new()],
    };
    for s in stats {
        for (i, h) in s.step_size.iter().enumerate() {
            let mut row = vec![s.name.clone(), (i + 1).to_string()];
            row.extend(cells(Some(h)));
            row.extend(cells(s.kl.get(i)));
            row.extend(cells(s.step_norm.get(i)));
            rows.push(row);
        }
    }
    Ok(write_atomic(path, &csv_bytes(&rows))?)
}

/// The line of `values` at t = `first_t`, `first_t` + 1, …, with its 95% band when `band`
/// and every value has one.
fn estimate_series(
    label: &str,
    values: &[Estimate],
    first_t: usize,
    colour: usize,
    band: bool,
) -> Series {
    let t = |i: usize| (i + first_t) as f64;
    let mut series = Series::line(
        label,
        values
            .iter()
            .enumerate()
            .map(|(i, e)| (t(i), e.mean))
            .collect(),
        colour,
    );
    if band && values.iter().all(|e| e.half.is_finite()) {
        series.band = values
            .iter()
            .enumerate()
            .map(|(i, e)| (t(i), e.low(), e.high()))
            .collect();
    }
    series
}

/// What the report compares FQI with.
struct Reference<'a> {
    j0: f64,
    oracle: Option<&'a MethodStats>,
}

impl Reference<'_> {
    /// First t ≥ 1 whose mean J reaches 90% of the oracle's final gain over J₀.
    fn steps_to_90(&self, s: &MethodStats) -> Option<usize> {
        let o = self.oracle?;
        let target = self.j0 + 0.9 * (o.curve.last()?.mean - self.j0);
        (1..s.curve.len()).find(|&t| s.curve[t].mean >= target)
    }
    /// (mean J@1..T − J₀) / (oracle's − J₀).
    fn gain_fraction(&self, s: &MethodStats) -> Option<f64> {
        let o = self.oracle?;
        Some((s.mean_j.mean - self.j0) / (o.mean_j.mean - self.j0))
    }
}

fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

/// Rebuilds the metric CSVs, the plots and `report.md` of the experiment in `root`.
pub fn write_experiment_report(root: &Path) -> Result<()> {
    let dir = ExperimentDir::open(root)?;
    let config = dir.config()?;
    let info = dir.info()?;
    let splits = read_evaluations(&dir.evaluations_csv())?;
    if splits.test.methods.is_empty() {
        return Err(Error::Parse {
            path: dir.evaluations_csv(),
            line: 1,
            message: "no scored seed yet".into(),
        }
        .into());
    }
    let optimum = read_optimum(&dir.optimum_csv())?;
    let stats = method_stats(&splits.test, config.eval.drop, &optimum);
    let validation = method_stats(&splits.validation, config.eval.drop, &BTreeMap::new());
    let shift = method_stats(&splits.shift, config.eval.drop, &BTreeMap::new());
    let importances = read_importances(&dir.importances_csv())?;
    let mut report = Report::new(
        root,
        &config,
        &info,
        &splits.test,
        (&stats, &validation),
        &importances,
    );
    report.optimum_j =
        (!optimum.is_empty()).then(|| optimum.values().sum::<f64>() / optimum.len() as f64);
    report.shift = &shift;
    report.write_csvs()?;
    let plots = report.write_plots()?;
    Ok(write_atomic(
        &root.join(metastep_common::run::REPORT_FILE),
        report.markdown(&plots).as_bytes(),
    )?)
}

/// One family's choice in an experiment, as `metastep compare` needs it: the method chosen
/// on validation (as the experiment's report chooses it) and its curve on the test contexts
/// per seed (mean J over contexts by meta-step).
#[derive(Debug, Clone)]
pub struct ChosenCurves {
    /// The family's key (`fqi`, `fixed`, `kl`, `hoof`).
    pub family: &'static str,
    /// What the family is, for a reader.
    pub label: &'static str,
    /// The chosen method.
    pub method: String,
    /// Its test curve by seed.
    pub seed_curves: BTreeMap<usize, Vec<f64>>,
}

/// Every family's choice in the experiment in `root`, the learned rule's first.
pub fn chosen_curves(root: &Path) -> Result<Vec<ChosenCurves>> {
    let dir = ExperimentDir::open(root)?;
    let splits = read_evaluations(&dir.evaluations_csv())?;
    let drop = dir.config()?.eval.drop;
    let stats = method_stats(&splits.test, drop, &BTreeMap::new());
    let validation = method_stats(&splits.validation, drop, &BTreeMap::new());
    Ok(choice::choose(&stats, &validation, thesis_name(&stats))
        .into_iter()
        .map(|c| ChosenCurves {
            family: c.family.key,
            label: c.family.label,
            method: c.method.name.clone(),
            seed_curves: c.method.seed_curves.clone(),
        })
        .collect())
}

/// The learned rule's row an experiment reports without a validation split to choose it:
/// the thesis's method, the shipped rule in an experiment of `--rule pretrained`, and `fqi`
/// in experiments from before the thesis's row was named.
fn thesis_name(stats: &[MethodStats]) -> &'static str {
    [FQI_THESIS, metastep_common::pretrained::METHOD]
        .into_iter()
        .find(|name| stats.iter().any(|s| s.name == *name))
        .unwrap_or("fqi")
}

/// A plot written, with its caption.
type Plot = (&'static str, String);

/// Everything the report of an experiment is derived from, and what it compares.
struct Report<'a> {
    root: &'a Path,
    config: &'a Config,
    info: &'a ExperimentInfo,
    /// The test rows.
    ev: &'a Evaluations,
    /// Every method on the test contexts.
    stats: &'a [MethodStats],
    /// Every method on the validation contexts (empty without a validation split).
    validation: &'a [MethodStats],
    importances: &'a [(String, String, Estimate)],
    /// The row chosen of each family, the learned rule's first.
    choices: Vec<Choice<'a>>,
    /// The thesis's method: the run's own model, last iteration.
    thesis: Option<&'a MethodStats>,
    best_fixed: Option<&'a MethodStats>,
    reference: Reference<'a>,
    checkpoints: Vec<usize>,
    t_max: usize,
    /// Mean J of the best linear policy found per test context, if searched for.
    optimum_j: Option<f64>,
    /// Every method on the shifted contexts (empty without a `shift` split).
    shift: &'a [MethodStats],
}

impl<'a> Report<'a> {
    fn new(
        root: &'a Path,
        config: &'a Config,
        info: &'a ExperimentInfo,
        ev: &'a Evaluations,
        (stats, validation): (&'a [MethodStats], &'a [MethodStats]),
        importances: &'a [(String, String, Estimate)],
    ) -> Self {
        let thesis_name = thesis_name(stats);
        let choices = choice::choose(stats, validation, thesis_name);
        let chosen = |key: &str| {
            choices
                .iter()
                .find(|c| c.family.key == key)
                .map(|c| c.method)
        };
        let best_fixed = chosen("fixed");
        let j0 = stats
            .first()
            .map(|s| at(&s.curve, 0).mean)
            .unwrap_or(f64::NAN);
        let reference = Reference {
            j0,
            oracle: stats.iter().find(|s| s.name == ORACLE),
        };
        let t_max = stats.iter().map(|s| s.curve.len()).max().unwrap_or(1) - 1;
        Report {
            root,
            config,
            info,
            ev,
            stats,
            validation,
            importances,
            thesis: stats.iter().find(|s| s.name == thesis_name),
            best_fixed,
            choices,
            reference,
            checkpoints: super::checkpoints(t_max),
            t_max,
            optimum_j: None,
            shift: &[],
        }
    }

    /// The learned rule the report is about: the chosen FQI row.
    fn fqi(&self) -> Option<&'a MethodStats> {
        self.choices
            .iter()
            .find(|c| c.family.key == "fqi")
            .map(|c| c.method)
    }

    /// The chosen FQI row's name (`fqi-thesis` when there is none).
    fn fqi_name(&self) -> &'a str {
        self.fqi().map_or(FQI_THESIS, |s| s.name.as_str())
    }

    /// The family key of `name` when it is its family's choice.
    fn chosen_key(&self, name: &str) -> Option<&'static str> {
        self.choices
            .iter()
            .find(|c| c.method.name == name)
            .map(|c| c.family.key)
    }

    fn validation_of(&self, name: &str) -> Option<&'a MethodStats> {
        self.validation.iter().find(|s| s.name == name)
    }

    fn find(&self, name: &str) -> Option<&'a MethodStats> {
        self.stats.iter().find(|s| s.name == name)
    }

    /// The metric CSVs: curves, regret, step sizes, the summary and the importances.
    fn write_csvs(&self) -> Result<()> {
        let (root, stats) = (self.root, self.stats);
        write_curve_csv(&root.join("curves.csv"), stats, |s| &s.curve, 0)?;
        write_curve_csv(&root.join("regret.csv"), stats, |s| &s.regret, 0)?;
        write_step_sizes_csv(&root.join("step_sizes.csv"), stats)?;
        write_atomic(&root.join("summary.csv"), &csv_bytes(&self.summary_rows()))?;
        let mut rows = vec![["model", "feature", "mean", "ci_low", "ci_high"]
            .map(String::from)
            .to_vec()];
        for (model, feature, e) in self.importances {
            let (m, lo, hi) = (
                e.mean.to_string(),
                e.low().to_string(),
                e.high().to_string(),
            );
            rows.push(vec![model.clone(), feature.clone(), m, lo, hi]);
        }
        Ok(write_atomic(
            &root.join("importances_summary.csv"),
            &csv_bytes(&rows),
        )?)
    }

    /// `summary.csv`: per method (test contexts) whether it is its family's choice, the
    /// validation mean J it was chosen by, the mean J with its interval, J at the
    /// checkpoints, regret, drops, steps to 90% of the oracle, the oracle gain fraction and
    /// extra trajectories.
    fn summary_rows(&self) -> Vec<Vec<String>> {
        let (best_fixed, reference) = (self.best_fixed, &self.reference);
        let mut header: Vec<String> =
            "method,chosen,best_fixed,validation_mean_j,validation_mean_j_ci,mean_j,mean_j_ci"
                .split(',')
                .map(String::from)
                .collect();
        for t in &self.checkpoints {
            header.extend([format!("j{t}"), format!("j{t}_ci")]);
        }
        header.extend(
            "regret,regret_ci,regret_to_optimum,regret_to_optimum_ci,drops,drops_ci,steps_to_90_oracle,oracle_gain_fraction,extra_trajectories"
                .split(',')
                .map(String::from),
        );
        let mut rows = vec![header];
        for s in self.stats {
            let is_best = best_fixed.is_some_and(|b| b.name == s.name);
            let v = self.validation_of(&s.name).map(|v| v.mean_j);
            let mut r = vec![
                s.name.clone(),
                opt(self.chosen_key(&s.name)),
                is_best.to_string(),
                opt(v.map(|v| v.mean)),
                opt(v.map(|v| v.half)),
                s.mean_j.mean.to_string(),
                s.mean_j.half.to_string(),
            ];
            for &t in &self.checkpoints {
                let e = at(&s.curve, t);
                r.extend([e.mean.to_string(), e.half.to_string()]);
            }
            r.extend([
                s.mean_regret.mean.to_string(),
                s.mean_regret.half.to_string(),
                s.optimum_regret.mean.to_string(),
                s.optimum_regret.half.to_string(),
                s.drops.mean.to_string(),
                s.drops.half.to_string(),
                opt(reference.steps_to_90(s)),
                opt(reference.gain_fraction(s)),
                s.extra.mean.to_string(),
            ]);
            rows.push(r);
        }
        rows
    }

    /// The curves of the methods named, with 95% bands, coloured in the order given.
    fn group(&self, names: &[&str]) -> Vec<Series> {
        self.series(names, |s| &s.curve, 0, true)
    }

    /// One of the methods' per-step estimates (`pick`) for each method named, from meta-step
    /// `first_t`, coloured in the order given, with or without its band.
    fn series(
        &self,
        names: &[&str],
        pick: fn(&MethodStats) -> &[Estimate],
        first_t: usize,
        band: bool,
    ) -> Vec<Series> {
        names
            .iter()
            .filter_map(|n| self.find(n))
            .enumerate()
            .map(|(c, s)| estimate_series(&s.name, pick(s), first_t, c, band))
            .collect()
    }

    /// The first seed scored (the per-context panels show it).
    fn first_seed(&self) -> usize {
        self.ev.seeds[0]
    }

    /// The episodes by context of method `name` on the first seed.
    fn first_seed_episodes(&self, name: &str) -> Option<&'a BTreeMap<usize, Episode>> {
        let m = self.ev.methods.iter().position(|n| n == name)?;
        Some(&self.ev.episodes[&(m, self.first_seed())])
    }
}
