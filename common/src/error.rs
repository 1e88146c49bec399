//! Error types of the method library.
//!
//! Every failure a caller can act on is a variant here: a config field out of range names the
//! field and its allowed range, a non-finite estimate names the quantity, so that processes can
//! count and skip bad meta-steps instead of crashing.

use std::path::PathBuf;

/// Errors raised by `metastep-common`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is outside its allowed range.
    #[error("invalid config: `{field}` {message}")]
    Config {
        /// Dotted path of the field, e.g. `fqi.lambda`.
        field: String,
        /// What is allowed, e.g. "must be in (0.5, 1], got 0.4".
        message: String,
    },
    /// An estimate (return, gradient, Fisher matrix, meta reward) was NaN or infinite.
    ///
    /// The meta-step that produced it is discarded; no tuple carries a non-finite value.
    #[error("non-finite {what} in meta-step")]
    NonFinite {
        /// Which quantity, e.g. "gradient".
        what: &'static str,
    },
    /// Dimensions that must agree do not (e.g. a meta state against a model's feature count).
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// An inter-process call failed.
    #[error(transparent)]
    Ipc(#[from] crate::ipc::IpcError),
    /// SIGINT or SIGTERM asked the process to stop.
    #[error("stopped by a signal")]
    Stopped,
    /// A peer process stopped answering.
    #[error("unresponsive: {0}")]
    Unresponsive(String),
    /// Bytes that could not be decoded.
    #[error(transparent)]
    Wire(#[from] crate::wire::WireError),
    /// A data file (tuples CSV, model file) could not be parsed.
    #[error("{path}: line {line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// An I/O error with the file it happened on.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A plot could not be drawn or written.
    #[error("{path}: plot: {message}")]
    Plot {
        /// The image file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

impl Error {
    /// A config error for `field`.
    pub fn config(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Config {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
