//! TensorBoard event files: scalars, written the way TensorBoard's own `RecordWriter` writes
//! them, so that `tensorboard --logdir runs` shows a run while it runs.
//!
//! Why our own: the maintained Rust crates for this either pull in protobuf 2 and image 0.23
//! or need `protoc` at build time, and a scalar event is four protobuf fields. A file is a
//! sequence of TFRecords:
//!
//! ```text
//! u64 length (little-endian) · u32 masked CRC-32C of the length · data · u32 masked CRC-32C of the data
//! ```
//!
//! where the data is an `Event` message: `wall_time` (field 1, double), `step` (field 2,
//! int64), and either `file_version` (field 3, string; the first record of every file) or
//! `summary` (field 5) holding one `Summary.Value` with `tag` (field 1) and `simple_value`
//! (field 2, a 32-bit float). proto3 leaves out a scalar field equal to zero (step 0), but
//! not a member of a `oneof` that is set, so `simple_value` 0.0 is written. A test checks the
//! bytes against a file TensorBoard itself wrote.
//!
//! A run's hyperparameters go the same way, as the summaries of TensorBoard's hparams plugin
//! (a session's start with its resolved configuration, and its end), so that TensorBoard's
//! HParams tab can filter and compare runs; checked against its own writer's bytes too.

use std::io::{self, Write};

/// The mask TensorFlow's record format applies to every CRC-32C.
fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// Appends the protobuf varint of `v`.
fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// Appends a length-delimited field (wire type 2).
fn bytes_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    varint(out, u64::from(field << 3 | 2));
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// The `Event` message header fields every event has: `wall_time` and `step` (left out at 0).
fn event_head(wall_time: f64, step: i64) -> Vec<u8> {
    let mut e = Vec::with_capacity(64);
    double_field(&mut e, 1, wall_time);
    if step != 0 {
        e.push(2 << 3);
        // int64 is encoded as the two's complement u64 (ten bytes for a negative step).
        varint(&mut e, step as u64);
    }
    e
}

/// The bytes of the `Event` with `file_version`, the first record of an event file.
pub fn file_version_event(wall_time: f64) -> Vec<u8> {
    let mut e = event_head(wall_time, 0);
    bytes_field(&mut e, 3, b"brain.Event:2");
    e
}

/// The bytes of a scalar `Event`: `tag` = `value` at `step`.
pub fn scalar_event(wall_time: f64, step: i64, tag: &str, value: f32) -> Vec<u8> {
    let mut v = Vec::with_capacity(tag.len() + 8);
    bytes_field(&mut v, 1, tag.as_bytes());
    v.push(2 << 3 | 5);
    v.extend_from_slice(&value.to_le_bytes());
    let mut summary = Vec::with_capacity(v.len() + 2);
    bytes_field(&mut summary, 1, &v);
    let mut e = event_head(wall_time, step);
    bytes_field(&mut e, 5, &summary);
    e
}

/// A hyperparameter's value as TensorBoard's hparams plugin keeps it (a
/// `google.protobuf.Value`: number, string or bool).
#[derive(Debug, Clone, PartialEq)]
pub enum HParamValue {
    /// `number_value` (field 2, double): integers too.
    Number(f64),
    /// `string_value` (field 3).
    Text(String),
    /// `bool_value` (field 4).
    Bool(bool),
}

/// How a session (a run) ended, as the hparams plugin's `Status` enum numbers it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionStatus {
    /// `STATUS_SUCCESS`.
    Success = 1,
    /// `STATUS_FAILURE`.
    Failure = 2,
}

/// The tags the hparams plugin looks for (`tensorboard.plugins.hparams.metadata`).
const SESSION_START_TAG: &str = "_hparams_/session_start_info";
const SESSION_END_TAG: &str = "_hparams_/session_end_info";

