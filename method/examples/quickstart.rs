//! The method end to end on Navigation2D with small settings: Phase 1 data, double-clipped
//! FQI, and the greedy rule of every FQI iteration against fixed step sizes and α/t on
//! held-out contexts, with common random numbers.
//!
//! ```text
//! cargo run --release -p metastep-method --example quickstart
//! ```

use metastep_method::config::Config;
use metastep_method::env::EnvKind;
use metastep_method::fqi::FqiModel;
use metastep_method::pipeline;
use metastep_method::schedule::{Decreasing, Fixed, Greedy, StepSizeRule};
use metastep_method::tuple::Dataset;
use std::sync::Arc;
use std::time::Instant;

fn main() -> Result<(), metastep_method::Error> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let mut config = Config::for_env(EnvKind::Nav2d);
    config.data.meta_episodes = 1000;
    config.data.meta_horizon = 10;
    config.npg.batch_size = 30;
    config.fqi.iterations = 4;
    config.eval.contexts = 20;
    config.eval.meta_horizon = 20;
    let config = config.check()?;

    let start = Instant::now();
    eprintln!(
        "Phase 1: {} meta-episodes x {} meta-steps on {} (h ~ U({}, {}))",
        config.data.meta_episodes,
        config.data.meta_horizon,
        config.env,
        config.meta.h_min,
        config.meta.h_max
    );
    let generated = pipeline::generate(&config, 0, 0..config.data.meta_episodes as u64);
    let data = Dataset::from_tuples(&generated.tuples)?;
    eprintln!(
        "         {} tuples, {} guarded steps, {} failed meta-episodes ({:.1} s)",
        data.len(),
        generated.guarded,
        generated.failed_episodes,
        start.elapsed().as_secs_f64()
    );

    let t = Instant::now();
    eprintln!(
        "Phase 2: FQI, {} iterations, 2 x {} trees, lambda {}, gamma {}",
        config.fqi.iterations, config.fqi.trees.n_trees, config.fqi.lambda, config.fqi.gamma
    );
    let model = Arc::new(FqiModel::fit(
        &data,
        &config.fqi,
        (config.meta.h_min, config.meta.h_max),
        config.seed,
    )?);
    eprintln!("         done ({:.1} s)", t.elapsed().as_secs_f64());

    let t = Instant::now();
    let greedy: Vec<Greedy> = (0..config.fqi.iterations)
        .map(|iteration| Greedy {
            model: model.clone(),
            iteration,
            version: None,
        })
        .collect();
    let fixed: Vec<Fixed> = config.eval.fixed_alphas.iter().map(|&a| Fixed(a)).collect();
    let decreasing = Decreasing(config.eval.decreasing_alpha);
    let mut rules: Vec<&dyn StepSizeRule> = greedy.iter().map(|g| g as &dyn StepSizeRule).collect();
    rules.extend(fixed.iter().map(|f| f as &dyn StepSizeRule));
    rules.push(&decreasing);
    eprintln!(
        "Phase 3: {} rules on {} held-out contexts, {} meta-steps each",
        rules.len(),
        config.eval.contexts,
        config.eval.meta_horizon
    );
    let eval = pipeline::evaluate(&config, &rules);
    eprintln!("         done ({:.1} s)\n", t.elapsed().as_secs_f64());

    println!(
        "Mean J over {} held-out Nav2D contexts (higher is better):",
        config.eval.contexts
    );
    print!("{}", eval.table());
    let importances = model.feature_importances(config.fqi.iterations - 1);
    let mut ranked: Vec<(String, f64)> = config
        .feature_names()
        .into_iter()
        .zip(importances)
        .collect();
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!(
        "\nFeature importances (last iteration): {}",
        ranked
            .iter()
            .map(|(n, v)| format!("{n} {v:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    eprintln!("\nTotal {:.1} s", start.elapsed().as_secs_f64());
    Ok(())
}
