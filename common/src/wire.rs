//! Every byte format of metastep: meta-tuples and Q-models, as bincode inside a header.
//! (One file past 600 lines on purpose: it is the only user of bincode, and every magic,
//! version and length check of the protocol is read in one place.)
//!
//! bincode is pinned (`=2.0.1`: the crate is unmaintained and 3.0.0 does not compile), so no
//! other module calls it: replacing the encoding touches this file only. Every decoder treats
//! its input as untrusted: lengths are checked against limits before anything is allocated,
//! and decoded values are validated (finite, consistent dimensions).
//!
//! Layouts (little-endian):
//! - tuple: `b"MSTT"`, format `u16`, sampler id `u32`, sequence number `u64`, then the
//!   bincode payload (at most [`MAX_TUPLE_BYTES`]); the header names who sent it, so that a
//!   bridge checks a payload's sampler without decoding it ([`sampler_of`]).
//! - sampler notice (a resume, a round's end; on the tuples service beside the tuples):
//!   `b"MSTU"`, format `u16`, sampler id `u32`, then the bincode payload of a [`Notice`].
//! - message of one service ([`ServiceMessage`]: acknowledgement tables, model notices,
//!   control, scores): the service's own magic, format `u16`, then the bincode payload (at
//!   most [`MAX_MESSAGE_BYTES`]). Bytes sent on the wrong service fail the magic check.
//! - model: `b"MSTQ"`, format `u16`, model version `u64`, dataset size `u64`, payload length
//!   `u64`, CRC-32 of the payload `u32`, then the payload.
//! - tuple-log record (the learner's `tuples.log`): payload length `u32`, CRC-32 of the
//!   payload `u32`, then an encoded tuple.
//! - bridge frame (between hosts, see `ipc::remote`): `b"MSTB"`, format `u16`, count `u32`,
//!   then each message as length `u32` and its bytes (a tuple or a message above);
//!   `b"MSTJ"`, format `u16`, then the bincode payload of a [`JoinMessage`].

use crate::error::WireError;
use metastep_method::fqi::FqiModel;
use metastep_method::tuple::MetaTuple;
use serde::Deserialize;
use serde::{de::DeserializeOwned, Serialize};

const TUPLE_MAGIC: &[u8; 4] = b"MSTT";
const NOTICE_MAGIC: &[u8; 4] = b"MSTU";
/// Largest control-plane message accepted (acknowledgement tables, control, scores).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024;
const MODEL_MAGIC: &[u8; 4] = b"MSTQ";
/// Format version of the tuple, message and model layouts.
pub const FORMAT_VERSION: u16 = 4;
/// Largest encoded tuple accepted.
pub const MAX_TUPLE_BYTES: usize = 64 * 1024;
/// Largest model payload accepted.
pub const MAX_MODEL_BYTES: usize = 512 * 1024 * 1024;
/// Unacknowledged tuples a sampler keeps before it waits for the learner; the learner
/// judges how far ahead of its acknowledgements a sampler can be from it.
pub const MAX_OUTBOX: usize = 50_000;
/// Magic and format version: the start of every layout.
const TAG: usize = 6;
/// A tuple's header: the tag, its sampler and its sequence number.
const TUPLE_HEADER: usize = TAG + 4 + 8;
/// A sampler notice's header: the tag and its sampler.
const NOTICE_HEADER: usize = TAG + 4;
const MODEL_HEADER: usize = 4 + 2 + 8 + 8 + 8 + 4;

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

fn u32_at(bytes: &[u8], i: usize) -> u32 {
    u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"))
}

fn u64_at(bytes: &[u8], i: usize) -> u64 {
    u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"))
}

