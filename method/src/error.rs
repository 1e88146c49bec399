//! The method's errors. They name what the method itself can get wrong: a setting out of
//! range, a non-finite estimate, dimensions that disagree, a text file it reads. Nothing of
//! the process system (messages, shared memory) is here: `metastep-common` wraps this type
//! in its own.

use std::path::{Path, PathBuf};

/// Errors raised by `metastep-method`.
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
    /// A text file (tuples CSV, config file) could not be parsed.
    #[error("{path}: line {line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// An I/O error with the file it happened on. The message carries the OS error, so it
    /// is not also the error's `source` (a chain printed with `{:#}` would say it twice).
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        error: std::io::Error,
    },
}

impl Clone for Error {
    /// The same error; an I/O error keeps its kind and message. Rules that shared a
    /// meta-episode ([`crate::pipeline::evaluate_in`]) each get the error it ended with.
    fn clone(&self) -> Self {
        match self {
            Error::Config { field, message } => Error::config(field.clone(), message.clone()),
            Error::NonFinite { what } => Error::NonFinite { what },
            Error::Shape(message) => Error::Shape(message.clone()),
            Error::Parse {
                path,
                line,
                message,
            } => Error::Parse {
                path: path.clone(),
                line: *line,
                message: message.clone(),
            },
            Error::Io { path, error } => Error::Io {
                path: path.clone(),
                error: std::io::Error::new(error.kind(), error.to_string()),
            },
        }
    }
}

impl Error {
    /// A config error for `field`.
    pub fn config(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Config {
            field: field.into(),
            message: message.into(),
        }
    }

    /// Wraps an I/O error on `path`: `.map_err(Error::io(&path))`.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
        move |error| Error::Io {
            path: path.to_path_buf(),
            error,
        }
    }
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
