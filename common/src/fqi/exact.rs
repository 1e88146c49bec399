//! The exact max over h of the double-clipped Q (seed §4.4.2), without a grid.
//!
//! With the meta state x fixed, each tree is a piecewise-constant function of h whose
//! breakpoints are its thresholds on h; so is the clipped combination of both ensembles, and
//! its maximum over `[lo, hi]` is attained on a piece between two consecutive thresholds.
//!
//! [`ExactMax`] is a [`DoubleQ`] compiled once for this: every distinct h threshold of both
//! ensembles inside `[lo, hi)` gets its rank, so the h-interval is cut into *segments* and a
//! split on h becomes a split of segment ranges. One walk per tree then reaches each leaf
//! that some h in range can reach, with the range of segments it covers, and adds its value
//! into a difference array over segments. A sweep over the touched segments in order (found
//! through a bitmap) yields the pieces of Q(x, ·): no per-state sort, no allocation, and the
//! cost of a state is the nodes its walks visit plus one word per 64 segments.

use super::{clip, DoubleQ, GreedyChoice};
use crate::matrix::Matrix;
use crate::trees::{ExtraTrees, LEAF};
use rayon::prelude::*;

/// In [`FlatNode::code`]: a split on h at segment code `code - H_SPLIT`; below it, the
/// feature of a split on the meta state; [`LEAF`] for a leaf.
const H_SPLIT: u32 = 1 << 31;

/// A node of an ensemble flattened into one array, children indices absolute.
#[derive(Debug, Clone, Copy)]
struct FlatNode {
    code: u32,
    right: u32,
    /// A split's threshold on the meta state, or a leaf's value.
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

/// Reusable buffers of [`ExactMax::max`]: one per thread.
#[derive(Debug, Default)]
pub struct PieceScratch {
    /// Per segment start, the change of each ensemble's tree sum there.
    diff: Vec<[f64; 2]>,
    /// Segment starts with a change.
    touched: Vec<u64>,
}

impl PieceScratch {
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

/// States walked together, tree by tree (see [`ExactMax::max_many`]).
const BLOCK: usize = 128;

/// Reusable buffers of [`ExactMax::max_many`]: one per thread.
#[derive(Debug, Default)]
struct BlockScratch {
    /// Per state of the block, its walks' changes `(segment, ensemble, change)` in tree order.
    changes: Vec<Vec<(u32, u32, f64)>>,
    pieces: PieceScratch,
}

impl ExactMax {
    /// [`ExactMax::max`] for every row of `x`, rows in parallel, with the same results.
    ///
    /// States are taken in blocks and each tree walks the whole block before the next tree:
    /// a tree's nodes stay in the first-level cache and the walks of different states are
    /// independent work for the processor, where one state's walks through all trees each
    /// find their tree in a colder cache.
    pub fn max_many(&self, x: &Matrix) -> Vec<GreedyChoice> {
        let starts: Vec<usize> = (0..x.rows()).step_by(BLOCK).collect();
        let blocks: Vec<Vec<GreedyChoice>> = starts
            .into_par_iter()
            .map_init(BlockScratch::default, |s, start| {
                let end = (start + BLOCK).min(x.rows());
                self.max_block(x, start..end, s)
            })
            .collect();
        blocks.concat()
    }

