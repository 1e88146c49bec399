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
pub(crate) mod tests {
    use super::*;
    use crate::rng::derive;

    fn params(n_trees: usize, split: MinSamplesSplit) -> ExtraTreesParams {
        ExtraTreesParams {
            n_trees,
            min_samples_split: split,
            max_features: None,
        }
    }

    /// Friedman #1 data (scikit-learn's `make_friedman1`); with d < 5 features indices wrap.
    pub(crate) fn friedman(n: usize, d: usize, noise: f64, rng: &mut Rng) -> (Matrix, Vec<f64>) {
        use rand_distr::{Distribution, StandardNormal};
        let mut x = Matrix::with_cols(d);
        let mut y = Vec::with_capacity(n);
        for _ in 0..n {
            let r: Vec<f64> = (0..d).map(|_| rng.random::<f64>()).collect();
            let z: f64 = StandardNormal.sample(rng);
            let pi = std::f64::consts::PI;
            y.push(
                10.0 * (pi * r[0] * r[1 % d]).sin()
                    + 20.0 * (r[2 % d] - 0.5).powi(2)
                    + 10.0 * r[3 % d]
                    + 5.0 * r[4 % d]
                    + noise * z,
            );
            x.push_row(&r);
        }
        (x, y)
    }

    fn r2(pred: &[f64], y: &[f64]) -> f64 {
        let mean = y.iter().sum::<f64>() / y.len() as f64;
        let ss_res: f64 = pred.iter().zip(y).map(|(p, t)| (p - t).powi(2)).sum();
        let ss_tot: f64 = y.iter().map(|t| (t - mean).powi(2)).sum();
        1.0 - ss_res / ss_tot
    }

    /// The builder in its plain form, as the definition reads: a node is a list of row
    /// indices, its sums and ranges one loop over them in order, each drawn feature's left
    /// sums a loop of their own, an index partition, the left child grown before the right.
    fn reference_tree(x: &Matrix, y: &[f64], min_split: usize, rng: &mut Rng) -> Tree {
        #[allow(clippy::too_many_arguments)]
        fn grow(
            x: &Matrix,
            y: &[f64],
            node: &mut [usize],
            min_split: usize,
            s: &mut Scratch,
            nodes: &mut Vec<Node>,
            importances: &mut [f64],
            rng: &mut Rng,
        ) {
            let (n, d) = (node.len(), x.cols());
            let (mut sum, mut sum_sq) = (0.0, 0.0);
            let (mut lo, mut hi) = (vec![f64::INFINITY; d], vec![f64::NEG_INFINITY; d]);
            for &i in node.iter() {
                sum += y[i];
                sum_sq += y[i] * y[i];
                for f in 0..d {
                    let v = x.row(i)[f];
                    lo[f] = if v < lo[f] { v } else { lo[f] };
                    hi[f] = if v > hi[f] { v } else { hi[f] };
                }
            }
            let mean = sum / n as f64;
            let variance = sum_sq / n as f64 - mean * mean;
            let mut split = None;
            if n >= min_split && variance > f64::EPSILON && draw_thresholds(&lo, &hi, d, s, rng) {
                for &f in &s.drawn {
                    let (mut sl, mut nl) = (0.0, 0.0);
                    for &i in node.iter() {
                        if x.row(i)[f] <= s.threshold[f] {
                            sl += y[i];
                            nl += 1.0;
                        }
                    }
                    (s.sum_left[f], s.n_left[f]) = (sl, nl);
                }
                split = best_split(s, n as f64, sum);
            }
            let Some((feature, threshold, proxy)) = split else {
                nodes.push(Node::leaf(mean));
                return;
            };
            importances[feature] += (proxy - sum * sum / n as f64).max(0.0);
            let mut left = 0;
            for k in 0..n {
                if x.row(node[k])[feature] <= threshold {
                    node.swap(left, k);
                    left += 1;
                }
            }
            let index = nodes.len();
            nodes.push(Node::split(feature, threshold));
            let (l, r) = node.split_at_mut(left);
            grow(x, y, l, min_split, s, nodes, importances, rng);
            nodes[index].right = nodes.len() as u32;
            grow(x, y, r, min_split, s, nodes, importances, rng);
        }
        let (mut nodes, mut importances) = (Vec::new(), vec![0.0; x.cols()]);
        let mut node: Vec<usize> = (0..y.len()).collect();
        let mut s = Scratch::new(x.cols());
        grow(
            x,
            y,
            &mut node,
            min_split,
            &mut s,
            &mut nodes,
            &mut importances,
            rng,
        );
        Tree { nodes, importances }
    }

