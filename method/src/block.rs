//! A block of up to [`BLOCK`] states walked through a tree together, as a bitmask.
//!
//! A tree walk of one state branches at every split it meets, and on a split of the meta
//! state the processor guesses wrong about half the time. Walked as a block, the states that
//! reach a node are the set bits of a [`Mask`], and a split on feature `f` at threshold `t`
//! compares the block's column `f` with `t` in groups of eight states that hold at least one
//! state of the node: the left child gets the states whose value is `<= t`, the right child
//! the others. The cost of a node is its groups, not its states, and no list of states is
//! written: near the root a group of eight costs about what one state did in a list, and deep
//! in the tree, where a single state reaches a node, the walk takes a plain step.
//!
//! The comparisons are those of [`crate::trees::Tree::predict`] (`x <= t`, false for NaN), so
//! every state reaches exactly the leaves its own walk would.

use crate::matrix::Matrix;
use rayon::prelude::*;

/// States walked together: a mask of one word.
pub(crate) const BLOCK: usize = 64;

/// The states of a block that reach a node: bit `k` for state `k`.
pub(crate) type Mask = u64;

/// The block's states column by column (feature-major), each column [`BLOCK`] long, so that a
/// split reads the eight values of a group from one cache line.
#[derive(Debug, Default)]
pub(crate) struct Columns {
    data: Vec<f64>,
    states: usize,
}

impl Columns {
    /// Takes the `states` rows of `xs` (row-major, `xs.len() / states` columns). Padding
    /// states are never in a mask, so their values are never read as a decision.
    pub(crate) fn fill(&mut self, xs: &[f64], states: usize) {
        assert!(states > 0 && states <= BLOCK && xs.len().is_multiple_of(states));
        let cols = xs.len() / states;
        self.data.clear();
        self.data.resize(cols * BLOCK, 0.0);
        for (k, row) in xs.chunks_exact(cols).enumerate() {
            for (f, &v) in row.iter().enumerate() {
                self.data[f * BLOCK + k] = v;
            }
        }
        self.states = states;
    }

    /// Every state of the block.
    pub(crate) fn all(&self) -> Mask {
        u64::MAX >> (BLOCK - self.states)
    }

    /// The states of `m` whose feature `f` is `<= t`.
    #[inline]
    pub(crate) fn le(&self, f: usize, t: f64, m: Mask) -> Mask {
        let col: &[f64; BLOCK] = self.data[f * BLOCK..(f + 1) * BLOCK]
            .try_into()
            .expect("a column is a block long");
        let mut out = 0u64;
        let mut groups = m;
        while groups != 0 {
            let g = groups.trailing_zeros() as usize / 8;
            groups &= !(0xffu64 << (8 * g));
            let group: &[f64; 8] = col[8 * g..8 * g + 8].try_into().expect("eight");
            out |= u64::from(le8(group, t)) << (8 * g);
        }
        out & m
    }
}

/// `per_block(scratch, rows, states)` for every block of [`BLOCK`] rows of `x` (row-major,
/// the last block possibly shorter), blocks in parallel with one scratch per thread, the
/// results concatenated in row order.
pub(crate) fn par_blocks<S: Send, T: Send>(
    x: &Matrix,
    scratch: impl Fn() -> S + Send + Sync,
    per_block: impl Fn(&mut S, &[f64], usize) -> Vec<T> + Send + Sync,
) -> Vec<T> {
    let starts: Vec<usize> = (0..x.rows()).step_by(BLOCK).collect();
    let blocks: Vec<Vec<T>> = starts
        .into_par_iter()
        .map_init(scratch, |s, start| {
            let end = (start + BLOCK).min(x.rows());
            per_block(s, x.row_block(start..end), end - start)
        })
        .collect();
    blocks.into_iter().flatten().collect()
}