/// Checks the magic, then the format version, then that the header of `header` bytes is
/// whole: bytes of another kind are refused as such (`bad_magic`), however short.
fn check_magic(bytes: &[u8], magic: &[u8; 4], header: usize) -> Result<(), WireError> {
    let truncated = |need: usize| WireError::Truncated {
        got: bytes.len(),
        need,
    };
    let got: [u8; 4] = bytes
        .get(..4)
        .ok_or_else(|| truncated(header))?
        .try_into()
        .expect("4 bytes");
    if &got != magic {
        return Err(WireError::BadMagic(got));
    }
    let version = bytes.get(4..TAG).ok_or_else(|| truncated(header))?;
    let version = u16::from_le_bytes([version[0], version[1]]);
    if version != FORMAT_VERSION {
        return Err(WireError::Version {
            got: version,
            reads: FORMAT_VERSION,
        });
    }
    if bytes.len() < header {
        return Err(truncated(header));
    }
    Ok(())
}

/// Encodes a tuple.
pub fn encode_tuple(t: &MetaTuple) -> Vec<u8> {
    let mut out = Vec::with_capacity(TUPLE_HEADER + 16 * t.x.len() + 64);
    out.extend_from_slice(TUPLE_MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&t.provenance.sampler_id.to_le_bytes());
    out.extend_from_slice(&t.provenance.seq.to_le_bytes());
    out.extend_from_slice(&encode(t));
    out
}

/// The most bytes a tuple with a meta state of `dim` features encodes to (every integer at
/// its widest): what a tuple slot of shared memory must hold.
pub fn max_tuple_bytes(dim: usize) -> usize {
    use metastep_method::tuple::Provenance;
    encode_tuple(&MetaTuple {
        x: vec![0.0; dim],
        h: 0.0,
        x_next: vec![0.0; dim],
        reward: 0.0,
        j_next: 0.0,
        guarded: false,
        provenance: Provenance {
            sampler_id: u32::MAX,
            meta_episode: u64::MAX,
            step: u32::MAX,
            seq: u64::MAX,
            model_version: Some(u64::MAX),
        },
    })
    .len()
}

/// The most bytes an acknowledgement table of `samplers` entries encodes to.
pub fn max_ack_bytes(samplers: usize) -> usize {
    let entry = SamplerAck {
        sampler_id: u32::MAX,
        contiguous: u64::MAX,
        accepted: u64::MAX,
        next_seq: u64::MAX,
        next_episode: u64::MAX,
        last_step: u32::MAX,
    };
    encode_message(&AckTable {
        entries: vec![entry; samplers],
        dataset_size: u64::MAX,
        model_version: Some(u64::MAX),
    })
    .len()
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
    let (sampler_id, seq) = (u32_at(bytes, TAG), u64_at(bytes, TAG + 4));
    if (sampler_id, seq) != (t.provenance.sampler_id, t.provenance.seq) {
        return Err(WireError::Invalid(format!(
            "header names sampler {sampler_id} seq {seq}, payload sampler {} seq {}",
            t.provenance.sampler_id, t.provenance.seq
        )));
    }
    Ok(t)
}

/// A model with the facts its header carries.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelBlob {
    /// Version of the model, increasing with each refit.
    pub version: u64,
    /// Tuples the learner held when it fit the model (all of them went into the fit below
    /// `run.refit_max_tuples`; past it, each sampler's newest share).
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

/// The header of a model blob, `(model version, dataset size)`, without decoding the model.
pub fn model_header(bytes: &[u8]) -> Result<(u64, u64), WireError> {
    check_magic(bytes, MODEL_MAGIC, MODEL_HEADER)?;
    Ok((u64_at(bytes, 6), u64_at(bytes, 14)))
}

/// Decodes and checks a model blob: magic, version, length, checksum, then the payload.
pub fn decode_model(bytes: &[u8]) -> Result<ModelBlob, WireError> {
    check_magic(bytes, MODEL_MAGIC, MODEL_HEADER)?;
    let version = u64_at(bytes, 6);
    let dataset_size = u64_at(bytes, 14);
    let len = u64_at(bytes, 22);
    let crc = u32_at(bytes, 30);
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

/// The learner's acknowledgements: for each sampler, how many of its tuples, counted from
/// sequence number 0 without a gap, are in the dataset and the tuple log.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AckTable {
    /// One entry per sampler seen.
    pub entries: Vec<SamplerAck>,
    /// Tuples in the dataset.
    pub dataset_size: u64,
    /// The latest model version published, if any.
    pub model_version: Option<u64>,
}

