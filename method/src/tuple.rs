//! Meta-tuples `(x, h, x′, L)` and the dataset FQI learns from (thesis §4.4.1).

use crate::matrix::Matrix;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;

/// Where a meta-tuple came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Provenance {
    /// The sampler that made it.
    pub sampler_id: u32,
    /// The sampler's meta-episode index.
    pub meta_episode: u64,
    /// Meta-step within the meta-episode (0-based).
    pub step: u32,
    /// The sampler's sequence number: dense, from 0, in the order the sampler made tuples.
    pub seq: u64,
    /// The Q-model version that chose h, or `None` when h was drawn at random.
    pub model_version: Option<u64>,
}

impl Provenance {
    /// One key per meta-episode across samplers, used to split episodes between the two
    /// Q ensembles.
    pub fn episode_key(&self) -> u64 {
        (u64::from(self.sampler_id) << 40) | (self.meta_episode & ((1 << 40) - 1))
    }
}

/// One meta transition: meta state x, step size h, next meta state x′ and meta reward L.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetaTuple {
    /// Meta state before the step.
    pub x: Vec<f64>,
    /// Step size applied.
    pub h: f64,
    /// Meta state after the step.
    pub x_next: Vec<f64>,
    /// Meta reward L = Ĵ(θ′) − Ĵ(θ).
    pub reward: f64,
    /// Ĵ(θ′), the level the step reached: kept so that a level meta reward can be fit
    /// from the same tuples as the gain L.
    pub j_next: f64,
    /// The zero-gradient guard held the step back (θ′ = θ).
    pub guarded: bool,
    /// Where it came from.
    pub provenance: Provenance,
}

impl MetaTuple {
    /// Checks that every value is finite and that x and x′ have the same dimension.
    pub fn validate(&self) -> Result<()> {
        if self.x.len() != self.x_next.len() || self.x.is_empty() {
            return Err(Error::Shape(format!(
                "meta state dimensions {} and {}",
                self.x.len(),
                self.x_next.len()
            )));
        }
        if !self.x.iter().chain(&self.x_next).all(|v| v.is_finite()) {
            return Err(Error::NonFinite { what: "meta state" });
        }
        if !self.h.is_finite() {
            return Err(Error::NonFinite { what: "step size" });
        }
        if !self.reward.is_finite() || !self.j_next.is_finite() {
            return Err(Error::NonFinite {
                what: "meta reward",
            });
        }
        Ok(())
    }
}

/// The tuples in the column form the regressors take.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// Meta states, one row per tuple.
    pub x: Matrix,
    /// Step sizes.
    pub h: Vec<f64>,
    /// Meta rewards.
    pub reward: Vec<f64>,
    /// Next meta states.
    pub x_next: Matrix,
    /// Ĵ(θ′) of each tuple; `None` for a tuples CSV, whose format does not carry it.
    pub j_next: Option<Vec<f64>>,
    /// Meta-episode of each tuple ([`Provenance::episode_key`]).
    pub episode: Vec<u64>,
    /// Sampler sequence number of each tuple (the row number for a CSV without one).
    pub seq: Vec<u64>,
}

impl Dataset {
    /// An empty dataset of meta-state dimension `dim`.
    pub fn new(dim: usize) -> Self {
        Dataset {
            x: Matrix::with_cols(dim),
            h: Vec::new(),
            reward: Vec::new(),
            x_next: Matrix::with_cols(dim),
            j_next: Some(Vec::new()),
            episode: Vec::new(),
            seq: Vec::new(),
        }
    }

