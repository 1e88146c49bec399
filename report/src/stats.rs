//! Means over seeds with 95% Student-t intervals.

/// The 97.5% quantile of Student's t with `df` degrees of freedom: the half-width factor of
/// a two-sided 95% interval.
pub fn t975(df: usize) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    StudentsT::new(0.0, 1.0, df as f64)
        .expect("df ≥ 1 is a valid Student-t")
        .inverse_cdf(0.975)
}

/// A mean over seeds with the half-width of its 95% confidence interval (NaN with fewer
/// than two seeds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// The mean.
    pub mean: f64,
    /// Half-width of the 95% Student-t interval.
    pub half: f64,
}

impl Estimate {
    /// The mean and 95% interval of `values` (NaNs left out).
    pub fn of(values: &[f64]) -> Estimate {
        let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        let n = v.len();
        if n == 0 {
            return Estimate {
                mean: f64::NAN,
                half: f64::NAN,
            };
        }
        let mean = v.iter().sum::<f64>() / n as f64;
        if n < 2 {
            return Estimate {
                mean,
                half: f64::NAN,
            };
        }
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let t = t975(n - 1);
        Estimate {
            mean,
            half: t * (var / n as f64).sqrt(),
        }
    }
    /// Lower end of the interval.
    pub fn low(&self) -> f64 {
        self.mean - self.half
    }
    /// Upper end of the interval.
    pub fn high(&self) -> f64 {
        self.mean + self.half
    }
    /// Whether this interval lies wholly above `other`'s.
    pub fn above(&self, other: &Estimate) -> bool {
        self.low() > other.high()
    }
    /// `mean ± half`, or the mean alone without an interval.
    pub fn show(&self) -> String {
        if self.half.is_finite() {
            format!("{:.3} ± {:.3}", self.mean, self.half)
        } else {
            format!("{:.3}", self.mean)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn student_t_interval() {
        let e = Estimate::of(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(e.mean, 3.0);
        // s = √2.5, t(0.975, 4) = 2.7764451051977987.
        assert!((e.half - 2.776_445_105_197_799 * (2.5f64 / 5.0).sqrt()).abs() < 1e-9);
        // Past the old 30-row table it goes on falling towards 1.96 (no jump).
        assert!((t975(9) - 2.262_157_162_798_2).abs() < 1e-9);
        assert!((t975(40) - 2.021_075_390_306_3).abs() < 1e-9);
        assert!(t975(30) > t975(31) && t975(31) > 1.96);
        assert!(Estimate::of(&[7.0]).half.is_nan());
        assert!(Estimate::of(&[]).mean.is_nan());
        let (a, b) = (
            Estimate {
                mean: 5.0,
                half: 1.0,
            },
            Estimate {
                mean: 2.0,
                half: 1.5,
            },
        );
        assert!(a.above(&b) && !b.above(&a));
    }
}
