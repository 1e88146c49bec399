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

use super::choice::{self, Choice};
use super::plot::{self, Series};
use super::stats::Estimate;
use super::Result;

use crate::experiment::{
    csv_bytes, fqi_iteration, ExperimentDir, ExperimentInfo, EVALUATIONS_HEADER,
    EVALUATIONS_HEADER_V1, FQI_RESIDUAL, FQI_THESIS, ORACLE,
};
use metastep_common::run::write_atomic;
use metastep_common::Error;
use metastep_method::config::Config;
use metastep_method::pipeline::{mean_after_start, Split};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// One meta-episode of one method: J(θ_t), h_t and extra trajectories by t.
#[derive(Debug, Clone, Default)]
struct Episode {
    j: Vec<f64>,
    h: Vec<f64>,
    extra: u64,
}

/// `evaluations.csv` in memory.
struct Evaluations {
    /// Methods in the order of first appearance.
    methods: Vec<String>,
    seeds: Vec<usize>,
    /// (method index, seed) → episodes by context.
    episodes: BTreeMap<(usize, usize), BTreeMap<usize, Episode>>,
}

/// `evaluations.csv` in memory, by split.
struct Splits {
    validation: Evaluations,
    test: Evaluations,
}

impl Evaluations {
    fn new() -> Self {
        Evaluations {
            methods: Vec::new(),
            seeds: Vec::new(),
            episodes: BTreeMap::new(),
        }
    }

    /// Records J(θ_t) (and h_t, the extra trajectories) of `method` on `context` of `seed`;
    /// false when t does not follow the context's last meta-step.
    fn push(
        &mut self,
        method: &str,
        seed: usize,
        context: usize,
        t: usize,
        j: f64,
        h: Option<(f64, u64)>,
    ) -> bool {
        let m = match self.methods.iter().position(|m| m == method) {
            Some(m) => m,
            None => {
                self.methods.push(method.to_string());
                self.methods.len() - 1
            }
        };
        if !self.seeds.contains(&seed) {
            self.seeds.push(seed);
        }
        let e = self
            .episodes
            .entry((m, seed))
            .or_default()
            .entry(context)
            .or_default();
        if t != e.j.len() {
            return false;
        }
        e.j.push(j);
        if let Some((h, extra)) = h {
            e.h.push(h);
            e.extra = extra;
        }
        true
    }
}

/// Reads `evaluations.csv`; a file from before the validation split (no `split` column) is
/// all test rows.
fn read_evaluations(path: &Path) -> Result<Splits> {
    let mut records = csv_records(path)?.into_iter();
    let with_split = match records.next() {
        Some((_, h)) if h.join(",") == EVALUATIONS_HEADER => true,
        Some((_, h)) if h.join(",") == EVALUATIONS_HEADER_V1 => false,
        _ => {
            return Err(Error::Parse {
                path: path.to_path_buf(),
                line: 1,
                message: format!("header must be `{}`", EVALUATIONS_HEADER),
            }
            .into())
        }
    };
    let mut splits = Splits {
        validation: Evaluations::new(),
        test: Evaluations::new(),
    };
    for (line, record) in records {
        let bad = |m: &str| Error::Parse {
            path: path.to_path_buf(),
            line,
            message: m.to_string(),
        };
        let mut f: Vec<&str> = record.iter().map(String::as_str).collect();
        let split = if with_split {
            if f.len() != 8 {
                return Err(bad("expected 8 fields").into());
            }
            f.remove(1)
                .parse::<Split>()
                .map_err(|_| bad("split is not validation or test"))?
        } else {
            Split::Test
        };
        if f.len() != 7 {
            return Err(bad("expected 7 fields").into());
        }
        let int = |s: &str| s.parse::<usize>().map_err(|_| bad("not a count"));
        let (seed, context, t) = (int(f[0])?, int(f[2])?, int(f[3])?);
        let j: f64 = f[4].parse().map_err(|_| bad("J is not a number"))?;
        let h = match t {
            0 => None,
            _ => Some((
                f[5].parse().map_err(|_| bad("h is not a number"))?,
                f[6].parse().map_err(|_| bad("not a count"))?,
            )),
        };
        let ev = match split {
            Split::Validation => &mut splits.validation,
            Split::Test => &mut splits.test,
        };
        if !ev.push(f[1], seed, context, t, j, h) {
            return Err(bad("meta-steps of a context must follow each other from 0").into());
        }
    }
    splits.validation.seeds.sort_unstable();
    splits.test.seeds.sort_unstable();
    Ok(splits)
}

