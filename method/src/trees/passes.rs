//! The tree builder's passes over a node's rows, the part of a fit that touches every row:
//! the target's sums with every feature's range, the left sums of the drawn thresholds, and
//! the partition of the rows by the chosen split.
//!
//! Why they look like this: a node's rows are row-major (`d` features then the target), and
//! the plain form of a pass keeps one accumulator per feature in memory, so every row costs
//! a load and a store per feature and accumulator. Here the rows go by blocks that stay in
//! the first-level cache, and within a block by groups of up to [`GROUP`] features whose
//! accumulators live in registers for the whole block. Each feature's accumulator still adds
//! the rows in row order, so every sum is the same bits as the plain form's (the tests hold
//! them to it). Where the processor has AVX2 the same code is compiled for it once more and
//! chosen at run time: the operations are elementwise compares, selects, additions, minima
//! and maxima, which give the same bits in any vector width, and no fused multiply-add is
//! enabled.

/// Rows of a block: 64 rows of Navigation2D's 27 values are 14 KB, within the first-level
/// cache, so every group of features after the first reads them from there.
const BLOCK_ROWS: usize = 64;
/// Features whose accumulators a pass holds in registers at once: 16 keep more independent
/// additions in flight per row than 8 (the left sums wait on their additions' latency), and
/// fit a 26-feature node 5–7% faster with the same sums.
const GROUP: usize = 16;

/// One pass's work on a block of rows for the features `f0..f0 + G`.
trait GroupPass {
    fn group<const G: usize>(&mut self, block: &[f64], w: usize, f0: usize);
}

/// Runs `pass` over `rows` (row-major, `d` features then the target) block by block, the
/// features of each block in groups of [`GROUP`], then one group of the rest.
#[inline(always)]
fn by_blocks_and_groups<P: GroupPass>(pass: &mut P, rows: &[f64], d: usize) {
    let w = d + 1;
    for block in rows.chunks(BLOCK_ROWS * w) {
        let mut f0 = 0;
        while f0 + GROUP <= d {
            pass.group::<GROUP>(block, w, f0);
            f0 += GROUP;
        }
        rest(pass, block, w, f0, d - f0);
    }
}

/// The features `f0..f0 + r` left after the full groups, `r < GROUP`, as one group of their
/// own width: each group's loop over the block waits on its additions' latency, so the rest
/// in one loop takes one wait where the halving widths (8, 4, 2, 1) took up to four.
#[inline(always)]
fn rest<P: GroupPass>(pass: &mut P, block: &[f64], w: usize, f0: usize, r: usize) {
    macro_rules! widths {
        ($($g:literal)*) => {
            match r {
                0 => {}
                $($g => pass.group::<$g>(block, w, f0),)*
                _ => unreachable!("fewer than GROUP features are left"),
            }
        };
    }
    widths!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15);
}
const _: () = assert!(GROUP == 16, "`rest` lists the widths below GROUP");

#[inline(always)]
fn load<const G: usize>(v: &[f64], f0: usize) -> [f64; G] {
    v[f0..f0 + G]
        .try_into()
        .expect("a group lies within the features")
}

/// Every feature's range over the rows, and Σ y and Σ y² in row order.
struct Ranges<'a> {
    d: usize,
    lo: &'a mut [f64],
    hi: &'a mut [f64],
    sum: f64,
    sum_sq: f64,
}

impl Ranges<'_> {
    /// The ranges of the group `f0..f0 + G`; with `SUMS`, the target's sums in the same
    /// loop, whose two chained additions a row then wait beside the group's minima and
    /// maxima instead of in a loop of their own.
    #[inline(always)]
    fn ranges<const G: usize, const SUMS: bool>(&mut self, block: &[f64], w: usize, f0: usize) {
        let mut lo: [f64; G] = load(self.lo, f0);
        let mut hi: [f64; G] = load(self.hi, f0);
        let (mut sum, mut sum_sq) = (self.sum, self.sum_sq);
        for r in block.chunks_exact(w) {
            let x: [f64; G] = load(r, f0);
            for j in 0..G {
                lo[j] = if x[j] < lo[j] { x[j] } else { lo[j] };
                hi[j] = if x[j] > hi[j] { x[j] } else { hi[j] };
            }
            if SUMS {
                let y = r[self.d];
                sum += y;
                sum_sq += y * y;
            }
        }
        self.lo[f0..f0 + G].copy_from_slice(&lo);
        self.hi[f0..f0 + G].copy_from_slice(&hi);
        (self.sum, self.sum_sq) = (sum, sum_sq);
    }
}

