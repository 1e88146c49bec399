//! A run folder, after the conventions of cleanrl and d3rlpy:
//! `runs/{env}__{exp}__{seed}__{timestamp}/` with
//!
//! - `config.toml` — the fully resolved configuration,
//! - `run.json` — the run id (which names its iceoryx2 prefix),
//! - `tuples.log` — every accepted meta-tuple, append-only, each record checksummed,
//! - `models/v{N}.bin` — each model version as the `wire` blob,
//! - `scores.csv` — the evaluator's scores per version and the baselines,
//! - `samplers/{id}.claim`, `samplers/{id}.json`, `learner.json`, `evaluator.json` — who took
//!   part and what each process counted,
//! - `summary.json` — the run's accounting, `logs/` — each process's log.

use crate::config::Config;
use crate::tuple::MetaTuple;
use crate::wire;
use crate::{Error, Result};
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A run's folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
    run_id: String,
}

#[derive(Serialize, Deserialize)]
struct RunInfo {
    run_id: String,
    created_unix: u64,
}

impl RunDir {
    /// Creates `{base}/{env}__{exp}__{seed}__{timestamp}` with its subfolders and
    /// `config.toml`, and a fresh run id.
    pub fn create(base: &Path, exp: &str, config: &Config) -> Result<RunDir> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let stamp = now.as_secs();
        let mut name = format!("{}__{}__{}__{}", config.env, exp, config.seed, stamp);
        let mut k = 1;
        while base.join(&name).exists() {
            k += 1;
            name = format!("{}__{}__{}__{}_{k}", config.env, exp, config.seed, stamp);
        }
        let root = base.join(name);
        for d in [
            root.clone(),
            root.join("models"),
            root.join("samplers"),
            root.join("logs"),
        ] {
            std::fs::create_dir_all(&d).map_err(io_err(&d))?;
        }
        // Short, unique on this machine, and a valid file-name prefix: seconds, process id
        // and sub-second nanoseconds in hex.
        let run_id = format!(
            "{:x}{:x}{:x}",
            stamp & 0xffff_ffff,
            std::process::id(),
            now.subsec_nanos() >> 12
        );
        let dir = RunDir { root, run_id };
        write_json(
            &dir.root.join("run.json"),
            &RunInfo {
                run_id: dir.run_id.clone(),
                created_unix: stamp,
            },
        )?;
        dir.write_config(config)?;
        Ok(dir)
    }

    /// Opens an existing run folder.
    pub fn open(root: &Path) -> Result<RunDir> {
        let info: RunInfo = read_json(&root.join("run.json"))?;
        Ok(RunDir {
            root: root.to_path_buf(),
            run_id: info.run_id,
        })
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The run id (it names the run's iceoryx2 prefix).
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// `config.toml`.
    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    /// The resolved configuration of the run.
    pub fn config(&self) -> Result<Config> {
        read_config(&self.config_path())
    }

    fn write_config(&self, config: &Config) -> Result<()> {
        let text =
            toml::to_string_pretty(config).map_err(|e| Error::config("config", e.to_string()))?;
        write_atomic(&self.config_path(), text.as_bytes())
    }

    /// The append-only tuple log.
    pub fn tuple_log(&self) -> PathBuf {
        self.root.join("tuples.log")
    }

    /// The file of model version `version`.
    pub fn model_path(&self, version: u64) -> PathBuf {
        self.root.join("models").join(format!("v{version}.bin"))
    }

    /// `scores.csv`.
    pub fn scores_csv(&self) -> PathBuf {
        self.root.join("scores.csv")
    }

    /// `summary.json`.
    pub fn summary_path(&self) -> PathBuf {
        self.root.join("summary.json")
    }

    /// The log file of process `name`.
    pub fn log_path(&self, name: &str) -> PathBuf {
        self.root.join("logs").join(format!("{name}.log"))
    }

    /// The stats file of a process: `learner.json`, `evaluator.json`, `samplers/{id}.json`.
    pub fn stats_path(&self, who: Who) -> PathBuf {
        match who {
            Who::Learner => self.root.join("learner.json"),
            Who::Evaluator => self.root.join("evaluator.json"),
            Who::Sampler(id) => self.root.join("samplers").join(format!("{id}.json")),
        }
    }

    /// Takes the smallest free sampler id (an exclusive `samplers/{id}.claim`), so that the
    /// launcher and `metastep attach` never hand out the same id.
    pub fn claim_sampler_id(&self) -> Result<u32> {
        for id in 0..u32::MAX {
            let path = self.root.join("samplers").join(format!("{id}.claim"));
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(_) => return Ok(id),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(io_err(&path)(e)),
            }
        }
        Err(Error::config("samplers", "no free sampler id"))
    }

    /// Records the process id of a claimed sampler, so that others can tell whether it lives.
    pub fn record_sampler_pid(&self, id: u32, pid: u32) -> Result<()> {
        write_atomic(
            &self.root.join("samplers").join(format!("{id}.claim")),
            pid.to_string().as_bytes(),
        )
    }

    /// Records the process id of the run's learner or evaluator (`role`), so that a resumed
    /// run can wait for an interrupted one's processes to end.
    pub fn record_pid(&self, role: &str, pid: u32) -> Result<()> {
        write_atomic(
            &self.root.join(format!("{role}.pid")),
            pid.to_string().as_bytes(),
        )
    }

    /// Every process the run has recorded, `(role, pid)`: the learner, the evaluator and
    /// each claimed sampler (`sampler`), alive or not.
    pub fn recorded_pids(&self) -> Result<Vec<(String, u32)>> {
        let mut out: Vec<(String, u32)> = ["learner", "evaluator"]
            .into_iter()
            .filter_map(|role| {
                let text = std::fs::read_to_string(self.root.join(format!("{role}.pid"))).ok()?;
                Some((role.to_string(), text.trim().parse().ok()?))
            })
            .collect();
        for (_, pid) in self.claimed_samplers()? {
            out.extend(pid.map(|p| ("sampler".to_string(), p)));
        }
        Ok(out)
    }

    /// Every claimed sampler id with its process id (if recorded yet).
    pub fn claimed_samplers(&self) -> Result<Vec<(u32, Option<u32>)>> {
        let dir = self.root.join("samplers");
        let mut out = Vec::new();
        for e in std::fs::read_dir(&dir).map_err(io_err(&dir))?.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some(id) = name
                .strip_suffix(".claim")
                .and_then(|s| s.parse::<u32>().ok())
            {
                let pid = std::fs::read_to_string(e.path())
                    .ok()
                    .and_then(|s| s.trim().parse().ok());
                out.push((id, pid));
            }
        }
        out.sort_unstable();
        Ok(out)
    }
}