/// Every record of a CSV file (the header first) with its line number; an error names the
/// file and the line.
fn csv_records(path: &Path) -> Result<Vec<(usize, Vec<String>)>> {
    let file = std::fs::File::open(path).map_err(Error::io(path))?;
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .from_reader(file);
    let mut out = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| Error::Parse {
            path: path.to_path_buf(),
            line: e.position().map_or(0, |p| p.line() as usize),
            message: e.to_string(),
        })?;
        let line = record.position().map_or(0, |p| p.line() as usize);
        out.push((line, record.iter().map(String::from).collect()));
    }
    Ok(out)
}

/// Mean over the contexts that reached each t.
fn mean_by_t(rows: impl Iterator<Item = Vec<f64>>) -> Vec<f64> {
    let rows: Vec<Vec<f64>> = rows.collect();
    let len = rows.iter().map(Vec::len).max().unwrap_or(0);
    (0..len)
        .map(|t| {
            let v: Vec<f64> = rows.iter().filter_map(|r| r.get(t).copied()).collect();
            v.iter().sum::<f64>() / v.len() as f64
        })
        .collect()
}

/// Everything the report shows of one method.
#[derive(Debug, Clone)]
pub(super) struct MethodStats {
    pub(super) name: String,
    /// J by t over seeds.
    curve: Vec<Estimate>,
    /// Regret by t over seeds.
    regret: Vec<Estimate>,
    /// Mean h by meta-step t = 1..T.
    step_size: Vec<Estimate>,
    /// Mean J over t = 1..T.
    pub(super) mean_j: Estimate,
    /// Mean regret over t = 1..T.
    mean_regret: Estimate,
    /// Mean regret to the per-context optimum over t = 1..T (NaN without `optimum.csv`).
    optimum_regret: Estimate,
    /// Drops per meta-episode.
    drops: Estimate,
    /// Extra trajectories per meta-episode.
    extra: Estimate,
    /// Each seed's curve (mean J over contexts by t).
    seed_curves: BTreeMap<usize, Vec<f64>>,
}

impl MethodStats {
    /// The difference `self − other` of a per-seed statistic, paired by seed: both
    /// methods faced the same contexts and random numbers within a seed, so the paired
    /// interval is the sharper test.
    fn paired(&self, other: &MethodStats, stat: impl Fn(&[f64]) -> f64) -> Estimate {
        let d: Vec<f64> = self
            .seed_curves
            .iter()
            .filter_map(|(s, c)| other.seed_curves.get(s).map(|o| stat(c) - stat(o)))
            .collect();
        Estimate::of(&d)
    }
}

fn at(v: &[Estimate], t: usize) -> Estimate {
    v.get(t).copied().unwrap_or(Estimate {
        mean: f64::NAN,
        half: f64::NAN,
    })
}

/// One seed's statistics of one method, before they are summarized over seeds.
#[derive(Default)]
struct PerSeed {
    curves: Vec<Vec<f64>>,
    regrets: Vec<Vec<f64>>,
    step_sizes: Vec<Vec<f64>>,
    drops: Vec<f64>,
    extra: Vec<f64>,
    to_optimum: Vec<f64>,
    seed_curves: BTreeMap<usize, Vec<f64>>,
}

impl PerSeed {
    /// Adds seed `seed`'s episodes by context; `best` is the best J seen per (seed, context),
    /// `optimum` the per-context optimum's J (empty if not searched).
    fn add(
        &mut self,
        seed: usize,
        contexts: &BTreeMap<usize, Episode>,
        best: &BTreeMap<(usize, usize), f64>,
        (drop, optimum): (f64, &BTreeMap<usize, f64>),
    ) {
        let curve = mean_by_t(contexts.values().map(|e| e.j.clone()));
        self.seed_curves.insert(seed, curve.clone());
        self.curves.push(curve);
        self.regrets.push(mean_by_t(contexts.iter().map(|(k, e)| {
            let b = best[&(seed, *k)];
            e.j.iter().map(|j| b - j).collect()
        })));
        self.step_sizes
            .push(mean_by_t(contexts.values().map(|e| e.h.clone())));
        let n = contexts.len() as f64;
        let mean = |f: &dyn Fn(usize, &Episode) -> f64| {
            contexts.iter().map(|(k, e)| f(*k, e)).sum::<f64>() / n
        };
        self.drops.push(mean(&|_, e| {
            e.j.windows(2).filter(|w| w[0] - w[1] > drop).count() as f64
        }));
        self.extra.push(mean(&|_, e| e.extra as f64));
        if !optimum.is_empty() {
            self.to_optimum.push(mean(&|k, e| {
                optimum.get(&k).copied().unwrap_or(f64::NAN) - mean_after_start(&e.j)
            }));
        }
    }

