//! The shipped rule: the task-free rule meta-trained once on every family of the suite.
//!
//! Its tuples are leave one family out's for the same seed ([`train`]), all ten families
//! pooled; its caution κ is the one of [`CAUTION`] with the best mean validation lead over
//! every family, each family's lead measured with a model that had not seen it (the
//! folds of [`prepare`]), so that κ is chosen as each fold of leave one family out chose
//! its own, on validation contexts only. What building it cost, in environment steps, goes
//! with it: a user who never meta-trains pays none of it, and a table that shows the rule
//! says what it cost once.

use super::leave_one_out::{best_caution, prepare, train, Prepared, Training, CAUTION};
use super::Family;
use crate::fqi::FqiModel;
use crate::tuple::Dataset;
use crate::Result;
use serde::{Deserialize, Serialize};

/// What the shipped rule is and what building it cost: the facts beside its model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Card {
    /// The families it was meta-trained on, in suite order.
    pub families: Vec<String>,
    /// Meta-episodes per family.
    pub meta_episodes: usize,
    /// The seed of the families' meta-training and of the fit.
    pub seed: u64,
    /// The tuples it was fit on.
    pub tuples: u64,
    /// Its caution κ ([`crate::schedule::Cautious`]; 0 is the greedy rule).
    pub kappa: f64,
    /// Each κ of [`CAUTION`] with its mean validation lead over the families, in shares of
    /// the best tuned baseline's progress from the initial policy.
    pub caution_leads: Vec<(f64, f64)>,
    /// Environment steps of the families' meta-episodes.
    pub meta_training_steps: u64,
    /// Environment steps of choosing κ: scoring each κ on every family's validation
    /// contexts, and tuning the baselines there as the yardstick of those scores.
    pub choice_steps: u64,
}

/// The shipped rule: its model and its card.
pub struct Pretrained {
    /// The model, fit on every family's tuples (its last FQI iteration: the rule reads no
    /// other).
    pub model: FqiModel,
    /// What it is and cost.
    pub card: Card,
}

/// Meta-trains on every family of `families` for `episodes` meta-episodes of seed `seed`,
/// chooses κ on their validation contexts and fits the model on all their tuples.
/// `progress` hears of each stage as it starts.
pub fn pretrain(
    families: &[Family],
    episodes: usize,
    seed: u64,
    progress: &mut dyn FnMut(&str),
) -> Result<Pretrained> {
    let mut trained: Vec<Training> = Vec::with_capacity(families.len());
    for (i, f) in families.iter().enumerate() {
        progress(&format!(
            "meta-training on {} ({episodes} meta-episodes)",
            f.name
        ));
        trained.push(train(f, i as u32, episodes, seed)?);
    }
    let mut folds: Vec<Prepared> = Vec::with_capacity(families.len());
    for f in families {
        progress(&format!("scoring κ on {}'s validation contexts", f.name));
        folds.push(prepare(&trained, f, seed)?);
    }
    let all: Vec<&Prepared> = folds.iter().collect();
    let (kappa, caution_cost) = best_caution(&all);
    let caution_leads = CAUTION
        .iter()
        .enumerate()
        .map(|(k, &kappa)| {
            let leads: Vec<f64> = folds.iter().map(|p| p.caution()[k]).collect();
            (kappa, leads.iter().sum::<f64>() / leads.len().max(1) as f64)
        })
        .collect();
    progress("fitting the model on every family's tuples");
    let config = families
        .first()
        .ok_or_else(|| crate::Error::config("families", "must name at least one family"))?
        .config(episodes.max(1), seed)?;
    let data = Dataset::from_tuples(trained.iter().flat_map(|t| &t.tuples))?;
    let model =
        FqiModel::fit(&data, &config.fqi, config.meta.action_range(), seed)?.last_iteration_only();
    Ok(Pretrained {
        model,
        card: Card {
            families: families.iter().map(|f| f.name.to_string()).collect(),
            meta_episodes: episodes,
            seed,
            tuples: data.len() as u64,
            kappa,
            caution_leads,
            meta_training_steps: trained.iter().map(|t| t.steps).sum(),
            choice_steps: caution_cost + folds.iter().map(Prepared::tuning_cost).sum::<u64>(),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::suite;

    #[test]
    fn the_shipped_rule_pools_every_family_and_chooses_kappa_over_all_their_folds() {
        crate::registry::install(suite::registry().unwrap());
        let families: Vec<Family> = suite::families()
            .into_iter()
            .filter(|f| f.name == "lqr-1" || f.name == "sparse-reach")
            .collect();
        let rule = pretrain(&families, 4, 5, &mut |_| {}).unwrap();
        let trained: Vec<Training> = families
            .iter()
            .enumerate()
            .map(|(i, f)| train(f, i as u32, 4, 5).unwrap())
            .collect();
        let folds: Vec<Prepared> = families
            .iter()
            .map(|f| prepare(&trained, f, 5).unwrap())
            .collect();
        let (kappa, _) = best_caution(&folds.iter().collect::<Vec<_>>());
        let card = &rule.card;
        assert_eq!(card.families, ["lqr-1", "sparse-reach"]);
        assert_eq!(card.kappa, kappa);
        // The costs come from the process's step counter, which the tests running beside
        // this one also advance: they are checked for what holds whatever runs beside.
        assert!(card.meta_training_steps >= 2 * 4 * 20, "{card:?}");
        assert!(card.choice_steps > 0, "{card:?}");
        let all = Dataset::from_tuples(trained.iter().flat_map(|t| &t.tuples)).unwrap();
        assert_eq!(card.tuples, all.len() as u64);
        let c = families[0].config(4, 5).unwrap();
        let whole = FqiModel::fit(&all, &c.fqi, c.meta.action_range(), 5).unwrap();
        assert_eq!(rule.model, whole.last_iteration_only());
        let means: Vec<f64> = (0..CAUTION.len())
            .map(|k| folds.iter().map(|p| p.caution()[k]).sum::<f64>() / 2.0)
            .collect();
        let leads: Vec<f64> = card.caution_leads.iter().map(|l| l.1).collect();
        assert_eq!(leads, means);
    }
}