/// Whose stats file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Who {
    /// The learner.
    Learner,
    /// The evaluator.
    Evaluator,
    /// A sampler by id.
    Sampler(u32),
}

/// Writes `bytes` to `path` through a temporary file and a rename, so that a reader (or a
/// crash) never sees half a file.
/// Reads and validates a configuration file written by a run or an experiment.
pub fn read_config(path: &Path) -> Result<Config> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let config: Config = toml::from_str(&text).map_err(|e| Error::Parse {
        path: path.to_path_buf(),
        line: 0,
        message: e.to_string(),
    })?;
    config.validate()?;
    Ok(config)
}

/// Writes `bytes` to `path` atomically (a temporary file renamed over it).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// Writes `value` as pretty JSON, atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("stats serialize");
    write_atomic(path, text.as_bytes())
}

/// Reads a JSON file; the error names the file.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    serde_json::from_str(&text).map_err(|e| Error::Parse {
        path: path.to_path_buf(),
        line: e.line(),
        message: e.to_string(),
    })
}

/// Payloads a process rejected, by kind of fault, by the publisher that sent them, and by
/// the service they came on. Logging is rate-limited: a flood of garbage is counted, not
/// echoed.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Rejects {
    /// Count per kind of fault (`bad_magic`, `truncated`, …).
    pub by_kind: BTreeMap<String, u64>,
    /// Count per sending publisher.
    pub by_source: BTreeMap<String, u64>,
    /// Count per service (`tuples`, `acks`, `models`, `control`, `scores`).
    pub by_service: BTreeMap<String, u64>,
    #[serde(skip)]
    last_log: Option<std::time::Instant>,
}

impl Rejects {
    /// Counts one rejected payload, logging at most once a second.
    pub fn record(
        &mut self,
        service: &str,
        kind: &str,
        source: &dyn std::fmt::Display,
        detail: &dyn std::fmt::Display,
    ) {
        *self.by_kind.entry(kind.to_string()).or_default() += 1;
        *self.by_source.entry(source.to_string()).or_default() += 1;
        *self.by_service.entry(service.to_string()).or_default() += 1;
        if self
            .last_log
            .is_none_or(|t| t.elapsed() >= std::time::Duration::from_secs(1))
        {
            self.last_log = Some(std::time::Instant::now());
            tracing::warn!(service, kind, %source, %detail, total = self.total(), "rejected payload");
        }
    }

