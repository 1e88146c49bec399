//! ε-greedy exploration on the latest learned model: the data of later rounds.

use super::{Greedy, MetaStateRule, StepChoice, Uniform};
use crate::rng::Rng;
use rand::Rng as _;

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

impl MetaStateRule for EpsilonGreedy {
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
    fn chooses_meta_action(&self) -> bool {
        true
    }
}
