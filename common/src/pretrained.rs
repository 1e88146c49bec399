//! The shipped rule, loaded by name: the task-free rule meta-trained once on every family
//! of the cross-task suite ([`metastep_method::suite::pretrain`]), which any registered
//! environment uses with no meta-training of its own.
//!
//! Its model is a model file of the run folder's format (`pretrained/<name>.bin`, with the
//! header and checksum every model file has) and its card (`pretrained/<name>.json`: the
//! families, κ and what building it cost) sits beside it; both are compiled into the
//! binary, so a rule loaded by name never depends on where the program runs.
//! `examples/pretrain.rs` writes them.

use crate::run::write_durable;
use crate::wire::{self, ModelBlob};
use crate::{Error, Result};
use metastep_method::config::{Config, ValidConfig};
use metastep_method::fqi::FqiModel;
use metastep_method::schedule::StepSizeRule;
use metastep_method::suite::leave_one_out::learned;
use metastep_method::suite::pretrain::{Card, Pretrained};
use std::path::Path;
use std::sync::Arc;

/// The method name of the shipped rule in evaluations and reports.
pub const METHOD: &str = "pretrained";

/// The name of the shipped rule at caution κ other than its card's, in evaluations.
pub fn variant(kappa: f64) -> String {
    format!("{METHOD}[kappa={kappa}]")
}

/// Whether an evaluation's method is the shipped rule at some κ.
pub fn is_shipped(method: &str) -> bool {
    method
        .strip_prefix(METHOD)
        .is_some_and(|rest| rest.is_empty() || rest.starts_with('['))
}

/// The shipped rules, the default first: name, model file, card.
const SHIPPED: [(&str, &[u8], &str); 1] = [(
    "suite",
    include_bytes!("../pretrained/suite.bin"),
    include_str!("../pretrained/suite.json"),
)];

/// The shipped rule `metastep run --rule pretrained` and Python's `rule="pretrained"` use.
pub const DEFAULT: &str = SHIPPED[0].0;

/// The shipped rules' names, the default first.
pub fn names() -> impl Iterator<Item = &'static str> {
    SHIPPED.iter().map(|s| s.0)
}

/// A shipped rule: its model and its card.
#[derive(Debug, Clone)]
pub struct Shipped {
    /// The rule's name (one of [`names`]).
    pub name: &'static str,
    /// The model, checked as every model file is.
    pub model: Arc<FqiModel>,
    /// What it was trained on, its κ and what it cost.
    pub card: Card,
}

impl Shipped {
    /// The shipped rule named `name`.
    pub fn load(name: &str) -> Result<Shipped> {
        let Some(&(name, bytes, card)) = SHIPPED.iter().find(|s| s.0 == name) else {
            return Err(metastep_method::Error::config(
                "rule",
                format!(
                    "names no shipped rule: `{name}` (there are: {})",
                    names().collect::<Vec<_>>().join(", ")
                ),
            )
            .into());
        };
        Self::from_parts(name, bytes, card)
    }

    /// A rule from a model file's bytes and its card's text.
    fn from_parts(name: &'static str, bytes: &[u8], card: &str) -> Result<Shipped> {
        let corrupt = |file: &str, message: String| Error::Corrupt {
            path: Path::new("pretrained").join(file),
            offset: None,
            message,
        };
        let blob = wire::decode_model(bytes)
            .map_err(|e| corrupt(&format!("{name}.bin"), e.to_string()))?;
        let card: Card = serde_json::from_str(card)
            .map_err(|e| corrupt(&format!("{name}.json"), e.to_string()))?;
        Ok(Shipped {
            name,
            model: Arc::new(blob.model),
            card,
        })
    }

    /// The step-size rule: argmax over a grid of h of Q − κ·spread with the card's κ (the
    /// greedy rule when κ = 0). It reads the task-free meta state and chooses a KL budget,
    /// so it runs on a configuration of [`Shipped::configure`].
    pub fn rule(&self) -> Box<dyn StepSizeRule> {
        self.rule_with(self.card.kappa)
    }

    /// The rule at caution `kappa` instead of the card's: what an experiment scores beside
    /// it, so that validation contexts of the user's own task may choose another κ.
    pub fn rule_with(&self, kappa: f64) -> Box<dyn StepSizeRule> {
        learned(&self.model, kappa)
    }

    /// `config` with the meta-MDP the rule was trained in (the task-free meta state, the
    /// log-KL meta action and the normalised reward), checked; the user's h_max, batch,
    /// horizon and baselines stay as they are.
    pub fn configure(
        &self,
        config: Config,
    ) -> std::result::Result<ValidConfig, metastep_method::Error> {
        config.task_free().check()
    }
}