    fn summarize(self, name: &str) -> MethodStats {
        let by_t = |per_seed: &[Vec<f64>]| -> Vec<Estimate> {
            let len = per_seed.iter().map(Vec::len).max().unwrap_or(0);
            (0..len)
                .map(|t| {
                    let v: Vec<f64> = per_seed.iter().filter_map(|c| c.get(t).copied()).collect();
                    Estimate::of(&v)
                })
                .collect()
        };
        let after_start = |c: &[Vec<f64>]| {
            Estimate::of(&c.iter().map(|c| mean_after_start(c)).collect::<Vec<_>>())
        };
        MethodStats {
            name: name.to_string(),
            curve: by_t(&self.curves),
            regret: by_t(&self.regrets),
            step_size: by_t(&self.step_sizes),
            mean_j: after_start(&self.curves),
            mean_regret: after_start(&self.regrets),
            drops: Estimate::of(&self.drops),
            extra: Estimate::of(&self.extra),
            optimum_regret: Estimate::of(&self.to_optimum),
            seed_curves: self.seed_curves,
        }
    }
}

fn method_stats(ev: &Evaluations, drop: f64, optimum: &BTreeMap<usize, f64>) -> Vec<MethodStats> {
    // The best J seen on each (seed, context), over every method and step.
    let mut best: BTreeMap<(usize, usize), f64> = BTreeMap::new();
    for (&(_, seed), contexts) in &ev.episodes {
        for (&k, e) in contexts {
            let b = best.entry((seed, k)).or_insert(f64::NEG_INFINITY);
            *b = e.j.iter().copied().fold(*b, f64::max);
        }
    }
    ev.methods
        .iter()
        .enumerate()
        .map(|(m, name)| {
            let mut per_seed = PerSeed::default();
            for &seed in &ev.seeds {
                if let Some(contexts) = ev.episodes.get(&(m, seed)) {
                    per_seed.add(seed, contexts, &best, (drop, optimum));
                }
            }
            per_seed.summarize(name)
        })
        .collect()
}

/// J of the best linear policy found on each test context (`optimum.csv`), if the
/// experiment searched for it.
fn read_optimum(path: &Path) -> Result<BTreeMap<usize, f64>> {
    if !path.exists() {
        return Ok(BTreeMap::new());
    }
    let mut out = BTreeMap::new();
    for (line, f) in csv_records(path)?.into_iter().skip(1) {
        let parsed = (f.len() >= 2)
            .then(|| Some((f[0].parse::<usize>().ok()?, f[1].parse::<f64>().ok()?)))
            .flatten();
        let Some((context, j)) = parsed else {
            return Err(Error::Parse {
                path: path.to_path_buf(),
                line,
                message: "expected context,j,theta…".into(),
            }
            .into());
        };
        out.insert(context, j);
    }
    Ok(out)
}

