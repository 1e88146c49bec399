//! `scores.csv`: the evaluator's mean Ĵ per meta-step for each baseline and model version.
//! This module is the one owner of its layout; the evaluator appends, the reports read.
//!
//! Columns: `method,version,dataset_size,mean_j,final_j,j0,…,jT`; `version` and
//! `dataset_size` are empty for baselines.

use crate::{Error, Result};
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

/// One row of `scores.csv`: a method (or a model version) and its mean Ĵ per meta-step.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreRow {
    /// `fixed(α)`, `α/t` or `fqi`.
    pub method: String,
    /// The model version, for `fqi` rows.
    pub version: Option<u64>,
    /// Tuples the model was fit on, for `fqi` rows.
    pub dataset_size: Option<u64>,
    /// Mean Ĵ over meta-steps 1..T.
    pub mean_j: f64,
    /// Mean Ĵ at the last meta-step.
    pub final_j: f64,
    /// Mean Ĵ at meta-step t = 0..T.
    pub curve: Vec<f64>,
}

impl ScoreRow {
    /// The row's fields, in the file's column order.
    fn record(&self) -> Vec<String> {
        let opt = |v: Option<u64>| v.map(|v| v.to_string()).unwrap_or_default();
        let mut r = vec![
            self.method.clone(),
            opt(self.version),
            opt(self.dataset_size),
            self.mean_j.to_string(),
            self.final_j.to_string(),
        ];
        r.extend(self.curve.iter().map(f64::to_string));
        r
    }

    fn parse(f: &csv::StringRecord, bad: impl Fn(&str) -> Error) -> Result<ScoreRow> {
        if f.len() < 6 {
            return Err(bad("too few fields"));
        }
        let num = |s: &str| s.parse::<f64>().map_err(|_| bad("not a number"));
        let opt = |s: &str| {
            if s.is_empty() {
                Ok(None)
            } else {
                s.parse::<u64>().map(Some).map_err(|_| bad("not a count"))
            }
        };
        Ok(ScoreRow {
            method: f[0].to_string(),
            version: opt(&f[1])?,
            dataset_size: opt(&f[2])?,
            mean_j: num(&f[3])?,
            final_j: num(&f[4])?,
            curve: f.iter().skip(5).map(num).collect::<Result<_>>()?,
        })
    }
}

/// The header of a `scores.csv` whose curves run over meta-steps 0..=`meta_horizon`.
fn header(meta_horizon: usize) -> Vec<String> {
    let mut h: Vec<String> = ["method", "version", "dataset_size", "mean_j", "final_j"]
        .map(String::from)
        .into();
    h.extend((0..=meta_horizon).map(|k| format!("j{k}")));
    h
}

/// `scores.csv` open for appending rows, each flushed as it is written.
pub struct ScoresCsv {
    file: csv::Writer<File>,
    path: PathBuf,
}

impl ScoresCsv {
    /// Opens `path` to continue it when it already holds the header and `keep_rows` rows
    /// (what a previous evaluator of the run wrote first); otherwise starts it anew with the
    /// header. Returns whether it started anew.
    pub fn open(path: &Path, meta_horizon: usize, keep_rows: usize) -> Result<(Self, bool)> {
        let lines = std::fs::read_to_string(path)
            .map(|t| t.lines().count())
            .unwrap_or(0);
        let fresh = lines < 1 + keep_rows;
        let file = super::private_file(
            path,
            OpenOptions::new()
                .create(true)
                .write(true)
                .append(!fresh)
                .truncate(fresh),
        )?;
        let mut csv = ScoresCsv {
            // Each row is flushed on its own: no buffer that a crash would lose.
            file: csv::WriterBuilder::new().flexible(true).from_writer(file),
            path: path.to_path_buf(),
        };
        if fresh {
            csv.write_record(&header(meta_horizon))?;
        }
        Ok((csv, fresh))
    }

    /// Whether a `scores.csv` exists with anything in it (a previous evaluator ran).
    pub fn started(path: &Path) -> bool {
        std::fs::metadata(path).is_ok_and(|m| m.len() > 0)
    }

    /// Appends `row` and flushes it.
    pub fn append(&mut self, row: &ScoreRow) -> Result<()> {
        self.write_record(&row.record())
    }

    fn write_record(&mut self, fields: &[String]) -> Result<()> {
        let io = |e: csv::Error| Error::io(&self.path)(e.into());
        self.file.write_record(fields).map_err(io)?;
        self.file.flush().map_err(Error::io(&self.path))
    }
}

/// Reads `scores.csv`; an error names the file and the line.
pub fn read_scores(path: &Path) -> Result<Vec<ScoreRow>> {
    let file = File::open(path).map_err(Error::io(path))?;
    let mut reader = csv::ReaderBuilder::new().flexible(true).from_reader(file);
    let mut rows = Vec::new();
    for record in reader.records() {
        let bad_at = |line: u64| {
            move |m: &str| Error::Parse {
                path: path.to_path_buf(),
                line: line as usize,
                message: m.to_string(),
            }
        };
        let record = record.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            bad_at(line)(&e.to_string())
        })?;
        let line = record.position().map_or(0, |p| p.line());
        rows.push(ScoreRow::parse(&record, bad_at(line))?);
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_and_a_restart_continues_the_file() {
        let dir = std::env::temp_dir().join(format!("metastep-scores-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("scores.csv");
        let row = |method: &str, version| ScoreRow {
            method: method.into(),
            version,
            dataset_size: version.map(|v| 100 * v),
            mean_j: -1.5,
            final_j: -1.25,
            curve: vec![-2.0, -1.5, -1.25],
        };
        let (mut csv, fresh) = ScoresCsv::open(&path, 2, 1).unwrap();
        assert!(fresh);
        csv.append(&row("fixed(1)", None)).unwrap();
        drop(csv);
        let (mut csv, fresh) = ScoresCsv::open(&path, 2, 1).unwrap();
        assert!(!fresh, "header and one baseline row are kept");
        csv.append(&row("fqi", Some(3))).unwrap();
        drop(csv);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("method,version,dataset_size,mean_j,final_j,j0,j1,j2\n"));
        assert_eq!(
            read_scores(&path).unwrap(),
            vec![row("fixed(1)", None), row("fqi", Some(3))]
        );
        std::fs::write(&path, format!("{text}fqi,x,1,2,3,4\n")).unwrap();
        let e = read_scores(&path).unwrap_err().to_string();
        assert!(e.contains("line 4") && e.contains("not a count"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