/// What the learner holds of one sampler.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SamplerAck {
    /// The sampler.
    pub sampler_id: u32,
    /// Every sequence number below this is held (or was given up by a restarted sampler):
    /// the sampler may drop these from its outbox.
    pub contiguous: u64,
    /// Tuples of this sampler in the dataset.
    pub accepted: u64,
    /// One past the highest sequence number held: where a restarted sampler continues.
    pub next_seq: u64,
    /// One past the meta-episode of that tuple: where a restarted sampler continues.
    pub next_episode: u64,
    /// The meta-step of that tuple within its meta-episode: a restarted sampler that can
    /// replay the meta-episode continues it after this step.
    pub last_step: u32,
}

/// A score of one model version on the held-out contexts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScoreReport {
    /// The model version.
    pub version: u64,
    /// Tuples it was fit on.
    pub dataset_size: u64,
    /// Mean Ĵ over contexts and meta-steps 1..T.
    pub mean_j: f64,
    /// Mean Ĵ over contexts at the last meta-step.
    pub final_j: f64,
}

/// What the launcher tells the learner and the evaluator.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum Control {
    /// Every sampler has ended: refit once more if the dataset grew, publish, and exit.
    LearnerFinish,
    /// Score up to model `final_version`, then exit.
    EvaluatorFinish {
        /// The last version the learner published (`None`: it published none).
        final_version: Option<u64>,
    },
}

/// Model `version`, fit on `dataset_size` tuples, is in the run folder (`models/`, written
/// durably before this is sent): models travel as files, so that shared memory holds only
/// small messages whatever the model size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelNotice {
    /// The model version.
    pub version: u64,
    /// Tuples it was fit on.
    pub dataset_size: u64,
}

/// What a sampler tells the learner besides its tuples (on the same service, so that it
/// arrives in order with them); the sampler is named in the header.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Notice {
    /// A restarted sampler continues at `from_seq`: the sequence numbers below it that the
    /// learner does not hold died with the sampler's outbox and will never come.
    Resume {
        /// Its next sequence number.
        from_seq: u64,
    },
    /// The sampler has made every meta-episode of round `round` (collection in rounds): its
    /// tuples of that round are the sequence numbers below `next_seq`. Sent again while the
    /// sampler waits for the round's model, so that a lost one or a restarted learner
    /// costs a resend, not a stall.
    RoundDone {
        /// The round finished (1 is the first).
        round: u64,
        /// Its next sequence number.
        next_seq: u64,
    },
}

/// A sampler's notice with the sampler it speaks for.
pub fn encode_notice(sampler_id: u32, notice: &Notice) -> Vec<u8> {
    let mut out = Vec::with_capacity(32);
    out.extend_from_slice(NOTICE_MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&sampler_id.to_le_bytes());
    out.extend_from_slice(&encode(notice));
    out
}

/// Decodes a sampler's notice: the sampler and what it says.
pub fn decode_notice(bytes: &[u8]) -> Result<(u32, Notice), WireError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(WireError::Oversized {
            len: bytes.len() as u64,
            limit: MAX_MESSAGE_BYTES,
        });
    }
    check_magic(bytes, NOTICE_MAGIC, NOTICE_HEADER)?;
    let notice = decode::<_, MAX_MESSAGE_BYTES>(&bytes[NOTICE_HEADER..])?;
    Ok((u32_at(bytes, TAG), notice))
}

/// What a payload of the tuples service is, read from its header alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Uplink {
    /// A meta-tuple of this sampler, with its sequence number.
    Tuple {
        /// The sampler.
        sampler_id: u32,
        /// Its sequence number.
        seq: u64,
    },
    /// A notice of this sampler.
    Notice {
        /// The sampler.
        sampler_id: u32,
    },
}

impl Uplink {
    /// The sampler the payload speaks for.
    pub fn sampler_id(self) -> u32 {
        match self {
            Uplink::Tuple { sampler_id, .. } | Uplink::Notice { sampler_id } => sampler_id,
        }
    }
}