/// Mean importance of each (model, feature) over seeds, in first-appearance order.
fn read_importances(path: &Path) -> Result<Vec<(String, String, Estimate)>> {
    let mut order: Vec<(String, String)> = Vec::new();
    let mut values: BTreeMap<(String, String), Vec<f64>> = BTreeMap::new();
    for (line, f) in csv_records(path)?.into_iter().skip(1) {
        let v = match (f.len(), f.last().map(|v| v.parse::<f64>())) {
            (4, Some(Ok(v))) => v,
            _ => {
                return Err(Error::Parse {
                    path: path.to_path_buf(),
                    line,
                    message: "expected seed,model,feature,importance".into(),
                }
                .into())
            }
        };
        let key = (f[1].to_string(), f[2].to_string());
        if !values.contains_key(&key) {
            order.push(key.clone());
        }
        values.entry(key).or_default().push(v);
    }
    Ok(order
        .into_iter()
        .map(|key| {
            let e = Estimate::of(&values[&key]);
            (key.0, key.1, e)
        })
        .collect())
}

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
    let thesis = if stats.iter().any(|s| s.name == FQI_THESIS) {
        FQI_THESIS
    } else {
        "fqi"
    };
    Ok(choice::choose(&stats, &validation, thesis)
        .into_iter()
        .map(|c| ChosenCurves {
            family: c.family.key,
            label: c.family.label,
            method: c.method.name.clone(),
            seed_curves: c.method.seed_curves.clone(),
        })
        .collect())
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
        // Experiments from before the thesis row was named call it `fqi`.
        let thesis_name = if stats.iter().any(|s| s.name == FQI_THESIS) {
            FQI_THESIS
        } else {
            "fqi"
        };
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
            checkpoints: crate::run_report::checkpoints(t_max),
            t_max,
            optimum_j: None,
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
        write_curve_csv(&root.join("step_sizes.csv"), stats, |s| &s.step_size, 1)?;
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

    /// Every plot, into `plots/`; returns what was written, with captions.
    fn write_plots(&self) -> Result<Vec<Plot>> {
        let plots = self.root.join("plots");
        metastep_common::run::private_dir(&plots)?;
        let mut written = vec![
            self.returns_per_context(&plots)?,
            self.step_sizes(&plots)?,
            self.fqi_iterations(&plots)?,
            self.baselines(&plots)?,
        ];
        written.extend(self.against_fqi(&plots)?);
        written.extend(self.importances_plot(&plots)?);
        Ok(written)
    }

    /// Per-context curves of the first seed, the thesis's Figs 5.2/5.3.
    fn returns_per_context(&self, plots: &Path) -> Result<Plot> {
        let first_seed = self.first_seed();
        let per_context = |name: &str| -> Vec<Series> {
            let Some(contexts) = self.first_seed_episodes(name) else {
                return Vec::new();
            };
            let mut series: Vec<Series> = contexts
                .values()
                .map(|e| Series::thin(points(&e.j, 0), None))
                .collect();
            let mean = mean_by_t(contexts.values().map(|e| e.j.clone()));
            series.push(Series {
                width: 3,
                ..Series::line("mean", points(&mean, 0), 0)
            });
            series
        };
        let mut panels = Vec::new();
        if let Some(b) = self.best_fixed {
            panels.push((
                format!("{} (best fixed), seed {first_seed}", b.name),
                per_context(&b.name),
            ));
        }
        let fqi = self.fqi_name();
        panels.push((format!("{fqi}, seed {first_seed}"), per_context(fqi)));
        plot::line_panels(
            &plots.join("returns_per_context.png"),
            &panels,
            "meta-step",
            Y,
        )?;
        Ok((
            "returns_per_context.png",
            "J per held-out context (grey) and their mean, best fixed α and FQI".into(),
        ))
    }

    /// Step sizes: FQI per context, and mean h of the adaptive rules.
    fn step_sizes(&self, plots: &Path) -> Result<Plot> {
        // Twenty lines of one colour cannot be told apart: the spread over contexts as a
        // band (median, 10th to 90th percentile), and three contexts as thin lines.
        let fqi_h: Vec<Series> = self
            .first_seed_episodes(self.fqi_name())
            .map(|contexts| {
                let per_context: Vec<&[f64]> = contexts.values().map(|e| e.h.as_slice()).collect();
                let mut out = vec![spread_series("median, 10–90% of contexts", &per_context)];
                out.extend(
                    per_context
                        .iter()
                        .take(3)
                        .map(|h| Series::thin(points(h, 1), None)),
                );
                out
            })
            .unwrap_or_default();
        let mut names = vec![self.fqi_name(), ORACLE];
        names.extend(self.chosen_name("hoof"));
        names.extend(self.chosen_name("kl"));
        let mean_h = self.series(&names, |s| &s.step_size, 1, true);
        plot::line_panels(
            &plots.join("step_sizes.png"),
            &[
                (
                    format!(
                        "h chosen by {} per context, seed {}",
                        self.fqi_name(),
                        self.first_seed()
                    ),
                    fqi_h,
                ),
                ("mean h chosen".into(), mean_h),
            ],
            "meta-step",
            "step size h",
        )?;
        Ok(("step_sizes.png", "step sizes chosen".into()))
    }

    /// FQI's iterations against each other, for the thesis's target and the residual one.
    fn fqi_iterations(&self, plots: &Path) -> Result<Plot> {
        let thesis = self.thesis.map_or(FQI_THESIS, |s| s.name.as_str());
        let panels: Vec<(String, Vec<Series>)> = [thesis, FQI_RESIDUAL]
            .into_iter()
            .filter(|base| self.find(base).is_some())
            .map(|base| {
                let k = (1..)
                    .take_while(|k| self.find(&fqi_iteration(base, *k)).is_some())
                    .count();
                let iterations: Vec<String> = (1..=k)
                    .map(|k| fqi_iteration(base, k))
                    .chain([base.to_string()])
                    .collect();
                let names: Vec<&str> = iterations.iter().map(String::as_str).collect();
                (
                    format!("{base}: iterations 1..{} ({base} = the last)", k + 1),
                    self.group(&names),
                )
            })
            .collect();
        plot::line_panels(&plots.join("fqi_iterations.png"), &panels, "meta-step", Y)?;
        Ok(("fqi_iterations.png", "FQI iterations compared".into()))
    }

    /// The chosen row of family `key`, by name.
    fn chosen_name(&self, key: &str) -> Option<&'a str> {
        self.choices
            .iter()
            .find(|c| c.family.key == key)
            .map(|c| c.method.name.as_str())
    }

    /// FQI against the baselines, and their regret.
    fn baselines(&self, plots: &Path) -> Result<Plot> {
        let alpha_t = format!("{}/t", self.config.eval.decreasing_alpha);
        let mut main: Vec<&str> = vec![self.fqi_name()];
        if let Some(t) = self.thesis.filter(|t| t.name != self.fqi_name()) {
            main.push(&t.name);
        }
        main.extend(self.chosen_name("fixed"));
        main.extend(self.chosen_name("kl"));
        main.extend(self.chosen_name("hoof"));
        main.extend([alpha_t.as_str(), ORACLE]);
        let regret = self.series(&main, |s| &s.regret, 0, false);
        plot::line_panels(
            &plots.join("baselines.png"),
            &[
                (
                    "FQI against the baselines (95% CI over seeds)".into(),
                    self.group(&main),
                ),
                ("regret to the best J seen per context".into(), regret),
            ],
            "meta-step",
            Y,
        )?;
        Ok((
            "baselines.png",
            "FQI against every baseline, with 95% CI bands, and regret".into(),
        ))
    }

    /// FQI against the methods whose names pass a filter, one plot each.
    fn against_fqi(&self, plots: &Path) -> Result<Vec<Plot>> {
        // (file, title, caption, which methods beside FQI)
        type AgainstFqi = (&'static str, &'static str, &'static str, fn(&str) -> bool);
        let against_fqi: [AgainstFqi; 3] = [
            (
                "fixed_alphas.png",
                "every fixed α",
                "every fixed α against FQI",
                |n| n.starts_with("fixed("),
            ),
            (
                "meta_states.png",
                "meta states compared",
                "meta states compared (same tuples, features dropped)",
                |n| n.starts_with("fqi[theta"),
            ),
            (
                "ablations.png",
                "γ̃, meta reward and exploration",
                "γ̃, meta reward and exploration ablations",
                |n| n.starts_with("fqi[") && !n.starts_with("fqi[theta") || n == FQI_RESIDUAL,
            ),
        ];
        let mut written = Vec::new();
        for (file, title, caption, keep) in against_fqi {
            let names: Vec<&str> = std::iter::once(self.fqi_name())
                .chain(
                    self.stats
                        .iter()
                        .map(|s| s.name.as_str())
                        .filter(|n| keep(n)),
                )
                .collect();
            plot::line_panels(
                &plots.join(file),
                &[(title.into(), self.group(&names))],
                "meta-step",
                Y,
            )?;
            written.push((file, caption.into()));
        }
        Ok(written)
    }

    /// The feature importances of FQI's last iteration, if the experiment recorded them.
    fn importances_plot(&self, plots: &Path) -> Result<Option<Plot>> {
        let main_imp = self.main_importances();
        if main_imp.is_empty() {
            return Ok(None);
        }
        let labels: Vec<String> = main_imp.iter().map(|i| i.1.clone()).collect();
        let values: Vec<f64> = main_imp.iter().map(|i| i.2.mean).collect();
        plot::bars(
            &plots.join("importances.png"),
            "feature importances of the chosen FQI model's last iteration (mean over seeds)",
            &labels,
            &values,
            "importance",
        )?;
        Ok(Some(("importances.png", "feature importances".into())))
    }

    /// The importances of the model behind the chosen FQI row (the thesis's model or the
    /// residual fit).
    fn main_importances(&self) -> Vec<&'a (String, String, Estimate)> {
        let model = if self.fqi_name().starts_with(FQI_RESIDUAL) {
            FQI_RESIDUAL
        } else {
            self.thesis.map_or(FQI_THESIS, |s| s.name.as_str())
        };
        self.importances.iter().filter(|i| i.0 == model).collect()
    }

    /// `report.md`: the setting, what was chosen on validation, the answers on test, the
    /// levers, every method, the importances and the plots.
    fn markdown(&self, plots: &[Plot]) -> String {
        let mut md = self.introduction();
        self.choices_table(&mut md);
        let _ = writeln!(md, "\n## Answers (test contexts)\n");
        if let Some(fqi) = self.fqi() {
            self.answers(&mut md, fqi);
        }
        if let Some(thesis) = self.thesis {
            self.levers_table(&mut md, thesis);
        }
        let _ = writeln!(md);
        self.methods_table(&mut md);
        let mut ranked = self.main_importances();
        if !ranked.is_empty() {
            ranked.sort_by(|a, b| b.2.mean.total_cmp(&a.2.mean));
            let _ = writeln!(
                md,
                "\nFeature importances of {}'s last iteration, highest first: {}.",
                ranked[0].0,
                ranked
                    .iter()
                    .take(8)
                    .map(|i| format!("{} {:.3}", i.1, i.2.mean))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let _ = writeln!(md, "\n## Plots\n");
        for (file, caption) in plots {
            let _ = writeln!(md, "{caption}:\n\n![{caption}](plots/{file})\n");
        }
        let _ = writeln!(
            md,
            "Every number here comes from `summary.csv`, `curves.csv`, `regret.csv`, `step_sizes.csv` \
             and `importances_summary.csv`, which `metastep report --run DIR` rebuilds from \
             `evaluations.csv` and `importances.csv`."
        );
        md
    }

    /// What was chosen of each family, on which contexts, and how it did on test.
    fn choices_table(&self, md: &mut String) {
        let _ = writeln!(md, "## Chosen on validation, reported on test\n");
        if self.validation.is_empty() {
            let _ = writeln!(
                md,
                "This experiment has no validation contexts: the learned rule is the thesis's \
                 method, and each baseline's best value below was chosen **on the reported \
                 contexts**, which flatters the baselines.\n"
            );
        }
        let with_optimum = self.optimum_j.is_some();
        let _ = writeln!(
            md,
            "| what was chosen | chosen | validation mean J@1..{t} | test mean J@1..{t} | test J@{t} |{}\n| --- | --- | ---: | ---: | ---: |{}",
            if with_optimum { " test regret to the per-context optimum |" } else { "" },
            if with_optimum { " ---: |" } else { "" },
            t = self.t_max
        );
        let rows = self.choices.iter().map(|c| {
            let edge = if self.at_grid_edge(c) {
                " (at its grid's edge)"
            } else {
                ""
            };
            (
                c.family.label,
                format!("{}{edge}", c.method.name),
                c.validation,
                c.method,
            )
        });
        let oracle = self
            .reference
            .oracle
            .map(|o| ("(the ceiling of one-step choice)", o.name.clone(), None, o));
        for (label, name, validation, s) in rows.chain(oracle) {
            let optimum = if with_optimum {
                format!(" {} |", s.optimum_regret.show())
            } else {
                String::new()
            };
            let _ = writeln!(
                md,
                "| {label} | {name} | {} | {} | {} |{optimum}",
                validation.map(|v| v.show()).unwrap_or_else(|| "—".into()),
                s.mean_j.show(),
                at(&s.curve, self.t_max).show()
            );
        }
    }

    /// Whether a choice is the smallest or largest value its family tried.
    fn at_grid_edge(&self, c: &Choice<'_>) -> bool {
        let value = |name: &str| -> Option<f64> {
            let inner = name.split_once('(')?.1.strip_suffix(')')?;
            inner.parse().ok()
        };
        let values: Vec<f64> = self
            .stats
            .iter()
            .filter(|s| (c.family.member)(&s.name))
            .filter_map(|s| value(&s.name))
            .collect();
        match value(&c.method.name) {
            Some(v) if values.len() > 2 => {
                let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                v == lo || v == hi
            }
            _ => false,
        }
    }

    /// The title and the paragraph that defines every column.
    fn introduction(&self) -> String {
        let (config, info, t_max) = (self.config, self.info, self.t_max);
        let mut md = String::new();
        let _ = writeln!(
            md,
            "# metastep experiment: {}{}\n",
            config.env,
            info.preset
                .as_ref()
                .map(|p| format!(" (preset `{p}`)"))
                .unwrap_or_default()
        );
        let _ = writeln!(
            md,
            "{} of {} seeds scored (root seeds {}..{}); {} held-out contexts per seed, the same for \
             every method; {} meta-steps. J(θ_t) is scored at every meta-step on an independent \
             batch of {} trajectories with the same random numbers for every method. ± is the half-width \
             of a 95% Student-t interval over seeds. Regret: the best J seen on a context (any \
             method, any step) minus J(θ_t), averaged over contexts and steps 1..{t_max}. Drops: meta-steps \
             per meta-episode where J fell by more than {}. Steps to 90%: the first meta-step whose \
             mean J reaches J₀ + 0.9·(oracle's final J − J₀); oracle gain fraction: (mean J − J₀) / \
             (oracle's mean J − J₀), with J₀ = {:.3} the common start. {}\n",
            self.ev.seeds.len(),
            info.seeds,
            info.base_seed,
            info.base_seed + info.seeds.saturating_sub(1) as u64,
            config.eval.contexts,
            t_max,
            config.eval.score_batch,
            config.eval.drop,
            self.reference.j0,
            if self.validation.is_empty() {
                "There are no validation contexts.".to_string()
            } else {
                format!(
                    "Every choice (the FQI variant and iteration, the fixed α, δ, HOOF's bound) \
                     was made on {} validation contexts, drawn from streams disjoint from the {} \
                     test contexts that every table reports.",
                    config.eval.validation_contexts, config.eval.contexts
                )
            }
        );
        if let Some(j) = self.optimum_j {
            let _ = writeln!(
                md,
                "The best linear policy found on each test context (a grid search over θ, \
                 refined in rounds, its J scored on a fresh batch: `optimum.csv`) reaches a mean \
                 J of {j:.3}; regret to the per-context optimum is that J minus J(θ_t), averaged \
                 over contexts and meta-steps 1..{}.\n",
                self.t_max
            );
        }
        md
    }

    /// One row per method.
    fn methods_table(&self, md: &mut String) {
        let t_max = self.t_max;
        let _ = writeln!(md, "## Every method (test contexts)\n");
        let mut header = format!("| method | mean J@1..{t_max} |");
        let mut rule = "| --- | ---: |".to_string();
        for t in &self.checkpoints {
            let _ = write!(header, " J@{t} |");
            rule += " ---: |";
        }
        let _ = writeln!(
            md,
            "{header} regret | drops | steps to 90% oracle | oracle gain fraction | extra trajectories |\n{rule} ---: | ---: | ---: | ---: | ---: |"
        );
        for s in self.stats {
            let mark = match self.chosen_key(&s.name) {
                Some("fixed") => " **(best fixed)**",
                Some(_) => " **(chosen)**",
                None => "",
            };
            let mut line = format!("| {}{mark} | {} |", s.name, s.mean_j.show());
            for &t in &self.checkpoints {
                let _ = write!(line, " {} |", at(&s.curve, t).show());
            }
            let _ = writeln!(
                md,
                "{line} {} | {} | {} | {} | {:.0} |",
                s.mean_regret.show(),
                s.drops.show(),
                self.reference
                    .steps_to_90(s)
                    .map(|t| t.to_string())
                    .unwrap_or_else(|| "—".into()),
                self.reference
                    .gain_fraction(s)
                    .map(|f| format!("{f:.2}"))
                    .unwrap_or_default(),
                s.extra.mean
            );
        }
    }

    /// Does the chosen FQI row beat the thesis's method and each chosen baseline, paired by
    /// seed on the test contexts, and how much of the oracle's gain does it reach.
    fn answers(&self, md: &mut String, fqi: &MethodStats) {
        let t_max = self.t_max;
        let mut others: Vec<(String, &MethodStats)> = Vec::new();
        if let Some(t) = self.thesis.filter(|t| t.name != fqi.name) {
            others.push((format!("the thesis's method, {}", t.name), t));
        }
        for c in self.choices.iter().filter(|c| c.family.key != "fqi") {
            others.push((
                format!("the best {}, {}", c.family.label, c.method.name),
                c.method,
            ));
        }
        let alpha_t = format!("{}/t", self.config.eval.decreasing_alpha);
        others.extend(self.find(&alpha_t).map(|s| (alpha_t.clone(), s)));
        for (label, o) in others {
            let paired = fqi.paired(o, mean_after_start);
            let _ = writeln!(
                md,
                "- Does {} beat {label}? Mean J over meta-steps 1..{t_max}: {} against {}; \
                 paired by seed, difference {}: {}.",
                fqi.name,
                fqi.mean_j.show(),
                o.mean_j.show(),
                paired.show(),
                paired_verdict(&paired)
            );
        }
        if let Some(f) = self.reference.gain_fraction(fqi) {
            let _ = writeln!(
                md,
                "- {} reaches {:.0}% of the lookahead oracle's gain (mean J over meta-steps 1..{t_max}); the oracle paid {:.0} extra trajectories per meta-episode for it.",
                fqi.name,
                100.0 * f,
                self.reference.oracle.map(|o| o.extra.mean).unwrap_or(f64::NAN)
            );
        }
    }

    /// Every variant of the learned rule against the thesis's method, paired by seed on
    /// the validation and on the test contexts: what each lever moved.
    fn levers_table(&self, md: &mut String, thesis: &MethodStats) {
        let t = self.t_max;
        let _ = writeln!(
            md,
            "\n## Levers: every variant of the learned rule against {}\n\n\
             | variant | validation mean J@1..{t} | − {0}, paired (validation) | test mean J@1..{t} | − {0}, paired (test) |\n| --- | ---: | ---: | ---: | ---: |",
            thesis.name
        );
        let v_thesis = self.validation_of(&thesis.name);
        for s in self.stats.iter().filter(|s| s.name.starts_with("fqi")) {
            let v = self.validation_of(&s.name);
            let v_paired = match (v, v_thesis) {
                (Some(v), Some(vt)) => v.paired(vt, mean_after_start).show(),
                _ => "—".into(),
            };
            let _ = writeln!(
                md,
                "| {}{} | {} | {v_paired} | {} | {} |",
                s.name,
                if self.chosen_key(&s.name) == Some("fqi") {
                    " **(chosen)**"
                } else {
                    ""
                },
                v.map(|v| v.mean_j.show()).unwrap_or_else(|| "—".into()),
                s.mean_j.show(),
                s.paired(thesis, mean_after_start).show()
            );
        }
    }
}

/// What a paired difference says: above 0, below 0, or not shown, by its 95% interval.
fn paired_verdict(d: &Estimate) -> &'static str {
    if !d.half.is_finite() {
        "no interval (one seed)"
    } else if d.low() > 0.0 {
        "yes (the 95% interval is above 0)"
    } else if d.high() < 0.0 {
        "no: it is lower (the 95% interval is below 0)"
    } else {
        "not shown (the 95% interval contains 0)"
    }
}