    #[test]
    fn the_builder_grows_the_plain_forms_trees_bit_for_bit() {
        // Widths through every group size of the passes, repeated values (ties on the
        // thresholds), a constant feature, and leaves both by size and by zero variance.
        for (n, d, split) in [(300, 1, 2), (500, 5, 2), (700, 26, 7), (400, 13, 40)] {
            let mut rng = derive(d as u64, &[]);
            let (mut x, mut y) = friedman(n, d, 0.5, &mut rng);
            let mut rounded = Matrix::with_cols(d);
            for (i, row) in x.iter_rows().enumerate() {
                let mut r = row.to_vec();
                r[0] = (r[0] * 8.0).floor() / 8.0;
                if d > 2 {
                    r[d - 1] = 0.25;
                }
                rounded.push_row(&r);
                if i % 50 == 0 {
                    y[i] = 3.0;
                }
            }
            x = rounded;
            let p = params(3, MinSamplesSplit::Count(split));
            let fast = ExtraTrees::fit(&x, &y, &p, 9).unwrap();
            for (t, tree) in fast.trees().iter().enumerate() {
                let mut rng = rng::derive(9, &[rng::purpose::TREES, t as u64]);
                let plain = reference_tree(&x, &y, split, &mut rng);
                assert!(plain.len() > 10, "a tree with splits");
                let bits = |t: &Tree| -> Vec<(u32, u32, u64)> {
                    t.nodes
                        .iter()
                        .map(|n| (n.feature, n.right, n.value.to_bits()))
                        .collect()
                };
                assert_eq!(bits(tree), bits(&plain), "n {n}, d {d}, tree {t}");
                let imp =
                    |t: &Tree| -> Vec<u64> { t.importances.iter().map(|v| v.to_bits()).collect() };
                assert_eq!(imp(tree), imp(&plain), "n {n}, d {d}, tree {t}");
            }
        }
    }

    #[test]
    fn same_seed_same_model_whatever_the_thread_count() {
        let (x, y) = friedman(500, 6, 1.0, &mut derive(1, &[]));
        let p = params(20, MinSamplesSplit::Count(2));
        let a = ExtraTrees::fit(&x, &y, &p, 42).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let b = pool.install(|| ExtraTrees::fit(&x, &y, &p, 42).unwrap());
        assert_eq!(a, b);
        let c = ExtraTrees::fit(&x, &y, &p, 43).unwrap();
        assert_ne!(a, c);
        let pa = a.predict_many(&x);
        let pb = pool.install(|| b.predict_many(&x));
        assert!(pa.iter().zip(&pb).all(|(u, v)| u.to_bits() == v.to_bits()));
    }

    #[test]
    fn fits_a_constant_exactly() {
        let (x, _) = friedman(200, 3, 0.0, &mut derive(2, &[]));
        let y = vec![3.25; 200];
        let m = ExtraTrees::fit(&x, &y, &params(5, MinSamplesSplit::Count(2)), 0).unwrap();
        assert!(
            m.trees().iter().all(|t| t.len() == 1),
            "a constant needs no split"
        );
        assert!(x.iter_rows().all(|r| m.predict(r) == 3.25));
        assert_eq!(m.predict(&[100.0, -100.0, 0.5]), 3.25);
    }

    #[test]
    fn fits_a_step_exactly() {
        let mut rng = derive(3, &[]);
        let mut x = Matrix::with_cols(2);
        let mut y = Vec::new();
        for _ in 0..300 {
            let r = [rng.random::<f64>(), rng.random::<f64>()];
            y.push(if r[0] > 0.4 { 5.0 } else { -1.0 });
            x.push_row(&r);
        }
        let m = ExtraTrees::fit(&x, &y, &params(10, MinSamplesSplit::Count(2)), 0).unwrap();
        // Fully grown trees end in pure leaves: the training rows are reproduced exactly.
        assert!(x.iter_rows().zip(&y).all(|(r, &t)| m.predict(r) == t));
        // Far from the step every tree agrees.
        assert_eq!(m.predict(&[0.05, 0.5]), -1.0);
        assert_eq!(m.predict(&[0.95, 0.5]), 5.0);
    }

