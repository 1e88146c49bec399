//! One rule for every task, leave one family out: for each family of the cross-task suite
//! (`metastep_method::suite`), the task-free rule meta-trained on the other nine, scored on
//! the held-out family's test contexts against every baseline family at its library default
//! and tuned on that family's validation contexts.
//!
//! ```sh
//! cargo run --release -p metastep-report --example leave_one_family_out -- [meta-episodes per family] [seeds] [out dir]
//! ```
//!
//! Defaults: 1000 meta-episodes, 5 seeds, `results/cross-task`. The folder gets
//! `seeds.csv` (each seed's rows, written as each seed ends, so a stopped run keeps the
//! seeds it finished), `table.md` (means over seeds with 95% Student-t intervals, the
//! learned rule's lead paired by seed, the cost of every row) and `leads.png` (the lead over
//! the best tuned rule and over fixed α = h_max, in shares of the best tuned rule's
//! progress from the initial policy).

use metastep_method::registry;
use metastep_method::suite;
use metastep_method::suite::leave_one_out::{run_seed, Fold, Origin};
use metastep_report::plot;
use metastep_report::Estimate;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

type AnyResult<T> = Result<T, Box<dyn std::error::Error>>;

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Appends one seed's rows to `seeds.csv` (started anew with seed 0) and syncs it.
fn write_seed(out: &Path, seed: u64, folds: &[Fold]) -> AnyResult<()> {
    let path = out.join("seeds.csv");
    let fresh = seed == 0 || !path.exists();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(!fresh)
        .write(true)
        .truncate(fresh)
        .open(&path)?;
    let mut w = csv::Writer::from_writer(file);
    if fresh {
        w.write_record([
            "seed",
            "held-out family",
            "rule",
            "baseline family",
            "origin",
            "best tuned",
            "kappa",
            "mean J",
            "initial J",
            "environment steps",
        ])?;
    }
    for f in folds {
        for (i, r) in f.rows.iter().enumerate() {
            w.write_record([
                seed.to_string(),
                f.held_out.to_string(),
                r.rule.clone(),
                r.family.to_string(),
                r.origin.name().to_string(),
                (i == f.best_tuned).to_string(),
                f.kappa.to_string(),
                format!("{:.6}", mean(&r.per_context)),
                format!("{:.6}", mean(&f.start)),
                r.cost.to_string(),
            ])?;
        }
    }
    let file = w.into_inner().map_err(|e| e.to_string())?;
    Ok(file.sync_all()?)
}

/// A row's label in the table: the default's rule, or the tuned family with the members
/// the seeds chose.
fn label(runs: &[Vec<Fold>], f: usize, r: usize) -> String {
    let row = &runs[0][f].rows[r];
    match row.origin {
        Origin::Learned => {
            let mut kappas: Vec<String> = runs.iter().map(|s| s[f].kappa.to_string()).collect();
            kappas.sort();
            kappas.dedup();
            format!("**task-free learned** (κ = {})", kappas.join(", "))
        }
        Origin::Lever => format!("lever: {} (the greedy rule)", row.rule),
        Origin::Default => format!("default {}", row.rule),
        Origin::Tuned => {
            let mut chosen: Vec<&str> = runs.iter().map(|s| s[f].rows[r].rule.as_str()).collect();
            chosen.sort();
            chosen.dedup();
            format!("tuned {} ({})", row.family, chosen.join(", "))
        }
    }
}

/// The learned rule's lead over the row `pick` chooses in fold `f`, paired by seed: in J,
/// and in shares of the best tuned rule's progress from the initial policy (one yardstick
/// per family, whichever row the lead is over, and one that a diverging row cannot shrink
/// to zero).
fn lead(runs: &[Vec<Fold>], f: usize, pick: impl Fn(&Fold) -> usize) -> (Estimate, Estimate) {
    let (mut raw, mut share) = (Vec::new(), Vec::new());
    for s in runs {
        let fold = &s[f];
        let j = |r: usize| mean(&fold.rows[r].per_context);
        let progress = (j(fold.best_tuned) - mean(&fold.start)).abs().max(1e-12);
        raw.push(j(0) - j(pick(fold)));
        share.push((j(0) - j(pick(fold))) / progress);
    }
    (Estimate::of(&raw), Estimate::of(&share))
}

fn verdict(d: &Estimate) -> &'static str {
    if d.low() > 0.0 {
        " (ahead)"
    } else if d.high() < 0.0 {
        " (behind)"
    } else {
        ""
    }
}

