//! A dense row-major matrix of `f64`: the regressors' input.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::io::BufRead;
use std::path::Path;

/// Dense row-major matrix.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Matrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

impl Matrix {
    /// A matrix of `rows × cols` from row-major `data`.
    ///
    /// # Panics
    /// If `data.len() != rows * cols`.
    pub fn from_row_major(rows: usize, cols: usize, data: Vec<f64>) -> Self {
        assert_eq!(data.len(), rows * cols, "matrix data length");
        Matrix { rows, cols, data }
    }

    /// An empty matrix with `cols` columns, to be filled with [`Matrix::push_row`].
    pub fn with_cols(cols: usize) -> Self {
        Matrix {
            rows: 0,
            cols,
            data: Vec::new(),
        }
    }

    /// Appends a row.
    ///
    /// # Panics
    /// If `row.len()` differs from the column count.
    pub fn push_row(&mut self, row: &[f64]) {
        assert_eq!(row.len(), self.cols, "row length");
        self.data.extend_from_slice(row);
        self.rows += 1;
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// Rows `range`, one after the other in one slice.
    pub fn row_block(&self, range: std::ops::Range<usize>) -> &[f64] {
        &self.data[range.start * self.cols..range.end * self.cols]
    }

    /// The rows, in order.
    pub fn iter_rows(&self) -> impl Iterator<Item = &[f64]> {
        self.data.chunks_exact(self.cols.max(1)).take(self.rows)
    }
}

impl Matrix {
    /// Reads a numeric CSV with a header row: returns the column names and the rows. Every
    /// field must parse as a finite number and every row must have the header's width; the
    /// error names the file and line.
    pub fn read_csv(path: &Path) -> Result<(Vec<String>, Matrix)> {
        let parse_err = |line: usize, message: String| Error::Parse {
            path: path.to_path_buf(),
            line,
            message,
        };
        let file = std::fs::File::open(path).map_err(Error::io(path))?;
        let mut lines = std::io::BufReader::new(file).lines();
        let header = lines
            .next()
            .ok_or_else(|| parse_err(1, "empty file".into()))?
            .map_err(Error::io(path))?;
        let names: Vec<String> = header
            .trim()
            .split(',')
            .map(|c| c.trim().to_string())
            .collect();
        let mut m = Matrix::with_cols(names.len());
        let mut row = Vec::with_capacity(names.len());
        for (k, line) in lines.enumerate() {
            let line = line.map_err(Error::io(path))?;
            if line.trim().is_empty() {
                continue;
            }
            row.clear();
            for field in line.trim().split(',') {
                let v = field
                    .trim()
                    .parse::<f64>()
                    .map_err(|e| parse_err(k + 2, format!("`{field}`: {e}")))?;
                if !v.is_finite() {
                    return Err(parse_err(k + 2, format!("non-finite value `{field}`")));
                }
                row.push(v);
            }
            if row.len() != names.len() {
                return Err(parse_err(
                    k + 2,
                    format!("{} fields, header has {}", row.len(), names.len()),
                ));
            }
            m.push_row(&row);
        }
        Ok((names, m))
    }

    /// Columns `range` of every row, as a new matrix.
    pub fn select_cols(&self, range: std::ops::Range<usize>) -> Matrix {
        let mut m = Matrix::with_cols(range.len());
        for r in self.iter_rows() {
            m.push_row(&r[range.clone()]);
        }
        m
    }

    /// Rows `rows` (in that order), as a new matrix.
    pub fn select_rows(&self, rows: &[usize]) -> Matrix {
        let mut m = Matrix::with_cols(self.cols);
        rows.iter().for_each(|&r| m.push_row(self.row(r)));
        m
    }

    /// Column `j` as a vector.
    pub fn col(&self, j: usize) -> Vec<f64> {
        self.iter_rows().map(|r| r[j]).collect()
    }
}