/// The y label of every plot of J.
const Y: &str = "J (independent scoring batch)";

/// `(t, v)` points of a curve whose first value is at meta-step `first_t`.
/// The median of `curves` by meta-step (from t = 1), with the 10th to 90th percentile as
/// its band.
fn spread_series(label: &str, curves: &[&[f64]]) -> Series {
    let len = curves.iter().map(|c| c.len()).max().unwrap_or(0);
    let quantile = |v: &[f64], q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    let (mut line, mut band) = (Vec::new(), Vec::new());
    for t in 0..len {
        let mut v: Vec<f64> = curves
            .iter()
            .filter_map(|c| c.get(t).copied())
            .filter(|x| x.is_finite())
            .collect();
        if v.is_empty() {
            continue;
        }
        v.sort_by(f64::total_cmp);
        let x = (t + 1) as f64;
        line.push((x, quantile(&v, 0.5)));
        band.push((x, quantile(&v, 0.1), quantile(&v, 0.9)));
    }
    let mut s = Series::line(label, line, 0);
    s.band = band;
    s
}

fn points(values: &[f64], first_t: usize) -> Vec<(f64, f64)> {
    values
        .iter()
        .enumerate()
        .map(|(t, v)| ((t + first_t) as f64, *v))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimate(mean: f64, half: f64) -> Estimate {
        Estimate { mean, half }
    }

    #[test]
    fn a_paired_difference_counts_only_when_its_interval_excludes_zero() {
        assert_eq!(
            paired_verdict(&estimate(0.5, 0.4)),
            "yes (the 95% interval is above 0)"
        );
        assert_eq!(
            paired_verdict(&estimate(-0.5, 0.4)),
            "no: it is lower (the 95% interval is below 0)"
        );
        assert_eq!(
            paired_verdict(&estimate(0.5, 0.6)),
            "not shown (the 95% interval contains 0)"
        );
        assert_eq!(
            paired_verdict(&estimate(1.0, f64::NAN)),
            "no interval (one seed)"
        );
    }
}