impl GroupPass for Ranges<'_> {
    /// The sums go with a block's first group (every block has one: `d >= 1`).
    #[inline(always)]
    fn group<const G: usize>(&mut self, block: &[f64], w: usize, f0: usize) {
        if f0 == 0 {
            self.ranges::<G, true>(block, w, f0);
        } else {
            self.ranges::<G, false>(block, w, f0);
        }
    }
}

/// Σ y and the count of the rows with `x[f] <= threshold[f]`, per feature.
struct LeftSums<'a> {
    d: usize,
    threshold: &'a [f64],
    sum_left: &'a mut [f64],
    n_left: &'a mut [f64],
}

impl GroupPass for LeftSums<'_> {
    #[inline(always)]
    fn group<const G: usize>(&mut self, block: &[f64], w: usize, f0: usize) {
        let t: [f64; G] = load(self.threshold, f0);
        let mut sl: [f64; G] = load(self.sum_left, f0);
        // The counts as integers within the block: a count below 2^53 is exact in f64, so
        // adding the block's count gives the bits of adding 1.0 a row, and integer additions
        // leave the floating-point ports to the sums, whose order is fixed.
        let mut nl = [0u64; G];
        for r in block.chunks_exact(w) {
            let y = r[self.d];
            let x: [f64; G] = load(r, f0);
            for j in 0..G {
                // Adding 0.0 where the plain form added 0.0 · y (±0): the same bits, as a
                // sum that starts at +0 never becomes −0.
                let left = x[j] <= t[j];
                sl[j] += if left { y } else { 0.0 };
                nl[j] += u64::from(left);
            }
        }
        self.sum_left[f0..f0 + G].copy_from_slice(&sl);
        for (total, count) in self.n_left[f0..f0 + G].iter_mut().zip(nl) {
            *total += count as f64;
        }
    }
}

/// What a node's own pass over its rows would give: Σ y and Σ y² in row order and, for a
/// node that may split, every feature's range.
#[derive(Clone)]
pub(super) struct NodeStats {
    pub(super) sum: f64,
    pub(super) sum_sq: f64,
    pub(super) lo: Vec<f64>,
    pub(super) hi: Vec<f64>,
}

impl NodeStats {
    pub(super) fn new(d: usize) -> Self {
        NodeStats {
            sum: 0.0,
            sum_sq: 0.0,
            lo: vec![f64::INFINITY; d],
            hi: vec![f64::NEG_INFINITY; d],
        }
    }

    fn reset(&mut self) {
        self.sum = 0.0;
        self.sum_sq = 0.0;
        self.lo.fill(f64::INFINITY);
        self.hi.fill(f64::NEG_INFINITY);
    }
}

#[inline(always)]
fn measure_body(rows: &[f64], d: usize, stats: &mut NodeStats, ranges: bool) {
    stats.reset();
    if ranges {
        let mut pass = Ranges {
            d,
            lo: &mut stats.lo,
            hi: &mut stats.hi,
            sum: 0.0,
            sum_sq: 0.0,
        };
        by_blocks_and_groups(&mut pass, rows, d);
        (stats.sum, stats.sum_sq) = (pass.sum, pass.sum_sq);
    } else {
        let (mut sum, mut sum_sq) = (0.0, 0.0);
        for r in rows.chunks_exact(d + 1) {
            sum += r[d];
            sum_sq += r[d] * r[d];
        }
        (stats.sum, stats.sum_sq) = (sum, sum_sq);
    }
}

#[inline(always)]
fn left_sums_body(
    rows: &[f64],
    d: usize,
    threshold: &[f64],
    sum_left: &mut [f64],
    n_left: &mut [f64],
) {
    sum_left.fill(0.0);
    n_left.fill(0.0);
    let mut pass = LeftSums {
        d,
        threshold,
        sum_left,
        n_left,
    };
    by_blocks_and_groups(&mut pass, rows, d);
}

