//! `metastep compare DIR...`: two or more experiments (or runs) side by side.
//!
//! Experiments: each family's choice (made on that experiment's validation contexts, as its
//! report makes it) on the test contexts, mean J over seeds with its 95% interval, and, when
//! the experiments share their seeds, the difference to the first experiment paired by seed.
//! Runs: the final model's curve and the best fixed α of each, one seed each (no interval).
//! Writes `compare.md`, `compare.csv` and `compare.png` into a folder of its own.

use crate::experiment::{csv_bytes, ExperimentDir};
use crate::report::plot::{self, Series};
use crate::report::{chosen_curves, ChosenCurves, Estimate};
use anyhow::{bail, Context};
use clap::Args;
use metastep_common::run::{private_dir, read_scores, unused_path, write_atomic, RunDir, ScoreRow};
use metastep_method::pipeline::mean_after_start;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// `metastep compare`.
#[derive(Debug, Clone, Args)]
pub struct CompareArgs {
    /// Two or more experiment folders, or two or more run folders.
    #[arg(required = true, num_args = 2..)]
    pub dirs: Vec<PathBuf>,
    /// Where the comparison's folder is made.
    #[arg(long, default_value = "runs")]
    pub out: PathBuf,
}

/// One experiment's choices, named for the tables.
struct Side {
    name: String,
    seeds: Vec<usize>,
    base_seed: u64,
    choices: Vec<ChosenCurves>,
}

/// `metastep compare`: writes the comparison and prints where it is.
pub fn compare(args: CompareArgs) -> anyhow::Result<()> {
    let experiments = args
        .dirs
        .iter()
        .filter(|d| ExperimentDir::is_experiment(d))
        .count();
    if experiments != 0 && experiments != args.dirs.len() {
        bail!("compare either experiments or runs, not both: {experiments} of the {} folders are experiments", args.dirs.len());
    }
    let out = new_folder(&args.out)?;
    let written = if experiments == 0 {
        compare_runs(&args.dirs, &out)
    } else {
        compare_experiments(&args.dirs, &out)
    };
    if let Err(e) = written {
        // The folder is this command's own and holds at most a part of a comparison.
        let _ = std::fs::remove_dir_all(&out);
        return Err(e);
    }
    println!("{}", out.join("compare.md").display());
    Ok(())
}

/// `{out}/compare__{timestamp}`, made private.
fn new_folder(out: &Path) -> anyhow::Result<PathBuf> {
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs();
    let dir = unused_path(out, &format!("compare__{stamp}"));
    private_dir(&dir)?;
    Ok(dir)
}

/// The folder's last path component, for tables and legends.
fn short_name(dir: &Path) -> String {
    dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().to_string(),
    )
}

fn read_side(dir: &Path) -> anyhow::Result<Side> {
    let exp = ExperimentDir::open(dir)?;
    let info = exp.info()?;
    let choices = chosen_curves(dir).with_context(|| format!("reading {}", dir.display()))?;
    let seeds = choices
        .first()
        .map(|c| c.seed_curves.keys().copied().collect())
        .unwrap_or_default();
    Ok(Side {
        name: short_name(dir),
        seeds,
        base_seed: info.base_seed,
        choices,
    })
}

