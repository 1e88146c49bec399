//! A run folder, after the conventions of cleanrl and d3rlpy (one file past 600 lines on
//! purpose: every file name of the folder and its one write and read path stand together;
//! the files' formats are the submodules):
//! `runs/{env}__{exp}__{seed}__{timestamp}/` with
//!
//! - `config.toml` — the fully resolved configuration,
//! - `run.json` — the run id (which names its iceoryx2 prefix) and its provenance: the
//!   metastep version, the git commit it was built from, the launcher's command line,
//! - `tuples.log` — every accepted meta-tuple, append-only, each record checksummed,
//! - `models/v{N}.bin` — each model version as the `wire` blob,
//! - `scores.csv` — the evaluator's scores per version and the baselines,
//! - `samplers/{id}.claim`, `samplers/{id}.json`, `learner.json`, `evaluator.json` — who took
//!   part and what each process counted,
//! - `metrics.csv`, `tb/{process}/` — every process's scalars over time, as CSV and as
//!   TensorBoard event files; `tb/` itself the run's configuration as TensorBoard
//!   hyperparameters,
//! - `summary.json` — the run's accounting, `logs/` — each process's log.

mod hparams;
mod metrics;
mod scores;
mod stats;
pub mod tfevents;
mod tuple_log;

pub use hparams::{config_hparams, write_session};
pub use metrics::{
    metric_rows, read_metrics, unix_now, MetricRow, Metrics, RateMeter, METRICS_HEADER,
};
pub use scores::{read_scores, ScoreRow, ScoresCsv};
pub use stats::{EvaluatorStats, LearnerStats, SamplerStats, Segment, Summary};
pub use tuple_log::{read_tuple_log, TupleLog};

use crate::wire::{self, ModelBlob};
use crate::{Error, Result};
use metastep_method::config::{Config, ValidConfig};
use metastep_method::schedule::Greedy;
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The report of a run or an experiment folder.
pub const REPORT_FILE: &str = "report.md";
/// The process id of the launcher that runs a run or an experiment folder.
pub const LAUNCHER_FILE: &str = "launcher.json";

/// A model file's greedy rule: the step-size rule h* = argmax_h Q(x, h) of its last FQI
/// iteration (versioned, so that tuples record which model chose them).
#[derive(Debug, Clone)]
pub struct GreedyModel {
    /// The rule.
    pub rule: Greedy,
    /// Tuples the learner held when it fit the model.
    pub dataset_size: u64,
}

impl GreedyModel {
    /// The model's version.
    pub fn version(&self) -> u64 {
        self.rule
            .version
            .expect("a model file's rule carries its version")
    }
}

/// A run's folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
    run_id: String,
}

/// `run.json`: the run id, and where the run came from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    /// The run id (it names the run's iceoryx2 prefix).
    pub run_id: String,
    /// When the folder was made, in seconds since the Unix epoch.
    pub created_unix: u64,
    /// The metastep version that made it.
    #[serde(default)]
    pub metastep_version: String,
    /// The git commit it was built from (`unknown` outside a checkout).
    #[serde(default)]
    pub git_commit: String,
    /// The command line of the launcher that made it.
    #[serde(default)]
    pub command_line: Vec<String>,
}

impl RunInfo {
    /// The provenance of a run made now by this process.
    fn now(run_id: String, created_unix: u64) -> RunInfo {
        RunInfo {
            run_id,
            created_unix,
            metastep_version: env!("CARGO_PKG_VERSION").to_string(),
            git_commit: env!("METASTEP_GIT_COMMIT").to_string(),
            command_line: std::env::args().collect(),
        }
    }
}

