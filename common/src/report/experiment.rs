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

use super::plot::{self, Series};
use crate::config::Config;
use crate::experiment::{self, ExperimentDir, ExperimentInfo, FQI, HOOF, ORACLE};
use crate::pipeline::mean_after_start;
use crate::run::write_atomic;
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// Two-sided 97.5% Student-t quantiles for 1..=30 degrees of freedom.
const T975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

/// A mean over seeds with the half-width of its 95% confidence interval (NaN with fewer
/// than two seeds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// The mean.
    pub mean: f64,
    /// Half-width of the 95% Student-t interval.
    pub half: f64,
}

impl Estimate {
    /// The mean and 95% interval of `values` (NaNs left out).
    pub fn of(values: &[f64]) -> Estimate {
        let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        let n = v.len();
        if n == 0 {
            return Estimate {
                mean: f64::NAN,
                half: f64::NAN,
            };
        }
        let mean = v.iter().sum::<f64>() / n as f64;
        if n < 2 {
            return Estimate {
                mean,
                half: f64::NAN,
            };
        }
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let t = T975.get(n - 2).copied().unwrap_or(1.96);
        Estimate {
            mean,
            half: t * (var / n as f64).sqrt(),
        }
    }
    /// Lower end of the interval.
    pub fn low(&self) -> f64 {
        self.mean - self.half
    }
    /// Upper end of the interval.
    pub fn high(&self) -> f64 {
        self.mean + self.half
    }
    /// Whether this interval lies wholly above `other`'s.
    pub fn above(&self, other: &Estimate) -> bool {
        self.low() > other.high()
    }
    fn show(&self) -> String {
        if self.half.is_finite() {
            format!("{:.3} ± {:.3}", self.mean, self.half)
        } else {
            format!("{:.3}", self.mean)
        }
    }
}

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