fn compare_experiments(dirs: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    let sides: Vec<Side> = dirs
        .iter()
        .map(|d| read_side(d))
        .collect::<anyhow::Result<_>>()?;
    let first = &sides[0];
    let paired = sides
        .iter()
        .all(|s| s.seeds == first.seeds && s.base_seed == first.base_seed);
    let mut md = String::from("# Comparison of experiments\n\n");
    for (k, (s, d)) in sides.iter().zip(dirs).enumerate() {
        let _ = writeln!(md, "{}. `{}` ({} seeds)", k + 1, d.display(), s.seeds.len());
    }
    let _ = writeln!(
        md,
        "\nEach family's method is the one its experiment chose on its validation contexts; \
         the numbers are mean J over meta-steps 1..T on the test contexts, mean over seeds with \
         a 95% Student-t interval. {}\n",
        if paired {
            "The experiments share their seeds, so each difference to experiment 1 is paired by seed."
        } else {
            "The experiments do not share their seeds: no paired differences."
        }
    );
    md += "| family | experiment | method | mean J | vs experiment 1 (paired) |\n|---|---|---|---|---|\n";
    let mut rows = vec![[
        "family",
        "experiment",
        "method",
        "seeds",
        "mean_j",
        "mean_j_ci",
        "paired_diff",
        "paired_diff_ci",
    ]
    .map(String::from)
    .to_vec()];
    for family in first.choices.iter().map(|c| c.family) {
        let base = first.choices.iter().find(|c| c.family == family);
        for (k, s) in sides.iter().enumerate() {
            let Some(c) = s.choices.iter().find(|c| c.family == family) else {
                continue;
            };
            let per_seed: Vec<f64> = c
                .seed_curves
                .values()
                .map(|v| mean_after_start(v))
                .collect();
            let e = Estimate::of(&per_seed);
            let diff = base
                .filter(|_| paired && k > 0)
                .map(|b| paired_difference(c, b));
            let show = diff.map_or("".to_string(), |d| d.show());
            let _ = writeln!(
                md,
                "| {family} | {}. {} | {} | {} | {show} |",
                k + 1,
                s.name,
                c.method,
                e.show()
            );
            rows.push(vec![
                family.to_string(),
                s.name.clone(),
                c.method.clone(),
                per_seed.len().to_string(),
                e.mean.to_string(),
                e.half.to_string(),
                diff.map_or(String::new(), |d| d.mean.to_string()),
                diff.map_or(String::new(), |d| d.half.to_string()),
            ]);
        }
    }
    write_atomic(&out.join("compare.csv"), &csv_bytes(&rows))?;
    plot_experiments(&sides, out)?;
    md += "\n![learned rule and best fixed α of each experiment](compare.png)\n";
    write_atomic(&out.join("compare.md"), md.as_bytes())?;
    Ok(())
}

/// mean over seeds of (mean J of `c` − mean J of `base`), for the seeds both have.
fn paired_difference(c: &ChosenCurves, base: &ChosenCurves) -> Estimate {
    let d: Vec<f64> = c
        .seed_curves
        .iter()
        .filter_map(|(seed, v)| {
            let b = base.seed_curves.get(seed)?;
            Some(mean_after_start(v) - mean_after_start(b))
        })
        .collect();
    Estimate::of(&d)
}

/// The curve over seeds by meta-step with its 95% band.
fn band_series(label: String, curves: &BTreeMap<usize, Vec<f64>>, colour: usize) -> Series {
    let len = curves.values().map(Vec::len).max().unwrap_or(0);
    let (mut line, mut band) = (Vec::new(), Vec::new());
    for t in 0..len {
        let v: Vec<f64> = curves.values().filter_map(|c| c.get(t).copied()).collect();
        let e = Estimate::of(&v);
        line.push((t as f64, e.mean));
        if e.half.is_finite() {
            band.push((t as f64, e.low(), e.high()));
        }
    }
    let mut s = Series::line(label, line, colour);
    if band.len() == len {
        s.band = band;
    }
    s
}

fn plot_experiments(sides: &[Side], out: &Path) -> anyhow::Result<()> {
    let panel = |family: &str, title: &str| {
        let series: Vec<Series> = sides
            .iter()
            .enumerate()
            .filter_map(|(k, s)| {
                let c = s.choices.iter().find(|c| c.family == family)?;
                let label = format!("{}: {}", k + 1, c.method);
                Some(band_series(label, &c.seed_curves, k))
            })
            .collect();
        (title.to_string(), series)
    };
    let panels = [
        panel("fqi", "learned rule (test contexts, 95% band)"),
        panel("fixed", "best fixed α (test contexts, 95% band)"),
    ];
    plot::line_panels(&out.join("compare.png"), &panels, "meta-step", "J")?;
    Ok(())
}