    fn max_block(
        &self,
        x: &Matrix,
        rows: std::ops::Range<usize>,
        s: &mut BlockScratch,
    ) -> Vec<GreedyChoice> {
        let last = self.bounds.len() as u32 - 1;
        s.changes.resize_with(rows.len(), Vec::new);
        s.changes.iter_mut().for_each(Vec::clear);
        for (e, ens) in self.ensembles.iter().enumerate() {
            for &root in &ens.roots {
                for (r, changes) in rows.clone().zip(s.changes.iter_mut()) {
                    let mut prev = 0.0;
                    walk(
                        &ens.nodes,
                        root as usize,
                        x.row(r),
                        1,
                        last,
                        &mut prev,
                        &mut |a, d| changes.push((a, e as u32, d)),
                    );
                }
            }
        }
        let p = &mut s.pieces;
        p.reserve(last as usize + 1);
        let choices: Vec<(f64, u32)> = s
            .changes
            .iter()
            .map(|changes| {
                for &(a, e, d) in changes {
                    p.add(a, e as usize, d);
                }
                self.argmax(p, |q, s, piece| q.sweep_changes(s, piece))
            })
            .collect();
        // The values at h*, also tree by tree, each state's sum in tree order.
        let mut sums = vec![[0.0f64; 2]; choices.len()];
        for (e, ens) in self.ensembles.iter().enumerate() {
            for &root in &ens.roots {
                for ((r, &(_, segment)), sum) in rows.clone().zip(&choices).zip(&mut sums) {
                    sum[e] += leaf_value(&ens.nodes, root, x.row(r), segment);
                }
            }
        }
        let n = self.tree_counts();
        choices
            .iter()
            .zip(&sums)
            .map(|(&(h, _), sum)| GreedyChoice {
                h,
                value: clip(self.lambda, sum[0] / n[0], sum[1] / n[1]),
            })
            .collect()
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
        let flatten = |e: &ExtraTrees| {
            let mut flat = FlatEnsemble {
                nodes: Vec::with_capacity(e.trees().iter().map(|t| t.len()).sum()),
                roots: Vec::with_capacity(e.trees().len()),
            };
            for t in e.trees() {
                let base = flat.nodes.len() as u32;
                flat.roots.push(base);
                flat.nodes.extend(t.nodes().iter().map(|n| match n.feature {
                    LEAF => FlatNode {
                        code: LEAF,
                        right: 0,
                        value: n.value,
                    },
                    f if f as usize == hf => FlatNode {
                        code: H_SPLIT + code(n.value),
                        right: base + n.right,
                        value: n.value,
                    },
                    f => FlatNode {
                        code: f,
                        right: base + n.right,
                        value: n.value,
                    },
                }));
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
        let (h, segment) = self.argmax(s, |q, s, piece| q.sweep(x, s, piece));
        GreedyChoice {
            h,
            value: self.value_at(x, segment),
        }
    }

    /// h* and the first segment of its piece, over the pieces that `sweep` yields, by the
    /// tie rule of [`ExactMax::max`].
    fn argmax(
        &self,
        s: &mut PieceScratch,
        sweep: impl FnOnce(&Self, &mut PieceScratch, &mut dyn FnMut(f64, f64, f64, u32)),
    ) -> (f64, u32) {
        let mut best = (f64::NEG_INFINITY, 0.0, 0.0, 1);
        sweep(self, s, &mut |left, right, value, segment| {
            if value > best.0 {
                best = (value, left, right, segment);
            }
        });
        let (_, left, right, segment) = best;
        (0.5 * (left + right), segment)
    }

    /// Q(x, ·) over `[lo, hi]` as pieces `(right end, value)` in increasing h: the first
    /// piece is `[lo, b₀]`, each next one `(b_{k−1}, b_k]`, the last ends at `hi`.
    pub fn pieces(&self, x: &[f64], s: &mut PieceScratch) -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        self.sweep(x, s, |_, right, value, _| out.push((right, value)));
        out
    }

    /// Walks every tree for `x`, then calls `piece(left, right, value, first segment)` for
    /// each piece of Q(x, ·) in increasing h. Pieces split wherever some tree changes leaf,
    /// even to an equal value.
    fn sweep(&self, x: &[f64], s: &mut PieceScratch, piece: impl FnMut(f64, f64, f64, u32)) {
        let last = self.bounds.len() as u32 - 1; // K + 1, the last segment
        s.reserve(last as usize + 1); // segment starts 1..=K+1
        for (e, ens) in self.ensembles.iter().enumerate() {
            for &root in &ens.roots {
                let mut prev = 0.0;
                walk(
                    &ens.nodes,
                    root as usize,
                    x,
                    1,
                    last,
                    &mut prev,
                    &mut |a, d| s.add(a, e, d),
                );
            }
        }
        self.sweep_changes(s, piece);
    }

    /// Sweeps the changes in `s` (and clears them), calling `piece` as [`ExactMax::sweep`]
    /// says.
    fn sweep_changes(&self, s: &mut PieceScratch, mut piece: impl FnMut(f64, f64, f64, u32)) {
        let last = self.bounds.len() as u32 - 1;
        let n = self.tree_counts();
        let mut sums = [0.0f64; 2];
        let mut open: Option<(u32, f64)> = None;
        for w in 0..s.touched.len() {
            let mut word = std::mem::take(&mut s.touched[w]);
            while word != 0 {
                let j = (w * 64) as u32 + word.trailing_zeros();
                word &= word - 1;
                let change = std::mem::take(&mut s.diff[j as usize]);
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

    /// Q(x, h) for the h of `segment`, summed in tree order like [`ExtraTrees::predict`].
    fn value_at(&self, x: &[f64], segment: u32) -> f64 {
        let mean = |ens: &FlatEnsemble| {
            let sum = ens.roots.iter().fold(0.0, |sum, &root| {
                sum + leaf_value(&ens.nodes, root, x, segment)
            });
            sum / ens.roots.len() as f64
        };
        clip(
            self.lambda,
            mean(&self.ensembles[0]),
            mean(&self.ensembles[1]),
        )
    }
}

/// The value of the leaf that `x` and the h of `segment` reach from `root`.
fn leaf_value(nodes: &[FlatNode], root: u32, x: &[f64], segment: u32) -> f64 {
    let mut i = root as usize;
    loop {
        let n = nodes[i];
        i = match n.code {
            LEAF => return n.value,
            c if c >= H_SPLIT => {
                if segment <= c - H_SPLIT {
                    i + 1
                } else {
                    n.right as usize
                }
            }
            f => {
                if x[f as usize] <= n.value {
                    i + 1
                } else {
                    n.right as usize
                }
            }
        };
    }
}

/// Walks the subtree at `i` over segments `a..=b`, calling `emit(first segment, change)` for
/// each reached leaf: the change of the tree's value where the leaf's segments begin. Splits
/// on the meta state follow `x`; a split on h inside the range walks both sides, left first,
/// so a tree's leaves arrive in increasing h and `prev` is the value of the one before.
fn walk(
    nodes: &[FlatNode],
    mut i: usize,
    x: &[f64],
    mut a: u32,
    b: u32,
    prev: &mut f64,
    emit: &mut impl FnMut(u32, f64),
) {
    loop {
        let n = nodes[i];
        if n.code == LEAF {
            emit(a, n.value - *prev);
            *prev = n.value;
            return;
        }
        if n.code < H_SPLIT {
            i = if x[n.code as usize] <= n.value {
                i + 1
            } else {
                n.right as usize
            };
            continue;
        }
        let c = n.code - H_SPLIT;
        if b <= c {
            i += 1;
        } else if a > c {
            i = n.right as usize;
        } else {
            walk(nodes, i + 1, x, a, c, prev, emit);
            a = c + 1;
            i = n.right as usize;
        }
    }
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
        for _ in 0..2 * BLOCK + 37 {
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