    /// Builds a dataset from validated tuples of one dimension.
    pub fn from_tuples<'a>(tuples: impl IntoIterator<Item = &'a MetaTuple>) -> Result<Self> {
        let mut it = tuples.into_iter().peekable();
        let dim = it.peek().map_or(0, |t| t.x.len());
        let mut d = Dataset::new(dim);
        for t in it {
            d.push(t)?;
        }
        Ok(d)
    }

    /// A dataset from its columns (meta states row by row, step sizes, meta rewards, next
    /// meta states, meta-episode keys), as a tuples CSV or a binding holds them: the shapes
    /// must agree and every value be finite. Rows are numbered as their sequence.
    pub fn from_columns(
        x: Matrix,
        h: Vec<f64>,
        reward: Vec<f64>,
        x_next: Matrix,
        episode: Vec<u64>,
    ) -> Result<Self> {
        let n = x.rows();
        let lengths = [h.len(), reward.len(), x_next.rows(), episode.len()];
        if lengths.iter().any(|&l| l != n) || x.cols() != x_next.cols() {
            return Err(Error::Shape(format!(
                "x has {n} rows of {}; h, reward, x_next and episode have {lengths:?} rows, x_next {} columns",
                x.cols(),
                x_next.cols()
            )));
        }
        let finite = |v: &[f64]| v.iter().all(|a| a.is_finite());
        if !finite(x.row_block(0..n)) || !finite(x_next.row_block(0..n)) {
            return Err(Error::NonFinite { what: "meta state" });
        }
        if !finite(&h) {
            return Err(Error::NonFinite { what: "step size" });
        }
        if !finite(&reward) {
            return Err(Error::NonFinite {
                what: "meta reward",
            });
        }
        Ok(Dataset {
            x,
            h,
            reward,
            x_next,
            j_next: None,
            episode,
            seq: (0..n as u64).collect(),
        })
    }

    /// Appends one tuple after validating it.
    pub fn push(&mut self, t: &MetaTuple) -> Result<()> {
        t.validate()?;
        if t.x.len() != self.x.cols() {
            return Err(Error::Shape(format!(
                "tuple of dimension {} in a dataset of dimension {}",
                t.x.len(),
                self.x.cols()
            )));
        }
        self.x.push_row(&t.x);
        self.h.push(t.h);
        self.reward.push(t.reward);
        self.x_next.push_row(&t.x_next);
        if let Some(j) = &mut self.j_next {
            j.push(t.j_next);
        }
        self.episode.push(t.provenance.episode_key());
        self.seq.push(t.provenance.seq);
        Ok(())
    }

    /// The rows of `self`, then those of `other`: two runs' tuples as one dataset. Their
    /// meta states must have the same dimension. Episode keys are kept, so a meta-episode of
    /// one run and the same-numbered one of the other fall in the same half of FQI's split
    /// (the halves stay sets of whole meta-episodes, independent of each other).
    pub fn concat(&self, other: &Dataset) -> Result<Dataset> {
        if self.dim() != other.dim() {
            return Err(Error::Shape(format!(
                "datasets of dimension {} and {} do not concatenate",
                self.dim(),
                other.dim()
            )));
        }
        let mut out = self.clone();
        for r in 0..other.len() {
            out.x.push_row(other.x.row(r));
            out.x_next.push_row(other.x_next.row(r));
        }
        out.h.extend_from_slice(&other.h);
        out.reward.extend_from_slice(&other.reward);
        out.j_next = match (&self.j_next, &other.j_next) {
            (Some(a), Some(b)) => Some([a.as_slice(), b].concat()),
            _ => None,
        };
        out.episode.extend_from_slice(&other.episode);
        out.seq.extend_from_slice(&other.seq);
        Ok(out)
    }

    /// The rows sorted by (sampler, sequence number): the same tuples give the same dataset
    /// whatever order they arrived in, so a refit does not depend on arrival timing.
    pub fn canonical(&self) -> Dataset {
        let mut order: Vec<usize> = (0..self.len()).collect();
        // The episode key holds the sampler id in its high bits; seq grows within a sampler.
        order.sort_by_key(|&i| (self.episode[i] >> 40, self.seq[i]));
        self.rows(&order)
    }

    /// [`Dataset::canonical`], bounded to about `max` tuples (0: no bound): past the bound,
    /// each sampler keeps its newest whole meta-episodes, up to its share of `max` (its share
    /// of the dataset), and at least its newest one. The choice depends on the set of tuples
    /// alone, not on their arrival order; below the bound it is every tuple.
    pub fn canonical_bounded(&self, max: usize) -> Dataset {
        if max == 0 || self.len() <= max {
            return self.canonical();
        }
        let mut order: Vec<usize> = (0..self.len()).collect();
        order.sort_by_key(|&i| (self.episode[i] >> 40, self.seq[i]));
        let mut kept = Vec::with_capacity(max);
        for sampler in order.chunk_by(|&a, &b| self.episode[a] >> 40 == self.episode[b] >> 40) {
            let quota = (max as u128 * sampler.len() as u128 / self.len() as u128) as usize;
            // Newest first, whole meta-episodes (FQI splits its halves by meta-episode).
            let mut taken: Vec<usize> = Vec::new();
            let episodes: Vec<&[usize]> = sampler
                .chunk_by(|&a, &b| self.episode[a] == self.episode[b])
                .collect();
            for episode in episodes.into_iter().rev() {
                if !taken.is_empty() && taken.len() + episode.len() > quota {
                    break;
                }
                taken.extend_from_slice(episode);
            }
            taken.sort_unstable_by_key(|&i| self.seq[i]);
            kept.extend(taken);
        }
        self.rows(&kept)
    }

    /// The rows `order`, in that order.
    fn rows(&self, order: &[usize]) -> Dataset {
        let mut out = Dataset::new(self.dim());
        out.j_next = self
            .j_next
            .as_ref()
            .map(|_| Vec::with_capacity(order.len()));
        for &i in order {
            out.x.push_row(self.x.row(i));
            out.h.push(self.h[i]);
            out.reward.push(self.reward[i]);
            out.x_next.push_row(self.x_next.row(i));
            if let (Some(dst), Some(src)) = (&mut out.j_next, &self.j_next) {
                dst.push(src[i]);
            }
            out.episode.push(self.episode[i]);
            out.seq.push(self.seq[i]);
        }
        out
    }

    /// The same tuples with only the meta-state features `columns` (in both x and x′): the
    /// meta-state ablations fit on exactly the tuples of the full meta state.
    pub fn select_features(&self, columns: &[usize]) -> Result<Dataset> {
        if let Some(&c) = columns.iter().find(|&&c| c >= self.dim()) {
            return Err(Error::Shape(format!(
                "feature {c} of a meta state of dimension {}",
                self.dim()
            )));
        }
        let pick = |m: &Matrix| {
            let mut out = Matrix::with_cols(columns.len());
            for row in m.iter_rows() {
                let r: Vec<f64> = columns.iter().map(|&c| row[c]).collect();
                out.push_row(&r);
            }
            out
        };
        Ok(Dataset {
            x: pick(&self.x),
            x_next: pick(&self.x_next),
            ..self.clone()
        })
    }

    /// The same tuples with the level meta reward Ĵ(θ′) in place of the gain L: its
    /// discounted sum is an area under the learning curve, so it rewards speed directly.
    pub fn with_level_reward(&self) -> Result<Dataset> {
        let j = self.j_next.clone().ok_or_else(|| {
            Error::Shape("the level reward needs Ĵ(θ′), which a tuples CSV does not carry".into())
        })?;
        Ok(Dataset {
            reward: j,
            ..self.clone()
        })
    }

    /// Number of tuples.
    pub fn len(&self) -> usize {
        self.h.len()
    }

    /// Whether there are no tuples.
    pub fn is_empty(&self) -> bool {
        self.h.is_empty()
    }

    /// Meta-state dimension.
    pub fn dim(&self) -> usize {
        self.x.cols()
    }

    /// Writes the tuples CSV: header `episode,x0..,h,L,xn0..`, one tuple a row, numbers in
    /// shortest round-trip form (the format of the project's benchmark scripts).
    pub fn write_csv(&self, mut w: impl Write) -> std::io::Result<()> {
        writeln!(w, "{}", Self::csv_header(self.dim()).join(","))?;
        for i in 0..self.len() {
            write!(w, "{}", self.episode[i])?;
            for v in self.x.row(i) {
                write!(w, ",{v}")?;
            }
            write!(w, ",{},{}", self.h[i], self.reward[i])?;
            for v in self.x_next.row(i) {
                write!(w, ",{v}")?;
            }
            writeln!(w)?;
        }
        Ok(())
    }

    /// Reads a tuples CSV as [`Dataset::write_csv`] writes it.
    pub fn read_csv(path: &Path) -> Result<Self> {
        let (cols, m) = Matrix::read_csv(path)?;
        let d = cols
            .iter()
            .filter(|c| c.starts_with('x') && !c.starts_with("xn"))
            .count();
        let expected = Self::csv_header(d);
        if cols != expected {
            return Err(Error::Parse {
                path: path.to_path_buf(),
                line: 1,
                message: format!("header must be `{}`", expected.join(",")),
            });
        }
        Dataset::from_columns(
            m.select_cols(1..1 + d),
            m.col(1 + d),
            m.col(2 + d),
            m.select_cols(3 + d..3 + 2 * d),
            m.iter_rows().map(|r| r[0] as u64).collect(),
        )
    }

    /// The CSV columns for meta-state dimension `d`: `episode,x0..,h,L,xn0..`.
    fn csv_header(d: usize) -> Vec<String> {
        let mut header = vec!["episode".to_string()];
        header.extend((0..d).map(|i| format!("x{i}")));
        header.extend(["h".to_string(), "L".to_string()]);
        header.extend((0..d).map(|i| format!("xn{i}")));
        header
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` tuples of sampler `sampler`, meta-episodes of `len` steps, seq from 0.
    fn sampler_tuples(sampler: u32, n: u64, len: u64) -> Vec<MetaTuple> {
        (0..n)
            .map(|seq| MetaTuple {
                x: vec![seq as f64],
                h: 1.0,
                x_next: vec![seq as f64 + 1.0],
                reward: 0.5,
                j_next: -1.0,
                guarded: false,
                provenance: Provenance {
                    sampler_id: sampler,
                    meta_episode: seq / len,
                    step: (seq % len) as u32,
                    seq,
                    model_version: None,
                },
            })
            .collect()
    }

    #[test]
    fn a_bounded_refit_keeps_each_samplers_newest_whole_meta_episodes() {
        // Sampler 0 made 3000 tuples, sampler 1 made 1000, in meta-episodes of 10.
        let mut tuples = sampler_tuples(0, 3000, 10);
        tuples.extend(sampler_tuples(1, 1000, 10));
        tuples.reverse(); // arrival order does not matter
        let data = Dataset::from_tuples(&tuples).unwrap();
        assert_eq!(data.canonical_bounded(0), data.canonical());
        assert_eq!(data.canonical_bounded(4000), data.canonical());
        let b = data.canonical_bounded(1005);
        // Shares of the bound: 753 and 251 tuples, in whole meta-episodes: 750 and 250.
        assert_eq!(b.len(), 1000);
        let of = |s: u64| -> Vec<u64> {
            (0..b.len())
                .filter(|&i| b.episode[i] >> 40 == s)
                .map(|i| b.seq[i])
                .collect()
        };
        assert_eq!(
            of(0),
            (2250..3000).collect::<Vec<_>>(),
            "the newest, in order"
        );
        assert_eq!(of(1), (750..1000).collect::<Vec<_>>());
        // Its rows are the canonical dataset's rows, not copies of other ones.
        let all = data.canonical();
        let first = (0..all.len()).find(|&i| all.seq[i] == 2250 && all.episode[i] >> 40 == 0);
        assert_eq!(b.x.row(0), all.x.row(first.unwrap()));
        // A sampler whose share is less than a meta-episode still gives its newest one.
        let mut few = sampler_tuples(0, 100_000, 10);
        few.extend(sampler_tuples(1, 20, 10));
        let b = Dataset::from_tuples(&few).unwrap().canonical_bounded(1000);
        assert_eq!(
            (0..b.len()).filter(|&i| b.episode[i] >> 40 == 1).count(),
            10
        );
    }

    #[test]
    fn two_runs_concatenate_row_for_row_and_other_dimensions_are_refused() {
        let a = Dataset::from_tuples(&sampler_tuples(0, 30, 10)).unwrap();
        let b = Dataset::from_tuples(&sampler_tuples(1, 20, 10)[5..]).unwrap();
        let both = a.concat(&b).unwrap();
        assert_eq!(both.len(), 45);
        assert_eq!(both.rows(&(0..30).collect::<Vec<_>>()), a);
        assert_eq!(both.rows(&(30..45).collect::<Vec<_>>()), b);
        // A CSV's dataset carries no Ĵ(θ′): the concatenation does not either.
        let mut no_j = b.clone();
        no_j.j_next = None;
        assert_eq!(a.concat(&no_j).unwrap().j_next, None);
        let mut wide = sampler_tuples(2, 10, 10);
        wide.iter_mut().for_each(|t| {
            t.x.push(0.0);
            t.x_next.push(0.0);
        });
        let wide = Dataset::from_tuples(&wide).unwrap();
        let e = a.concat(&wide).unwrap_err().to_string();
        assert!(e.contains("dimension 1 and 2"), "{e}");
    }

    #[test]
    fn csv_round_trip_is_exact() {
        let tuples: Vec<MetaTuple> = (0..5u64)
            .map(|i| MetaTuple {
                x: vec![0.1 * i as f64, -1.0 / 3.0],
                h: 7.0 / (i + 1) as f64,
                x_next: vec![1e-17, std::f64::consts::PI],
                reward: -(i as f64).sqrt(),
                j_next: -1.0 - i as f64,
                guarded: false,
                provenance: Provenance {
                    sampler_id: 1,
                    meta_episode: i / 2,
                    step: (i % 2) as u32,
                    seq: i,
                    model_version: None,
                },
            })
            .collect();
        let data = Dataset::from_tuples(&tuples).unwrap();
        let path = std::env::temp_dir().join(format!("metastep-csv-{}.csv", std::process::id()));
        data.write_csv(std::fs::File::create(&path).unwrap())
            .unwrap();
        let back = Dataset::read_csv(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        // The CSV format of the benchmark scripts has no Ĵ(θ′) column.
        assert_eq!(
            back,
            Dataset {
                j_next: None,
                ..data.clone()
            }
        );
        assert!(back.with_level_reward().is_err());
        let level = data.with_level_reward().unwrap();
        assert_eq!(level.reward, vec![-1.0, -2.0, -3.0, -4.0, -5.0]);
        let theta_only = data.select_features(&[1]).unwrap();
        assert_eq!(theta_only.x.row(2), &[-1.0 / 3.0]);
        assert_eq!(theta_only.x_next.row(4), &[std::f64::consts::PI]);
        assert!(data.select_features(&[2]).is_err());
        // Arrival order does not matter after canonical ordering.
        let mut reversed = tuples.clone();
        reversed.reverse();
        assert_eq!(
            Dataset::from_tuples(&reversed).unwrap().canonical(),
            data.canonical()
        );
    }

    #[test]
    fn bad_csv_names_file_and_line() {
        let path = std::env::temp_dir().join(format!("metastep-badcsv-{}.csv", std::process::id()));
        std::fs::write(&path, "episode,x0,h,L,xn0\n0,1,2,3,4\n0,1,oops,3,4\n").unwrap();
        let err = Dataset::read_csv(&path).unwrap_err().to_string();
        std::fs::write(&path, "episode,x0,h,xn0\n").unwrap();
        let header_err = Dataset::read_csv(&path).unwrap_err().to_string();
        std::fs::remove_file(&path).unwrap();
        assert!(err.contains("line 3") && err.contains("oops"), "{err}");
        assert!(
            header_err.contains("line 1") && header_err.contains("episode,x0,h,L,xn0"),
            "{header_err}"
        );
    }

    #[test]
    fn non_finite_tuples_are_refused() {
        let mut t = MetaTuple {
            x: vec![1.0],
            h: 1.0,
            x_next: vec![1.0],
            reward: 0.0,
            j_next: 0.0,
            guarded: false,
            provenance: Provenance {
                sampler_id: 0,
                meta_episode: 0,
                step: 0,
                seq: 0,
                model_version: None,
            },
        };
        t.x_next[0] = f64::INFINITY;
        let mut d = Dataset::new(1);
        assert!(matches!(
            d.push(&t),
            Err(Error::NonFinite { what: "meta state" })
        ));
        assert!(d.is_empty());
    }
}
