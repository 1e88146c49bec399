//! What each process of a run counts, and the run's accounting (`summary.json`).

use crate::ipc::Rejects;
use crate::wire;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// What a sampler counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SamplerStats {
    /// The sampler id.
    pub id: u32,
    /// Tuples made and sent, counted by sequence number (resends not counted; a restarted
    /// sampler continues the numbering after the last tuple the learner holds).
    pub tuples_sent: u64,
    /// Tuples the learner acknowledged (contiguous from sequence number 0).
    pub tuples_acked: u64,
    /// Sends of tuples that had been sent before.
    pub resends: u64,
    /// Meta-episodes completed.
    pub meta_episodes: u64,
    /// Meta-episodes this sampler makes in all: its share of the run's, or an attached
    /// sampler's own `--meta-episodes` (0 in files written before it was recorded).
    #[serde(default)]
    pub meta_episodes_budget: u64,
    /// Meta-steps the zero-gradient guard held back.
    pub guarded: u64,
    /// Meta-episodes cut short by a non-finite estimate.
    pub failed_episodes: u64,
    /// Meta-steps of a meta-episode interrupted by a crash or a stop that a restarted
    /// sampler could not make again (ε-greedy without rounds), so short of the budget.
    #[serde(default)]
    pub steps_not_made: u64,
    /// Model versions received (the latest).
    pub latest_model_version: Option<u64>,
    /// The model version the rule acts with now (none for the uniform rule, or before
    /// the first model); the policy lag is the latest version less this one.
    #[serde(default)]
    pub acting_model_version: Option<u64>,
    /// Payloads rejected on the acks and models services.
    pub rejected: Rejects,
    /// Whether the sampler ended on its own (false in a file written mid-run).
    pub finished: bool,
    /// Why it ended early, if it did.
    pub error: Option<String>,
    /// Seconds since the sampler started.
    pub seconds: f64,
    /// tuples_sent / seconds.
    pub tuples_per_s: f64,
    /// Environment steps this process made (since its last start; 0 in files written
    /// before it was recorded).
    #[serde(default)]
    pub env_steps: u64,
}

/// What the learner counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerStats {
    /// Tuples accepted into the dataset and the log.
    pub tuples_accepted: u64,
    /// Tuples received again (resends) and dropped.
    pub duplicates: u64,
    /// Payloads rejected on the tuples and control services.
    pub rejected: Rejects,
    /// Times a learner of this run started again after another had stopped.
    pub restarts: u64,
    /// Torn last records of the tuple log found and dropped on a restart.
    pub torn_records_dropped: u64,
    /// Tuples accepted per sampler.
    pub accepted_by_sampler: BTreeMap<u32, u64>,
    /// FQI fits completed.
    pub refits: u64,
    /// Model versions published (the last is `model_versions`).
    pub model_versions: u64,
    /// Size of the last model blob in bytes.
    pub model_bytes: u64,
    /// Peak resident memory of the learner process (dataset, log buffers, models in fit).
    #[serde(default)]
    pub peak_rss_bytes: u64,
    /// `fsync`s of the tuple log this process made (0 unless `run.durability = "fsync"`).
    #[serde(default)]
    pub log_syncs: u64,
    /// Acknowledgement tables published while some accepted tuple was not yet synced to
    /// the disk (under `run.durability = "fsync"` this stays 0: the record of it).
    #[serde(default)]
    pub acks_before_sync: u64,
    /// Whether the learner ended on a finish request (false on a signal or mid-run).
    pub finished: bool,
    /// Seconds since the learner started.
    pub seconds: f64,
    /// tuples_accepted / seconds.
    pub tuples_per_s: f64,
}

/// What the evaluator counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EvaluatorStats {
    /// Model versions scored.
    pub versions_scored: u64,
    /// Versions skipped because a newer one was waiting.
    pub versions_skipped: u64,
    /// Payloads rejected on the models and control services.
    pub rejected: Rejects,
    /// The latest score.
    pub latest: Option<wire::ScoreReport>,
    /// The best score by mean Ĵ.
    pub best: Option<wire::ScoreReport>,
    /// Whether the evaluator ended on a finish request.
    pub finished: bool,
    /// Times an evaluator of this run started again after another had stopped.
    pub restarts: u64,
    /// Seconds since the evaluator started.
    pub seconds: f64,
    /// Environment steps this process made scoring models (since its last start; 0 in
    /// files written before it was recorded).
    #[serde(default)]
    pub env_steps: u64,
}

/// One launch of a run (`segments.json`): started by `metastep run`, or by `--resume`
/// after an interruption.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// `start` or `resume`.
    pub how: String,
    /// When it began, in seconds since the Unix epoch.
    pub started_unix_s: f64,
    /// Its wall time (as of its last update, for a launcher that was killed).
    pub seconds: f64,
    /// How it ended: `completed`, `failed`, `stopped` (a signal); none if its launcher was
    /// killed.
    pub ended: Option<String>,
}

/// The accounting of a whole run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The run id.
    pub run_id: String,
    /// The environment.
    pub env: String,
    /// Every sampler that took part.
    pub samplers: Vec<SamplerStats>,
    /// The learner.
    pub learner: LearnerStats,
    /// The evaluator.
    pub evaluator: EvaluatorStats,
    /// Σ tuples_sent over samplers.
    pub tuples_sent: u64,
    /// Σ tuples_acked over samplers.
    pub tuples_acked: u64,
    /// Payloads the launcher rejected on the acks and scores services.
    pub launcher_rejected: Rejects,
    /// Every rejected payload of the run: all processes' counts added up.
    pub rejected: Rejects,
    /// Wall time of the run: every segment's added up.
    pub wall_seconds: f64,
    /// Each launch of the run, in order: the first, then every `--resume`.
    #[serde(default)]
    pub segments: Vec<Segment>,
    /// What went wrong, if anything (a process that did not finish, a missing stats file).
    pub problems: Vec<String>,
}
