//! Metrics over time: every process of a run appends its scalars to the run's long-format
//! `metrics.csv` (`wall_time,process,name,step,value`, ready for pandas or a spreadsheet) and
//! to its own TensorBoard event file under `tb/{process}/`, so that `tensorboard --logdir
//! runs` shows every process of a live run as its own series.
//!
//! Several processes append to one `metrics.csv`: each flush is one `write` to a file opened
//! with `O_APPEND`, which the kernel does not interleave with another process's, and a reader
//! skips (and counts) a line torn by a crash or a full disk. Metrics are a record, not the
//! data: a write that fails is counted and logged once, and never stops the process that
//! holds tuples or models.

use super::tfevents::{self, EventWriter};
use super::{private_dir, private_file, RunDir};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// The header of `metrics.csv`.
pub const METRICS_HEADER: &str = "wall_time,process,name,step,value";

/// Buffered scalars are written at least this often by [`Metrics::scalar`].
const FLUSH_EVERY: Duration = Duration::from_secs(1);

/// One row of `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricRow {
    /// Seconds since the Unix epoch.
    pub wall_time: f64,
    /// `launcher`, `learner`, `evaluator` or `sampler/{id}`.
    pub process: String,
    /// What was measured, e.g. `tuples_per_s` or `fqi/bellman_residual/it3`.
    pub name: String,
    /// Its step: tuples, meta-episodes or a model version, as the name says.
    pub step: u64,
    /// The value.
    pub value: f64,
}

impl MetricRow {
    /// The TensorBoard tag of this series: `{process}/{name}`.
    pub fn tag(&self) -> String {
        format!("{}/{}", self.process, self.name)
    }
}

/// Seconds since the Unix epoch, now.
pub fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs_f64()
}

/// This machine's host name (as TensorBoard's writers put it in a file name).
pub(super) fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname NUL-terminates within it or
    // truncates, and we stop at the first NUL.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    let name = String::from_utf8_lossy(&buf[..end]).replace(['/', '.'], "-");
    if ok && !name.is_empty() {
        name
    } else {
        "localhost".into()
    }
}

/// A rate over the interval since it was last read: tuples per second *now*, where a
/// process's stats give the average since it started.
#[derive(Debug, Clone, Copy)]
pub struct RateMeter {
    at: Instant,
    count: u64,
}

impl RateMeter {
    /// A meter starting now at `count`.
    pub fn new(count: u64) -> Self {
        RateMeter {
            at: Instant::now(),
            count,
        }
    }

    /// `(count − last count) / seconds since last read`, and restarts from here.
    pub fn per_s(&mut self, count: u64) -> f64 {
        let seconds = self.at.elapsed().as_secs_f64().max(1e-9);
        let rate = count.saturating_sub(self.count) as f64 / seconds;
        *self = RateMeter::new(count);
        rate
    }
}

/// One process's metrics writer.
pub struct Metrics {
    process: String,
    csv_path: PathBuf,
    csv: Option<File>,
    tb: Option<EventWriter<BufWriter<File>>>,
    pending: csv::Writer<Vec<u8>>,
    last_flush: Instant,
    /// Writes that failed (a full disk, say); the first is logged.
    pub write_errors: u64,
}

impl Metrics {
    /// Opens the metrics of `process` in `run`: `metrics.csv` (made with its header if it is
    /// not there yet) and a new event file in `tb/{process}/`. A failure to open either is
    /// logged and counted, and that half is left out.
    pub fn open(run: &RunDir, process: &str) -> Metrics {
        let csv_path = run.metrics_path();
        let mut m = Metrics {
            process: process.to_string(),
            csv: None,
            tb: None,
            pending: row_buffer(),
            last_flush: Instant::now(),
            write_errors: 0,
            csv_path,
        };
        match open_csv(&m.csv_path) {
            Ok(f) => m.csv = Some(f),
            Err(e) => m.failed(&e),
        }
        match open_event_file(&run.tb_dir(process)) {
            Ok(w) => m.tb = Some(w),
            Err(e) => m.failed(&e),
        }
        m
    }

    fn failed(&mut self, e: &Error) {
        if self.write_errors == 0 {
            tracing::warn!(%e, "metrics not written (the run goes on)");
        }
        self.write_errors += 1;
    }

    /// Records `name` = `value` at `step`, now; written within a second.
    pub fn scalar(&mut self, name: &str, step: u64, value: f64) {
        let row = MetricRow {
            wall_time: unix_now(),
            process: self.process.clone(),
            name: name.to_string(),
            step,
            value,
        };
        self.record(&row);
    }

