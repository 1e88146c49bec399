//! Reading an experiment's raw CSVs (`evaluations.csv`, `importances.csv`, `optimum.csv`)
//! into what the statistics are computed from.

use super::stats::Estimate;
use super::Result;
use metastep_common::experiment::{
    EVALUATIONS_HEADER, EVALUATIONS_HEADER_V1, EVALUATIONS_HEADER_V2,
};
use metastep_common::Error;
use metastep_method::pipeline::Split;
use std::collections::BTreeMap;
use std::path::Path;

/// One meta-episode of one method: J(θ_t), h_t, what each step did, and extra trajectories.
#[derive(Debug, Clone, Default)]
pub(super) struct Episode {
    pub(super) j: Vec<f64>,
    pub(super) h: Vec<f64>,
    /// The exact KL of the step into θ_t, t = 1..T (empty in files from before it was kept).
    pub(super) kl: Vec<f64>,
    /// ‖θ_t − θ_{t−1}‖, t = 1..T (likewise).
    pub(super) step_norm: Vec<f64>,
    pub(super) extra: u64,
}

/// What a row of `evaluations.csv` says of the step into θ_t (t ≥ 1).
#[derive(Debug, Clone, Copy)]
pub(super) struct StepRow {
    pub(super) h: f64,
    pub(super) extra: u64,
    /// (KL, ‖Δθ‖), when the file records them.
    pub(super) effect: Option<(f64, f64)>,
}

/// `evaluations.csv` in memory.
pub(super) struct Evaluations {
    /// Methods in the order of first appearance.
    pub(super) methods: Vec<String>,
    pub(super) seeds: Vec<usize>,
    /// (method index, seed) → episodes by context.
    pub(super) episodes: BTreeMap<(usize, usize), BTreeMap<usize, Episode>>,
}

/// `evaluations.csv` in memory, by split.
pub(super) struct Splits {
    pub(super) validation: Evaluations,
    pub(super) test: Evaluations,
    pub(super) shift: Evaluations,
}

impl Evaluations {
    pub(super) fn new() -> Self {
        Evaluations {
            methods: Vec::new(),
            seeds: Vec::new(),
            episodes: BTreeMap::new(),
        }
    }

    /// Records J(θ_t) (and the step into it) of `method` on `context` of `seed`; false when
    /// t does not follow the context's last meta-step.
    pub(super) fn push(
        &mut self,
        method: &str,
        seed: usize,
        (context, t): (usize, usize),
        j: f64,
        step: Option<StepRow>,
    ) -> bool {
        let m = match self.methods.iter().position(|m| m == method) {
            Some(m) => m,
            None => {
                self.methods.push(method.to_string());
                self.methods.len() - 1
            }
        };
        if !self.seeds.contains(&seed) {
            self.seeds.push(seed);
        }
        let e = self
            .episodes
            .entry((m, seed))
            .or_default()
            .entry(context)
            .or_default();
        if t != e.j.len() {
            return false;
        }
        e.j.push(j);
        if let Some(step) = step {
            e.h.push(step.h);
            e.extra = step.extra;
            if let Some((kl, norm)) = step.effect {
                e.kl.push(kl);
                e.step_norm.push(norm);
            }
        }
        true
    }
}

/// Which of the three headers a file has: whether rows carry a split, and the effect.
fn layout(path: &Path, header: Option<&Vec<String>>) -> Result<(bool, bool)> {
    match header.map(|h| h.join(",")) {
        Some(h) if h == EVALUATIONS_HEADER => Ok((true, true)),
        Some(h) if h == EVALUATIONS_HEADER_V2 => Ok((true, false)),
        Some(h) if h == EVALUATIONS_HEADER_V1 => Ok((false, false)),
        _ => Err(Error::Parse {
            path: path.to_path_buf(),
            line: 1,
            message: format!("header must be `{}`", EVALUATIONS_HEADER),
        }
        .into()),
    }
}