/// Reads the header of a payload of the tuples service (its magic, format and sampler),
/// without decoding the payload.
pub fn uplink_of(bytes: &[u8]) -> Result<Uplink, WireError> {
    // The tuples service's largest payload is a tuple; a notice is far smaller.
    if bytes.len() > MAX_TUPLE_BYTES {
        return Err(WireError::Oversized {
            len: bytes.len() as u64,
            limit: MAX_TUPLE_BYTES,
        });
    }
    if bytes.starts_with(NOTICE_MAGIC) {
        check_magic(bytes, NOTICE_MAGIC, NOTICE_HEADER)?;
        return Ok(Uplink::Notice {
            sampler_id: u32_at(bytes, TAG),
        });
    }
    check_magic(bytes, TUPLE_MAGIC, TUPLE_HEADER)?;
    Ok(Uplink::Tuple {
        sampler_id: u32_at(bytes, TAG),
        seq: u64_at(bytes, TAG + 4),
    })
}

/// A message of one service, with the service's own magic: a reader decodes only the kind
/// its service carries, and bytes sent on another service are refused by the magic check
/// (counted as `bad_magic`).
pub trait ServiceMessage: Serialize + DeserializeOwned {
    /// The first four bytes of every message of this kind.
    const MAGIC: &'static [u8; 4];
    /// What decoding alone cannot check (finite values).
    fn check(&self) -> Result<(), WireError> {
        Ok(())
    }
}

impl ServiceMessage for AckTable {
    const MAGIC: &'static [u8; 4] = b"MSTA";
}

impl ServiceMessage for ModelNotice {
    const MAGIC: &'static [u8; 4] = b"MSTN";
}

impl ServiceMessage for Control {
    const MAGIC: &'static [u8; 4] = b"MSTC";
}

impl ServiceMessage for ScoreReport {
    const MAGIC: &'static [u8; 4] = b"MSTS";
    fn check(&self) -> Result<(), WireError> {
        if self.mean_j.is_finite() && self.final_j.is_finite() {
            Ok(())
        } else {
            Err(WireError::Invalid("non-finite score".into()))
        }
    }
}

/// `magic`, the format version, then the bincode payload of `m`: the layout of messages
/// and joins.
fn encode_tagged<T: Serialize>(magic: &[u8; 4], m: &T) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(magic);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&encode(m));
    out
}

/// The value of an [`encode_tagged`] layout, at most [`MAX_MESSAGE_BYTES`].
fn decode_tagged<T: DeserializeOwned>(magic: &[u8; 4], bytes: &[u8]) -> Result<T, WireError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(WireError::Oversized {
            len: bytes.len() as u64,
            limit: MAX_MESSAGE_BYTES,
        });
    }
    check_magic(bytes, magic, TAG)?;
    decode::<_, MAX_MESSAGE_BYTES>(&bytes[TAG..])
}

/// Encodes a message of its service.
pub fn encode_message<M: ServiceMessage>(m: &M) -> Vec<u8> {
    encode_tagged(M::MAGIC, m)
}

/// Decodes and checks a message of its service.
pub fn decode_message<M: ServiceMessage>(bytes: &[u8]) -> Result<M, WireError> {
    let m: M = decode_tagged(M::MAGIC, bytes)?;
    m.check()?;
    Ok(m)
}

/// Bytes before each tuple of a tuple log.
pub const LOG_RECORD_HEADER: usize = 8;

/// The header of the tuple-log record of `encoded_tuple`.
pub fn log_record_header(encoded_tuple: &[u8]) -> [u8; LOG_RECORD_HEADER] {
    let mut head = [0u8; LOG_RECORD_HEADER];
    head[..4].copy_from_slice(&(encoded_tuple.len() as u32).to_le_bytes());
    head[4..].copy_from_slice(&crc32fast::hash(encoded_tuple).to_le_bytes());
    head
}

/// The tuples of a tuple log's bytes.
#[derive(Debug, Default)]
pub struct DecodedLog {
    /// The tuples, in log order.
    pub tuples: Vec<MetaTuple>,
    /// A torn last record (a crash mid-write), dropped: its byte offset.
    pub torn_tail_at: Option<u64>,
}

