//! The experiment report's plots: each a method of [`Report`], each written as a PNG.

use super::super::method_stats::mean_by_t;
use super::super::plot::{self, Series};
use super::super::stats::Estimate;
use super::super::Result;
use super::{Plot, Report};
use metastep_common::experiment::fqi_iteration;
use metastep_common::experiment::{DEFAULT_PREFIX, FQI_RESIDUAL, FQI_THESIS, HINDSIGHT, ORACLE};
use std::path::Path;

impl<'a> Report<'a> {
    /// Every plot, into `plots/`; returns what was written, with captions.
    pub(super) fn write_plots(&self) -> Result<Vec<Plot>> {
        let plots = self.root.join("plots");
        metastep_common::run::private_dir(&plots)?;
        let mut written = vec![self.returns_per_context(&plots)?, self.step_sizes(&plots)?];
        written.extend(self.step_kl(&plots)?);
        written.extend(self.fqi_iterations(&plots)?);
        written.push(self.baselines(&plots)?);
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
        let mut names = vec![self.fqi_name(), ORACLE, HINDSIGHT];
        for key in ["hoof", "kl", "ls", "kla"] {
            names.extend(self.chosen_name(key));
        }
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

    /// The exact KL of each step of the chosen rows and the oracle (none for experiments
    /// scored before steps recorded it).
    fn step_kl(&self, plots: &Path) -> Result<Option<Plot>> {
        let mut names: Vec<&str> = self
            .choices
            .iter()
            .map(|c| c.method.name.as_str())
            .collect();
        names.extend([ORACLE, HINDSIGHT]);
        let series: Vec<Series> = self
            .series(&names, |s| &s.kl, 1, true)
            .into_iter()
            .filter(|s| !s.points.is_empty())
            .collect();
        if series.is_empty() {
            return Ok(None);
        }
        plot::line_panels(
            &plots.join("step_kl.png"),
            &[("mean exact KL(π_θ ‖ π_θ′) of each step".into(), series)],
            "meta-step",
            "KL",
        )?;
        Ok(Some((
            "step_kl.png",
            "the exact KL of each step, chosen rows and the oracle".into(),
        )))
    }

    /// FQI's iterations against each other, for the thesis's target and the residual one
    /// (none for a learned rule of one iteration, such as the shipped rule).
    fn fqi_iterations(&self, plots: &Path) -> Result<Option<Plot>> {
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
            .filter(|(_, series)| series.len() > 1)
            .collect();
        if panels.is_empty() {
            return Ok(None);
        }
        plot::line_panels(&plots.join("fqi_iterations.png"), &panels, "meta-step", Y)?;
        Ok(Some((
            "fqi_iterations.png",
            "FQI iterations compared".into(),
        )))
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
        for key in ["kl", "ls", "kla", "hoof"] {
            main.extend(self.chosen_name(key));
        }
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
        let against_fqi: [AgainstFqi; 4] = [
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
            (
                "defaults.png",
                "the baselines at their libraries' defaults",
                "the baselines at their libraries' defaults against the learned rule",
                |n| n.starts_with(DEFAULT_PREFIX),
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
            if names.len() < 2 {
                // Nothing beside the learned rule: an experiment without these rows.
                continue;
            }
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
    pub(super) fn main_importances(&self) -> Vec<&'a (String, String, Estimate)> {
        let model = if self.fqi_name().starts_with(FQI_RESIDUAL) {
            FQI_RESIDUAL
        } else {
            self.thesis.map_or(FQI_THESIS, |s| s.name.as_str())
        };
        self.importances.iter().filter(|i| i.0 == model).collect()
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
