//! The best a linear policy reaches on one context: the ceiling that regret to the
//! per-context optimum is measured against (how far from optimal a rule ends is then a
//! number, not an impression).
//!
//! A search over θ on a grid, refined in rounds around the best point so far; every point's
//! J is a batch mean, so the winner's J is biased upward by the max over noisy estimates.
//! The returned J is therefore the winner's score on a fresh, larger batch: an unbiased
//! estimate of a policy that exists, hence a lower bound of the optimum.

use crate::config::{OptimumConfig, OptimumSearch, ValidConfig};
use crate::npg::sample_mean_return;
use crate::rng::{self, purpose};
use crate::Result;
use rayon::prelude::*;

/// The best policy found on a context.
#[derive(Debug, Clone, PartialEq)]
pub struct Optimum {
    /// Its parameters θ.
    pub theta: Vec<f64>,
    /// Its J on `score_batch` fresh trajectories.
    pub j: f64,
}

/// Every point of a `points`-per-axis grid over the box `[low, high]`.
fn grid(low: &[f64], high: &[f64], points: usize) -> Vec<Vec<f64>> {
    let axis = |d: usize| crate::schedule::grid(low[d], high[d], points);
    let mut out = vec![Vec::new()];
    for d in 0..low.len() {
        out = out
            .into_iter()
            .flat_map(|p| {
                axis(d).into_iter().map(move |v| {
                    let mut q = p.clone();
                    q.push(v);
                    q
                })
            })
            .collect();
    }
    out
}

/// J(θ) on `n` trajectories of `context` from the stream `path` of `seed`.
fn score(
    config: &ValidConfig,
    context: &[f64],
    theta: &[f64],
    n: usize,
    seed: u64,
    path: &[u64],
) -> Result<f64> {
    let mut task = config.task();
    sample_mean_return(&mut task, context, theta, n, &mut rng::derive(seed, path))
}

/// The best linear policy of `config`'s task on `context` by the search `search`; `key`
/// names the context in the random streams (so that every context searches with its own).
pub fn best_linear_policy(
    config: &ValidConfig,
    search: &OptimumConfig,
    context: &[f64],
    key: u64,
) -> Result<Optimum> {
    let _span = tracing::info_span!("optimum", key).entered();
    let best = match search.search {
        OptimumSearch::Grid => grid_search(config, search, context, key)?,
        OptimumSearch::Cem => cross_entropy(config, search, context, key)?,
    };
    let path = [purpose::OPTIMUM, key, u64::MAX];
    let j = score(
        config,
        context,
        &best,
        search.score_batch,
        config.seed,
        &path,
    )?;
    Ok(Optimum { theta: best, j })
}

/// The best of `points` by their J on `search.batch` trajectories each (round `round`'s
/// streams), with the J of every point.
fn score_all(
    config: &ValidConfig,
    search: &OptimumConfig,
    (context, key, round): (&[f64], u64, usize),
    points: &[Vec<f64>],
) -> Result<Vec<f64>> {
    points
        .par_iter()
        .enumerate()
        .map(|(i, theta)| {
            let path = [purpose::OPTIMUM, key, round as u64, i as u64];
            score(config, context, theta, search.batch, config.seed, &path)
        })
        .collect()
}

/// The grid search, refined in rounds: the best θ by its batch J.
fn grid_search(
    config: &ValidConfig,
    search: &OptimumConfig,
    context: &[f64],
    key: u64,
) -> Result<Vec<f64>> {
    let (mut low, mut high) = (search.low.clone(), search.high.clone());
    let mut best = (low.clone(), f64::NEG_INFINITY);
    for round in 0..search.rounds {
        let points = grid(&low, &high, search.points);
        let js = score_all(config, search, (context, key, round), &points)?;
        for (theta, j) in points.into_iter().zip(js) {
            if j > best.1 {
                best = (theta, j);
            }
        }
        // The next round's box: two of this round's grid steps around the best point.
        for d in 0..low.len() {
            let step = (high[d] - low[d]) / (search.points.max(2) - 1) as f64;
            low[d] = best.0[d] - 2.0 * step;
            high[d] = best.0[d] + 2.0 * step;
        }
    }
    Ok(best.0)
}