/// Damage inside a tuple log, before its last record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogDamage {
    /// Byte offset of the damaged record.
    pub offset: u64,
    /// What was wrong.
    pub message: String,
}

/// Decodes a tuple log. A last record cut short or failing its checksum is a torn write and
/// is reported, not an error; damage before the last record is an error naming its offset.
pub fn decode_log(bytes: &[u8]) -> Result<DecodedLog, LogDamage> {
    let mut out = DecodedLog::default();
    let mut at = 0usize;
    while at < bytes.len() {
        let bad = |message: String| LogDamage {
            offset: at as u64,
            message,
        };
        let head_ok = bytes.len() - at >= LOG_RECORD_HEADER;
        let len = if head_ok {
            u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4")) as usize
        } else {
            0
        };
        let end = at + LOG_RECORD_HEADER + len;
        if !head_ok || end > bytes.len() || len > MAX_TUPLE_BYTES {
            if !head_ok || end > bytes.len() {
                out.torn_tail_at = Some(at as u64);
                break;
            }
            return Err(bad(format!("length {len} over the limit")));
        }
        let crc = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().expect("4"));
        let payload = &bytes[at + LOG_RECORD_HEADER..end];
        if crc32fast::hash(payload) != crc {
            if end == bytes.len() {
                out.torn_tail_at = Some(at as u64);
                break;
            }
            return Err(bad("checksum mismatch".into()));
        }
        out.tuples
            .push(decode_tuple(payload).map_err(|e| bad(e.to_string()))?);
        at = end;
    }
    Ok(out)
}

const FRAME_MAGIC: &[u8; 4] = b"MSTB";
const FRAME_HEADER: usize = 4 + 2 + 4;
/// Largest bridge frame accepted: many tuples in one network message.
pub const MAX_FRAME_BYTES: usize = 4 * 1024 * 1024;

/// Packs messages (encoded tuples, acknowledgement tables, notices) into one bridge frame,
/// so that a network message carries many tuples.
pub fn encode_frame<'a>(messages: impl IntoIterator<Item = &'a [u8]>) -> Vec<u8> {
    let mut packer = FramePacker::new(usize::MAX);
    packer.bytes_limit = usize::MAX;
    for m in messages {
        packer.push(m);
    }
    packer.finish().pop().unwrap_or_else(empty_frame)
}

/// Packs `messages` into as few frames as fit [`MAX_FRAME_BYTES`] and `max_messages` each,
/// in order.
pub fn encode_frames(messages: &[Vec<u8>], max_messages: usize) -> Vec<Vec<u8>> {
    let mut packer = FramePacker::new(max_messages);
    for m in messages {
        packer.push(m);
    }
    packer.finish()
}