/// The rows of `x` in an order whose blocks of [`BLOCK`] hold near states: the rows split at
/// the median of the feature of widest spread (relative to its range over all rows), and
/// each half again, down to a block.
///
/// Why: a block's states share a walk through a tree only while their masks hold more than
/// one state. States that lie together take the same sides of most splits, so a block of
/// them walks fewer nodes, and fewer of them alone, than a block of states in the order
/// they came (a refit on one Navigation2D seed's tuples: a third less time in the exact max's
/// walk).
/// A state's result does not depend on the states beside it, so only the time changes.
pub(crate) fn nearby_order(x: &Matrix) -> Vec<usize> {
    let d = x.cols();
    let mut order: Vec<usize> = (0..x.rows()).collect();
    let range = spans(x, &order);
    let scale: Vec<f64> = range
        .iter()
        .map(|&s| {
            if s > 0.0 && s.is_finite() {
                1.0 / s
            } else {
                0.0
            }
        })
        .collect();
    // The root's spread is the range: measured once.
    let mut root = Some(range);
    let mut todo = vec![(0, order.len())];
    while let Some((a, b)) = todo.pop() {
        if b - a <= BLOCK {
            continue;
        }
        let part = &mut order[a..b];
        let spread = root.take().unwrap_or_else(|| spans(x, part));
        let f = (0..d)
            .max_by(|&i, &j| (spread[i] * scale[i]).total_cmp(&(spread[j] * scale[j])))
            .unwrap_or(0);
        let mid = part.len() / 2;
        part.select_nth_unstable_by(mid, |&i, &j| x.row(i)[f].total_cmp(&x.row(j)[f]));
        todo.push((a, a + mid));
        todo.push((a + mid, b));
    }
    order
}

/// Per feature, max − min over the rows `rows` of `x`.
fn spans(x: &Matrix, rows: &[usize]) -> Vec<f64> {
    let d = x.cols();
    let (mut lo, mut hi) = (vec![f64::INFINITY; d], vec![f64::NEG_INFINITY; d]);
    for &i in rows {
        for (f, &v) in x.row(i).iter().enumerate() {
            lo[f] = lo[f].min(v);
            hi[f] = hi[f].max(v);
        }
    }
    hi.iter().zip(&lo).map(|(h, l)| h - l).collect()
}

/// What a walk meets at a node of a tree in pre-order (a split's left child is the next
/// node).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Step {
    /// A leaf: the walk hands it the states that reach it.
    Leaf,
    /// A split that every state passes both ways (in [`crate::fqi::ExactMax`], a split on h).
    Both { right: u32 },
    /// A split of the states on feature `feature` at `threshold` (`<=` goes left).
    Split {
        feature: u32,
        threshold: f64,
        right: u32,
    },
}

/// Walks the tree whose nodes `node` decodes from `root`, for every state of `columns`,
/// calling `leaf(node, states)` for each leaf some state reaches, in pre-order, so that each
/// state meets its leaves left to right. The right sides wait in `pending`, last in first
/// out, so the stack does not grow with the tree's depth.
#[inline]
pub(crate) fn walk(
    columns: &Columns,
    pending: &mut Vec<(u32, Mask)>,
    root: u32,
    node: impl Fn(usize) -> Step,
    mut leaf: impl FnMut(usize, Mask),
) {
    pending.clear();
    let (mut i, mut m) = (root as usize, columns.all());
    loop {
        match node(i) {
            Step::Leaf => {
                leaf(i, m);
                let Some(p) = pending.pop() else { return };
                (i, m) = (p.0 as usize, p.1);
            }
            Step::Both { right } => {
                pending.push((right, m));
                i += 1;
            }
            Step::Split {
                feature,
                threshold,
                right,
            } => {
                if let Some(k) = single(m) {
                    // One state (one state's walk, or deep in a block's): a plain step.
                    let f = feature as usize;
                    i = if columns.data[f * BLOCK + k] <= threshold {
                        i + 1
                    } else {
                        right as usize
                    };
                    continue;
                }
                let left = columns.le(feature as usize, threshold, m);
                let other = m & !left;
                if other == 0 {
                    (i, m) = (i + 1, left);
                } else if left == 0 {
                    (i, m) = (right as usize, other);
                } else {
                    pending.push((right, other));
                    (i, m) = (i + 1, left);
                }
            }
        }
    }
}