/// The cross-entropy method (Rubinstein 1999): each round draws `points` θ from a diagonal
/// Gaussian (first centred on the box with a quarter of its width as deviation), scores
/// them, and fits the next Gaussian to the best eighth; the deviation keeps a floor of a
/// thousandth of the first, so that a round never collapses onto one point. The best θ
/// seen, by its batch J.
fn cross_entropy(
    config: &ValidConfig,
    search: &OptimumConfig,
    context: &[f64],
    key: u64,
) -> Result<Vec<f64>> {
    use rand_distr::{Distribution, StandardNormal};
    let p = search.low.len();
    let mut mean: Vec<f64> = (0..p)
        .map(|d| 0.5 * (search.low[d] + search.high[d]))
        .collect();
    let first: Vec<f64> = (0..p)
        .map(|d| 0.25 * (search.high[d] - search.low[d]))
        .collect();
    let mut std = first.clone();
    let elites = (search.points / 8).max(2);
    let mut best = (mean.clone(), f64::NEG_INFINITY);
    for round in 0..search.rounds {
        let mut rng = rng::derive(
            config.seed,
            &[purpose::OPTIMUM, key, round as u64, u64::MAX],
        );
        let points: Vec<Vec<f64>> = (0..search.points)
            .map(|_| {
                (0..p)
                    .map(|d| {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        mean[d] + std[d] * z
                    })
                    .collect()
            })
            .collect();
        let js = score_all(config, search, (context, key, round), &points)?;
        let mut order: Vec<usize> = (0..points.len()).collect();
        order.sort_by(|&a, &b| js[b].total_cmp(&js[a]));
        if js[order[0]] > best.1 {
            best = (points[order[0]].clone(), js[order[0]]);
        }
        let top = &order[..elites];
        for d in 0..p {
            let m = top.iter().map(|&i| points[i][d]).sum::<f64>() / elites as f64;
            let var = top.iter().map(|&i| (points[i][d] - m).powi(2)).sum::<f64>() / elites as f64;
            mean[d] = m;
            std[d] = var.sqrt().max(1e-3 * first[d]);
        }
    }
    Ok(best.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::env::EnvKind;

    #[test]
    fn the_grid_covers_the_box() {
        let g = grid(&[0.0, 10.0], &[1.0, 12.0], 3);
        assert_eq!(g.len(), 9);
        assert_eq!(g[0], vec![0.0, 10.0]);
        assert_eq!(g[8], vec![1.0, 12.0]);
    }

    #[test]
    fn the_search_beats_every_policy_a_meta_episode_starts_from() {
        let config = Config::for_env(EnvKind::Minigolf);
        let search = OptimumConfig {
            search: OptimumSearch::Grid,
            low: vec![-1.0, -2.0],
            high: vec![2.0, 5.0],
            points: 9,
            batch: 40,
            rounds: 2,
            score_batch: 400,
        };
        let context = [0.85, 0.13];
        let config = config.check().unwrap();
        let best = best_linear_policy(&config, &search, &context, 0).unwrap();
        // Far better than the policies θ₀ is drawn from, scored the same way.
        for theta in [[-1.0, -2.0], [0.5, 0.75], [2.0, 3.5]] {
            let j = score(&config, &context, &theta, 400, 0, &[99]).unwrap();
            assert!(best.j > j, "{best:?} against θ {theta:?} with J {j}");
        }
        // The same search gives the same answer.
        assert_eq!(
            best_linear_policy(&config, &search, &context, 0).unwrap(),
            best
        );
        // The cross-entropy method on the same budget finds a policy as good, within the
        // scoring batch's noise, and is as reproducible.
        let cem = OptimumConfig {
            search: OptimumSearch::Cem,
            points: 40,
            rounds: 4,
            ..search
        };
        let by_cem = best_linear_policy(&config, &cem, &context, 0).unwrap();
        assert!(by_cem.j > best.j - 1.0, "{by_cem:?} against {best:?}");
        assert_eq!(
            best_linear_policy(&config, &cem, &context, 0).unwrap(),
            by_cem
        );
    }
}
