//! What the launcher shows while a run goes on: a progress bar fed by the learner's
//! acknowledgements and the evaluator's scores.

use indicatif::{ProgressBar, ProgressStyle};
use metastep_common::ipc::{self, Rejects};
use metastep_common::wire::{self, Message};

/// What the launcher shows while a run goes on.
pub struct Progress {
    /// The bar.
    pub bar: ProgressBar,
    acked: u64,
    dataset: u64,
    model: Option<u64>,
    score: Option<wire::ScoreReport>,
    /// Payloads the launcher refused on the acks and scores services.
    pub rejected: Rejects,
}

impl Progress {
    /// A bar for `expected` tuples.
    pub fn new(expected: u64) -> Self {
        let bar = ProgressBar::new(expected);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} tuples ({per_sec}) {msg}",
            )
            .expect("template")
            .progress_chars("=> "),
        );
        Progress {
            bar,
            acked: 0,
            dataset: 0,
            model: None,
            score: None,
            rejected: Rejects::default(),
        }
    }

    /// Reads what arrived and updates the bar.
    pub fn read(&mut self, acks: &ipc::Receiver, scores: &ipc::Receiver) -> anyhow::Result<()> {
        acks.drain_messages("acks", &mut self.rejected, |m| match m {
            Message::Acks(t) => {
                self.acked = t.entries.iter().map(|e| e.accepted).sum();
                self.dataset = t.dataset_size;
                self.model = t.model_version;
                true
            }
            _ => false,
        })?;
        scores.drain_messages("scores", &mut self.rejected, |m| match m {
            Message::Score(s) => {
                self.score = Some(s);
                true
            }
            _ => false,
        })?;
        self.bar.set_position(self.acked);
        let score = self
            .score
            .as_ref()
            .map(|s| format!(" | v{} mean J {:.3}", s.version, s.mean_j))
            .unwrap_or_default();
        self.bar.set_message(format!(
            "| dataset {} | models {}{score}",
            self.dataset,
            self.model.unwrap_or(0)
        ));
        Ok(())
    }
}
