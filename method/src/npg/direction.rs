//! The natural direction: `(F + δI) x = ∇J` solved by conjugate gradient, normalised to a
//! unit step, or held back by the zero-gradient guard.

use super::batch::BatchEstimate;
use crate::{Error, Result};

/// Solves `(A + δI) x = b` for a symmetric positive semi-definite `A` (`p × p` row-major) by
/// conjugate gradient, stopping after `max_iter` iterations or when ‖r‖² ≤ 1e-20·‖b‖².
pub fn conjugate_gradient(a: &[f64], b: &[f64], damping: f64, max_iter: usize) -> Vec<f64> {
    let p = b.len();
    let apply = |v: &[f64], out: &mut [f64]| {
        for (i, o) in out.iter_mut().enumerate() {
            *o = damping * v[i]
                + a[i * p..(i + 1) * p]
                    .iter()
                    .zip(v)
                    .map(|(x, y)| x * y)
                    .sum::<f64>();
        }
    };
    let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(x, y)| x * y).sum::<f64>();
    let mut x = vec![0.0; p];
    let mut r = b.to_vec();
    let mut d = r.clone();
    let mut ad = vec![0.0; p];
    let mut rr = dot(&r, &r);
    let stop = 1e-20 * rr;
    for _ in 0..max_iter {
        if rr <= stop || rr == 0.0 {
            break;
        }
        apply(&d, &mut ad);
        let dad = dot(&d, &ad);
        if dad <= 0.0 {
            break;
        }
        let alpha = rr / dad;
        for i in 0..p {
            x[i] += alpha * d[i];
            r[i] -= alpha * ad[i];
        }
        let rr_new = dot(&r, &r);
        let beta = rr_new / rr;
        rr = rr_new;
        for i in 0..p {
            d[i] = r[i] + beta * d[i];
        }
    }
    x
}

/// The update direction of one meta-step.
#[derive(Debug, Clone, PartialEq)]
pub enum Direction {
    /// The normalized natural gradient `x/‖x‖`.
    Step(Vec<f64>),
    /// ‖x‖ fell below the guard: no step is taken.
    Guarded {
        /// The norm that was too small.
        norm: f64,
    },
}

/// The normalized natural gradient of `est`, or [`Direction::Guarded`] below `guard`.
pub fn natural_direction(
    est: &BatchEstimate,
    damping: f64,
    guard: f64,
    cg_iterations: usize,
) -> Result<Direction> {
    let x = conjugate_gradient(&est.fisher, &est.grad, damping, cg_iterations);
    let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !norm.is_finite() {
        return Err(Error::NonFinite {
            what: "natural gradient",
        });
    }
    if norm <= guard || norm == 0.0 {
        return Ok(Direction::Guarded { norm });
    }
    Ok(Direction::Step(x.into_iter().map(|v| v / norm).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::derive;

    #[test]
    fn conjugate_gradient_matches_direct_solve() {
        let mut rng = derive(5, &[]);
        for p in [1, 2, 5, 6, 9] {
            let m = crate::policy::InitDist::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .sample(p * p, &mut rng);
            let mat = nalgebra::DMatrix::from_row_slice(p, p, &m);
            let spd = &mat * mat.transpose() + nalgebra::DMatrix::identity(p, p) * 0.1;
            let b = crate::policy::InitDist::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .sample(p, &mut rng);
            let damping = 1e-3;
            let a: Vec<f64> = (0..p * p).map(|k| spd[(k / p, k % p)]).collect();
            let x = conjugate_gradient(&a, &b, damping, 10 * p);
            let direct = (spd + nalgebra::DMatrix::identity(p, p) * damping)
                .lu()
                .solve(&nalgebra::DVector::from_column_slice(&b))
                .unwrap();
            for i in 0..p {
                assert!(
                    (x[i] - direct[i]).abs() < 1e-8 * (1.0 + direct[i].abs()),
                    "p={p}: {x:?} vs {direct}"
                );
            }
        }
    }

    #[test]
    fn natural_direction_has_unit_norm_and_guard_holds_round_off() {
        let est = BatchEstimate {
            j: 0.0,
            grad: vec![0.3, -2.0, 0.7],
            fisher: vec![2.0, 0.1, 0.0, 0.1, 1.0, 0.2, 0.0, 0.2, 0.5],
        };
        match natural_direction(&est, 1e-3, 1e-8, 50).unwrap() {
            Direction::Step(d) => {
                assert!((d.iter().map(|v| v * v).sum::<f64>().sqrt() - 1.0).abs() < 1e-12)
            }
            other => panic!("expected a step, got {other:?}"),
        }
        let tiny = BatchEstimate {
            grad: vec![1e-16, 0.0, -1e-16],
            ..est.clone()
        };
        assert!(matches!(
            natural_direction(&tiny, 1e-3, 1e-8, 50).unwrap(),
            Direction::Guarded { .. }
        ));
        let nan = BatchEstimate {
            grad: vec![f64::NAN, 0.0, 0.0],
            ..est
        };
        assert!(matches!(
            natural_direction(&nan, 1e-3, 1e-8, 50),
            Err(Error::NonFinite { .. })
        ));
    }
}