#[inline(always)]
fn partition_body(rows: &mut [f64], w: usize, feature: usize, threshold: f64) -> usize {
    let mut left = 0;
    for k in 0..rows.len() / w {
        if rows[k * w + feature] <= threshold {
            if left < k {
                let (head, tail) = rows.split_at_mut(k * w);
                swap_rows(&mut head[left * w..(left + 1) * w], &mut tail[..w]);
            }
            left += 1;
        }
    }
    left
}

/// `a.swap_with_slice(b)` four values a move: the library's swap moves one value at a time
/// for a length known only at run time.
#[inline(always)]
fn swap_rows(a: &mut [f64], b: &mut [f64]) {
    let mut a4 = a.chunks_exact_mut(4);
    let mut b4 = b.chunks_exact_mut(4);
    for (x, y) in (&mut a4).zip(&mut b4) {
        let t: [f64; 4] = (&*x).try_into().expect("four values");
        x.copy_from_slice(y);
        y.copy_from_slice(&t);
    }
    a4.into_remainder().swap_with_slice(b4.into_remainder());
}

/// Defines a pass as a function that runs its body compiled for AVX2 where the processor has
/// it and for the baseline elsewhere: the feature condition is written here once.
macro_rules! dispatched {
    ($(#[$doc:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),*) $(-> $ret:ty)? = $body:ident;) => {
        $(#[$doc])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn avx2($($arg: $ty),*) $(-> $ret)? {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the processor has AVX2, checked just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

dispatched! {
    /// Sets `stats` to the rows' (row-major, `d` features then the target) in one pass: the
    /// sums in row order, and every feature's range if `ranges` (a node that may split
    /// needs both, one that may not only the sums).
    pub(super) fn measure(rows: &[f64], d: usize, stats: &mut NodeStats, ranges: bool) = measure_body;
}

dispatched! {
    /// Per feature, Σ y and the count of the rows with `x[f] <= threshold[f]` (a feature not
    /// drawn has threshold −∞ and sends no row left), each summed in row order.
    pub(super) fn left_sums(rows: &[f64], d: usize, threshold: &[f64], sum_left: &mut [f64], n_left: &mut [f64]) = left_sums_body;
}

dispatched! {
    /// Moves the rows with `x[feature] <= threshold` before the others, by swapping each such
    /// row with the first row that goes right (the order an index partition gives), and
    /// returns how many go left.
    pub(super) fn partition(rows: &mut [f64], w: usize, feature: usize, threshold: f64) -> usize = partition_body;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;
    use rand::Rng as _;

    /// Rows with repeated values, values on the thresholds and negative targets, for `d`
    /// features, `n` rows.
    fn rows(n: usize, d: usize, seed: u64) -> Vec<f64> {
        let mut rng = derive(seed, &[]);
        let mut v = Vec::with_capacity(n * (d + 1));
        for _ in 0..n {
            for _ in 0..d {
                v.push(match rng.random_range(0..4) {
                    0 => rng.random_range(-3..3) as f64 * 0.5,
                    _ => rng.random::<f64>() * 4.0 - 2.0,
                });
            }
            v.push(rng.random::<f64>() * 10.0 - 7.0);
        }
        v
    }

    /// The plain forms, one accumulator per feature in memory, as the builder had them.
    fn plain_sums_and_ranges(rows: &[f64], d: usize) -> (f64, f64, Vec<f64>, Vec<f64>) {
        let (mut lo, mut hi) = (vec![f64::INFINITY; d], vec![f64::NEG_INFINITY; d]);
        let (mut sum, mut sum_sq) = (0.0, 0.0);
        for r in rows.chunks_exact(d + 1) {
            for f in 0..d {
                lo[f] = if r[f] < lo[f] { r[f] } else { lo[f] };
                hi[f] = if r[f] > hi[f] { r[f] } else { hi[f] };
            }
            sum += r[d];
            sum_sq += r[d] * r[d];
        }
        (sum, sum_sq, lo, hi)
    }

    fn plain_left_sums(rows: &[f64], d: usize, threshold: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let (mut sl, mut nl) = (vec![0.0; d], vec![0.0; d]);
        for r in rows.chunks_exact(d + 1) {
            for f in 0..d {
                let m = if r[f] <= threshold[f] { 1.0 } else { 0.0 };
                sl[f] += m * r[d];
                nl[f] += m;
            }
        }
        (sl, nl)
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn the_blocked_passes_give_the_plain_passes_bits_for_every_width_and_length() {
        // Widths that exercise each group size and its tails, lengths below, at and past a
        // block, and a node of one row.
        for d in [1, 2, 3, 5, 8, 13, 26, 40] {
            for n in [1, 7, 64, 65, 300] {
                let data = rows(n, d, (d * 1000 + n) as u64);
                let (psum, psq, plo, phi) = plain_sums_and_ranges(&data, d);
                // Measured over stats that held another node's.
                let mut stats = NodeStats::new(d);
                measure(&rows(9, d, 1), d, &mut stats, true);
                measure(&data, d, &mut stats, true);
                assert_eq!(
                    (stats.sum.to_bits(), stats.sum_sq.to_bits()),
                    (psum.to_bits(), psq.to_bits())
                );
                assert_eq!((bits(&stats.lo), bits(&stats.hi)), (bits(&plo), bits(&phi)));
                let mut sums_only = NodeStats::new(d);
                measure(&data, d, &mut sums_only, false);
                assert_eq!(
                    (sums_only.sum.to_bits(), sums_only.sum_sq.to_bits()),
                    (psum.to_bits(), psq.to_bits())
                );
                assert_eq!(sums_only.lo, vec![f64::INFINITY; d], "no ranges asked");
                // Thresholds inside the range, on a repeated value, and −∞ (not drawn).
                let threshold: Vec<f64> = (0..d)
                    .map(|f| match f % 3 {
                        0 => 0.5,
                        1 => f64::NEG_INFINITY,
                        _ => (plo[f] + phi[f]) / 2.0,
                    })
                    .collect();
                let (mut sl, mut nl) = (vec![9.0; d], vec![9.0; d]);
                left_sums(&data, d, &threshold, &mut sl, &mut nl);
                let (psl, pnl) = plain_left_sums(&data, d, &threshold);
                // The baseline build of the same code, which an AVX2 processor never runs.
                let (mut bsl, mut bnl) = (vec![0.0; d], vec![0.0; d]);
                left_sums_body(&data, d, &threshold, &mut bsl, &mut bnl);
                assert_eq!((bits(&bsl), bits(&bnl)), (bits(&psl), bits(&pnl)));
                let mut baseline = NodeStats::new(d);
                measure_body(&data, d, &mut baseline, true);
                assert_eq!(
                    (bits(&baseline.lo), bits(&baseline.hi)),
                    (bits(&plo), bits(&phi))
                );
                assert_eq!(baseline.sum_sq.to_bits(), psq.to_bits());
                assert_eq!(
                    (bits(&sl), bits(&nl)),
                    (bits(&psl), bits(&pnl)),
                    "d {d}, n {n}"
                );
            }
        }
    }

    #[test]
    fn the_partition_keeps_the_order_of_an_index_partition() {
        let (d, n) = (5, 300);
        let w = d + 1;
        let mut data = rows(n, d, 3);
        // Tag each row by its index in the target, to follow where it goes.
        for (i, r) in data.chunks_exact_mut(w).enumerate() {
            r[d] = i as f64;
        }
        let (feature, threshold) = (2, 0.0);
        let goes_left: Vec<bool> = data
            .chunks_exact(w)
            .map(|r| r[feature] <= threshold)
            .collect();
        // The same swaps on the row indices alone.
        let mut order: Vec<usize> = (0..n).collect();
        let mut left = 0;
        for k in 0..n {
            if goes_left[order[k]] {
                order.swap(left, k);
                left += 1;
            }
        }
        let original = data.clone();
        let mut baseline = data.clone();
        assert_eq!(partition(&mut data, w, feature, threshold), left);
        assert_eq!(partition_body(&mut baseline, w, feature, threshold), left);
        assert_eq!(
            bits(&baseline),
            bits(&data),
            "the baseline build moves rows alike"
        );
        let got: Vec<usize> = data.chunks_exact(w).map(|r| r[d] as usize).collect();
        assert_eq!(got, order);
        for (to, &from) in data.chunks_exact(w).zip(&got) {
            assert_eq!(to, &original[from * w..(from + 1) * w], "rows move whole");
        }
        assert!(got[..left].iter().all(|&i| goes_left[i]));
        assert!(got[left..].iter().all(|&i| !goes_left[i]));
    }
}
