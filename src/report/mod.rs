//! The report of an experiment ([`write_experiment_report`]), rebuilt from its CSVs alone
//! (so that `metastep report --run DIR` gives the same files long after the run), with its
//! plots and statistics. A single run's report is [`crate::run_report`].

mod choice;
mod experiment;
pub mod plot;
mod stats;

pub use experiment::{chosen_curves, write_experiment_report, ChosenCurves};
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