    #[test]
    fn ranks_informative_features_first_and_importances_sum_to_one() {
        // Friedman: x0..x4 matter, x5..x9 are noise features.
        let (x, y) = friedman(2000, 10, 0.5, &mut derive(4, &[]));
        let m = ExtraTrees::fit(&x, &y, &params(50, MinSamplesSplit::Fraction(0.01)), 0).unwrap();
        let imp = m.feature_importances();
        assert!((imp.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let min_informative = imp[..5].iter().cloned().fold(f64::INFINITY, f64::min);
        let max_noise = imp[5..].iter().cloned().fold(0.0, f64::max);
        assert!(min_informative > max_noise, "{imp:?}");
        // x3 (weight 10, linear) matters more than x4 (weight 5, linear).
        assert!(imp[3] > imp[4], "{imp:?}");
    }

    #[test]
    fn held_out_r2_on_friedman_is_high() {
        // With noise σ = 1 the best possible R² is Var(f)/(Var(f) + 1) ≈ 0.96 (Var(f) ≈ 23.8).
        // scikit-learn 1.x's ExtraTreesRegressor (100 trees, min split 0.01) scores 0.860–0.862
        // on 5 000 rows of this set (3 seeds); we require 0.85, about 0.01 below it. A broken
        // split rule or leaf value falls far below (a mean predictor scores 0).
        let mut rng = derive(5, &[]);
        let (xtr, ytr) = friedman(5000, 10, 1.0, &mut rng);
        let (xte, yte) = friedman(2000, 10, 1.0, &mut rng);
        let m =
            ExtraTrees::fit(&xtr, &ytr, &params(100, MinSamplesSplit::Fraction(0.01)), 0).unwrap();
        let score = r2(&m.predict_many(&xte), &yte);
        assert!(score > 0.85, "held-out R² {score}");
    }

    #[test]
    fn predictions_of_many_rows_are_each_rows_own_bit_for_bit() {
        // Fully grown trees, more rows than a block and a last block that is not full, NaN
        // and values on the thresholds themselves, which `<=` sends left.
        let (x, y) = friedman(800, 4, 0.5, &mut derive(11, &[]));
        let m = ExtraTrees::fit(&x, &y, &params(7, MinSamplesSplit::Count(2)), 3).unwrap();
        let (mut rows, _) = friedman(2 * crate::block::BLOCK + 45, 4, 0.5, &mut derive(12, &[]));
        let split = m.trees()[0].nodes()[0];
        let mut on_threshold = vec![0.5; 4];
        on_threshold[split.feature as usize] = split.value;
        rows.push_row(&on_threshold);
        rows.push_row(&[f64::NAN, 0.5, f64::NAN, 0.5]);
        let many = m.predict_many(&rows);
        assert_eq!(many.len(), rows.rows());
        for (i, got) in many.iter().enumerate() {
            assert_eq!(got.to_bits(), m.predict(rows.row(i)).to_bits(), "row {i}");
        }
    }

    #[test]
    fn min_samples_split_bounds_leaf_parents() {
        let (x, y) = friedman(1000, 4, 1.0, &mut derive(6, &[]));
        let big = ExtraTrees::fit(&x, &y, &params(5, MinSamplesSplit::Fraction(0.2)), 0).unwrap();
        let small = ExtraTrees::fit(&x, &y, &params(5, MinSamplesSplit::Count(2)), 0).unwrap();
        let nodes = |m: &ExtraTrees| m.trees().iter().map(|t| t.len()).sum::<usize>();
        // A node of < 200 rows is never split: at most 2·1000/200 leaves per tree, roughly.
        assert!(nodes(&big) < 5 * 30, "{}", nodes(&big));
        assert!(nodes(&small) > 10 * nodes(&big));
        assert_eq!(MinSamplesSplit::Fraction(0.01).resolve(20_000), 200);
        assert_eq!(MinSamplesSplit::Fraction(0.01).resolve(50), 2);
    }

    #[test]
    fn check_accepts_fitted_trees_and_refuses_graphs_that_are_not_trees() {
        let (x, y) = friedman(300, 3, 1.0, &mut derive(7, &[]));
        let fitted = ExtraTrees::fit(&x, &y, &params(4, MinSamplesSplit::Count(2)), 0).unwrap();
        assert_eq!(fitted.check(), Ok(()));
        let split = |right| Node {
            right,
            ..Node::split(0, 0.5)
        };
        let leaf = Node::leaf(1.0);
        let one = |nodes: Vec<Node>| ExtraTrees {
            trees: vec![Tree {
                nodes,
                importances: vec![0.0],
            }],
            n_features: 1,
        };
        assert_eq!(one(vec![split(2), leaf, leaf]).check(), Ok(()));
        // Node 1's left subtree (node 2) ends at 3 but its right child is 4, which is node
        // 0's right child too; node 3 belongs to nobody.
        let shared = one(vec![split(4), split(4), leaf, leaf, leaf]);
        assert!(shared.check().unwrap_err().contains("not a tree"));
        let stray = one(vec![split(2), leaf, leaf, leaf]);
        assert!(stray.check().unwrap_err().contains("outside the tree"));
        let backwards = one(vec![split(1), leaf]);
        assert!(backwards.check().unwrap_err().contains("malformed split"));
    }
}
