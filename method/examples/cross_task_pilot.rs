//! A pilot of one rule for every task: the task-free learned rule meta-trained on the other
//! built-in families, scored on a family it never saw against the baselines at their usual
//! defaults (no tuning on that family).
//!
//! For each held-out family F of {Navigation2D, Minigolf, CartPole}: uniform-exploration
//! tuples of the task-free meta state (`meta.meta_state = "task-free"`, the log-KL meta action
//! in [10⁻³, 1], the normalised meta reward) from the other two families, pooled into one
//! dataset; double-clipped FQI on it; then on F's 20 test contexts the greedy rule against
//! the trust region and TRPO's line search at δ = 0.01 (as TRPO implementations ship), the
//! KL-adaptive step at 0.008 (rl_games), HOOF at its default bound and fixed α = h_max and
//! h_max / 4. Each seed meta-trains anew on its own tuples and is scored on its own 20 test
//! contexts; standard output has each seed's rows (the lead paired by context), standard
//! error the table over seeds (the lead paired by seed, 95% Student-t intervals).
//!
//! ```sh
//! cargo run --release -p metastep-method --example cross_task_pilot -- [meta-episodes per family] [seeds]
//! ```

use metastep_method::config::{Config, ValidConfig};
use metastep_method::env::EnvKind;
use metastep_method::fqi::FqiModel;
use metastep_method::pipeline::{self, Split};
use metastep_method::schedule::{
    Fixed, Greedy, Hoof, KlAdaptive, LineSearch, StepSizeRule, TrustRegion, KL_ADAPTIVE_FACTOR,
};
use metastep_method::tuple::Dataset;
use std::sync::Arc;

/// A family's configuration with the task-free meta state, action and reward.
fn task_free(env: EnvKind, episodes: usize, seed: u64) -> metastep_method::Result<ValidConfig> {
    let mut c = Config::for_env(env).task_free();
    c.seed = seed;
    c.data.meta_episodes = episodes;
    c.check()
}

/// The baselines at the defaults their libraries ship, on `c`'s family.
fn defaults(c: &ValidConfig) -> Vec<Box<dyn StepSizeRule>> {
    let (h_min, h_max) = (c.meta.h_min, c.meta.h_max);
    let top = c.eval.baseline_h_max(h_max);
    let candidates = metastep_method::schedule::grid(h_min, top, c.eval.candidates);
    vec![
        Box::new(TrustRegion {
            delta: 0.01,
            h_min,
            h_max: top,
        }),
        Box::new(LineSearch::trpo(0.01, top)),
        Box::new(KlAdaptive {
            target: 0.008,
            factor: KL_ADAPTIVE_FACTOR,
            h_min,
            h_max: top,
        }),
        Box::new(Hoof {
            grid: candidates,
            kl_bound: c.eval.hoof_kl,
        }),
        Box::new(Fixed(h_max)),
        Box::new(Fixed(h_max / 4.0)),
    ]
}

/// Mean and 95% half-width (Student t, n − 1 degrees of freedom) of `v`.
fn interval(v: &[f64]) -> (f64, f64) {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    let t = StudentsT::new(0.0, 1.0, n - 1.0).map_or(2.0, |d| d.inverse_cdf(0.975));
    (mean, t * (var / n).sqrt())
}

/// One seed: for each held-out family, each rule's per-context mean J (the learned rule's
/// first), and the meta-training's environment steps.
type SeedScores = Vec<(EnvKind, u64, Vec<(String, Vec<f64>)>)>;

fn one_seed(episodes: usize, seed: u64) -> Result<SeedScores, Box<dyn std::error::Error>> {
    let families = [EnvKind::Nav2d, EnvKind::Minigolf, EnvKind::Cartpole];
    let mut scores = Vec::new();
    for held_out in families {
        let mut tuples = Vec::new();
        let mut steps = 0;
        for (i, &train) in families.iter().enumerate().filter(|(_, f)| **f != held_out) {
            let c = task_free(train, episodes, seed)?;
            let before = metastep_method::npg::env_steps();
            tuples.extend(pipeline::generate(&c, i as u32, 0..episodes as u64).tuples);
            steps += metastep_method::npg::env_steps() - before;
        }
        let c = task_free(held_out, episodes, seed)?;
        let data = Dataset::from_tuples(&tuples)?;
        let model = FqiModel::fit(&data, &c.fqi, c.meta.action_range(), seed)?;
        let learned = Greedy::last(Arc::new(model));
        let baselines = defaults(&c);
        let mut rules: Vec<&dyn StepSizeRule> = vec![&learned];
        rules.extend(baselines.iter().map(|b| b.as_ref()));
        let eval = pipeline::evaluate_in(&c, Split::Test, &rules);
        let mut rows: Vec<(String, Vec<f64>)> = eval
            .curves
            .iter()
            .map(|curve| (curve.method.clone(), curve.scores()))
            .collect();
        rows[0].0 = "task-free learned".into();
        scores.push((held_out, steps, rows));
    }
    Ok(scores)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let episodes: usize = args.next().map_or(Ok(1000), |a| a.parse())?;
    let seeds: u64 = args.next().map_or(Ok(5), |a| a.parse())?;
    let runs: Vec<SeedScores> = (0..seeds)
        .map(|s| one_seed(episodes, s))
        .collect::<Result<_, _>>()?;
    // Per seed and held-out family: each rule's mean J over the test contexts, and the
    // learned rule's lead paired by context.
    println!("seed,held-out family,rule,mean J,paired learned - rule (by context),95% half-width,meta-training environment steps");
    for (seed, run) in runs.iter().enumerate() {
        for (family, steps, rows) in run {
            let ours = &rows[0].1;
            for (rule, theirs) in rows {
                let diff: Vec<f64> = ours.iter().zip(theirs).map(|(a, b)| a - b).collect();
                let (d, hw) = interval(&diff);
                println!(
                    "{seed},{family},{rule},{:.4},{d:+.4},{hw:.4},{steps}",
                    interval(theirs).0
                );
            }
        }
    }
    // Over seeds: each rule's mean J, and the learned rule's lead paired by seed.
    eprintln!("| held-out family | rule (its default) | mean J | paired by seed: learned − rule |");
    eprintln!("| --- | --- | ---: | ---: |");
    for (f, (family, _, rows)) in runs[0].iter().enumerate() {
        for (r, (rule, _)) in rows.iter().enumerate() {
            let mean_j = |run: &SeedScores, r: usize| interval(&run[f].2[r].1).0;
            let (j, hw_j) = interval(&runs.iter().map(|run| mean_j(run, r)).collect::<Vec<_>>());
            let lead: Vec<f64> = runs
                .iter()
                .map(|run| mean_j(run, 0) - mean_j(run, r))
                .collect();
            let (d, hw) = interval(&lead);
            let cell = if r == 0 {
                String::new()
            } else {
                format!("{d:+.3} ± {hw:.3}")
            };
            eprintln!("| {family} | {rule} | {j:.3} ± {hw_j:.3} | {cell} |");
        }
    }
    Ok(())
}