    /// All rejected payloads.
    pub fn total(&self) -> u64 {
        self.by_kind.values().sum()
    }

    /// Adds `other`'s counts to these.
    pub fn add(&mut self, other: &Rejects) {
        for (mine, theirs) in [
            (&mut self.by_kind, &other.by_kind),
            (&mut self.by_source, &other.by_source),
            (&mut self.by_service, &other.by_service),
        ] {
            for (k, v) in theirs {
                *mine.entry(k.clone()).or_default() += v;
            }
        }
    }
}

/// What a sampler counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SamplerStats {
    /// The sampler id.
    pub id: u32,
    /// Tuples made and sent, counted by sequence number (resends not counted; a restarted
    /// sampler continues the numbering after the last tuple the learner holds).
    pub tuples_sent: u64,
    /// Tuples the learner acknowledged (contiguous from sequence number 0).
    pub tuples_acked: u64,
    /// Sends of tuples that had been sent before.
    pub resends: u64,
    /// Meta-episodes completed.
    pub meta_episodes: u64,
    /// Meta-steps the zero-gradient guard held back.
    pub guarded: u64,
    /// Meta-episodes cut short by a non-finite estimate.
    pub failed_episodes: u64,
    /// Model versions received (the latest).
    pub latest_model_version: Option<u64>,
    /// Payloads rejected on the acks and models services.
    pub rejected: Rejects,
    /// Whether the sampler ended on its own (false in a file written mid-run).
    pub finished: bool,
    /// Why it ended early, if it did.
    pub error: Option<String>,
    /// Seconds since the sampler started.
    pub seconds: f64,
    /// tuples_sent / seconds.
    pub tuples_per_s: f64,
}

/// What the learner counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerStats {
    /// Tuples accepted into the dataset and the log.
    pub tuples_accepted: u64,
    /// Tuples received again (resends) and dropped.
    pub duplicates: u64,
    /// Payloads rejected on the tuples and control services.
    pub rejected: Rejects,
    /// Times a learner of this run started again after another had stopped.
    pub restarts: u64,
    /// Torn last records of the tuple log found and dropped on a restart.
    pub torn_records_dropped: u64,
    /// Tuples accepted per sampler.
    pub accepted_by_sampler: BTreeMap<u32, u64>,
    /// FQI fits completed.
    pub refits: u64,
    /// Model versions published (the last is `model_versions`).
    pub model_versions: u64,
    /// Size of the last model blob in bytes.
    pub model_bytes: u64,
    /// Peak resident memory of the learner process (dataset, log buffers, models in fit).
    #[serde(default)]
    pub peak_rss_bytes: u64,
    /// Whether the learner ended on a finish request (false on a signal or mid-run).
    pub finished: bool,
    /// Seconds since the learner started.
    pub seconds: f64,
    /// tuples_accepted / seconds.
    pub tuples_per_s: f64,
}

/// What the evaluator counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EvaluatorStats {
    /// Model versions scored.
    pub versions_scored: u64,
    /// Versions skipped because a newer one was waiting.
    pub versions_skipped: u64,
    /// Payloads rejected on the models and control services.
    pub rejected: Rejects,
    /// The latest score.
    pub latest: Option<wire::ScoreReport>,
    /// The best score by mean Ĵ.
    pub best: Option<wire::ScoreReport>,
    /// Whether the evaluator ended on a finish request.
    pub finished: bool,
    /// Times an evaluator of this run started again after another had stopped.
    pub restarts: u64,
    /// Seconds since the evaluator started.
    pub seconds: f64,
}

/// The accounting of a whole run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The run id.
    pub run_id: String,
    /// The environment.
    pub env: String,
    /// Every sampler that took part.
    pub samplers: Vec<SamplerStats>,
    /// The learner.
    pub learner: LearnerStats,
    /// The evaluator.
    pub evaluator: EvaluatorStats,
    /// Σ tuples_sent over samplers.
    pub tuples_sent: u64,
    /// Σ tuples_acked over samplers.
    pub tuples_acked: u64,
    /// Payloads the launcher rejected on the acks and scores services.
    pub launcher_rejected: Rejects,
    /// Every rejected payload of the run: all processes' counts added up.
    pub rejected: Rejects,
    /// Wall time of the run.
    pub wall_seconds: f64,
    /// What went wrong, if anything (a process that did not finish, a missing stats file).
    pub problems: Vec<String>,
}