/// Writes `rule` as the shipped rule `name` into `dir`: `<name>.bin` (a model file) and
/// `<name>.json` (its card), each durably.
pub fn write(dir: &Path, name: &str, rule: &Pretrained) -> Result<()> {
    let bytes = wire::encode_model(&ModelBlob {
        version: 1,
        dataset_size: rule.card.tuples,
        model: rule.model.clone(),
    });
    write_durable(&dir.join(format!("{name}.bin")), &bytes)?;
    let card = serde_json::to_vec_pretty(&rule.card).expect("a card is plain data");
    write_durable(&dir.join(format!("{name}.json")), &card)
}

#[cfg(test)]
mod tests {
    use super::*;
    use metastep_method::config::MetaStateKind;
    use metastep_method::suite::{self, leave_one_out::CAUTION};

    #[test]
    fn the_shipped_rule_reads_the_task_free_meta_state_of_every_family_it_was_trained_on() {
        let rule = Shipped::load("suite").unwrap();
        metastep_method::registry::install(suite::registry().unwrap());
        let names: Vec<String> = suite::families()
            .iter()
            .map(|f| f.name.to_string())
            .collect();
        assert_eq!(rule.card.families, names);
        assert!(CAUTION.contains(&rule.card.kappa));
        assert_eq!(rule.card.caution_leads.len(), CAUTION.len());
        assert!(rule.card.meta_training_steps > 0 && rule.card.choice_steps > 0);
        assert_eq!(rule.model.iterations().len(), 1, "the last iteration alone");
        for f in suite::families() {
            let c = rule
                .configure(Config::for_registered(f.env).unwrap())
                .unwrap();
            assert_eq!(c.meta.meta_state, MetaStateKind::TaskFree);
            assert_eq!(
                rule.model.meta_state_dim(),
                c.meta_state_features().len(),
                "{}",
                f.name
            );
            assert_eq!(rule.model.h_range(), c.meta.action_range(), "{}", f.name);
        }
    }

    #[test]
    fn the_shipped_rule_steps_within_the_users_range_on_a_configured_environment() {
        use metastep_method::env::EnvKind;
        use metastep_method::pipeline;
        use metastep_method::schedule::Fixed;
        let shipped = Shipped::load("suite").unwrap();
        let mut c = Config::for_env(EnvKind::Nav2d);
        (c.eval.contexts, c.eval.meta_horizon, c.npg.batch_size) = (2, 4, 10);
        c.meta.h_max = 3.0;
        let config = shipped.configure(c).unwrap();
        let rule = shipped.rule();
        let eval = pipeline::evaluate(&config, &[rule.as_ref(), &Fixed(2.0)]);
        let ours = &eval.curves[0];
        assert_eq!(ours.step_sizes.len(), 2);
        for h in ours.step_sizes.iter().flatten() {
            assert!(h.is_finite() && (0.0..=3.0).contains(h), "{h}");
        }
        assert!(ours.returns.iter().flatten().all(|j| j.is_finite()));
    }

    #[test]
    fn an_unknown_name_is_refused_naming_the_shipped_rules() {
        let e = Shipped::load("nav2d").unwrap_err().to_string();
        assert!(
            e.contains("`rule`") && e.contains("`nav2d`") && e.contains("suite"),
            "{e}"
        );
    }

    #[test]
    fn a_damaged_model_or_card_names_its_file() {
        let mut bytes = SHIPPED[0].1.to_vec();
        let last = bytes.len() - 1;
        bytes[last] ^= 0xff;
        let e = Shipped::from_parts("suite", &bytes, SHIPPED[0].2).unwrap_err();
        assert!(e.to_string().contains("pretrained/suite.bin"), "{e}");
        let e = Shipped::from_parts("suite", SHIPPED[0].1, "{").unwrap_err();
        assert!(e.to_string().contains("pretrained/suite.json"), "{e}");
    }

    #[test]
    fn a_written_rule_loads_back_the_same() {
        let dir = std::env::temp_dir().join(format!("metastep-pretrained-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let shipped = Shipped::load("suite").unwrap();
        let rule = Pretrained {
            model: (*shipped.model).clone(),
            card: shipped.card.clone(),
        };
        write(&dir, "suite", &rule).unwrap();
        let bytes = std::fs::read(dir.join("suite.bin")).unwrap();
        let card = std::fs::read_to_string(dir.join("suite.json")).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(bytes, SHIPPED[0].1);
        let back = Shipped::from_parts("suite", &bytes, &card).unwrap();
        assert_eq!(
            (*back.model == *shipped.model, back.card),
            (true, shipped.card)
        );
    }
}