/// Bit `j` for `group[j] <= t`: in SSE2, which every x86-64 processor has, two at a time.
#[cfg(target_arch = "x86_64")]
#[inline]
fn le8(group: &[f64; 8], t: f64) -> u8 {
    use std::arch::x86_64::{_mm_cmple_pd, _mm_loadu_pd, _mm_movemask_pd, _mm_set1_pd};
    // SAFETY: SSE2 is part of x86-64 itself, so these instructions exist on every processor
    // this is compiled for; `group` holds eight f64, so the two loaded from 2k are in bounds
    // (an unaligned load).
    unsafe {
        let t = _mm_set1_pd(t);
        let mut bits = 0;
        for k in 0..4 {
            let v = _mm_loadu_pd(group.as_ptr().add(2 * k));
            // cmplepd is `<=`, false for NaN, as the scalar comparison.
            bits |= (_mm_movemask_pd(_mm_cmple_pd(v, t)) as u8) << (2 * k);
        }
        bits
    }
}

/// Bit `j` for `group[j] <= t`.
#[cfg(not(target_arch = "x86_64"))]
#[inline]
fn le8(group: &[f64; 8], t: f64) -> u8 {
    (0..8).fold(0, |bits, j| bits | (u8::from(group[j] <= t) << j))
}

/// The state of `m` if it holds exactly one.
#[inline]
fn single(m: Mask) -> Option<usize> {
    m.is_power_of_two().then(|| m.trailing_zeros() as usize)
}

/// Calls `f` for each state of `m` in increasing order.
#[inline]
pub(crate) fn for_each_state(m: Mask, mut f: impl FnMut(usize)) {
    let mut m = m;
    while m != 0 {
        f(m.trailing_zeros() as usize);
        m &= m - 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_split_sends_each_state_of_the_mask_the_way_its_value_goes() {
        let states = 50;
        let cols = 3;
        let xs: Vec<f64> = (0..states * cols)
            .map(|i| match i % 7 {
                0 => f64::NAN,
                k => (k as f64 - 3.0) * 0.25 + (i / cols) as f64 * 1e-3,
            })
            .collect();
        let mut c = Columns::default();
        c.fill(&xs, states);
        assert_eq!(c.all(), (1 << 50) - 1);
        // A mask with holes, groups partly and wholly empty, and one state alone.
        for m in [0x0003_f0f0_00ff_8001u64, 1 << 37] {
            for f in 0..cols {
                for t in [-1.0, -0.1, 0.0, 0.3, 2.0, f64::INFINITY] {
                    let mut want = 0u64;
                    for_each_state(m, |k| {
                        if xs[k * cols + f] <= t {
                            want |= 1 << k;
                        }
                    });
                    assert_eq!(c.le(f, t, m), want, "feature {f}, threshold {t}");
                }
            }
        }
        let mut seen = Vec::new();
        for_each_state(0x8000_0000_0000_0101, |k| seen.push(k));
        assert_eq!(seen, [0, 8, 63]);
        assert_eq!(single(1 << 37), Some(37));
        assert_eq!(single(0b11), None);
        assert_eq!(single(0), None);
    }

    #[test]
    fn the_nearby_order_is_a_permutation_whose_blocks_are_small_boxes() {
        use rand::seq::SliceRandom as _;
        // A 32 × 32 grid in a shuffled order, the second feature on another scale and a
        // third constant: each block of the order should be an 8 × 8 square.
        let mut cells: Vec<(usize, usize)> =
            (0..32).flat_map(|i| (0..32).map(move |j| (i, j))).collect();
        cells.shuffle(&mut crate::rng::derive(5, &[]));
        let mut x = Matrix::with_cols(3);
        for &(i, j) in &cells {
            x.push_row(&[i as f64, 100.0 * j as f64, 1.0]);
        }
        let order = nearby_order(&x);
        let mut sorted = order.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..x.rows()).collect::<Vec<_>>(), "a permutation");
        for block in order.chunks(BLOCK) {
            let s = spans(&x, block);
            assert_eq!(s, [7.0, 700.0, 0.0], "block {block:?}");
        }
        // Fewer rows than a block: as they came.
        let mut few = Matrix::with_cols(1);
        (0..10).for_each(|i| few.push_row(&[-(i as f64)]));
        assert_eq!(nearby_order(&few), (0..10).collect::<Vec<_>>());
    }
}
