//! The learned rule: the greedy step h* = argmax_h Q(x, h) of an FQI model.

use super::{MetaStateRule, StepChoice};
use crate::fqi::FqiModel;
use crate::rng::Rng;
use std::sync::Arc;

/// The greedy rule h* = argmax_h Q(x, h) of one FQI iteration (thesis eq. 4.32).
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

impl MetaStateRule for Greedy {
    fn name(&self) -> String {
        format!("fqi(it {})", self.iteration + 1)
    }
    fn choose(&self, _: usize, x: &[f64], _: &mut Rng) -> StepChoice {
        StepChoice {
            h: self.model.greedy(self.iteration, x).h,
            model_version: self.version,
        }
    }
    fn deterministic(&self) -> bool {
        true
    }
    fn chooses_meta_action(&self) -> bool {
        true
    }
}
