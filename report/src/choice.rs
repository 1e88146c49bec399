//! The choices an experiment makes, each on the validation contexts: which FQI variant and
//! iteration, which fixed α, which trust-region δ, which line-search δ, which KL target,
//! which HOOF bound. The report shows the
//! chosen row of each family on the test contexts, which no choice looked at.

use super::method_stats::MethodStats;
use super::stats::Estimate;

/// A family of rows of which an experiment reports one, chosen on validation.
pub struct Family {
    /// What was chosen, for the report ("fixed α", …).
    pub label: &'static str,
    /// The short name of the family in `summary.csv`'s `chosen` column.
    pub key: &'static str,
    /// Whether a method belongs to the family.
    pub member: fn(&str) -> bool,
}

/// The families, the learned rule's first.
pub const FAMILIES: [Family; 6] = [
    Family {
        label: "the learned rule (FQI variant and iteration)",
        key: "fqi",
        member: |n| n.starts_with("fqi") || metastep_common::pretrained::is_shipped(n),
    },
    Family {
        label: "fixed α",
        key: "fixed",
        member: |n| n.starts_with("fixed("),
    },
    Family {
        label: "trust region δ",
        key: "kl",
        member: |n| n.starts_with("kl("),
    },
    Family {
        label: "line search δ",
        key: "ls",
        member: |n| n.starts_with("ls("),
    },
    Family {
        label: "KL-adaptive target",
        key: "kla",
        member: |n| n.starts_with("kl-adaptive("),
    },
    Family {
        label: "HOOF's KL bound",
        key: "hoof",
        member: |n| n.starts_with("hoof"),
    },
];

/// The row chosen for a family: its test statistics, and the validation mean J it was
/// chosen by (none without a validation split).
pub struct Choice<'a> {
    /// The family.
    pub family: &'static Family,
    /// The chosen method's test statistics.
    pub method: &'a MethodStats,
    /// Its mean J on the validation contexts.
    pub validation: Option<Estimate>,
}

/// The choice of each family that has rows: the highest validation mean J; without a
/// validation split, the thesis's FQI row (`thesis`) for the learned rule, and for the
/// baselines the highest mean J on the reported contexts (which the report flags).
pub fn choose<'a>(
    test: &'a [MethodStats],
    validation: &[MethodStats],
    thesis: &str,
) -> Vec<Choice<'a>> {
    let on_validation = |name: &str| validation.iter().find(|s| s.name == name).map(|s| s.mean_j);
    FAMILIES
        .iter()
        .filter_map(|family| {
            let members = test.iter().filter(|s| (family.member)(&s.name));
            let method = if validation.is_empty() {
                if family.key == "fqi" {
                    test.iter().find(|s| s.name == thesis)
                } else {
                    members.max_by(|a, b| a.mean_j.mean.total_cmp(&b.mean_j.mean))
                }
            } else {
                members
                    .filter_map(|s| on_validation(&s.name).map(|v| (s, v.mean)))
                    .filter(|(_, v)| v.is_finite())
                    .max_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|(s, _)| s)
            }?;
            Some(Choice {
                family,
                method,
                validation: on_validation(&method.name),
            })
        })
        .collect()
}

/// Spearman's rank correlation between two paired samples (average ranks for ties); NaN
/// for fewer than three pairs or a sample without spread. The report gives it for the
/// learned rule's candidates' validation and test means: how well validation ranks them.
pub fn spearman(pairs: &[(f64, f64)]) -> f64 {
    if pairs.len() < 3 {
        return f64::NAN;
    }
    let ranks = |v: Vec<f64>| -> Vec<f64> {
        let mut order: Vec<usize> = (0..v.len()).collect();
        order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
        let mut r = vec![0.0; v.len()];
        let mut i = 0;
        while i < order.len() {
            let mut j = i;
            while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
                j += 1;
            }
            for &k in &order[i..=j] {
                r[k] = (i + j) as f64 / 2.0;
            }
            i = j + 1;
        }
        r
    };
    let a = ranks(pairs.iter().map(|p| p.0).collect());
    let b = ranks(pairs.iter().map(|p| p.1).collect());
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (ma, mb) = (mean(&a), mean(&b));
    let cov: f64 = a.iter().zip(&b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let var = |v: &[f64], m: f64| v.iter().map(|x| (x - m) * (x - m)).sum::<f64>();
    cov / (var(&a, ma) * var(&b, mb)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::spearman;

    #[test]
    fn spearman_ranks_and_ties() {
        let same = [(1.0, 10.0), (2.0, 20.0), (3.0, 35.0), (4.0, 36.0)];
        assert!((spearman(&same) - 1.0).abs() < 1e-12);
        let reversed = [(1.0, 4.0), (2.0, 3.0), (3.0, 2.0), (4.0, 1.0)];
        assert!((spearman(&reversed) + 1.0).abs() < 1e-12);
        // Ranks (1, 2, 3, 4) against (1.5, 1.5, 3, 4): ρ = 4.5 / sqrt(5 · 4.5).
        let tied = [(1.0, 7.0), (2.0, 7.0), (3.0, 8.0), (4.0, 9.0)];
        assert!((spearman(&tied) - 4.5 / (5.0f64 * 4.5).sqrt()).abs() < 1e-12);
        assert!(spearman(&same[..2]).is_nan());
    }
}
