//! The exact max over h of the double-clipped Q (thesis §4.4.2), without a grid.
//!
//! With the meta state x fixed, each tree is a piecewise-constant function of h whose
//! breakpoints are its thresholds on h; so is the clipped combination of both ensembles, and
//! its maximum over `[lo, hi]` is attained on a piece between two consecutive thresholds.
//!
//! [`ExactMax`] is a [`DoubleQ`] compiled once for this: every distinct h threshold of both
//! ensembles inside `[lo, hi)` gets its rank, so the h-interval is cut into *segments* and a
//! split on h becomes a split of segment ranges. The segments that reach a node depend only
//! on the splits on h above it, not on x: so the compiled trees drop every split on h that
//! sends all of its segments one way, and each leaf knows the first segment it covers. One
//! walk per tree then reaches each leaf that some h in range can reach, and adds its value
//! into a difference array over segments. A sweep over the touched segments in order (found
//! through a bitmap) yields the pieces of Q(x, ·): no per-state sort, no allocation, and the
//! cost of a state is the nodes its walks visit plus one word per 64 segments.
//!
//! A tree is walked by a block of states at once, as a bitmask ([`crate::block`]): a split on
//! x compares the states that reach it eight at a time, and a split on h hands the whole mask
//! to both sides. A walk of one state at a time would branch on every split it meets, and
//! about half of those branches go the way the processor did not guess.

use super::{clip, DoubleQ, GreedyChoice};
use crate::block::{self, Columns, Mask, Step};
use crate::matrix::Matrix;
use crate::trees::{ExtraTrees, Node, LEAF};

/// In [`FlatNode::code`]: a split on h that some segments reaching it pass on each side;
/// below it, the feature of a split on the meta state; [`LEAF`] for a leaf.
const H_SPLIT: u32 = 1 << 31;

/// A node of an ensemble flattened into one array, in pre-order (a split's left child is the
/// next node), children indices absolute.
#[derive(Debug, Clone, Copy)]
struct FlatNode {
    code: u32,
    /// A split's right child, or the first segment a leaf covers.
    right: u32,
    /// A split's threshold, or a leaf's value.
    value: f64,
}

/// One ensemble's trees in one array.
#[derive(Debug, Clone)]
struct FlatEnsemble {
    nodes: Vec<FlatNode>,
    roots: Vec<u32>,
}

/// A [`DoubleQ`] compiled for exact maxima over h on `[lo, hi]` (see the module docs).
///
/// Segment `j` in `1..=K+1` is `(bounds[j-1], bounds[j]]`, the first one closed at `lo`:
/// `bounds[0] = lo`, `bounds[1..=K]` are the distinct h thresholds in `[lo, hi)` in
/// increasing order, `bounds[K+1] = hi`. A split on h at threshold t sends segments
/// `..=code` left, with `code` the rank of t, 0 for t < lo (all right) and K+1 for t ≥ hi
/// (all left), which is `h <= t` for every h of a segment.
#[derive(Debug, Clone)]
pub struct ExactMax {
    lambda: f64,
    bounds: Vec<f64>,
    ensembles: [FlatEnsemble; 2],
}

/// Reusable buffers of [`ExactMax`]'s maxima: one per thread.
#[derive(Debug, Default)]
pub struct PieceScratch {
    /// The block's states by column (see [`crate::block`]).
    columns: Columns,
    /// The subtrees a block walk has still to visit, with the states that reach them.
    pending: Vec<(u32, Mask)>,
    /// Per state of the block walked last, the leaves its walks reached, tree after tree.
    reached: Vec<Vec<Reached>>,
    changes: Changes,
}

/// The changes of both ensembles' tree sums over the segments, for one state's sweep.
#[derive(Debug, Default)]
struct Changes {
    /// Per segment start, the change of each ensemble's tree sum there.
    diff: Vec<[f64; 2]>,
    /// Segment starts with a change.
    touched: Vec<u64>,
}

impl Changes {
    fn reserve(&mut self, slots: usize) {
        if self.diff.len() < slots {
            self.diff.resize(slots, [0.0; 2]);
            self.touched.resize(slots.div_ceil(64), 0);
        }
    }

    /// Adds `change` to ensemble `e`'s tree sum from segment `a` on.
    #[inline]
    fn add(&mut self, a: u32, e: usize, change: f64) {
        self.diff[a as usize][e] += change;
        self.touched[a as usize / 64] |= 1 << (a % 64);
    }
}

