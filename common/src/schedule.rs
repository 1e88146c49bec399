//! Step-size rules: how a meta-episode picks h at each meta-step.

use crate::fqi::FqiModel;
use crate::rng::Rng;
use rand::Rng as _;
use std::sync::Arc;

/// A rule that picks the step size h at meta-step `t` (1-based) in meta state `x`.
///
/// Rules hold no per-episode state, so one rule serves many meta-episodes at once; a rule
/// that needs randomness draws it from the `rng` it is given.
pub trait StepSizeRule: Send + Sync {
    /// A short name for tables and plots, e.g. `fixed(5)`.
    fn name(&self) -> String;
    /// The step size for meta-step `t` in meta state `x`, with the model that chose it.
    fn choose(&self, t: usize, x: &[f64], rng: &mut Rng) -> StepChoice;
    /// The step size alone.
    fn step_size(&self, t: usize, x: &[f64], rng: &mut Rng) -> f64 {
        self.choose(t, x, rng).h
    }
}

/// A step size and where it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepChoice {
    /// The step size h.
    pub h: f64,
    /// The Q-model version that chose h; `None` for schedules and random draws.
    pub model_version: Option<u64>,
}

impl StepChoice {
    /// A choice made without a model.
    pub fn plain(h: f64) -> Self {
        StepChoice {
            h,
            model_version: None,
        }
    }
}

/// A constant step size α.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fixed(pub f64);

impl StepSizeRule for Fixed {
    fn name(&self) -> String {
        format!("fixed({})", self.0)
    }
    fn choose(&self, _: usize, _: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice::plain(self.0)
    }
}

/// The seed's linearly decreasing step size α/t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decreasing(pub f64);

impl StepSizeRule for Decreasing {
    fn name(&self) -> String {
        format!("{}/t", self.0)
    }
    fn choose(&self, t: usize, _: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice::plain(self.0 / t.max(1) as f64)
    }
}

/// h ~ U(h_min, h_max): the exploration of Phase 1 (seed Algorithm 10, line 9).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uniform {
    /// Smallest h.
    pub h_min: f64,
    /// Largest h.
    pub h_max: f64,
}

impl StepSizeRule for Uniform {
    fn name(&self) -> String {
        format!("uniform[{}, {}]", self.h_min, self.h_max)
    }
    fn choose(&self, _: usize, _: &[f64], rng: &mut Rng) -> StepChoice {
        StepChoice::plain(self.h_min + (self.h_max - self.h_min) * rng.random::<f64>())
    }
}

/// The greedy rule h* = argmax_h Q(x, h) of one FQI iteration (seed eq. 4.32).
#[derive(Debug, Clone)]
pub struct Greedy {
    /// The learned model.
    pub model: Arc<FqiModel>,
    /// Which iteration's Q (0-based); the last by default.
    pub iteration: usize,
    /// The model's version, recorded in tuples.
    pub version: Option<u64>,
}

impl Greedy {
    /// The greedy rule of the model's last iteration.
    pub fn last(model: Arc<FqiModel>) -> Self {
        let iteration = model.iterations().len() - 1;
        Greedy {
            model,
            iteration,
            version: None,
        }
    }
}

impl StepSizeRule for Greedy {
    fn name(&self) -> String {
        format!("fqi(it {})", self.iteration + 1)
    }
    fn choose(&self, _: usize, x: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice {
            h: self.model.greedy(self.iteration, x).h,
            model_version: self.version,
        }
    }
}

/// With probability 1 − ε the greedy rule of the latest model, otherwise h ~ U(h_min, h_max);
/// uniform while there is no model yet.
#[derive(Debug, Clone)]
pub struct EpsilonGreedy {
    /// The exploration probability ε.
    pub epsilon: f64,
    /// The uniform draw.
    pub uniform: Uniform,
    /// The latest model's greedy rule, once one has arrived.
    pub greedy: Option<Greedy>,
}

impl StepSizeRule for EpsilonGreedy {
    fn name(&self) -> String {
        format!("epsilon-greedy({})", self.epsilon)
    }
    fn choose(&self, t: usize, x: &[f64], rng: &mut Rng) -> StepChoice {
        let explore = rng.random::<f64>() < self.epsilon;
        match &self.greedy {
            Some(g) if !explore => g.choose(t, x, rng),
            _ => self.uniform.choose(t, x, rng),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;

    #[test]
    fn fixed_decreasing_and_uniform() {
        let mut rng = derive(0, &[]);
        assert_eq!(Fixed(2.5).step_size(7, &[], &mut rng), 2.5);
        assert_eq!(Decreasing(8.0).step_size(1, &[], &mut rng), 8.0);
        assert_eq!(Decreasing(8.0).step_size(4, &[], &mut rng), 2.0);
        let u = Uniform {
            h_min: 1.0,
            h_max: 3.0,
        };
        let draws: Vec<f64> = (0..2000).map(|_| u.step_size(1, &[], &mut rng)).collect();
        assert!(draws.iter().all(|h| (1.0..3.0).contains(h)));
        let mean = draws.iter().sum::<f64>() / draws.len() as f64;
        assert!((mean - 2.0).abs() < 0.05, "{mean}");
    }
}
