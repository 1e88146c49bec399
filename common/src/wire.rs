//! Every byte format of metastep: meta-tuples and Q-models, as bincode inside a header.
//!
//! bincode is pinned (`=2.0.1`: the crate is unmaintained and 3.0.0 does not compile), so no
//! other module calls it: replacing the encoding touches this file only. Every decoder treats
//! its input as untrusted: lengths are checked against limits before anything is allocated,
//! and decoded values are validated (finite, consistent dimensions).
//!
//! Layouts (little-endian):
//! - tuple: `b"MSTT"`, format `u16`, then the bincode payload (at most [`MAX_TUPLE_BYTES`]).
//! - model: `b"MSTQ"`, format `u16`, model version `u64`, dataset size `u64`, payload length
//!   `u64`, CRC-32 of the payload `u32`, then the payload.

use crate::fqi::FqiModel;
use crate::tuple::MetaTuple;
use serde::{de::DeserializeOwned, Serialize};

const TUPLE_MAGIC: &[u8; 4] = b"MSTT";
const MODEL_MAGIC: &[u8; 4] = b"MSTQ";
/// Format version of both layouts.
pub const FORMAT_VERSION: u16 = 1;
/// Largest encoded tuple accepted.
pub const MAX_TUPLE_BYTES: usize = 64 * 1024;
/// Largest model payload accepted.
pub const MAX_MODEL_BYTES: usize = 512 * 1024 * 1024;
const TUPLE_HEADER: usize = 6;
const MODEL_HEADER: usize = 4 + 2 + 8 + 8 + 8 + 4;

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
    #[error("unsupported format version {0} (this build reads {FORMAT_VERSION})")]
    Version(u16),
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

fn encode<T: Serialize>(value: &T) -> Vec<u8> {
    bincode::serde::encode_to_vec(value, bincode::config::standard())
        .expect("in-memory encoding does not fail")
}

fn decode<T: DeserializeOwned, const LIMIT: usize>(bytes: &[u8]) -> Result<T, WireError> {
    let cfg = bincode::config::standard().with_limit::<LIMIT>();
    let (value, used) = bincode::serde::decode_from_slice(bytes, cfg)
        .map_err(|e| WireError::Decode(e.to_string()))?;
    if used != bytes.len() {
        return Err(WireError::Trailing(bytes.len() - used));
    }
    Ok(value)
}

fn check_magic(bytes: &[u8], magic: &[u8; 4], header: usize) -> Result<(), WireError> {
    if bytes.len() < header {
        return Err(WireError::Truncated {
            got: bytes.len(),
            need: header,
        });
    }
    let got: [u8; 4] = bytes[..4].try_into().expect("4 bytes");
    if &got != magic {
        return Err(WireError::BadMagic(got));
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != FORMAT_VERSION {
        return Err(WireError::Version(version));
    }
    Ok(())
}

/// Encodes a tuple.
pub fn encode_tuple(t: &MetaTuple) -> Vec<u8> {
    let mut out = Vec::with_capacity(TUPLE_HEADER + 16 * t.x.len() + 64);
    out.extend_from_slice(TUPLE_MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&encode(t));
    out
}

/// Decodes and validates a tuple.
pub fn decode_tuple(bytes: &[u8]) -> Result<MetaTuple, WireError> {
    if bytes.len() > MAX_TUPLE_BYTES {
        return Err(WireError::Oversized {
            len: bytes.len() as u64,
            limit: MAX_TUPLE_BYTES,
        });
    }
    check_magic(bytes, TUPLE_MAGIC, TUPLE_HEADER)?;
    let t: MetaTuple = decode::<_, MAX_TUPLE_BYTES>(&bytes[TUPLE_HEADER..])?;
    t.validate()
        .map_err(|e| WireError::Invalid(e.to_string()))?;
    Ok(t)
}

/// A model with the facts its header carries.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelBlob {
    /// Version of the model, increasing with each refit.
    pub version: u64,
    /// Tuples the model was fit on.
    pub dataset_size: u64,
    /// The model.
    pub model: FqiModel,
}

/// Encodes a model with its header.
pub fn encode_model(blob: &ModelBlob) -> Vec<u8> {
    let payload = encode(&blob.model);
    let mut out = Vec::with_capacity(MODEL_HEADER + payload.len());
    out.extend_from_slice(MODEL_MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&blob.version.to_le_bytes());
    out.extend_from_slice(&blob.dataset_size.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    out.extend_from_slice(&payload);
    out
}

/// Decodes and checks a model blob: magic, version, length, checksum, then the payload.
pub fn decode_model(bytes: &[u8]) -> Result<ModelBlob, WireError> {
    check_magic(bytes, MODEL_MAGIC, MODEL_HEADER)?;
    let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
    let version = u64_at(6);
    let dataset_size = u64_at(14);
    let len = u64_at(22);
    let crc = u32::from_le_bytes(bytes[30..34].try_into().expect("4 bytes"));
    if len > MAX_MODEL_BYTES as u64 {
        return Err(WireError::Oversized {
            len,
            limit: MAX_MODEL_BYTES,
        });
    }
    let payload = &bytes[MODEL_HEADER..];
    if (payload.len() as u64) < len {
        return Err(WireError::Truncated {
            got: bytes.len(),
            need: MODEL_HEADER + len as usize,
        });
    }
    if payload.len() as u64 > len {
        return Err(WireError::Trailing(payload.len() - len as usize));
    }
    let actual = crc32fast::hash(payload);
    if actual != crc {
        return Err(WireError::Checksum {
            expected: crc,
            actual,
        });
    }
    let model: FqiModel = decode::<_, MAX_MODEL_BYTES>(payload)?;
    model.check().map_err(WireError::Invalid)?;
    Ok(ModelBlob {
        version,
        dataset_size,
        model,
    })
}