/// A leaf that a state's walk reached: the first segment it covers, its ensemble and value.
/// Every walk reaches its first leaf at segment 1 and no other there, so in a state's list a
/// new tree begins exactly where `a == 1`.
#[derive(Debug, Clone, Copy)]
struct Reached {
    a: u32,
    e: u32,
    value: f64,
}

impl ExactMax {
    /// [`ExactMax::max`] for every row of `x`, blocks of rows in parallel, with the same
    /// results.
    ///
    /// Each tree walks a whole block of states before the next tree: its nodes stay in the
    /// first-level cache and its splits divide the block's mask eight states at a time.
    pub fn max_many(&self, x: &Matrix) -> Vec<GreedyChoice> {
        block::par_blocks(x, PieceScratch::default, |s, rows, states| {
            self.walk_block(rows, states, s);
            (0..states).map(|state| self.choose(state, s)).collect()
        })
    }

    /// Compiles `q` for maxima over `[lo, hi]` with clipping weight `lambda`.
    pub fn new(q: &DoubleQ, lambda: f64, lo: f64, hi: f64) -> Self {
        assert!(lo < hi, "empty step-size range [{lo}, {hi}]");
        let hf = q.q1.n_features() - 1;
        let mut thresholds: Vec<f64> = [&q.q1, &q.q2]
            .iter()
            .flat_map(|e| e.trees())
            .flat_map(|t| t.nodes())
            .filter(|n| n.feature as usize == hf && n.value >= lo && n.value < hi)
            .map(|n| n.value)
            .collect();
        thresholds.sort_unstable_by(f64::total_cmp);
        thresholds.dedup();
        let mut bounds = Vec::with_capacity(thresholds.len() + 2);
        bounds.push(lo);
        bounds.extend_from_slice(&thresholds);
        bounds.push(hi);
        let code = |t: f64| -> u32 {
            if t < lo {
                0
            } else if t >= hi {
                thresholds.len() as u32 + 1
            } else {
                thresholds.partition_point(|&u| u < t) as u32 + 1
            }
        };
        let last = thresholds.len() as u32 + 1;
        let flatten = |e: &ExtraTrees| {
            let mut flat = FlatEnsemble {
                nodes: Vec::with_capacity(e.trees().iter().map(|t| t.len()).sum()),
                roots: Vec::with_capacity(e.trees().len()),
            };
            for t in e.trees() {
                flat.roots.push(flat.nodes.len() as u32);
                compile(t.nodes(), hf as u32, &code, last, &mut flat.nodes);
            }
            flat
        };
        ExactMax {
            lambda,
            bounds,
            ensembles: [flatten(&q.q1), flatten(&q.q2)],
        }
    }

    /// The exact maximum of Q(x, ·) over `[lo, hi]` and its argmax.
    ///
    /// Tie rule: among pieces of equal value the one of smallest h wins (the more cautious
    /// step), and h* is the midpoint of that piece, the point farthest from the breakpoints
    /// that the trees placed at random thresholds. The value is summed in tree order at h*'s
    /// leaves, as [`DoubleQ::q`] sums it, so it is exactly Q(x, h*).
    pub fn max(&self, x: &[f64], s: &mut PieceScratch) -> GreedyChoice {
        self.walk_block(x, 1, s);
        self.choose(0, s)
    }

    /// Q(x, ·) over `[lo, hi]` as pieces `(right end, value)` in increasing h: the first
    /// piece is `[lo, b₀]`, each next one `(b_{k−1}, b_k]`, the last ends at `hi`.
    pub fn pieces(&self, x: &[f64], s: &mut PieceScratch) -> Vec<(f64, f64)> {
        self.walk_block(x, 1, s);
        let mut out = Vec::new();
        self.sweep(0, s, |_, right, value, _| out.push((right, value)));
        out
    }

    /// Walks every tree, tree after tree, for the `states` rows of `xs` (row-major), leaving
    /// in `s.reached` each state's leaves.
    fn walk_block(&self, xs: &[f64], states: usize, s: &mut PieceScratch) {
        if s.reached.len() < states {
            s.reached.resize_with(states, Vec::new);
        }
        s.reached[..states].iter_mut().for_each(Vec::clear);
        s.columns.fill(xs, states);
        for (e, ens) in self.ensembles.iter().enumerate() {
            for &root in &ens.roots {
                walk_tree(
                    &ens.nodes,
                    root,
                    e as u32,
                    &s.columns,
                    &mut s.pending,
                    &mut s.reached,
                );
            }
        }
    }

