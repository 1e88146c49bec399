//! Extremely randomized trees for regression (Geurts, Ernst and Wehenkel 2006), built as
//! scikit-learn's `ExtraTreesRegressor` builds them: no bootstrap; at each node each of
//! `max_features` non-constant features draws one threshold uniformly in the node's
//! `[min, max)`; the candidate with the largest variance reduction wins; a node with fewer
//! than `min_samples_split` rows, or zero variance, is a leaf holding the mean.
//!
//! Trees fit in parallel, each from its own random stream, and predictions sum the trees in
//! index order: a seed gives the same model and the same bits whatever the thread count.

mod passes;

use crate::block::{self, Columns, Mask, Step};
use crate::matrix::Matrix;
use crate::rng::{self, Rng};
use crate::{Error, Result};
use passes::NodeStats;
use rand::Rng as _;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Features whose range in a node is at most this are constant there (scikit-learn's
/// `FEATURE_THRESHOLD`).
const FEATURE_THRESHOLD: f64 = 1e-7;
/// Marks a leaf in [`Node::feature`].
pub(crate) const LEAF: u32 = u32::MAX;

/// The smallest node that may be split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum MinSamplesSplit {
    /// An absolute number of rows (≥ 2).
    Count(usize),
    /// A fraction of the training rows in (0, 1]: `ceil(f · n)`, at least 2.
    Fraction(f64),
}

impl MinSamplesSplit {
    /// The row count for `n` training rows.
    pub fn resolve(self, n: usize) -> usize {
        match self {
            MinSamplesSplit::Count(c) => c.max(2),
            MinSamplesSplit::Fraction(f) => ((f * n as f64).ceil() as usize).max(2),
        }
    }
}

/// Hyper-parameters of an ensemble.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtraTreesParams {
    /// Number of trees.
    pub n_trees: usize,
    /// Smallest node that may be split.
    pub min_samples_split: MinSamplesSplit,
    /// Features drawn at each node; `None` means all (scikit-learn's default for regression).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_features: Option<usize>,
}

impl ExtraTreesParams {
    /// Checks the ranges; `prefix` is the config path for error messages.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        if self.n_trees == 0 {
            return Err(Error::config(
                format!("{prefix}.n_trees"),
                "must be >= 1, got 0",
            ));
        }
        match self.min_samples_split {
            MinSamplesSplit::Count(c) if c < 2 => {
                return Err(Error::config(
                    format!("{prefix}.min_samples_split"),
                    format!("a count must be >= 2, got {c}"),
                ))
            }
            MinSamplesSplit::Fraction(f) if !(f > 0.0 && f <= 1.0) => {
                return Err(Error::config(
                    format!("{prefix}.min_samples_split"),
                    format!("a fraction must be in (0, 1], got {f}"),
                ))
            }
            _ => {}
        }
        if self.max_features == Some(0) {
            return Err(Error::config(
                format!("{prefix}.max_features"),
                "must be >= 1, got 0",
            ));
        }
        Ok(())
    }
}

/// A node of a tree, in pre-order: a split's left child is the next node.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Node {
    /// The split feature, or `u32::MAX` for a leaf.
    pub(crate) feature: u32,
    /// Index of the right child (unused in a leaf).
    pub(crate) right: u32,
    /// The threshold (`x[feature] <= threshold` goes left), or the leaf's value.
    pub(crate) value: f64,
}

impl Node {
    /// A leaf holding `value`.
    fn leaf(value: f64) -> Self {
        Node {
            feature: LEAF,
            right: 0,
            value,
        }
    }

    /// A split on `feature` at `threshold`, its right child not yet known.
    fn split(feature: usize, threshold: f64) -> Self {
        Node {
            feature: feature as u32,
            right: 0,
            value: threshold,
        }
    }
}

/// One regression tree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tree {
    nodes: Vec<Node>,
    /// Unnormalized impurity decrease per feature (Σ over splits of n·Δvariance).
    importances: Vec<f64>,
}

impl Tree {
    /// The tree's prediction for `row`.
    #[inline]
    pub fn predict(&self, row: &[f64]) -> f64 {
        let nodes = &self.nodes[..];
        let mut i = 0usize;
        loop {
            let n = nodes[i];
            if n.feature == LEAF {
                return n.value;
            }
            i = if row[n.feature as usize] <= n.value {
                i + 1
            } else {
                n.right as usize
            };
        }
    }