impl RunDir {
    /// Creates `{base}/{env}__{exp}__{seed}__{timestamp}` with its subfolders and
    /// `config.toml`, and a fresh run id.
    pub fn create(base: &Path, exp: &str, config: &Config) -> Result<RunDir> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let stamp = now.as_secs();
        let root = unused_path(
            base,
            &format!("{}__{}__{}__{}", config.env, exp, config.seed, stamp),
        );
        for d in [
            root.clone(),
            root.join("models"),
            root.join("samplers"),
            root.join("logs"),
        ] {
            private_dir(&d)?;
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
            &RunInfo::now(dir.run_id.clone(), stamp),
        )?;
        write_config(&dir.config_path(), config)?;
        write_session(&dir, config, None)?;
        Ok(dir)
    }

    /// Creates `root` as the mirror, on a host of remote samplers, of a run whose head sent
    /// `config_toml`: the same subfolders and configuration, under `local_run_id` (which
    /// names this host's iceoryx2 prefix, so that a mirror beside its head on one machine
    /// never shares its services). Its samplers run as they would in the head's folder;
    /// the bridge fills `models/` and carries their tuples and stats to the head.
    pub fn create_mirror(root: &Path, local_run_id: &str, config_toml: &str) -> Result<RunDir> {
        for d in [
            root.to_path_buf(),
            root.join("models"),
            root.join("samplers"),
            root.join("logs"),
        ] {
            private_dir(&d)?;
        }
        let dir = RunDir {
            root: root.to_path_buf(),
            run_id: local_run_id.to_string(),
        };
        write_atomic(&dir.config_path(), config_toml.as_bytes())?;
        dir.config()?; // refuse a configuration this build does not read, naming the file
        let stamp = unix_now() as u64;
        write_json(
            &dir.root.join("run.json"),
            &RunInfo::now(dir.run_id.clone(), stamp),
        )?;
        Ok(dir)
    }

    /// Opens an existing run folder.
    pub fn open(root: &Path) -> Result<RunDir> {
        let why = if !root.is_dir() {
            Some("it does not exist")
        } else if !root.join("run.json").is_file() {
            Some("it has no run.json (a run folder is the one `metastep run` names as it starts)")
        } else {
            None
        };
        if let Some(why) = why {
            return Err(Error::NotARunFolder {
                path: root.to_path_buf(),
                why,
            });
        }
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

    /// `run.json`: the run id and the run's provenance.
    pub fn info(&self) -> Result<RunInfo> {
        read_json(&self.root.join("run.json"))
    }

    /// The run id (it names the run's iceoryx2 prefix).
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// `config.toml`.
    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    /// The resolved configuration of the run, checked.
    pub fn config(&self) -> Result<ValidConfig> {
        read_config(&self.config_path())
    }

    /// `report.md`: the run's report (scores, accounting, metrics plot).
    pub fn report_path(&self) -> PathBuf {
        self.root.join(REPORT_FILE)
    }

    /// `launcher.json`: the process id of the launcher that runs the job.
    pub fn launcher_path(&self) -> PathBuf {
        self.root.join(LAUNCHER_FILE)
    }

    /// `bridge.json`: what the head's bridge to remote hosts counted.
    pub fn bridge_path(&self) -> PathBuf {
        self.root.join("bridge.json")
    }

    /// The append-only tuple log.
    pub fn tuple_log(&self) -> PathBuf {
        self.root.join("tuples.log")
    }

    /// `metrics.csv`: every process's scalars over time, in long format.
    pub fn metrics_path(&self) -> PathBuf {
        self.root.join("metrics.csv")
    }

    /// The TensorBoard folder of `process` (`sampler/3` writes to `tb/sampler-3/`).
    pub fn tb_dir(&self, process: &str) -> PathBuf {
        self.root.join("tb").join(process.replace('/', "-"))
    }

    /// The file of model version `version`.
    pub fn model_path(&self, version: u64) -> PathBuf {
        self.root.join("models").join(format!("v{version}.bin"))
    }

    /// Writes a model file durably (fsynced, then renamed, then the folder synced), so that
    /// a model announced is whole on disk after any crash. The one write path of model
    /// files: the learner's own models and those a remote host's mirror receives.
    pub fn save_model(&self, blob: &ModelBlob) -> Result<Vec<u8>> {
        let bytes = wire::encode_model(blob);
        self.save_model_bytes(&bytes)?;
        Ok(bytes)
    }

    /// As [`RunDir::save_model`], for a model file's bytes as they arrived (a remote host's
    /// mirror): they are decoded and checked first, so that no damaged file is written.
    /// Returns the model's version and the dataset size it was fit on.
    pub fn save_model_bytes(&self, bytes: &[u8]) -> Result<(u64, u64)> {
        let blob = wire::decode_model(bytes)?;
        write_durable(&self.model_path(blob.version), bytes)?;
        Ok((blob.version, blob.dataset_size))
    }

    /// The bytes of model file `version`, checked to hold that version (its header, not its
    /// payload: what forwards the file whole, such as the bridge, leaves the payload to the
    /// reader). The one read path of model files.
    pub fn model_bytes(&self, version: u64) -> Result<Vec<u8>> {
        let path = self.model_path(version);
        let bytes = std::fs::read(&path).map_err(Error::io(&path))?;
        let (held, _) = wire::model_header(&bytes).map_err(|e| Error::corrupt(&path, None, e))?;
        if held != version {
            return Err(Error::corrupt(
                &path,
                None,
                format!("holds model version {held}, not {version}"),
            ));
        }
        Ok(bytes)
    }

    /// Model `version` from `models/`, as a notice of the models service names it (the
    /// learner writes the file durably before it sends the notice).
    pub fn load_model(&self, version: u64) -> Result<ModelBlob> {
        let bytes = self.model_bytes(version)?;
        wire::decode_model(&bytes).map_err(|e| Error::corrupt(&self.model_path(version), None, e))
    }

    /// The greedy rule of model `version` (h* = argmax_h Q of its last FQI iteration), with
    /// the dataset size it was fit on: what the evaluator scores and ε-greedy acts with.
    pub fn greedy_rule(&self, version: u64) -> Result<GreedyModel> {
        let blob = self.load_model(version)?;
        let mut rule = Greedy::last(Arc::new(blob.model));
        rule.version = Some(blob.version);
        Ok(GreedyModel {
            rule,
            dataset_size: blob.dataset_size,
        })
    }

    /// Removes the temporary files of model writes that never completed (a learner killed
    /// between writing and renaming); returns them. Published models are never touched.
    pub fn remove_torn_models(&self) -> Vec<PathBuf> {
        let Ok(entries) = std::fs::read_dir(self.root.join("models")) else {
            return Vec::new();
        };
        let torn: Vec<PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.extension()
                    .and_then(|x| x.to_str())
                    .is_some_and(|x| x.starts_with("tmp"))
            })
            .collect();
        for p in &torn {
            let _ = std::fs::remove_file(p);
        }
        torn
    }

    /// The newest model version in `models/` (the files are the record: a learner may die
    /// between publishing a version and counting it in its stats).
    pub fn latest_model_version(&self) -> Option<u64> {
        std::fs::read_dir(self.root.join("models"))
            .ok()?
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().to_string();
                name.strip_prefix('v')?.strip_suffix(".bin")?.parse().ok()
            })
            .max()
    }

    /// Marks the run as finishing: its samplers have ended and the learner is asked for its
    /// last refit. A learner that starts while the mark is there finishes too, so that a
    /// learner restarted during the final refit is never left waiting for a request that
    /// its predecessor consumed.
    pub fn mark_finishing(&self) -> Result<()> {
        write_atomic(&self.finishing_path(), b"")
    }

    /// Whether the run is finishing (see [`RunDir::mark_finishing`]).
    pub fn is_finishing(&self) -> bool {
        self.finishing_path().exists()
    }

    /// Removes the finishing mark (a resume, or the run's clean end).
    pub fn clear_finishing(&self) {
        let _ = std::fs::remove_file(self.finishing_path());
    }

    /// Removes what only a running job needs (the finishing mark, the learner's and the
    /// evaluator's pid files): a completed run keeps its record, not its state.
    pub fn clear_run_state(&self) {
        self.clear_finishing();
        for role in ["learner", "evaluator"] {
            let _ = std::fs::remove_file(self.root.join(format!("{role}.pid")));
        }
    }

    fn finishing_path(&self) -> PathBuf {
        self.root.join("finishing")
    }

    /// `scores.csv`.
    pub fn scores_csv(&self) -> PathBuf {
        self.root.join("scores.csv")
    }

    /// `summary.json`.
    pub fn summary_path(&self) -> PathBuf {
        self.root.join("summary.json")
    }

    /// Where each launch of the run is recorded ([`Segment`]).
    pub fn segments_path(&self) -> PathBuf {
        self.root.join("segments.json")
    }

    /// The run's launches so far (none before the first).
    pub fn segments(&self) -> Vec<Segment> {
        read_json(&self.segments_path()).unwrap_or_default()
    }

    /// Records a new launch of the run (`how`: `start` or `resume`); returns its index.
    pub fn begin_segment(&self, how: &str) -> Result<usize> {
        let mut all = self.segments();
        let started = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        all.push(Segment {
            how: how.to_string(),
            started_unix_s: started,
            seconds: 0.0,
            ended: None,
        });
        write_json(&self.segments_path(), &all)?;
        Ok(all.len() - 1)
    }

    /// Updates launch `index`: its wall time so far and, once it is over, how it ended.
    pub fn update_segment(&self, index: usize, seconds: f64, ended: Option<&str>) -> Result<()> {
        let mut all = self.segments();
        if let Some(s) = all.get_mut(index) {
            s.seconds = seconds;
            s.ended = ended.map(str::to_string);
        }
        write_json(&self.segments_path(), &all)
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
            match private_file(&path, OpenOptions::new().write(true).create_new(true)) {
                Ok(_) => return Ok(id),
                Err(Error::Io { error, .. })
                    if error.kind() == std::io::ErrorKind::AlreadyExists =>
                {
                    continue
                }
                Err(e) => return Err(e),
            }
        }
        Err(Error::NoFreeSamplerId {
            run: self.root.clone(),
            max: u32::MAX,
        })
    }

    /// Records that claimed sampler `id` runs on remote host `host` (or, `lost`, that the
    /// host's bridge has been gone too long for it to come back): the launcher waits for a
    /// remote sampler's stats to say it finished, or for it to be lost.
    pub fn record_remote_sampler(&self, id: u32, host: &str, lost: bool) -> Result<()> {
        let word = if lost { "lost" } else { "remote" };
        write_atomic(
            &self.root.join("samplers").join(format!("{id}.claim")),
            format!("{word} {host}").as_bytes(),
        )
    }

    /// Hands claimed sampler `id`, which `host` held before the run was resumed and did not
    /// come back for, to the launcher, which runs it on this machine.
    pub fn record_takeover(&self, id: u32, host: &str) -> Result<()> {
        write_atomic(
            &self.root.join("samplers").join(format!("{id}.claim")),
            format!("takeover {host}").as_bytes(),
        )
    }

    /// The host whose sampler `id` the launcher is to take over ([`RunDir::record_takeover`]).
    pub fn taken_over(&self, id: u32) -> Option<String> {
        let (word, host) = self.claim_of_host(id)?;
        (word == "takeover").then_some(host)
    }

    /// A claim that names a host: its word (`remote`, `lost`, `takeover`) and the host.
    fn claim_of_host(&self, id: u32) -> Option<(String, String)> {
        let text =
            std::fs::read_to_string(self.root.join("samplers").join(format!("{id}.claim"))).ok()?;
        let (word, host) = text.trim().split_once(' ')?;
        Some((word.to_string(), host.to_string()))
    }

    /// The remote host of claimed sampler `id`, and whether it is lost; `None` for a
    /// sampler of this machine.
    pub fn remote_sampler(&self, id: u32) -> Option<(String, bool)> {
        let (word, host) = self.claim_of_host(id)?;
        match word.as_str() {
            "remote" => Some((host, false)),
            "lost" => Some((host, true)),
            _ => None,
        }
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
        for e in std::fs::read_dir(&dir).map_err(Error::io(&dir))?.flatten() {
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

/// Reads and checks a configuration file written by a run or an experiment.
pub fn read_config(path: &Path) -> Result<ValidConfig> {
    let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
    let config: Config = toml::from_str(&text).map_err(|e| Error::Parse {
        path: path.to_path_buf(),
        line: toml_line(&text, &e),
        message: e.message().to_string(),
    })?;
    Ok(config.check()?)
}

/// `{base}/{name}`, or `{base}/{name}_2`, `_3`, … if that is taken: the folder of a run,
/// an experiment or a comparison made in the same second as another.
pub fn unused_path(base: &Path, name: &str) -> PathBuf {
    let mut path = base.join(name);
    for k in 2.. {
        if !path.exists() {
            break;
        }
        path = base.join(format!("{name}_{k}"));
    }
    path
}

/// Creates `path` (and its missing parents) private to its user (`0700`).
pub fn private_dir(path: &Path) -> Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(path)
        .map_err(Error::io(path))
}

/// Opens `path` for writing as `options` say, creating it private to its user (`0600`).
pub fn private_file(path: &Path, options: &mut OpenOptions) -> Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    options.mode(0o600).open(path).map_err(Error::io(path))
}