    /// The greedy choice of state `state` of the block walked last: h* by the tie rule of
    /// [`ExactMax::max`] and Q(x, h*).
    fn choose(&self, state: usize, s: &mut PieceScratch) -> GreedyChoice {
        let mut best = (f64::NEG_INFINITY, 0.0, 0.0, 1);
        self.sweep(state, s, |left, right, value, segment| {
            if value > best.0 {
                best = (value, left, right, segment);
            }
        });
        let (_, left, right, segment) = best;
        GreedyChoice {
            h: 0.5 * (left + right),
            value: self.value_at(&s.reached[state], segment),
        }
    }

    /// Calls `piece(left, right, value, first segment)` for each piece of Q(x, ·) in
    /// increasing h, x being state `state` of the block walked last. Pieces split wherever
    /// some tree changes leaf, even to an equal value.
    fn sweep(&self, state: usize, s: &mut PieceScratch, mut piece: impl FnMut(f64, f64, f64, u32)) {
        let last = self.bounds.len() as u32 - 1;
        let c = &mut s.changes;
        c.reserve(last as usize + 1); // segment starts 1..=K+1
        let mut prev = 0.0;
        for r in &s.reached[state] {
            if r.a == 1 {
                prev = 0.0; // a new tree
            }
            c.add(r.a, r.e as usize, r.value - prev);
            prev = r.value;
        }
        let n = self.tree_counts();
        let mut sums = [0.0f64; 2];
        let mut open: Option<(u32, f64)> = None;
        for w in 0..c.touched.len() {
            let mut word = std::mem::take(&mut c.touched[w]);
            while word != 0 {
                let j = (w * 64) as u32 + word.trailing_zeros();
                word &= word - 1;
                let change = std::mem::take(&mut c.diff[j as usize]);
                if let Some((start, value)) = open {
                    let b = &self.bounds;
                    piece(b[start as usize - 1], b[j as usize - 1], value, start);
                }
                sums[0] += change[0];
                sums[1] += change[1];
                open = Some((j, clip(self.lambda, sums[0] / n[0], sums[1] / n[1])));
            }
        }
        let (start, value) = open.expect("every walk starts at segment 1");
        piece(
            self.bounds[start as usize - 1],
            self.bounds[last as usize],
            value,
            start,
        );
    }

    /// The number of trees of each ensemble, the divisor of its tree sum.
    fn tree_counts(&self) -> [f64; 2] {
        self.ensembles.each_ref().map(|e| e.roots.len() as f64)
    }

    /// Q(x, h) for the h of `segment`, from the leaves x reached: per tree the last leaf that
    /// begins at or before `segment`, summed in tree order like [`ExtraTrees::predict`].
    fn value_at(&self, reached: &[Reached], segment: u32) -> f64 {
        let mut sums = [0.0f64; 2];
        let mut current: Option<&Reached> = None;
        for r in reached {
            if r.a == 1 {
                if let Some(c) = current {
                    sums[c.e as usize] += c.value;
                }
                current = Some(r);
            } else if r.a <= segment {
                current = Some(r);
            }
        }
        if let Some(c) = current {
            sums[c.e as usize] += c.value;
        }
        let n = self.tree_counts();
        clip(self.lambda, sums[0] / n[0], sums[1] / n[1])
    }
}

/// Appends `tree` to `out` for walks over the segments `1..=last`: a split on h (feature
/// `hf`, threshold code `code(t)`) that sends every segment reaching it one way is replaced
/// by that side, and a leaf records the first segment it covers. Iterative, so that a deep
/// tree from outside cannot exhaust the stack; [`crate::trees::ExtraTrees::check`] makes
/// sure that a tree is a tree, so the output is never larger than the input.
fn compile(tree: &[Node], hf: u32, code: &impl Fn(f64) -> u32, last: u32, out: &mut Vec<FlatNode>) {
    // (node, its segments a..=b, the compiled split whose right child it is)
    let mut todo: Vec<(usize, u32, u32, Option<usize>)> = vec![(0, 1, last, None)];
    while let Some((mut i, a, b, parent)) = todo.pop() {
        // Past the splits on h that send all of a..=b one way (segments ..=c go left, c+1..
        // right), to the node that stands here, with its code if it is a split on h.
        let h_split = loop {
            let n = tree[i];
            if n.feature != hf {
                break None;
            }
            let c = code(n.value);
            if c < a {
                i = n.right as usize;
            } else if c >= b {
                i += 1;
            } else {
                break Some(c);
            }
        };
        if let Some(p) = parent {
            out[p].right = out.len() as u32;
        }
        let n = tree[i];
        let here = out.len();
        match (n.feature, h_split) {
            (LEAF, _) => out.push(FlatNode {
                code: LEAF,
                right: a,
                value: n.value,
            }),
            (_, Some(c)) => {
                out.push(FlatNode {
                    code: H_SPLIT,
                    right: 0,
                    value: n.value,
                });
                todo.push((n.right as usize, c + 1, b, Some(here)));
                todo.push((i + 1, a, c, None));
            }
            (f, None) => {
                out.push(FlatNode {
                    code: f,
                    right: 0,
                    value: n.value,
                });
                todo.push((n.right as usize, a, b, Some(here)));
                todo.push((i + 1, a, b, None));
            }
        }
    }
}

