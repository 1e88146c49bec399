//! The learned rule made cautious where its trees disagree: h = argmax_h Q(x, h) − κ·s(x, h).
//!
//! A model meta-trained on other tasks meets meta states its tuples never covered; there the
//! trees of its ensembles extrapolate each in its own way, and the greedy maximum is drawn
//! to whichever h some of them overrate. Subtracting κ times the trees' spread s(x, h) is
//! the lower-confidence-bound choice of offline RL: a step is taken on the model's word only
//! where its trees agree. κ = 0 is the greedy rule on a grid of h.

use super::{MetaStateRule, StepChoice};
use crate::fqi::FqiModel;
use crate::rng::Rng;
use std::sync::Arc;

/// h = argmax over an even grid of the last iteration's Q(x, h) − κ·s(x, h), with s the
/// pooled standard deviation of both ensembles' trees ([`crate::fqi::DoubleQ::q_and_spread`]).
#[derive(Debug, Clone)]
pub struct Cautious {
    /// The learned model.
    pub model: Arc<FqiModel>,
    /// κ ≥ 0: how many spreads a step's Q is marked down by.
    pub kappa: f64,
    /// Points of the grid over the model's h range, both ends included (≥ 2).
    pub points: usize,
}

impl Cautious {
    /// The cautious rule of `model`'s last iteration on a grid of 65 points.
    pub fn new(model: Arc<FqiModel>, kappa: f64) -> Self {
        Cautious {
            model,
            kappa,
            points: 65,
        }
    }
}

impl MetaStateRule for Cautious {
    fn name(&self) -> String {
        format!("fqi-lcb({})", self.kappa)
    }
    fn choose(&self, _: usize, x: &[f64], _: &mut Rng) -> StepChoice {
        let q = self
            .model
            .iterations()
            .last()
            .expect("a fitted model has an iteration");
        let (lo, hi) = self.model.h_range();
        let lambda = self.model.lambda();
        let mut row: Vec<f64> = x.iter().copied().chain([lo]).collect();
        let last = row.len() - 1;
        let steps = self.points.max(2) - 1;
        let (mut best, mut best_h) = (f64::NEG_INFINITY, lo);
        for i in 0..=steps {
            let h = lo + (hi - lo) * i as f64 / steps as f64;
            row[last] = h;
            let (value, spread) = q.q_and_spread(lambda, &row);
            let score = value - self.kappa * spread;
            if score > best {
                (best, best_h) = (score, h);
            }
        }
        StepChoice {
            h: best_h,
            model_version: None,
        }
    }
    fn deterministic(&self) -> bool {
        true
    }
    fn chooses_meta_action(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tuple::{Dataset, MetaTuple, Provenance};

    /// Tuples where h ∈ [0, 1] pays h with little noise and h ∈ (1, 2] pays 1.5 on average
    /// with a noise that no tree agrees on: greedy goes high, caution stays below 1.
    fn model() -> Arc<FqiModel> {
        let mut rng = crate::rng::derive(5, &[]);
        let tuples: Vec<MetaTuple> = (0..400u64)
            .map(|i| {
                use rand::Rng as _;
                let h: f64 = rng.random_range(0.0..2.0);
                let x = vec![rng.random_range(0.0..1.0)];
                let reward = if h <= 1.0 {
                    h + rng.random_range(-0.01..0.01)
                } else {
                    1.5 + rng.random_range(-3.0..3.0)
                };
                MetaTuple {
                    x: x.clone(),
                    h,
                    x_next: x,
                    reward,
                    j_next: reward,
                    guarded: false,
                    provenance: Provenance {
                        sampler_id: 0,
                        meta_episode: i / 4,
                        step: (i % 4) as u32,
                        seq: i,
                        model_version: None,
                    },
                }
            })
            .collect();
        let data = Dataset::from_tuples(&tuples).unwrap();
        let mut config = crate::config::Config::for_env(crate::env::EnvKind::Nav2d).fqi;
        config.iterations = 1;
        Arc::new(FqiModel::fit(&data, &config, (0.0, 2.0), 1).unwrap())
    }

    #[test]
    fn caution_keeps_the_step_where_the_trees_agree() {
        let m = model();
        let mut rng = crate::rng::derive(0, &[]);
        let x = [0.5];
        let greedy = Cautious::new(Arc::clone(&m), 0.0).choose(0, &x, &mut rng).h;
        let cautious = Cautious::new(m, 2.0).choose(0, &x, &mut rng).h;
        assert!(greedy > 1.0, "greedy {greedy}");
        assert!(cautious <= 1.0 && cautious > 0.8, "cautious {cautious}");
    }
}