/// Writes a configuration file (the fully resolved TOML) that [`read_config`] reads back.
pub fn write_config(path: &Path, config: &Config) -> Result<()> {
    let text =
        toml::to_string_pretty(config).map_err(|e| Error::config("config", e.to_string()))?;
    write_durable(path, text.as_bytes())
}

/// Writes `bytes` to `path` atomically (a temporary file renamed over it), private to its
/// user: a reader sees the old file or the new one, never a part. For files rewritten often
/// (stats); what must survive a power loss too goes through [`write_durable`].
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    replace_file(path, bytes, false)
}

/// As [`write_atomic`], and durable: the temporary file is fsynced before the rename and the
/// folder after it, so that after a crash of the machine the file is there whole or the old
/// one is (models, configurations).
pub fn write_durable(path: &Path, bytes: &[u8]) -> Result<()> {
    replace_file(path, bytes, true)
}

fn replace_file(path: &Path, bytes: &[u8], sync: bool) -> Result<()> {
    use std::io::Write;
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    let mut f = private_file(
        &tmp,
        OpenOptions::new().write(true).create(true).truncate(true),
    )?;
    f.write_all(bytes).map_err(Error::io(&tmp))?;
    if sync {
        f.sync_all().map_err(Error::io(&tmp))?;
    }
    drop(f);
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path)(e));
    }
    if sync {
        let folder = path.parent().filter(|p| !p.as_os_str().is_empty());
        let folder = folder.unwrap_or(Path::new("."));
        std::fs::File::open(folder)
            .and_then(|d| d.sync_all())
            .map_err(Error::io(folder))?;
    }
    Ok(())
}

/// Writes `value` as pretty JSON, atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("stats serialize");
    write_atomic(path, text.as_bytes())
}

/// Reads a JSON file; the error names the file.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
    serde_json::from_str(&text).map_err(|e| Error::Parse {
        path: path.to_path_buf(),
        line: e.line(),
        message: e.to_string(),
    })
}

/// The 1-based line of a TOML error in `text` (0 when the error has no position).
pub fn toml_line(text: &str, error: &toml::de::Error) -> usize {
    error.span().map_or(0, |s| {
        text[..s.start.min(text.len())].lines().count().max(1)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampler_ids_are_claimed_once() {
        let base = std::env::temp_dir().join(format!("metastep-claim-{}", std::process::id()));
        let config = Config::for_env(metastep_method::env::EnvKind::Nav2d);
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
        assert_eq!(again.config().unwrap().into_inner(), config);
        std::fs::remove_dir_all(&base).unwrap();
    }
}
