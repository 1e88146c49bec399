//! # metastep-report
//!
//! The reports, each rebuilt from its folder's CSVs alone (so that `metastep report --run
//! DIR` gives the same files long after the run): a single run's ([`write_run_report`]) and
//! an experiment's ([`write_experiment_report`]) with its plots and statistics.
//!
//! An experiment's report is read (`read`: the raw CSVs), summarized over seeds
//! (`method_stats`, `stats`), chosen on validation (`choice`), then drawn and written
//! (`experiment`: its CSVs, `figures`, `markdown`); each step depends only on those before.
//!
//! It reads the folders' formats (`metastep_common::run`, `metastep_common::experiment`)
//! and nothing of the launcher, which writes them.

mod choice;
mod experiment;
mod method_stats;
pub mod plot;
mod read;
mod run;
mod stats;

pub use experiment::{chosen_curves, write_experiment_report, ChosenCurves};
pub use run::{checkpoints, write_run_report};
pub use stats::Estimate;

use std::path::PathBuf;

/// Why a report could not be written.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file of the run or experiment is missing or damaged.
    #[error(transparent)]
    Common(#[from] metastep_common::Error),
    /// A plot could not be drawn or written.
    #[error("{path}: plot: {message}")]
    Plot {
        /// The image file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// Result with the report's [`enum@Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
