//! The learner's tuple log file (`tuples.log`); its record layout is [`crate::wire`]'s.

use crate::wire;
use crate::{Error, Result};
use metastep_method::config::Durability;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// The learner's append-only log of accepted tuples, in the record layout of [`crate::wire`]. A record is
/// written and flushed before its tuple is acknowledged.
pub struct TupleLog {
    file: BufWriter<File>,
    path: PathBuf,
    durability: Durability,
    /// Records appended, and how many of them the last `fsync` covered.
    appended: u64,
    synced: u64,
    syncs: u64,
}

impl TupleLog {
    /// Opens `path` for appending (creating it); [`TupleLog::flush`] makes the records as
    /// durable as `durability` says.
    pub fn open(path: &Path, durability: Durability) -> Result<TupleLog> {
        let file = super::private_file(path, OpenOptions::new().create(true).append(true))?;
        Ok(TupleLog {
            file: BufWriter::with_capacity(1 << 16, file),
            path: path.to_path_buf(),
            durability,
            appended: 0,
            synced: 0,
            syncs: 0,
        })
    }

    /// Appends one encoded tuple.
    pub fn append(&mut self, encoded_tuple: &[u8]) -> Result<()> {
        let head = wire::log_record_header(encoded_tuple);
        self.file.write_all(&head).map_err(Error::io(&self.path))?;
        self.file
            .write_all(encoded_tuple)
            .map_err(Error::io(&self.path))?;
        self.appended += 1;
        Ok(())
    }

    /// Hands everything appended to the operating system (it survives the process) and,
    /// under [`Durability::Fsync`], to the disk (it survives the machine).
    pub fn flush(&mut self) -> Result<()> {
        self.file.flush().map_err(Error::io(&self.path))?;
        if self.durability == Durability::Fsync {
            self.file
                .get_ref()
                .sync_data()
                .map_err(Error::io(&self.path))?;
            self.synced = self.appended;
            self.syncs += 1;
        }
        Ok(())
    }

    /// `fsync`s made so far.
    pub fn syncs(&self) -> u64 {
        self.syncs
    }

    /// Whether a record appended by this process is not yet on the disk (always, for
    /// appended records, unless the durability is `fsync`): what the learner checks before
    /// each acknowledgement, so that a test sees the order rather than the setting.
    pub fn unsynced(&self) -> bool {
        self.synced < self.appended
    }
}

/// Reads a tuple log (a missing one is empty). A torn last record is reported in
/// [`wire::DecodedLog::torn_tail_at`]; damage before it is an error naming the byte offset.
pub fn read_tuple_log(path: &Path) -> Result<wire::DecodedLog> {
    let mut bytes = Vec::new();
    match File::open(path) {
        Ok(mut f) => {
            f.read_to_end(&mut bytes).map_err(Error::io(path))?;
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Default::default()),
        Err(e) => return Err(Error::io(path)(e)),
    }
    wire::decode_log(&bytes).map_err(|d| Error::corrupt(path, Some(d.offset), d.message))
}

#[cfg(test)]
mod tests {
    use super::*;
    use metastep_method::tuple::MetaTuple;
    use metastep_method::tuple::Provenance;

    fn tuple(seq: u64) -> MetaTuple {
        MetaTuple {
            x: vec![seq as f64, 1.0],
            h: 0.5,
            x_next: vec![2.0, 3.0],
            reward: -1.0,
            j_next: -2.0,
            guarded: false,
            provenance: Provenance {
                sampler_id: 1,
                meta_episode: 0,
                step: seq as u32,
                seq,
                model_version: None,
            },
        }
    }

    /// An empty tuple log in a folder of its own for test `name`: the folder, the log's path
    /// and the log.
    fn fresh_log(name: &str, durability: Durability) -> (PathBuf, PathBuf, TupleLog) {
        let dir = std::env::temp_dir().join(format!("metastep-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tuples.log");
        let _ = std::fs::remove_file(&path);
        let log = TupleLog::open(&path, durability).unwrap();
        (dir, path, log)
    }

    /// A crash can cut the log at any byte: cut at every offset of its last three records,
    /// the log reads back as every whole record before the cut, the torn one reported at its
    /// start (none at a record boundary), never as an error.
    #[test]
    fn a_log_cut_at_any_byte_of_its_last_records_reloads_what_was_whole() {
        let (dir, path, mut log) = fresh_log("cut", Durability::Os);
        let mut ends = vec![0u64];
        for s in 0..8 {
            log.append(&wire::encode_tuple(&tuple(s))).unwrap();
            log.flush().unwrap();
            ends.push(std::fs::metadata(&path).unwrap().len());
        }
        drop(log);
        let full = std::fs::read(&path).unwrap();
        let cut_path = dir.join("cut.log");
        for cut in ends[5]..=ends[8] {
            std::fs::write(&cut_path, &full[..cut as usize]).unwrap();
            let read = read_tuple_log(&cut_path).unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
            let whole = ends.iter().filter(|&&end| end > 0 && end <= cut).count();
            assert_eq!(
                read.tuples,
                (0..whole as u64).map(tuple).collect::<Vec<_>>(),
                "cut at {cut}"
            );
            let boundary = ends.contains(&cut);
            assert_eq!(
                read.torn_tail_at,
                (!boundary).then_some(ends[whole]),
                "cut at {cut}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn log_round_trip_and_torn_tail() {
        let (dir, path, mut log) = fresh_log("log", Durability::Fsync);
        for s in 0..5 {
            log.append(&wire::encode_tuple(&tuple(s))).unwrap();
        }
        log.flush().unwrap();
        drop(log);
        let read = read_tuple_log(&path).unwrap();
        assert_eq!(read.tuples, (0..5).map(tuple).collect::<Vec<_>>());
        assert_eq!(read.torn_tail_at, None);
        // A crash mid-record: the last record is cut short.
        let full = std::fs::read(&path).unwrap();
        std::fs::write(&path, &full[..full.len() - 3]).unwrap();
        let read = read_tuple_log(&path).unwrap();
        assert_eq!(read.tuples.len(), 4);
        assert!(read.torn_tail_at.is_some());
        // Damage inside an earlier record is an error naming the offset.
        let mut damaged = full.clone();
        damaged[12] ^= 0xff;
        std::fs::write(&path, &damaged).unwrap();
        let e = read_tuple_log(&path).unwrap_err().to_string();
        assert!(
            e.contains("record at byte 0") && e.contains("checksum"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