fn read_evaluations(path: &Path) -> Result<Evaluations> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h == experiment::EVALUATIONS_HEADER => {}
        _ => {
            return Err(Error::Parse {
                path: path.to_path_buf(),
                line: 1,
                message: format!("header must be `{}`", experiment::EVALUATIONS_HEADER),
            })
        }
    }
    let mut ev = Evaluations {
        methods: Vec::new(),
        seeds: Vec::new(),
        episodes: BTreeMap::new(),
    };
    for (k, line) in lines.filter(|(_, l)| !l.trim().is_empty()) {
        let bad = |m: &str| Error::Parse {
            path: path.to_path_buf(),
            line: k + 1,
            message: m.to_string(),
        };
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 7 {
            return Err(bad("expected 7 fields"));
        }
        let int = |s: &str| s.parse::<usize>().map_err(|_| bad("not a count"));
        let (seed, context, t) = (int(f[0])?, int(f[2])?, int(f[3])?);
        let j: f64 = f[4].parse().map_err(|_| bad("J is not a number"))?;
        let m = match ev.methods.iter().position(|m| m == f[1]) {
            Some(m) => m,
            None => {
                ev.methods.push(f[1].to_string());
                ev.methods.len() - 1
            }
        };
        if !ev.seeds.contains(&seed) {
            ev.seeds.push(seed);
        }
        let e = ev
            .episodes
            .entry((m, seed))
            .or_default()
            .entry(context)
            .or_default();
        if t != e.j.len() {
            return Err(bad("meta-steps of a context must follow each other from 0"));
        }
        e.j.push(j);
        if t > 0 {
            e.h.push(f[5].parse().map_err(|_| bad("h is not a number"))?);
            e.extra = f[6].parse().map_err(|_| bad("not a count"))?;
        }
    }
    ev.seeds.sort_unstable();
    Ok(ev)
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
struct MethodStats {
    name: String,
    /// J by t over seeds.
    curve: Vec<Estimate>,
    /// Regret by t over seeds.
    regret: Vec<Estimate>,
    /// Mean h by meta-step t = 1..T.
    step_size: Vec<Estimate>,
    /// Mean J over t = 1..T.
    mean_j: Estimate,
    /// Mean regret over t = 1..T.
    mean_regret: Estimate,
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

fn method_stats(ev: &Evaluations, drop: f64) -> Vec<MethodStats> {
    // The best J seen on each (seed, context), over every method and step.
    let mut best: BTreeMap<(usize, usize), f64> = BTreeMap::new();
    for (&(_, seed), contexts) in &ev.episodes {
        for (&k, e) in contexts {
            let b = best.entry((seed, k)).or_insert(f64::NEG_INFINITY);
            *b = e.j.iter().copied().fold(*b, f64::max);
        }
    }
    let by_t = |per_seed: &[Vec<f64>]| -> Vec<Estimate> {
        let len = per_seed.iter().map(Vec::len).max().unwrap_or(0);
        (0..len)
            .map(|t| {
                let v: Vec<f64> = per_seed.iter().filter_map(|c| c.get(t).copied()).collect();
                Estimate::of(&v)
            })
            .collect()
    };
    ev.methods
        .iter()
        .enumerate()
        .map(|(m, name)| {
            let (mut curves, mut regrets, mut hs) = (Vec::new(), Vec::new(), Vec::new());
            let (mut drops, mut extra) = (Vec::new(), Vec::new());
            let mut seed_curves = BTreeMap::new();
            for &seed in &ev.seeds {
                let Some(contexts) = ev.episodes.get(&(m, seed)) else {
                    continue;
                };
                let curve = mean_by_t(contexts.values().map(|e| e.j.clone()));
                seed_curves.insert(seed, curve.clone());
                curves.push(curve);
                regrets.push(mean_by_t(contexts.iter().map(|(k, e)| {
                    let b = best[&(seed, *k)];
                    e.j.iter().map(|j| b - j).collect()
                })));
                hs.push(mean_by_t(contexts.values().map(|e| e.h.clone())));
                let n = contexts.len() as f64;
                drops.push(
                    contexts
                        .values()
                        .map(|e| e.j.windows(2).filter(|w| w[0] - w[1] > drop).count() as f64)
                        .sum::<f64>()
                        / n,
                );
                extra.push(contexts.values().map(|e| e.extra as f64).sum::<f64>() / n);
            }
            MethodStats {
                name: name.clone(),
                curve: by_t(&curves),
                regret: by_t(&regrets),
                step_size: by_t(&hs),
                mean_j: Estimate::of(
                    &curves
                        .iter()
                        .map(|c| mean_after_start(c))
                        .collect::<Vec<_>>(),
                ),
                mean_regret: Estimate::of(
                    &regrets
                        .iter()
                        .map(|c| mean_after_start(c))
                        .collect::<Vec<_>>(),
                ),
                drops: Estimate::of(&drops),
                extra: Estimate::of(&extra),
                seed_curves,
            }
        })
        .collect()
}

/// Mean importance of each (model, feature) over seeds, in first-appearance order.
fn read_importances(path: &Path) -> Result<Vec<(String, String, Estimate)>> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut order: Vec<(String, String)> = Vec::new();
    let mut values: BTreeMap<(String, String), Vec<f64>> = BTreeMap::new();
    for (k, line) in text.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let v = match (f.len(), f.last().map(|v| v.parse::<f64>())) {
            (4, Some(Ok(v))) => v,
            _ => {
                return Err(Error::Parse {
                    path: path.to_path_buf(),
                    line: k + 1,
                    message: "expected seed,model,feature,importance".into(),
                })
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
    let mut out = String::from("method,t,mean,ci_low,ci_high\n");
    for s in stats {
        for (i, e) in pick(s).iter().enumerate() {
            let _ = writeln!(
                out,
                "{},{},{},{},{}",
                s.name,
                i + first_t,
                e.mean,
                e.low(),
                e.high()
            );
        }
    }
    write_atomic(path, out.as_bytes())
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

/// The report's answer to "does `a` beat `b`" on two estimates.
fn verdict(a: &Estimate, b: &Estimate) -> &'static str {
    if !(a.half.is_finite() && b.half.is_finite()) {
        "no interval (one seed)"
    } else if a.above(b) {
        "yes (the intervals do not overlap)"
    } else if b.above(a) {
        "no: it is lower (the intervals do not overlap)"
    } else {
        "not shown: the intervals overlap"
    }
}

/// Rebuilds the metric CSVs, the plots and `report.md` of the experiment in `root`.
pub fn write_experiment_report(root: &Path) -> Result<()> {
    let dir = ExperimentDir::open(root)?;
    let config = dir.config()?;
    let info = dir.info()?;
    let ev = read_evaluations(&dir.evaluations_csv())?;
    if ev.methods.is_empty() {
        return Err(Error::Parse {
            path: dir.evaluations_csv(),
            line: 1,
            message: "no scored seed yet".into(),
        });
    }
    let stats = method_stats(&ev, config.eval.drop);
    let importances = read_importances(&dir.importances_csv())?;
    let find = |name: &str| stats.iter().find(|s| s.name == name);
    let best_fixed = stats
        .iter()
        .filter(|s| s.name.starts_with("fixed("))
        .max_by(|a, b| a.mean_j.mean.total_cmp(&b.mean_j.mean));
    let j0 = stats
        .first()
        .map(|s| at(&s.curve, 0).mean)
        .unwrap_or(f64::NAN);
    let reference = Reference {
        j0,
        oracle: find(ORACLE),
    };
    let t_max = stats.iter().map(|s| s.curve.len()).max().unwrap_or(1) - 1;

    // Metric CSVs.
    write_curve_csv(&root.join("curves.csv"), &stats, |s| &s.curve, 0)?;
    write_curve_csv(&root.join("regret.csv"), &stats, |s| &s.regret, 0)?;
    write_curve_csv(&root.join("step_sizes.csv"), &stats, |s| &s.step_size, 1)?;
    let checkpoints = super::checkpoints(t_max);
    let mut csv = String::from("method,best_fixed,mean_j,mean_j_ci");
    for t in &checkpoints {
        let _ = write!(csv, ",j{t},j{t}_ci");
    }
    csv += ",regret,regret_ci,drops,drops_ci,steps_to_90_oracle,oracle_gain_fraction,extra_trajectories\n";
    for s in &stats {
        let is_best = best_fixed.is_some_and(|b| b.name == s.name);
        let _ = write!(
            csv,
            "{},{is_best},{},{}",
            s.name, s.mean_j.mean, s.mean_j.half
        );
        for &t in &checkpoints {
            let e = at(&s.curve, t);
            let _ = write!(csv, ",{},{}", e.mean, e.half);
        }
        let _ = writeln!(
            csv,
            ",{},{},{},{},{},{},{}",
            s.mean_regret.mean,
            s.mean_regret.half,
            s.drops.mean,
            s.drops.half,
            opt(reference.steps_to_90(s)),
            opt(reference.gain_fraction(s)),
            s.extra.mean
        );
    }
    write_atomic(&root.join("summary.csv"), csv.as_bytes())?;
    let mut csv = String::from("model,feature,mean,ci_low,ci_high\n");
    for (model, feature, e) in &importances {
        let _ = writeln!(csv, "{model},{feature},{},{},{}", e.mean, e.low(), e.high());
    }
    write_atomic(&root.join("importances_summary.csv"), csv.as_bytes())?;

    // Plots.
    let plots = root.join("plots");
    std::fs::create_dir_all(&plots).map_err(|source| Error::Io {
        path: plots.clone(),
        source,
    })?;
    let group = |names: &[&str]| -> Vec<Series> {
        names
            .iter()
            .filter_map(|n| find(n))
            .enumerate()
            .map(|(c, s)| estimate_series(&s.name, &s.curve, 0, c, true))
            .collect()
    };
    let mut written: Vec<(&str, String)> = Vec::new();
    let y = "J (independent scoring batch)";
    // Per-context curves of the first seed, the seed's Figs 5.2/5.3.
    let first_seed = ev.seeds[0];
    let per_context = |name: &str| -> Vec<Series> {
        let Some(m) = ev.methods.iter().position(|n| n == name) else {
            return Vec::new();
        };
        let contexts = &ev.episodes[&(m, first_seed)];
        let mut series: Vec<Series> = contexts
            .values()
            .map(|e| {
                Series::thin(
                    e.j.iter()
                        .enumerate()
                        .map(|(t, j)| (t as f64, *j))
                        .collect(),
                    None,
                )
            })
            .collect();
        let mean = mean_by_t(contexts.values().map(|e| e.j.clone()));
        series.push(Series {
            width: 3,
            ..Series::line(
                "mean",
                mean.into_iter()
                    .enumerate()
                    .map(|(t, j)| (t as f64, j))
                    .collect(),
                0,
            )
        });
        series
    };
    let mut panels = Vec::new();
    if let Some(b) = best_fixed {
        panels.push((
            format!("{} (best fixed), seed {first_seed}", b.name),
            per_context(&b.name),
        ));
    }
    panels.push((format!("FQI, seed {first_seed}"), per_context(FQI)));
    plot::line_panels(
        &plots.join("returns_per_context.png"),
        &panels,
        "meta-step",
        y,
    )?;
    written.push((
        "returns_per_context.png",
        "J per held-out context (grey) and their mean, best fixed α and FQI".into(),
    ));

    // Step sizes: FQI per context, and mean h of the adaptive rules.
    let fqi_h = ev.methods.iter().position(|n| n == FQI).map(|m| {
        ev.episodes[&(m, first_seed)]
            .values()
            .map(|e| {
                Series::thin(
                    e.h.iter()
                        .enumerate()
                        .map(|(t, h)| ((t + 1) as f64, *h))
                        .collect(),
                    Some(0),
                )
            })
            .collect::<Vec<_>>()
    });
    let mean_h: Vec<Series> = [FQI, ORACLE, HOOF]
        .iter()
        .filter_map(|n| find(n))
        .enumerate()
        .map(|(c, s)| estimate_series(&s.name, &s.step_size, 1, c, true))
        .collect();
    plot::line_panels(
        &plots.join("step_sizes.png"),
        &[
            (
                format!("h chosen by FQI per context, seed {first_seed}"),
                fqi_h.unwrap_or_default(),
            ),
            ("mean h chosen".into(), mean_h),
        ],
        "meta-step",
        "step size h",
    )?;
    written.push(("step_sizes.png", "step sizes chosen".into()));

    let k = (1..)
        .take_while(|k| find(&experiment::fqi_iteration(*k)).is_some())
        .count();
    let iterations: Vec<String> = (1..=k)
        .map(experiment::fqi_iteration)
        .chain([FQI.to_string()])
        .collect();
    let names: Vec<&str> = iterations.iter().map(String::as_str).collect();
    plot::line_panels(
        &plots.join("fqi_iterations.png"),
        &[(
            format!("FQI iterations 1..{} (fqi = the last)", k + 1),
            group(&names),
        )],
        "meta-step",
        y,
    )?;
    written.push(("fqi_iterations.png", "FQI iterations compared".into()));

    let alpha_t = format!("{}/t", config.eval.decreasing_alpha);
    let mut main: Vec<&str> = vec![FQI];
    if let Some(b) = best_fixed {
        main.push(&b.name);
    }
    main.extend([alpha_t.as_str(), HOOF, ORACLE]);
    let regret: Vec<Series> = main
        .iter()
        .filter_map(|n| find(n))
        .enumerate()
        .map(|(c, s)| estimate_series(&s.name, &s.regret, 0, c, false))
        .collect();
    plot::line_panels(
        &plots.join("baselines.png"),
        &[
            (
                "FQI against the baselines (95% CI over seeds)".into(),
                group(&main),
            ),
            ("regret to the best J seen per context".into(), regret),
        ],
        "meta-step",
        y,
    )?;
    written.push((
        "baselines.png",
        "FQI against every baseline, with 95% CI bands, and regret".into(),
    ));

    // FQI against the methods whose names pass a filter, one plot each.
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
            |n| n.starts_with("fqi[") && !n.starts_with("fqi[theta"),
        ),
    ];
    for (file, title, caption, keep) in against_fqi {
        let names: Vec<&str> = std::iter::once(FQI)
            .chain(stats.iter().map(|s| s.name.as_str()).filter(|n| keep(n)))
            .collect();
        plot::line_panels(
            &plots.join(file),
            &[(title.into(), group(&names))],
            "meta-step",
            y,
        )?;
        written.push((file, caption.into()));
    }

