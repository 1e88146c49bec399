//! The `run` section: how the process system runs a job (samplers, exploration, rounds,
//! refits, durability, timeouts). The method itself reads none of it.

use super::MAX_SAMPLERS;
use crate::check;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// How a sampler picks h while collecting tuples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Explore {
    /// h ~ U(h_min, h_max), as the thesis does.
    Uniform,
    /// The latest model's greedy h with probability 1 − ε, a uniform h otherwise.
    EpsilonGreedy(f64),
}

impl fmt::Display for Explore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Explore::Uniform => f.write_str("uniform"),
            Explore::EpsilonGreedy(e) => write!(f, "epsilon-greedy:{e}"),
        }
    }
}

impl FromStr for Explore {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            Error::config(
                "run.explore",
                format!("must be `uniform` or `epsilon-greedy:EPS` with EPS in [0, 1], got `{s}`"),
            )
        };
        if s == "uniform" {
            return Ok(Explore::Uniform);
        }
        let eps: f64 = s
            .strip_prefix("epsilon-greedy:")
            .ok_or_else(bad)?
            .parse()
            .map_err(|_| bad())?;
        if (0.0..=1.0).contains(&eps) {
            Ok(Explore::EpsilonGreedy(eps))
        } else {
            Err(bad())
        }
    }
}

impl Serialize for Explore {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Explore {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// When the learner acknowledges a tuple: once the tuple log has handed it to the operating
/// system (it survives the learner's crash), or once the log is fsynced (it survives a power
/// loss or a kernel crash too). Either way one flush or fsync covers every tuple the learner
/// took since the last (group commit).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Durability {
    /// Flushed to the operating system.
    #[default]
    Os,
    /// fsynced to the disk.
    Fsync,
}

/// The process system: how many samplers, when the learner refits, how samplers explore.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSettings {
    /// Samplers the launcher starts; `data.meta_episodes` is split among them (an attached
    /// sampler runs one share as well).
    pub samplers: usize,
    /// The learner refits whenever the dataset has grown by this many tuples, and once at
    /// the end.
    pub refit_every: usize,
    /// Whether the learner fits models at all. `false` makes a run that only collects: the
    /// learner logs and acknowledges every tuple and fits nothing, for tuples whose rules
    /// are fit elsewhere (an experiment's uniform run: its learned rules are fit on its
    /// tuples in the experiment, with seeds of their own). Only uniform exploration without
    /// rounds acts without models, so it asks for both.
    pub fit_models: bool,
    /// Whether the evaluator scores: the fixed-α and α/t baselines once, and each model
    /// version it is sent, on the held-out contexts (`scores.csv`). `false` makes a job whose
    /// rules are scored elsewhere (an experiment scores every seed's rules itself, on its
    /// own splits): the evaluator still joins the job and finishes when asked, and counts
    /// each version it is sent as skipped. Nothing the samplers or the learner do reads a
    /// score, so the job's tuples and models are the same either way.
    pub evaluate: bool,
    /// Whether each refit reports what its iterations saw to the learner's metrics: the
    /// Bellman residual and the target's statistics, and the seconds of the max over h and
    /// of the trees. The residual needs Q of the iteration before at every tuple, a
    /// prediction the fit itself does not make. `false` leaves them out and fits the same
    /// model (an experiment's jobs: the experiment reads none of their metrics).
    pub fit_stats: bool,
    /// How samplers pick h.
    pub explore: Explore,
    /// Collect in this many rounds (0: no rounds). Each sampler's share of meta-episodes is
    /// cut into `rounds` equal runs; the meta-episodes of round k act with model version
    /// k − 1, fit on exactly the tuples of rounds 1 … k − 1, and the learner refits only when
    /// every sampler of the job has finished a round (`refit_every` is then unused). Without
    /// rounds the learner refits every `refit_every` tuples and a sampler acts with
    /// whichever model has reached it: faster, but under ε-greedy the tuples then depend on
    /// timing. With rounds they are a function of the configuration alone.
    pub rounds: usize,
    /// How long a sampler waits for acknowledgements without progress before it gives up.
    pub ack_timeout_s: f64,
    /// When a tuple is acknowledged: `os` (flushed to the operating system) or `fsync`.
    pub durability: Durability,
    /// Times the launcher restarts a sampler killed by a signal, with the same id and its
    /// sequence continued; 0 leaves it ended.
    pub sampler_restarts: u32,
    /// The most tuples one refit fits on (0: all of them). A refit's cost grows a little
    /// faster than the dataset, so without a bound the model samplers act with grows ever
    /// staler as a long job goes on; past the bound each refit takes each sampler's newest
    /// whole meta-episodes (its share of the bound), which under ε-greedy are the states the
    /// current rule visits. Below the bound a refit is on every tuple, as before.
    pub refit_max_tuples: usize,
}

impl Default for RunSettings {
    fn default() -> Self {
        RunSettings {
            samplers: 2,
            refit_every: 2500,
            fit_models: true,
            evaluate: true,
            fit_stats: true,
            explore: Explore::Uniform,
            rounds: 0,
            ack_timeout_s: 60.0,
            durability: Durability::Os,
            sampler_restarts: 3,
            refit_max_tuples: 200_000,
        }
    }
}

impl RunSettings {
    /// Meta-episodes of one sampler's share of `total`.
    pub fn episodes_per_sampler(&self, total: usize) -> u64 {
        total.div_ceil(self.samplers.max(1)) as u64
    }

    /// Meta-episodes of one sampler's round, `None` without rounds.
    pub fn round_length(&self, total: usize) -> Option<u64> {
        (self.rounds > 0).then(|| {
            self.episodes_per_sampler(total)
                .div_ceil(self.rounds as u64)
        })
    }

    /// Rounds a sampler's share really has (the last one may be short, and a share that
    /// does not divide leaves fewer than `rounds`); 0 without rounds.
    pub fn round_count(&self, total: usize) -> u64 {
        self.round_length(total)
            .map_or(0, |len| self.episodes_per_sampler(total).div_ceil(len))
    }

    /// The model version a sampler's meta-episode `episode` acts with under rounds: the
    /// number of rounds before its own (0: none yet, explore uniformly).
    pub fn round_model(&self, total: usize, episode: u64) -> Option<u64> {
        self.round_length(total).map(|len| episode / len)
    }
}

impl RunSettings {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        if !(1..=MAX_SAMPLERS as usize).contains(&self.samplers) {
            return Err(Error::config(
                "run.samplers",
                format!("must be in [1, {MAX_SAMPLERS}], got {}", self.samplers),
            ));
        }
        check::at_least("run.refit_every", self.refit_every, 1)?;
        if self.refit_max_tuples != 0 && self.refit_max_tuples < 1000 {
            return Err(Error::config(
                "run.refit_max_tuples",
                format!(
                    "must be 0 (no bound) or at least 1000, got {}",
                    self.refit_max_tuples
                ),
            ));
        }
        check::positive("run.ack_timeout_s", self.ack_timeout_s)?;
        if !self.fit_models && (self.explore != Explore::Uniform || self.rounds > 0) {
            return Err(Error::config(
                "run.fit_models",
                format!(
                    "false needs explore = \"uniform\" and rounds = 0, as samplers act with \
                     the learner's models otherwise; got explore = \"{}\", rounds = {}",
                    self.explore, self.rounds
                ),
            ));
        }
        if let Explore::EpsilonGreedy(e) = self.explore {
            check::within(
                "run.explore",
                e,
                (0.0..=1.0).contains(&e),
                "[0, 1] (epsilon)",
            )?;
        }
        Ok(())
    }
}