    /// Adds to `sums[state]` the leaf value that each state of `columns` reaches.
    fn walk_block(&self, columns: &Columns, pending: &mut Vec<(u32, Mask)>, sums: &mut [f64]) {
        let nodes = &self.nodes[..];
        let step = |i: usize| {
            let n = nodes[i];
            if n.feature == LEAF {
                Step::Leaf
            } else {
                Step::Split {
                    feature: n.feature,
                    threshold: n.value,
                    right: n.right,
                }
            }
        };
        block::walk(columns, pending, 0, step, |i, m| {
            block::for_each_state(m, |state| sums[state] += nodes[i].value)
        });
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Whether the tree is a single leaf.
    pub fn is_empty(&self) -> bool {
        self.nodes.len() <= 1
    }

    /// The nodes in pre-order.
    pub(crate) fn nodes(&self) -> &[Node] {
        &self.nodes
    }
}

/// An ensemble of extremely randomized regression trees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExtraTrees {
    trees: Vec<Tree>,
    n_features: usize,
}

/// Per-feature scratch space reused across the nodes of one tree.
struct Scratch {
    /// Feature indices, permuted by the draws.
    features: Vec<usize>,
    /// The features drawn and evaluated at this node, in draw order.
    drawn: Vec<usize>,
    /// The drawn threshold per feature; −∞ (nothing goes left) for features not drawn.
    threshold: Vec<f64>,
    /// Σ y and the count of the rows going left, per feature.
    sum_left: Vec<f64>,
    n_left: Vec<f64>,
}

impl Scratch {
    fn new(d: usize) -> Self {
        Scratch {
            features: (0..d).collect(),
            drawn: Vec::with_capacity(d),
            threshold: vec![0.0; d],
            sum_left: vec![0.0; d],
            n_left: vec![0.0; d],
        }
    }
}

impl ExtraTrees {
    /// Fits `params.n_trees` trees on rows `x` and targets `y`, seeded by `seed`.
    pub fn fit(x: &Matrix, y: &[f64], params: &ExtraTreesParams, seed: u64) -> Result<Self> {
        params.validate("trees")?;
        if x.rows() != y.len() {
            return Err(Error::Shape(format!(
                "{} rows but {} targets",
                x.rows(),
                y.len()
            )));
        }
        if x.rows() == 0 {
            return Err(Error::Shape("no training rows".into()));
        }
        if let Some(i) = y.iter().position(|v| !v.is_finite()) {
            return Err(Error::Shape(format!("target {i} is not finite: {}", y[i])));
        }
        let min_split = params.min_samples_split.resolve(x.rows());
        let max_features = params.max_features.unwrap_or(x.cols()).min(x.cols());
        let training = TrainingRows::of(x, y, min_split);
        let trees = (0..params.n_trees)
            .into_par_iter()
            .map(|t| {
                let mut rng = rng::derive(seed, &[rng::purpose::TREES, t as u64]);
                build_tree(&training, min_split, max_features, &mut rng)
            })
            .collect();
        Ok(ExtraTrees {
            trees,
            n_features: x.cols(),
        })
    }

    /// Number of input features.
    pub fn n_features(&self) -> usize {
        self.n_features
    }

    /// The trees, in order.
    pub fn trees(&self) -> &[Tree] {
        &self.trees
    }

    /// The mean of the trees' predictions for `row`, summed in tree order.
    #[inline]
    pub fn predict(&self, row: &[f64]) -> f64 {
        let mut s = 0.0;
        for t in &self.trees {
            s += t.predict(row);
        }
        s / self.trees.len() as f64
    }

    /// [`ExtraTrees::predict`] for every row of `x`, with the same results: blocks of rows in
    /// parallel, each tree walked by a whole block before the next ([`crate::block`]), each
    /// row's sum in tree order.
    pub fn predict_many(&self, x: &Matrix) -> Vec<f64> {
        let scratch = || (Columns::default(), Vec::new());
        block::par_blocks(x, scratch, |(columns, pending), rows, states| {
            columns.fill(rows, states);
            let mut sums = vec![0.0; states];
            for t in &self.trees {
                t.walk_block(columns, pending, &mut sums);
            }
            let n = self.trees.len() as f64;
            sums.iter().map(|s| s / n).collect()
        })
    }