/// The learner's append-only log of accepted tuples: records of
/// `[payload length u32][CRC-32 of the payload u32][wire tuple]`, little-endian. A record is
/// written and flushed before its tuple is acknowledged.
pub struct TupleLog {
    file: BufWriter<File>,
    path: PathBuf,
}

impl TupleLog {
    /// Opens `path` for appending (creating it).
    pub fn open(path: &Path) -> Result<TupleLog> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io_err(path))?;
        Ok(TupleLog {
            file: BufWriter::with_capacity(1 << 16, file),
            path: path.to_path_buf(),
        })
    }

    /// Appends one encoded tuple.
    pub fn append(&mut self, encoded_tuple: &[u8]) -> Result<()> {
        let mut head = [0u8; 8];
        head[..4].copy_from_slice(&(encoded_tuple.len() as u32).to_le_bytes());
        head[4..].copy_from_slice(&crc32fast::hash(encoded_tuple).to_le_bytes());
        self.file.write_all(&head).map_err(io_err(&self.path))?;
        self.file
            .write_all(encoded_tuple)
            .map_err(io_err(&self.path))
    }

    /// Hands everything appended to the operating system (it survives the process).
    pub fn flush(&mut self) -> Result<()> {
        self.file.flush().map_err(io_err(&self.path))
    }
}

/// What reading a tuple log found.
#[derive(Debug, Default)]
pub struct LogContents {
    /// The tuples, in log order.
    pub tuples: Vec<MetaTuple>,
    /// A torn last record (a crash mid-write), dropped: its byte offset.
    pub torn_tail_at: Option<u64>,
}

/// Reads a tuple log. A last record cut short or failing its checksum is a torn write and
/// is reported, not an error; damage before the last record is an error naming the offset.
pub fn read_tuple_log(path: &Path) -> Result<LogContents> {
    let mut bytes = Vec::new();
    match File::open(path) {
        Ok(mut f) => {
            f.read_to_end(&mut bytes).map_err(io_err(path))?;
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(LogContents::default()),
        Err(e) => return Err(io_err(path)(e)),
    }
    let mut out = LogContents::default();
    let mut at = 0usize;
    while at < bytes.len() {
        let bad = |message: String| Error::Parse {
            path: path.to_path_buf(),
            line: 0,
            message: format!("record at byte {at}: {message}"),
        };
        let head_ok = bytes.len() - at >= 8;
        let len = if head_ok {
            u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4")) as usize
        } else {
            0
        };
        let end = at + 8 + len;
        if !head_ok || end > bytes.len() || len > wire::MAX_TUPLE_BYTES {
            if !head_ok || end > bytes.len() {
                out.torn_tail_at = Some(at as u64);
                break;
            }
            return Err(bad(format!("length {len} over the limit")));
        }
        let crc = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().expect("4"));
        let payload = &bytes[at + 8..end];
        if crc32fast::hash(payload) != crc {
            if end == bytes.len() {
                out.torn_tail_at = Some(at as u64);
                break;
            }
            return Err(bad("checksum mismatch".into()));
        }
        out.tuples
            .push(wire::decode_tuple(payload).map_err(|e| bad(e.to_string()))?);
        at = end;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tuple::Provenance;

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

    #[test]
    fn log_round_trip_and_torn_tail() {
        let dir = std::env::temp_dir().join(format!("metastep-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tuples.log");
        let _ = std::fs::remove_file(&path);
        let mut log = TupleLog::open(&path).unwrap();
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

    #[test]
    fn sampler_ids_are_claimed_once() {
        let base = std::env::temp_dir().join(format!("metastep-claim-{}", std::process::id()));
        let config = Config::for_env(crate::env::EnvKind::Nav2d);
        let run = RunDir::create(&base, "t", &config).unwrap();
        assert_eq!(run.claim_sampler_id().unwrap(), 0);
        assert_eq!(run.claim_sampler_id().unwrap(), 1);
        run.record_sampler_pid(1, 4242).unwrap();
        assert_eq!(
            run.claimed_samplers().unwrap(),
            vec![(0, None), (1, Some(4242))]
        );
        let again = RunDir::open(run.root()).unwrap();
        assert_eq!(again, run);
        assert_eq!(again.config().unwrap(), config);
        std::fs::remove_dir_all(&base).unwrap();
    }
}