    /// Records a row made elsewhere, with its own wall time (a remote sampler's, which the
    /// head's bridge writes into the head's run folder); written within a second.
    pub fn record(&mut self, row: &MetricRow) {
        if let Some(tb) = &mut self.tb {
            let step = i64::try_from(row.step).unwrap_or(i64::MAX);
            if let Err(e) = tb.scalar(row.wall_time, step, &row.tag(), row.value) {
                self.tb = None;
                self.failed(&Error::Io {
                    path: PathBuf::from("tb"),
                    error: e,
                });
            }
        }
        // Serializing into memory cannot fail for these field types.
        let _ = self.pending.serialize(row);
        if self.last_flush.elapsed() >= FLUSH_EVERY {
            self.flush();
        }
    }

    /// Writes what is buffered: the CSV rows in one append, the event file flushed.
    pub fn flush(&mut self) {
        self.last_flush = Instant::now();
        let rows = std::mem::replace(&mut self.pending, row_buffer())
            .into_inner()
            .unwrap_or_default();
        if let (Some(f), false) = (&mut self.csv, rows.is_empty()) {
            if let Err(e) = f.write_all(&rows) {
                let e = Error::io(&self.csv_path)(e);
                self.failed(&e);
            }
        }
        if let Some(tb) = &mut self.tb {
            if let Err(e) = tb.flush() {
                self.tb = None;
                self.failed(&Error::Io {
                    path: PathBuf::from("tb"),
                    error: e,
                });
            }
        }
    }
}

impl Drop for Metrics {
    fn drop(&mut self) {
        self.flush();
    }
}

/// CSV rows in memory, without a header (the file has one).
fn row_buffer() -> csv::Writer<Vec<u8>> {
    csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(Vec::new())
}

/// `metrics.csv` open for appending, with its header written by whichever process made it.
fn open_csv(path: &Path) -> Result<File> {
    match private_file(path, OpenOptions::new().append(true).create_new(true)) {
        Ok(mut f) => {
            f.write_all(format!("{METRICS_HEADER}\n").as_bytes())
                .map_err(Error::io(path))?;
            Ok(f)
        }
        Err(Error::Io { error, .. }) if error.kind() == std::io::ErrorKind::AlreadyExists => {
            private_file(path, OpenOptions::new().append(true))
        }
        Err(e) => Err(e),
    }
}

/// A new event file in `dir`, named as TensorBoard names its own (plus our process id, so
/// that a restarted process of the same second gets a file of its own).
fn open_event_file(dir: &Path) -> Result<EventWriter<BufWriter<File>>> {
    if let Some(parent) = dir.parent() {
        private_dir(parent)?;
    }
    private_dir(dir)?;
    let now = unix_now();
    let name = tfevents::file_name(now as u64, &host_name(), &std::process::id().to_string());
    let path = dir.join(name);
    let file = private_file(&path, OpenOptions::new().write(true).create_new(true))?;
    let mut w = EventWriter::new(BufWriter::new(file), now).map_err(Error::io(&path))?;
    w.flush().map_err(Error::io(&path))?;
    Ok(w)
}

/// Every row of a `metrics.csv`, and how many lines were skipped as unreadable (a line torn
/// by a crash or a full disk).
pub fn read_metrics(path: &Path) -> Result<(Vec<MetricRow>, usize)> {
    let file = File::open(path).map_err(Error::io(path))?;
    let mut reader = csv::ReaderBuilder::new().flexible(true).from_reader(file);
    let header_ok = reader
        .headers()
        .map(|h| h.iter().collect::<Vec<_>>().join(",") == METRICS_HEADER)
        .unwrap_or(false);
    if !header_ok {
        return Err(Error::corrupt(
            path,
            None,
            format!("is not a metrics file: its first line is not `{METRICS_HEADER}`"),
        ));
    }
    Ok(rows_of(reader))
}

/// The rows of a piece of `metrics.csv` (whole lines; its header line, if there, left out),
/// and how many lines were unreadable.
pub fn metric_rows(text: &str) -> (Vec<MetricRow>, usize) {
    let body = text
        .strip_prefix(&format!("{METRICS_HEADER}\n"))
        .unwrap_or(text);
    let reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .from_reader(body.as_bytes());
    rows_of(reader)
}

fn rows_of<R: std::io::Read>(mut reader: csv::Reader<R>) -> (Vec<MetricRow>, usize) {
    let (mut rows, mut skipped) = (Vec::new(), 0);
    for row in reader.deserialize::<MetricRow>() {
        match row {
            Ok(r) => rows.push(r),
            Err(_) => skipped += 1,
        }
    }
    (rows, skipped)
}