    let main_imp: Vec<&(String, String, Estimate)> =
        importances.iter().filter(|i| i.0 == FQI).collect();
    if !main_imp.is_empty() {
        let labels: Vec<String> = main_imp.iter().map(|i| i.1.clone()).collect();
        let values: Vec<f64> = main_imp.iter().map(|i| i.2.mean).collect();
        plot::bars(
            &plots.join("importances.png"),
            "feature importances of FQI's last iteration (mean over seeds)",
            &labels,
            &values,
            "importance",
        )?;
        written.push(("importances.png", "feature importances".into()));
    }

    let md = markdown(
        &config,
        &info,
        &ev,
        &stats,
        &checkpoints,
        best_fixed,
        &reference,
        &importances,
        &written,
    );
    write_atomic(&root.join("report.md"), md.as_bytes())
}

#[allow(clippy::too_many_arguments)]
fn markdown(
    config: &Config,
    info: &ExperimentInfo,
    ev: &Evaluations,
    stats: &[MethodStats],
    checkpoints: &[usize],
    best_fixed: Option<&MethodStats>,
    reference: &Reference<'_>,
    importances: &[(String, String, Estimate)],
    plots: &[(&str, String)],
) -> String {
    let find = |name: &str| stats.iter().find(|s| s.name == name);
    let t_max = checkpoints.last().copied().unwrap_or(0);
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
         (oracle's mean J − J₀), with J₀ = {:.3} the common start.\n",
        ev.seeds.len(),
        info.seeds,
        info.base_seed,
        info.base_seed + info.seeds.saturating_sub(1) as u64,
        config.eval.contexts,
        t_max,
        config.eval.score_batch,
        config.eval.drop,
        reference.j0
    );
    let _ = writeln!(md, "## Methods\n");
    let mut header = format!("| method | mean J@1..{t_max} |");
    let mut rule = "| --- | ---: |".to_string();
    for t in checkpoints {
        let _ = write!(header, " J@{t} |");
        rule += " ---: |";
    }
    let _ = writeln!(
        md,
        "{header} regret | drops | steps to 90% oracle | oracle gain fraction | extra trajectories |\n{rule} ---: | ---: | ---: | ---: | ---: |"
    );
    for s in stats {
        let mark = if best_fixed.is_some_and(|b| b.name == s.name) {
            " **(best fixed)**"
        } else {
            ""
        };
        let mut line = format!("| {}{mark} | {} |", s.name, s.mean_j.show());
        for &t in checkpoints {
            let _ = write!(line, " {} |", at(&s.curve, t).show());
        }
        let _ = writeln!(
            md,
            "{line} {} | {} | {} | {} | {:.0} |",
            s.mean_regret.show(),
            s.drops.show(),
            reference
                .steps_to_90(s)
                .map(|t| t.to_string())
                .unwrap_or_else(|| "—".into()),
            reference
                .gain_fraction(s)
                .map(|f| format!("{f:.2}"))
                .unwrap_or_default(),
            s.extra.mean
        );
    }
    let _ = writeln!(md, "\n## Answers\n");
    if let Some(fqi) = find(FQI) {
        let t10 = checkpoints
            .iter()
            .copied()
            .find(|&t| t == 10)
            .unwrap_or(t_max);
        for (label, other) in [
            (
                best_fixed.map(|b| format!("the best fixed α, {}", b.name)),
                best_fixed,
            ),
            (
                find(HOOF).map(|_| "the HOOF-style rule".to_string()),
                find(HOOF),
            ),
        ] {
            if let (Some(label), Some(o)) = (label, other) {
                let _ = writeln!(
                    md,
                    "- Does FQI beat {label}? Mean J over meta-steps 1..{t_max}: {} ({} against {}; paired by seed, FQI − it = {}). At meta-step {t10}: {} ({} against {}; paired {}).",
                    verdict(&fqi.mean_j, &o.mean_j),
                    fqi.mean_j.show(),
                    o.mean_j.show(),
                    fqi.paired(o, mean_after_start).show(),
                    verdict(&at(&fqi.curve, t10), &at(&o.curve, t10)),
                    at(&fqi.curve, t10).show(),
                    at(&o.curve, t10).show(),
                    fqi.paired(o, |c| c.get(t10).copied().unwrap_or(f64::NAN)).show()
                );
            }
        }
        if let Some(f) = reference.gain_fraction(fqi) {
            let _ = writeln!(
                md,
                "- FQI reaches {:.0}% of the lookahead oracle's gain (mean J over meta-steps 1..{t_max}); the oracle paid {:.0} extra trajectories per meta-episode for it.",
                100.0 * f,
                reference.oracle.map(|o| o.extra.mean).unwrap_or(f64::NAN)
            );
        }
        let _ = writeln!(md, "\n## Ablations (same held-out contexts and seeds)\n");
        let _ = writeln!(
            md,
            "| variant | mean J@1..{t_max} | variant − FQI, paired by seed | against FQI |\n| --- | ---: | ---: | --- |"
        );
        for s in stats.iter().filter(|s| s.name.starts_with("fqi[")) {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} |",
                s.name,
                s.mean_j.show(),
                s.paired(fqi, mean_after_start).show(),
                if s.mean_j.above(&fqi.mean_j) {
                    "better (intervals do not overlap)"
                } else if fqi.mean_j.above(&s.mean_j) {
                    "worse (intervals do not overlap)"
                } else {
                    "intervals overlap"
                }
            );
        }
    }
    let main_imp: Vec<_> = importances.iter().filter(|i| i.0 == FQI).collect();
    if !main_imp.is_empty() {
        let mut ranked = main_imp.clone();
        ranked.sort_by(|a, b| b.2.mean.total_cmp(&a.2.mean));
        let _ = writeln!(
            md,
            "\nFeature importances of FQI's last iteration, highest first: {}.",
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn student_t_interval() {
        let e = Estimate::of(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(e.mean, 3.0);
        // s = √2.5, t(0.975, 4) = 2.776.
        assert!((e.half - 2.776 * (2.5f64 / 5.0).sqrt()).abs() < 1e-12);
        assert!(Estimate::of(&[7.0]).half.is_nan());
        assert!(Estimate::of(&[]).mean.is_nan());
        let (a, b) = (
            Estimate {
                mean: 5.0,
                half: 1.0,
            },
            Estimate {
                mean: 2.0,
                half: 1.5,
            },
        );
        assert!(a.above(&b) && !b.above(&a));
        assert_eq!(verdict(&a, &b), "yes (the intervals do not overlap)");
    }
}