/// Reads `evaluations.csv`; a file from before the validation split (no `split` column) is
/// all test rows, one from before steps kept their KL has no effects.
pub(super) fn read_evaluations(path: &Path) -> Result<Splits> {
    let mut records = csv_records(path)?.into_iter();
    let (with_split, with_effect) = layout(path, records.next().as_ref().map(|(_, h)| h))?;
    let width = 7 + usize::from(with_split) + 2 * usize::from(with_effect);
    let mut splits = Splits {
        validation: Evaluations::new(),
        test: Evaluations::new(),
        shift: Evaluations::new(),
    };
    for (line, record) in records {
        let bad = |m: &str| Error::Parse {
            path: path.to_path_buf(),
            line,
            message: m.to_string(),
        };
        let mut f: Vec<&str> = record.iter().map(String::as_str).collect();
        if f.len() != width {
            return Err(bad(&format!("expected {width} fields")).into());
        }
        let split = if with_split {
            f.remove(1)
                .parse::<Split>()
                .map_err(|_| bad("split is not validation, test or shift"))?
        } else {
            Split::Test
        };
        let int = |s: &str| s.parse::<usize>().map_err(|_| bad("not a count"));
        let num = |s: &str, what: &str| s.parse::<f64>().map_err(|_| bad(what));
        let (seed, context, t) = (int(f[0])?, int(f[2])?, int(f[3])?);
        let j = num(f[4], "J is not a number")?;
        let step = match t {
            0 => None,
            _ => Some(StepRow {
                h: num(f[5], "h is not a number")?,
                extra: f[6].parse().map_err(|_| bad("not a count"))?,
                effect: match with_effect {
                    true => Some((
                        num(f[7], "kl is not a number")?,
                        num(f[8], "step_norm is not a number")?,
                    )),
                    false => None,
                },
            }),
        };
        let ev = match split {
            Split::Validation => &mut splits.validation,
            Split::Test => &mut splits.test,
            Split::Shift => &mut splits.shift,
        };
        if !ev.push(f[1], seed, (context, t), j, step) {
            return Err(bad("meta-steps of a context must follow each other from 0").into());
        }
    }
    for ev in [&mut splits.validation, &mut splits.test, &mut splits.shift] {
        ev.seeds.sort_unstable();
    }
    Ok(splits)
}

/// Every record of a CSV file (the header first) with its line number; an error names the
/// file and the line.
pub(super) fn csv_records(path: &Path) -> Result<Vec<(usize, Vec<String>)>> {
    let file = std::fs::File::open(path).map_err(Error::io(path))?;
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .from_reader(file);
    let mut out = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| Error::Parse {
            path: path.to_path_buf(),
            line: e.position().map_or(0, |p| p.line() as usize),
            message: e.to_string(),
        })?;
        let line = record.position().map_or(0, |p| p.line() as usize);
        out.push((line, record.iter().map(String::from).collect()));
    }
    Ok(out)
}

/// J of the best linear policy found on each test context (`optimum.csv`), if the
/// experiment searched for it.
pub(super) fn read_optimum(path: &Path) -> Result<BTreeMap<usize, f64>> {
    if !path.exists() {
        return Ok(BTreeMap::new());
    }
    let mut out = BTreeMap::new();
    for (line, f) in csv_records(path)?.into_iter().skip(1) {
        let parsed = (f.len() >= 2)
            .then(|| Some((f[0].parse::<usize>().ok()?, f[1].parse::<f64>().ok()?)))
            .flatten();
        let Some((context, j)) = parsed else {
            return Err(Error::Parse {
                path: path.to_path_buf(),
                line,
                message: "expected context,j,theta…".into(),
            }
            .into());
        };
        out.insert(context, j);
    }
    Ok(out)
}

/// Mean importance of each (model, feature) over seeds, in first-appearance order.
pub(super) fn read_importances(path: &Path) -> Result<Vec<(String, String, Estimate)>> {
    let mut order: Vec<(String, String)> = Vec::new();
    let mut values: BTreeMap<(String, String), Vec<f64>> = BTreeMap::new();
    for (line, f) in csv_records(path)?.into_iter().skip(1) {
        let v = match (f.len(), f.last().map(|v| v.parse::<f64>())) {
            (4, Some(Ok(v))) => v,
            _ => {
                return Err(Error::Parse {
                    path: path.to_path_buf(),
                    line,
                    message: "expected seed,model,feature,importance".into(),
                }
                .into())
            }
        };
        let key = (f[1].to_string(), f[2].to_string());
        if !values.contains_key(&key) {
            order.push(key.clone());
        }
        values.entry(key).or_default().push(v);
    }
    Ok(order
        .into_iter()
        .map(|key| {
            let e = Estimate::of(&values[&key]);
            (key.0, key.1, e)
        })
        .collect())
}