fn sci(steps: f64) -> String {
    if steps <= 0.0 {
        return "0".into();
    }
    let e = steps.log10().floor();
    format!("{:.1}e{e}", steps / 10f64.powf(e))
}

/// The table over seeds: per held-out family, every row's mean J, the paired lead and the
/// cost; then the summary of leads over the best tuned rule and fixed α = h_max.
fn table(runs: &[Vec<Fold>], episodes: usize) -> String {
    let mut t = String::new();
    let _ = writeln!(
        t,
        "{} seeds, {episodes} meta-episodes per training family.\n",
        runs.len()
    );
    let _ = writeln!(t, "| held-out family | rule | mean J | learned − rule, paired by seed | environment steps spent before scoring |");
    let _ = writeln!(t, "| --- | --- | ---: | ---: | ---: |");
    for (f, fold) in runs[0].iter().enumerate() {
        for r in 0..fold.rows.len() {
            let j: Vec<f64> = runs
                .iter()
                .map(|s| mean(&s[f].rows[r].per_context))
                .collect();
            let cost = mean(
                &runs
                    .iter()
                    .map(|s| s[f].rows[r].cost as f64)
                    .collect::<Vec<_>>(),
            );
            let cell = if r == 0 {
                String::new()
            } else {
                let d = lead(runs, f, |_| r).0;
                format!("{}{}", d.show(), verdict(&d))
            };
            let name = if r == 0 { fold.held_out } else { "" };
            let _ = writeln!(
                t,
                "| {name} | {} | {} | {cell} | {} |",
                label(runs, f, r),
                Estimate::of(&j).show(),
                sci(cost)
            );
        }
    }
    t
}

fn summary(runs: &[Vec<Fold>]) -> (String, Vec<plot::IntervalRow>) {
    let mut t = String::new();
    let _ = writeln!(t, "| held-out family | learned − best tuned (chosen on validation) | in shares of the best tuned rule's progress | learned − fixed α = h_max | in shares of the best tuned rule's progress |");
    let _ = writeln!(t, "| --- | ---: | ---: | ---: | ---: |");
    let mut rows = Vec::new();
    for (f, fold) in runs[0].iter().enumerate() {
        let (tuned, tuned_share) = lead(runs, f, |fold| fold.best_tuned);
        // The first fixed default is α = h_max (`leave_one_out::defaults`).
        let fixed_row = fold
            .rows
            .iter()
            .position(|r| r.origin == Origin::Default && r.family == "fixed");
        let (fixed, fixed_share) = lead(runs, f, |_| fixed_row.unwrap_or(0));
        let _ = writeln!(
            t,
            "| {} | {}{} | {} | {}{} | {} |",
            fold.held_out,
            tuned.show(),
            verdict(&tuned),
            tuned_share.show(),
            fixed.show(),
            verdict(&fixed),
            fixed_share.show()
        );
        rows.push((fold.held_out.to_string(), vec![tuned_share, fixed_share]));
    }
    (t, rows)
}

fn main() -> AnyResult<()> {
    let mut args = std::env::args().skip(1);
    let episodes: usize = args.next().map_or(Ok(1000), |a| a.parse())?;
    let seeds: u64 = args.next().map_or(Ok(5), |a| a.parse())?;
    let out = args
        .next()
        .map_or_else(|| PathBuf::from("results/cross-task"), PathBuf::from);
    std::fs::create_dir_all(&out)?;
    registry::install(suite::registry()?);
    let families = suite::families();
    let mut runs = Vec::new();
    for seed in 0..seeds {
        let folds = run_seed(&families, episodes, seed, &mut |stage| eprintln!("{stage}"))?;
        write_seed(&out, seed, &folds)?;
        runs.push(folds);
    }
    let (summary, rows) = summary(&runs);
    let text = format!("## The lead over the best tuned rule and over fixed α = h_max\n\n{summary}\n## Every row\n\n{}", table(&runs, episodes));
    std::fs::write(out.join("table.md"), &text)?;
    plot::intervals(
        &out.join("leads.png"),
        "task-free learned rule on a family it never saw",
        &[
            "learned − best tuned rule (chosen on validation)".into(),
            "learned − fixed α = h_max".into(),
        ],
        &rows,
        "paired lead, in shares of the best tuned rule's progress from the initial policy",
    )?;
    print!("{text}");
    eprintln!("wrote {}", out.display());
    Ok(())
}