/// Walks the tree at `root` of ensemble `e` for every state of `states`, pushing onto
/// `reached[state]` every leaf that state reaches for some h. A split on the meta state sends
/// each state the way its value goes; a split on h sends every state both ways, left first,
/// so each state's leaves of the tree arrive in increasing h.
fn walk_tree(
    nodes: &[FlatNode],
    root: u32,
    e: u32,
    states: &Columns,
    pending: &mut Vec<(u32, Mask)>,
    reached: &mut [Vec<Reached>],
) {
    let step = |i: usize| {
        let n = nodes[i];
        match n.code {
            LEAF => Step::Leaf,
            H_SPLIT => Step::Both { right: n.right },
            f => Step::Split {
                feature: f,
                threshold: n.value,
                right: n.right,
            },
        }
    };
    block::walk(states, pending, root, step, |i, m| {
        let n = nodes[i];
        block::for_each_state(m, |state| {
            reached[state].push(Reached {
                a: n.right,
                e,
                value: n.value,
            })
        })
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;
    use crate::trees::tests::friedman;
    use crate::trees::{ExtraTreesParams, MinSamplesSplit};
    use rand::Rng as _;

    fn pair() -> DoubleQ {
        // Feature 3 plays h; fully grown trees put many thresholds on it, some repeated
        // across trees of both ensembles only by chance, and some outside the ranges below.
        let params = ExtraTreesParams {
            n_trees: 8,
            min_samples_split: MinSamplesSplit::Count(4),
            max_features: None,
        };
        let (x, y) = friedman(600, 4, 0.5, &mut derive(7, &[]));
        DoubleQ {
            q1: ExtraTrees::fit(&x, &y, &params, 1).unwrap(),
            q2: ExtraTrees::fit(&x, &y, &params, 2).unwrap(),
        }
    }

    #[test]
    fn pieces_are_q_at_every_h_of_the_range() {
        let q = pair();
        let mut rng = derive(8, &[]);
        let mut s = PieceScratch::default();
        for (lo, hi) in [(0.0, 1.0), (0.3, 0.55)] {
            let exact = q.exact_max(0.75, lo, hi);
            for _ in 0..20 {
                let x: Vec<f64> = (0..3).map(|_| rng.random::<f64>()).collect();
                let pieces = exact.pieces(&x, &mut s);
                assert!(pieces.windows(2).all(|w| w[0].0 < w[1].0), "ordered");
                assert_eq!(pieces.last().unwrap().0, hi);
                for k in 0..=400 {
                    let h = lo + (hi - lo) * k as f64 / 400.0;
                    let piece = pieces.iter().find(|p| h <= p.0).unwrap();
                    let direct = q.q(0.75, &x, h);
                    assert!(
                        (piece.1 - direct).abs() <= 1e-12,
                        "h = {h}: {piece:?} vs {direct}"
                    );
                }
                let best = exact.max(&x, &mut s);
                assert!((lo..=hi).contains(&best.h));
                assert_eq!(best.value, q.q(0.75, &x, best.h), "the value is Q at h*");
                let top = pieces.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
                assert!((best.value - top).abs() <= 1e-12);
            }
        }
    }

    #[test]
    fn many_states_at_once_give_the_single_state_results_bit_for_bit() {
        let q = pair();
        let exact = q.exact_max(0.6, 0.1, 0.9);
        let mut rng = derive(9, &[]);
        // More rows than a block, and a last block that is not full.
        let mut x = Matrix::with_cols(3);
        for _ in 0..2 * crate::block::BLOCK + 37 {
            x.push_row(&[rng.random(), rng.random(), rng.random()]);
        }
        let many = exact.max_many(&x);
        assert_eq!(many.len(), x.rows());
        let mut s = PieceScratch::default();
        for (i, got) in many.iter().enumerate() {
            let one = exact.max(x.row(i), &mut s);
            assert_eq!(got.h.to_bits(), one.h.to_bits(), "row {i}: h");
            assert_eq!(got.value.to_bits(), one.value.to_bits(), "row {i}: value");
        }
    }
}
