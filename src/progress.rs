//! What the launcher shows while a run goes on: a progress bar fed by the learner's
//! acknowledgements and the evaluator's scores; when standard output is not a terminal
//! (a log file, a pipe, CI), a plain line every [`LINE_EVERY`] instead of nothing.

use indicatif::{ProgressBar, ProgressStyle};
use metastep_common::ipc::{self, Rejects};
use metastep_common::wire::{self, AckTable, ScoreReport};
use std::io::IsTerminal;
use std::time::{Duration, Instant};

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
    /// When the last plain line was printed; none on a terminal.
    last_line: Option<Instant>,
    started: Instant,
    /// The name plain lines carry when the job runs beside another ([`Progress::beside`]).
    name: Option<String>,
}

/// A plain progress line is printed this often when standard output is not a terminal.
pub const LINE_EVERY: Duration = Duration::from_secs(10);

/// `seconds` as `1h02m`, `3m05s` or `42s`.
pub fn clock(seconds: f64) -> String {
    if !seconds.is_finite() {
        return "unknown".into();
    }
    let s = seconds.round().max(0.0) as u64;
    match (s / 3600, s % 3600 / 60, s % 60) {
        (0, 0, s) => format!("{s}s"),
        (0, m, s) => format!("{m}m{s:02}s"),
        (h, m, _) => format!("{h}h{m:02}m"),
    }
}

impl Progress {
    /// A bar for `expected` tuples.
    pub fn new(expected: u64) -> Self {
        let bar = ProgressBar::new(expected);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} tuples ({per_sec}, ETA {eta}) {msg}",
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
            last_line: (!std::io::stdout().is_terminal()).then(Instant::now),
            started: Instant::now(),
            name: None,
        }
    }

    /// The progress of a job that runs beside another (an experiment's two runs of a
    /// seed): no bar, which the other job draws, and plain lines `progress (NAME): …`.
    pub fn beside(mut self, name: &str) -> Self {
        let hidden = ProgressBar::hidden();
        hidden.set_length(self.bar.length().unwrap_or(0));
        self.bar = hidden;
        self.name = Some(name.to_string());
        self
    }

    /// The plain line: tuples, rate, dataset, model, latest score and ETA.
    pub fn line(&self) -> String {
        let seconds = self.started.elapsed().as_secs_f64();
        let total = self.bar.length().unwrap_or(0);
        let rate = self.acked as f64 / seconds.max(1e-9);
        let eta = total.saturating_sub(self.acked) as f64 / rate;
        let score = self
            .score
            .as_ref()
            .map(|s| format!(", v{} mean J {:.3}", s.version, s.mean_j))
            .unwrap_or_default();
        let what = match &self.name {
            Some(name) => format!("progress ({name})"),
            None => "progress".into(),
        };
        format!(
            "{what}: {}/{total} tuples ({:.0}%), {rate:.0} tuples/s, dataset {}, models {}{score}, elapsed {}, ETA {}",
            self.acked,
            100.0 * self.acked as f64 / total.max(1) as f64,
            self.dataset,
            self.model.unwrap_or(0),
            clock(seconds),
            if self.acked == 0 { "unknown".into() } else { clock(eta) },
        )
    }

    /// Reads what arrived and updates the bar.
    pub fn read(&mut self, acks: &ipc::Receiver, scores: &ipc::Receiver) -> anyhow::Result<()> {
        acks.drain_messages("acks", &mut self.rejected, |t: AckTable| {
            self.acked = t.entries.iter().map(|e| e.accepted).sum();
            self.dataset = t.dataset_size;
            self.model = t.model_version;
        })?;
        scores.drain_messages("scores", &mut self.rejected, |s: ScoreReport| {
            self.score = Some(s);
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
        if self.last_line.is_some_and(|at| at.elapsed() >= LINE_EVERY) {
            println!("{}", self.line());
            self.last_line = Some(Instant::now());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_beside_another_names_its_lines_and_keeps_its_total() {
        let line = Progress::new(200).beside("seed0-explore").line();
        assert!(
            line.starts_with("progress (seed0-explore): 0/200 tuples (0%)"),
            "{line}"
        );
        let line = Progress::new(200).line();
        assert!(line.starts_with("progress: 0/200 tuples (0%)"), "{line}");
    }
}