/// A run's curves from its `scores.csv`: the final model's, and its baselines'.
struct RunSide {
    name: String,
    seed: u64,
    final_model: Option<ScoreRow>,
    best_fixed: Option<ScoreRow>,
}

fn read_run(dir: &Path) -> anyhow::Result<RunSide> {
    let run = RunDir::open(dir)?;
    let config = run.config()?;
    if !config.run.evaluate {
        // An experiment's jobs: the experiment scores their rules itself, on its own splits.
        bail!(
            "{} scored nothing (its config has `run.evaluate = false`, as an experiment's \
             jobs do): compare the experiment folders that hold such runs instead",
            dir.display()
        );
    }
    let rows = read_scores(&run.scores_csv())?;
    let best = |pred: &dyn Fn(&ScoreRow) -> bool| {
        rows.iter()
            .filter(|r| pred(r))
            .max_by(|a, b| a.mean_j.total_cmp(&b.mean_j))
            .cloned()
    };
    Ok(RunSide {
        name: short_name(dir),
        seed: config.seed,
        final_model: rows
            .iter()
            .filter(|r| r.version.is_some())
            .max_by_key(|r| r.version)
            .cloned(),
        best_fixed: best(&|r| r.method.starts_with("fixed(")),
    })
}

fn compare_runs(dirs: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    let sides: Vec<RunSide> = dirs
        .iter()
        .map(|d| read_run(d))
        .collect::<anyhow::Result<_>>()?;
    let mut md = String::from("# Comparison of runs\n\n");
    md += "One seed each, so no intervals: for intervals and paired differences compare \
           experiments (`metastep run --seeds K`). Best fixed α is the best on the run's own \
           evaluation contexts.\n\n| run | seed | final model | its mean J | best fixed α | its mean J |\n|---|---|---|---|---|---|\n";
    let mut rows = vec![["run", "seed", "method", "version", "mean_j", "final_j"]
        .map(String::from)
        .to_vec()];
    for s in &sides {
        let show = |r: &Option<ScoreRow>, name: &dyn Fn(&ScoreRow) -> String| {
            r.as_ref().map_or(("none".into(), String::new()), |r| {
                (name(r), format!("{:.3}", r.mean_j))
            })
        };
        let (m, mj) = show(&s.final_model, &|r| format!("v{}", r.version.unwrap_or(0)));
        let (f, fj) = show(&s.best_fixed, &|r| r.method.clone());
        let _ = writeln!(md, "| {} | {} | {m} | {mj} | {f} | {fj} |", s.name, s.seed);
        for r in s.final_model.iter().chain(&s.best_fixed) {
            rows.push(vec![
                s.name.clone(),
                s.seed.to_string(),
                r.method.clone(),
                r.version.map_or(String::new(), |v| v.to_string()),
                r.mean_j.to_string(),
                r.final_j.to_string(),
            ]);
        }
    }
    write_atomic(&out.join("compare.csv"), &csv_bytes(&rows))?;
    let curve = |r: &ScoreRow| {
        r.curve
            .iter()
            .enumerate()
            .map(|(t, j)| (t as f64, *j))
            .collect()
    };
    let series = |pick: fn(&RunSide) -> &Option<ScoreRow>| -> Vec<Series> {
        sides
            .iter()
            .enumerate()
            .filter_map(|(k, s)| {
                let r = pick(s).as_ref()?;
                Some(Series::line(format!("{}: {}", k + 1, s.name), curve(r), k))
            })
            .collect()
    };
    let panels = [
        ("final model".to_string(), series(|s| &s.final_model)),
        ("best fixed α".to_string(), series(|s| &s.best_fixed)),
    ];
    plot::line_panels(&out.join("compare.png"), &panels, "meta-step", "mean J")?;
    md += "\n![the final model and the best fixed α of each run](compare.png)\n";
    write_atomic(&out.join("compare.md"), md.as_bytes())?;
    Ok(())
}