/// Appends a double field (wire type 1) unless it is 0, as proto3 does.
fn double_field(out: &mut Vec<u8>, field: u32, v: f64) {
    if v != 0.0 {
        varint(out, u64::from(field << 3 | 1));
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// An `Event` holding one hparams-plugin summary: a `Summary.Value` with `tag` (field 1),
/// the plugin's null tensor (field 8: a float tensor of shape `[0]`, six bytes) and
/// `metadata` (field 9) whose `plugin_data` names the plugin and carries `content`, an
/// `HParamsPluginData` message (its `version` 0 left out). Fields in number order, as
/// protobuf's serializers write them.
fn hparams_event(wall_time: f64, tag: &str, content: &[u8]) -> Vec<u8> {
    const NULL_TENSOR: [u8; 6] = [0x08, 0x01, 0x12, 0x02, 0x12, 0x00];
    let mut plugin_data = Vec::with_capacity(content.len() + 16);
    bytes_field(&mut plugin_data, 1, b"hparams");
    bytes_field(&mut plugin_data, 2, content);
    let mut metadata = Vec::with_capacity(plugin_data.len() + 4);
    bytes_field(&mut metadata, 1, &plugin_data);
    let mut value = Vec::with_capacity(metadata.len() + tag.len() + 16);
    bytes_field(&mut value, 1, tag.as_bytes());
    bytes_field(&mut value, 8, &NULL_TENSOR);
    bytes_field(&mut value, 9, &metadata);
    let mut summary = Vec::with_capacity(value.len() + 4);
    bytes_field(&mut summary, 1, &value);
    let mut e = event_head(wall_time, 0);
    bytes_field(&mut e, 5, &summary);
    e
}

/// The bytes of the `Event` that starts an hparams session (what TensorBoard's
/// `hparams_pb` writes): `SessionStartInfo` with the `hparams` map (field 1; entries in key
/// order, as deterministic serialization writes a map), `group_name` (field 4) and
/// `start_time_secs` (field 5), as `HParamsPluginData.session_start_info` (field 3).
pub fn session_start_event(
    wall_time: f64,
    group_name: &str,
    start_time_secs: f64,
    hparams: &std::collections::BTreeMap<String, HParamValue>,
) -> Vec<u8> {
    let mut info = Vec::new();
    for (name, v) in hparams {
        let mut value = Vec::with_capacity(16);
        match v {
            HParamValue::Number(x) => {
                value.push(2 << 3 | 1);
                value.extend_from_slice(&x.to_le_bytes());
            }
            HParamValue::Text(s) => bytes_field(&mut value, 3, s.as_bytes()),
            HParamValue::Bool(b) => value.extend_from_slice(&[4 << 3, u8::from(*b)]),
        }
        let mut entry = Vec::with_capacity(name.len() + value.len() + 4);
        bytes_field(&mut entry, 1, name.as_bytes());
        bytes_field(&mut entry, 2, &value);
        bytes_field(&mut info, 1, &entry);
    }
    if !group_name.is_empty() {
        bytes_field(&mut info, 4, group_name.as_bytes());
    }
    double_field(&mut info, 5, start_time_secs);
    let mut content = Vec::with_capacity(info.len() + 4);
    bytes_field(&mut content, 3, &info);
    hparams_event(wall_time, SESSION_START_TAG, &content)
}

/// The bytes of the `Event` that ends an hparams session: `SessionEndInfo` with `status`
/// (field 1) and `end_time_secs` (field 2), as `HParamsPluginData.session_end_info`
/// (field 4).
pub fn session_end_event(wall_time: f64, status: SessionStatus, end_time_secs: f64) -> Vec<u8> {
    let mut info = vec![1 << 3, status as u8];
    double_field(&mut info, 2, end_time_secs);
    let mut content = Vec::with_capacity(info.len() + 2);
    bytes_field(&mut content, 4, &info);
    hparams_event(wall_time, SESSION_END_TAG, &content)
}

/// `data` framed as one TFRecord.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut r = Vec::with_capacity(data.len() + 16);
    r.extend_from_slice(&len);
    r.extend_from_slice(&masked_crc(&len).to_le_bytes());
    r.extend_from_slice(data);
    r.extend_from_slice(&masked_crc(data).to_le_bytes());
    r
}

/// An event file being written: the file-version record first, then one record a scalar.
pub struct EventWriter<W: Write> {
    out: W,
}

impl<W: Write> EventWriter<W> {
    /// Starts an event file on `out` with its file-version record stamped `wall_time`.
    pub fn new(mut out: W, wall_time: f64) -> io::Result<Self> {
        out.write_all(&record(&file_version_event(wall_time)))?;
        Ok(EventWriter { out })
    }

    /// Appends the scalar `tag` = `value` at `step` (TensorBoard keeps 32-bit floats).
    pub fn scalar(&mut self, wall_time: f64, step: i64, tag: &str, value: f64) -> io::Result<()> {
        self.out
            .write_all(&record(&scalar_event(wall_time, step, tag, value as f32)))
    }

    /// Appends an event given as its `Event` message bytes (e.g. [`session_start_event`]).
    pub fn event(&mut self, event: &[u8]) -> io::Result<()> {
        self.out.write_all(&record(event))
    }

    /// Flushes what was written (TensorBoard reads a live file as it grows).
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    /// The writer underneath.
    pub fn into_inner(self) -> W {
        self.out
    }
}

/// The file name TensorBoard's writers give an event file: `events.out.tfevents.{secs}.{host}`
/// (our suffix after the host tells two files of one second apart).
pub fn file_name(wall_secs: u64, host: &str, suffix: &str) -> String {
    if suffix.is_empty() {
        format!("events.out.tfevents.{wall_secs:010}.{host}")
    } else {
        format!("events.out.tfevents.{wall_secs:010}.{host}.{suffix}")
    }
}

/// A scalar read back from an event file.
#[derive(Debug, Clone, PartialEq)]
pub struct Scalar {
    /// Seconds since the Unix epoch.
    pub wall_time: f64,
    /// The step.
    pub step: i64,
    /// The tag.
    pub tag: String,
    /// The value (TensorBoard keeps 32 bits).
    pub value: f32,
}

/// Reads a varint at `*at`.
fn read_varint(b: &[u8], at: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let byte = *b.get(*at)?;
        *at += 1;
        v |= u64::from(byte & 0x7f) << shift;
        if byte & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

/// The fields of one protobuf message: `(field, wire type, bytes or value)`; `None` if it
/// is not well formed.
fn fields(b: &[u8]) -> Option<Vec<(u64, &[u8], u64)>> {
    let (mut at, mut out) = (0, Vec::new());
    while at < b.len() {
        let key = read_varint(b, &mut at)?;
        let (field, kind) = (key >> 3, key & 7);
        let width = match kind {
            0 => {
                let v = read_varint(b, &mut at)?;
                out.push((field, &b[at..at], v));
                continue;
            }
            1 => 8,
            5 => 4,
            2 => usize::try_from(read_varint(b, &mut at)?).ok()?,
            _ => return None,
        };
        let bytes = b.get(at..at.checked_add(width)?)?;
        at += width;
        out.push((field, bytes, 0));
    }
    Some(out)
}

/// The scalar of one `Event`'s bytes, if it holds one (the file-version event does not).
fn decode_scalar(event: &[u8]) -> Option<Option<Scalar>> {
    let (mut wall_time, mut step, mut value) = (0.0, 0i64, None);
    for (field, bytes, v) in fields(event)? {
        match field {
            1 => wall_time = f64::from_le_bytes(bytes.try_into().ok()?),
            2 => step = v as i64,
            5 => {
                for (f, value_msg, _) in fields(bytes)? {
                    if f == 1 {
                        let (mut tag, mut x) = (None, None);
                        for (g, b, _) in fields(value_msg)? {
                            match g {
                                1 => tag = Some(String::from_utf8(b.to_vec()).ok()?),
                                2 => x = Some(f32::from_le_bytes(b.try_into().ok()?)),
                                _ => {}
                            }
                        }
                        value = tag.zip(x);
                    }
                }
            }
            _ => {}
        }
    }
    Some(value.map(|(tag, value)| Scalar {
        wall_time,
        step,
        tag,
        value,
    }))
}

/// Every scalar of an event file, in order; an error naming the offset of the first record
/// whose framing or checksums are wrong. A record cut off at the end (a writer still
/// writing, or killed) ends the list without an error.
pub fn read_event_file(path: &std::path::Path) -> crate::Result<Vec<Scalar>> {
    let b = std::fs::read(path).map_err(crate::Error::io(path))?;
    let bad = |at: usize, what: &str| crate::Error::corrupt(path, Some(at as u64), what);
    let (mut at, mut out) = (0usize, Vec::new());
    while at + 12 <= b.len() {
        let len_bytes = &b[at..at + 8];
        let crc = u32::from_le_bytes(b[at + 8..at + 12].try_into().expect("4 bytes"));
        if masked_crc(len_bytes) != crc {
            return Err(bad(at, "length checksum mismatch"));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let Some(end) = (at + 12).checked_add(len).filter(|e| e + 4 <= b.len()) else {
            break; // cut off
        };
        let data = &b[at + 12..end];
        if masked_crc(data) != u32::from_le_bytes(b[end..end + 4].try_into().expect("4 bytes")) {
            return Err(bad(at, "data checksum mismatch"));
        }
        match decode_scalar(data) {
            Some(Some(s)) => out.push(s),
            Some(None) => {}
            None => return Err(bad(at, "not an Event message")),
        }
        at = end + 4;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_and_masked_crc_follow_the_formats() {
        let mut v = Vec::new();
        varint(&mut v, 300);
        assert_eq!(v, [0xac, 0x02]);
        let mut v = Vec::new();
        varint(&mut v, -1i64 as u64);
        assert_eq!(v.len(), 10);
        // CRC-32C check value of "123456789" is 0xe3069283.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
    }

    #[test]
    fn scalars_read_back_as_written_and_a_flipped_byte_is_named() {
        let dir = std::env::temp_dir().join(format!("tfevents-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("events");
        let mut w = EventWriter::new(Vec::new(), 5.0).unwrap();
        w.scalar(5.5, 0, "a/b", 0.0).unwrap();
        w.scalar(6.0, 42, "c", -1.25).unwrap();
        w.scalar(6.5, -3, "d", 3.0).unwrap();
        let bytes = w.into_inner();
        std::fs::write(&path, &bytes).unwrap();
        let read = read_event_file(&path).unwrap();
        let got: Vec<_> = read
            .iter()
            .map(|s| (s.wall_time, s.step, s.tag.as_str(), s.value))
            .collect();
        assert_eq!(
            got,
            [
                (5.5, 0, "a/b", 0.0),
                (6.0, 42, "c", -1.25),
                (6.5, -3, "d", 3.0)
            ]
        );
        // A record cut off at the end is a writer still writing: the rest reads.
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        assert_eq!(read_event_file(&path).unwrap().len(), 2);
        let mut flipped = bytes.clone();
        let at = flipped.len() - 6;
        flipped[at] ^= 1;
        std::fs::write(&path, &flipped).unwrap();
        let e = read_event_file(&path).unwrap_err().to_string();
        assert!(e.contains("checksum"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn step_zero_is_left_out_and_a_zero_value_is_kept() {
        let e = scalar_event(1.0, 0, "a", 0.0);
        // wall_time (9 bytes), summary field: tag, len, value msg(tag,len, "a" field 3 bytes, float 5 bytes)
        assert_eq!(e[0], 0x09);
        assert_eq!(e[9], 0x2a, "no step field before the summary");
        assert_eq!(&e[e.len() - 5..], &[0x15, 0, 0, 0, 0]);
    }
}