fn empty_frame() -> Vec<u8> {
    let mut out = Vec::with_capacity(1024);
    out.extend_from_slice(FRAME_MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    out
}

/// Bridge frames packed as messages come, each message copied once, straight into its frame
/// (a bridge takes tuples out of shared memory into frames with no copy in between): a frame
/// holds at most `max_messages` and [`MAX_FRAME_BYTES`] (a single larger message gets a
/// frame of its own).
pub struct FramePacker {
    max_messages: usize,
    bytes_limit: usize,
    frame: Vec<u8>,
    count: u32,
    done: Vec<Vec<u8>>,
}

impl FramePacker {
    /// An empty packer of frames of at most `max_messages` messages.
    pub fn new(max_messages: usize) -> FramePacker {
        FramePacker {
            max_messages,
            bytes_limit: MAX_FRAME_BYTES,
            frame: empty_frame(),
            count: 0,
            done: Vec::new(),
        }
    }

    /// Appends `m`, starting a new frame first when the current one is full.
    pub fn push(&mut self, m: &[u8]) {
        let full = self.count as usize >= self.max_messages
            || self.frame.len() + 4 + m.len() > self.bytes_limit;
        if self.count > 0 && full {
            self.close();
        }
        self.frame
            .extend_from_slice(&(m.len() as u32).to_le_bytes());
        self.frame.extend_from_slice(m);
        self.count += 1;
    }

    fn close(&mut self) {
        let mut frame = std::mem::replace(&mut self.frame, empty_frame());
        frame[6..10].copy_from_slice(&self.count.to_le_bytes());
        self.done.push(frame);
        self.count = 0;
    }

    /// Every frame, in order (none if nothing was pushed).
    pub fn finish(mut self) -> Vec<Vec<u8>> {
        if self.count > 0 {
            self.close();
        }
        self.done
    }
}

/// The sampler a payload of the `tuples` service speaks for (a tuple's, or a notice's),
/// from its header: what a bridge checks against the ids a host holds.
pub fn sampler_of(bytes: &[u8]) -> Result<u32, WireError> {
    uplink_of(bytes).map(Uplink::sampler_id)
}

/// The messages of a bridge frame, each still encoded (the reader decodes and counts each
/// as it would a message of its own transport). A frame whose lengths do not add up is
/// refused whole.
pub fn decode_frame(bytes: &[u8]) -> Result<Vec<&[u8]>, WireError> {
    if bytes.len() > MAX_FRAME_BYTES {
        return Err(WireError::Oversized {
            len: bytes.len() as u64,
            limit: MAX_FRAME_BYTES,
        });
    }
    check_magic(bytes, FRAME_MAGIC, FRAME_HEADER)?;
    let count = u32::from_le_bytes(bytes[6..10].try_into().expect("4")) as usize;
    // Each message takes at least its length field: no allocation beyond what is there.
    if count > (bytes.len() - FRAME_HEADER) / 4 {
        return Err(WireError::Invalid(format!(
            "frame of {} bytes claims {count} messages",
            bytes.len()
        )));
    }
    let mut out = Vec::with_capacity(count);
    let mut at = FRAME_HEADER;
    for _ in 0..count {
        let need = at + 4;
        if need > bytes.len() {
            return Err(WireError::Truncated {
                got: bytes.len(),
                need,
            });
        }
        let len = u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4")) as usize;
        if len > MAX_TUPLE_BYTES.max(MAX_MESSAGE_BYTES) {
            return Err(WireError::Oversized {
                len: len as u64,
                limit: MAX_TUPLE_BYTES,
            });
        }
        let end = need + len;
        if end > bytes.len() {
            return Err(WireError::Truncated {
                got: bytes.len(),
                need: end,
            });
        }
        out.push(&bytes[need..end]);
        at = end;
    }
    if at != bytes.len() {
        return Err(WireError::Trailing(bytes.len() - at));
    }
    Ok(out)
}

const JOIN_MAGIC: &[u8; 4] = b"MSTJ";

/// Joining a running job from another host (the head's join queryable).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum JoinMessage {
    /// A remote host asks for sampler ids.
    Request {
        /// The host's name, recorded with each id it holds.
        host: String,
        /// Samplers it will run.
        samplers: u32,
    },
    /// The head's answer.
    Accepted {
        /// The run id (the keys of every other service are under it).
        run_id: String,
        /// The run's `config.toml`, as the head's samplers read it.
        config_toml: String,
        /// The ids claimed for the host, one per sampler.
        sampler_ids: Vec<u32>,
        /// Of those, the ones the host held before and left unfinished (it was lost, or
        /// restarted), each with its last stats as the head has them (JSON): the host
        /// resumes them where the learner says their sequences stand.
        resume: Vec<(u32, String)>,
    },
    /// The head will not take the host's samplers (the job is finishing, say).
    Refused {
        /// Why, for the remote's error message.
        reason: String,
    },
}

/// Encodes a join message.
pub fn encode_join(m: &JoinMessage) -> Vec<u8> {
    encode_tagged(JOIN_MAGIC, m)
}

/// Decodes a join message.
pub fn decode_join(bytes: &[u8]) -> Result<JoinMessage, WireError> {
    let m: JoinMessage = decode_tagged(JOIN_MAGIC, bytes)?;
    if let JoinMessage::Request { samplers, .. } = &m {
        if *samplers == 0 || *samplers > metastep_method::config::MAX_SAMPLERS {
            return Err(WireError::Invalid(format!(
                "a join for {samplers} samplers"
            )));
        }
    }
    Ok(m)
}

#[cfg(test)]
mod frame_tests;
