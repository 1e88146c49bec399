//! Tests of the parent module.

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
    let m = ExtraTrees::fit(&xtr, &ytr, &params(100, MinSamplesSplit::Fraction(0.01)), 0).unwrap();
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