    /// Checks the structure of a model that came from outside (a file, a message): at least
    /// one tree, every split's feature in range, each tree a tree in pre-order (a split's
    /// left subtree follows it and its right child follows that, every node in exactly one
    /// place), finite thresholds and values. Walking a model that passes cannot panic or
    /// loop, and visits no node twice: a forged graph that shares subtrees could otherwise
    /// make a walk over all its paths take exponential time.
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.trees.is_empty() {
            return Err("ensemble without trees".into());
        }
        for (k, t) in self.trees.iter().enumerate() {
            let len = t.nodes.len();
            if len == 0 {
                return Err(format!("tree {k} has no nodes"));
            }
            if t.importances.len() != self.n_features {
                return Err(format!(
                    "tree {k}: {} importances for {} features",
                    t.importances.len(),
                    self.n_features
                ));
            }
            for (i, n) in t.nodes.iter().enumerate() {
                if !n.value.is_finite() {
                    return Err(format!("tree {k} node {i}: non-finite value"));
                }
                if n.feature == LEAF {
                    continue;
                }
                let right = n.right as usize;
                if n.feature as usize >= self.n_features
                    || i + 1 >= len
                    || right <= i + 1
                    || right >= len
                {
                    return Err(format!("tree {k} node {i}: malformed split"));
                }
            }
            // One past the last node of each subtree, from the leaves up: children come after
            // their parent, so they are known when the parent is reached.
            let mut end = vec![0usize; len];
            for (i, n) in t.nodes.iter().enumerate().rev() {
                end[i] = if n.feature == LEAF {
                    i + 1
                } else if end[i + 1] == n.right as usize {
                    end[n.right as usize]
                } else {
                    return Err(format!("tree {k} node {i}: not a tree in pre-order"));
                };
            }
            if end[0] != len {
                return Err(format!("tree {k}: nodes outside the tree"));
            }
        }
        Ok(())
    }

    /// Impurity-based feature importances, normalized as scikit-learn does: each tree's
    /// importances sum to 1 (single-leaf trees are left out), the mean over trees is taken,
    /// and normalized again.
    pub fn feature_importances(&self) -> Vec<f64> {
        let mut mean = vec![0.0; self.n_features];
        let mut counted = 0usize;
        for t in self.trees.iter().filter(|t| !t.is_empty()) {
            let total: f64 = t.importances.iter().sum();
            if total > 0.0 {
                for (m, v) in mean.iter_mut().zip(&t.importances) {
                    *m += v / total;
                }
            }
            counted += 1;
        }
        if counted == 0 {
            return mean;
        }
        let total: f64 = mean.iter().sum();
        if total > 0.0 {
            mean.iter_mut().for_each(|m| *m /= total);
        }
        mean
    }
}

/// The training rows as every tree of a fit starts from them: one row-major buffer, each
/// row's features followed by its target, and the root's statistics, which are the same
/// for every tree (the same rows in the same order), so they are measured once a fit.
struct TrainingRows {
    values: Vec<f64>,
    n: usize,
    d: usize,
    root: NodeStats,
}

impl TrainingRows {
    fn of(x: &Matrix, y: &[f64], min_split: usize) -> Self {
        let (n, d) = (y.len(), x.cols());
        let mut values: Vec<f64> = Vec::with_capacity(n * (d + 1));
        for (row, &target) in x.iter_rows().zip(y) {
            values.extend_from_slice(row);
            values.push(target);
        }
        let mut root = NodeStats::new(d);
        passes::measure(&values, d, &mut root, n >= min_split);
        TrainingRows { values, n, d, root }
    }
}

/// A pending node of the depth-first build: rows `start..end` of the build buffer, and the
/// parent whose `right` must point at it (`None` for the root and for left children, which
/// follow their parent).
struct Pending {
    start: usize,
    end: usize,
    patch_parent: Option<usize>,
}

