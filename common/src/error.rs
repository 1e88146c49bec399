//! Error types of the processes' contract, in one place so that every module can name them
//! and none has to import another for them.
//!
//! Every failure a caller can act on is a variant here: the method's own errors (a config
//! field out of range, a non-finite estimate) come wrapped in [`Error::Method`], so that
//! processes can count and skip bad meta-steps instead of crashing; a damaged file names the
//! file and the line (text) or byte offset (binary).

use std::path::{Path, PathBuf};

/// Errors raised by `metastep-common` and the processes.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The method refused (a setting out of range, a non-finite estimate, dimensions that
    /// disagree) or could not read one of its files.
    #[error(transparent)]
    Method(#[from] metastep_method::Error),
    /// An inter-process call failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// SIGINT or SIGTERM asked the process to stop.
    #[error("stopped by a signal")]
    Stopped,
    /// A peer process stopped answering.
    #[error("unresponsive: {0}")]
    Unresponsive(String),
    /// Bytes that could not be decoded.
    #[error(transparent)]
    Wire(#[from] WireError),
    /// A text file (tuples CSV, scores CSV) could not be parsed.
    #[error("{path}: line {line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A binary file (tuple log, model file) is damaged.
    #[error("{path}: {}{message}", offset.map(|o| format!("record at byte {o}: ")).unwrap_or_default())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Byte offset of the damaged record, where the file is a sequence of records.
        offset: Option<u64>,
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
    /// A folder given as a run folder is not one.
    #[error("{path} is not a run folder: {why}")]
    NotARunFolder {
        /// The folder.
        path: PathBuf,
        /// What is missing.
        why: &'static str,
    },
    /// A worker thread panicked (a bug, not bad input): what it was doing.
    #[error("{0} panicked")]
    Panicked(&'static str),
    /// Every sampler id a run admits is taken.
    #[error("{run}: no free sampler id (a run admits {max} samplers)")]
    NoFreeSamplerId {
        /// The run folder.
        run: PathBuf,
        /// How many it admits.
        max: u32,
    },
}

impl Error {
    /// A config error for `field` (the method's own kind, so that every bad setting ends
    /// the process with the same exit code).
    pub fn config(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Method(metastep_method::Error::config(field, message))
    }

    /// Wraps an I/O error on `path`: `.map_err(Error::io(&path))`.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
        move |error| Error::Io {
            path: path.to_path_buf(),
            error,
        }
    }

    /// A damaged binary file `path` (at record `offset`, if it has records).
    pub fn corrupt(path: &Path, offset: Option<u64>, message: impl std::fmt::Display) -> Self {
        Error::Corrupt {
            path: path.to_path_buf(),
            offset,
            message: message.to_string(),
        }
    }
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An IPC failure, with what was being done.
#[derive(Debug, thiserror::Error)]
#[error("ipc: {action}: {detail}")]
pub struct IpcError {
    pub(crate) action: String,
    pub(crate) detail: String,
}

/// Why bytes were rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// Fewer bytes than the header or the stated length.
    #[error("truncated: {got} bytes, need {need}")]
    Truncated {
        /// Bytes present.
        got: usize,
        /// Bytes needed.
        need: usize,
    },
    /// The message is larger than its limit.
    #[error("oversized: {len} bytes, limit {limit}")]
    Oversized {
        /// Stated or actual length.
        len: u64,
        /// The limit.
        limit: usize,
    },
    /// Not one of our messages.
    #[error("wrong magic {0:?}")]
    BadMagic([u8; 4]),
    /// A format this build does not read.
    #[error("unsupported format version {got} (this build reads {reads})")]
    Version {
        /// The version the bytes carry.
        got: u16,
        /// The version this build reads.
        reads: u16,
    },
    /// The payload does not match its checksum.
    #[error("checksum mismatch: header {expected:#010x}, payload {actual:#010x}")]
    Checksum {
        /// CRC in the header.
        expected: u32,
        /// CRC of the payload.
        actual: u32,
    },
    /// bincode could not decode the payload.
    #[error("undecodable payload: {0}")]
    Decode(String),
    /// Bytes after the payload.
    #[error("{0} trailing bytes")]
    Trailing(usize),
    /// Decoded, but the values are not acceptable (NaN, wrong dimensions).
    #[error("invalid content: {0}")]
    Invalid(String),
}

impl WireError {
    /// A short stable name of the kind of rejection, for counters.
    pub fn kind(&self) -> &'static str {
        match self {
            WireError::Truncated { .. } => "truncated",
            WireError::Oversized { .. } => "oversized",
            WireError::BadMagic(_) => "bad_magic",
            WireError::Version { .. } => "bad_version",
            WireError::Checksum { .. } => "checksum",
            WireError::Decode(_) => "undecodable",
            WireError::Trailing(_) => "trailing_bytes",
            WireError::Invalid(_) => "invalid_content",
        }
    }
}