/// Builds one tree depth-first. The rows live in one row-major buffer, each row's features
/// followed by its target (the tree's own copy of the fit's), and a split moves whole rows
/// so that every node's rows are one contiguous slice: the node's passes ([`passes`])
/// stream memory instead of gathering each feature from its column by row index. The rows
/// are swapped exactly as an index partition would swap them, so sums run over the rows in
/// the same order either way.
fn build_tree(
    training: &TrainingRows,
    min_split: usize,
    max_features: usize,
    rng: &mut Rng,
) -> Tree {
    let (n, d) = (training.n, training.d);
    let w = d + 1;
    let mut data = training.values.clone();
    let mut nodes: Vec<Node> = Vec::with_capacity(2 * n / min_split.max(1) + 1);
    let mut importances = vec![0.0; d];
    let mut scratch = Scratch::new(d);
    let mut stats = NodeStats::new(d);
    let mut stack = vec![Pending {
        start: 0,
        end: n,
        patch_parent: None,
    }];
    while let Some(p) = stack.pop() {
        let index = nodes.len();
        if let Some(parent) = p.patch_parent {
            nodes[parent].right = index as u32;
        }
        let rows = &mut data[p.start * w..p.end * w];
        let count = p.end - p.start;
        let splittable = count >= min_split;
        if index == 0 {
            stats.clone_from(&training.root);
        } else {
            passes::measure(rows, d, &mut stats, splittable);
        }
        let (sum, sum_sq) = (stats.sum, stats.sum_sq);
        let mean = sum / count as f64;
        let variance = sum_sq / count as f64 - mean * mean;
        let split = if splittable && variance > f64::EPSILON {
            find_split(rows, d, &stats, max_features, &mut scratch, rng)
        } else {
            None
        };
        let Some((feature, threshold, proxy)) = split else {
            nodes.push(Node::leaf(mean));
            continue;
        };
        // n·Var(node) − n_l·Var(left) − n_r·Var(right) = Σ_l²/n_l + Σ_r²/n_r − Σ²/n.
        importances[feature] += (proxy - sum * sum / count as f64).max(0.0);
        let left = passes::partition(rows, w, feature, threshold);
        nodes.push(Node::split(feature, threshold));
        let mid = p.start + left;
        stack.push(Pending {
            start: mid,
            end: p.end,
            patch_parent: Some(index),
        });
        stack.push(Pending {
            start: p.start,
            end: mid,
            patch_parent: None,
        });
    }
    Tree { nodes, importances }
}

/// Draws up to `max_features` non-constant features in random order, one uniform threshold
/// each, and returns the best `(feature, threshold, Σ_l²/n_l + Σ_r²/n_r)`; ties go to the
/// feature drawn first. `rows` is row-major, `d` features then the target per row; `node`
/// holds their target sum and the features' ranges over them.
///
/// One pass over the rows serves every feature at once: with the thresholds drawn, their
/// left sums.
fn find_split(
    rows: &[f64],
    d: usize,
    node: &NodeStats,
    max_features: usize,
    s: &mut Scratch,
    rng: &mut Rng,
) -> Option<(usize, f64, f64)> {
    if !draw_thresholds(&node.lo, &node.hi, max_features, s, rng) {
        return None;
    }
    passes::left_sums(rows, d, &s.threshold, &mut s.sum_left, &mut s.n_left);
    best_split(s, (rows.len() / (d + 1)) as f64, node.sum)
}

/// Sets `s.threshold` and `s.drawn` for a node whose features range over `lo..hi`: a partial
/// Fisher–Yates over `s.features` (which carries its order from node to node), skipping
/// the features constant in the node, and a uniform threshold in `[lo, hi)` for each drawn.
/// False if every feature is constant.
fn draw_thresholds(
    lo: &[f64],
    hi: &[f64],
    max_features: usize,
    s: &mut Scratch,
    rng: &mut Rng,
) -> bool {
    let d = lo.len();
    s.threshold.fill(f64::NEG_INFINITY);
    s.drawn.clear();
    for k in 0..d {
        if s.drawn.len() == max_features {
            break;
        }
        let j = rng.random_range(k..d);
        s.features.swap(k, j);
        let f = s.features[k];
        let (lo, hi) = (lo[f], hi[f]);
        if hi <= lo + FEATURE_THRESHOLD {
            continue; // constant in this node: does not count against max_features
        }
        let mut t = lo + (hi - lo) * rng.random::<f64>();
        if t >= hi {
            t = lo;
        }
        s.threshold[f] = t;
        s.drawn.push(f);
    }
    !s.drawn.is_empty()
}

/// The drawn feature whose threshold splits the node's `count` rows (target sum `sum`) best,
/// by `s.sum_left` and `s.n_left`: `(feature, threshold, Σ_l²/n_l + Σ_r²/n_r)`.
fn best_split(s: &Scratch, count: f64, sum: f64) -> Option<(usize, f64, f64)> {
    let mut best: Option<(usize, f64, f64)> = None;
    for &f in &s.drawn {
        let (sl, nl) = (s.sum_left[f], s.n_left[f]);
        let nr = count - nl;
        if nl == 0.0 || nr == 0.0 {
            continue;
        }
        let sr = sum - sl;
        let proxy = sl * sl / nl + sr * sr / nr;
        if best.is_none_or(|(_, _, b)| proxy > b) {
            best = Some((f, s.threshold[f], proxy));
        }
    }
    best
}

#[cfg(test)]
pub(crate) mod tests;
