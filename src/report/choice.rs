//! The choices an experiment makes, each on the validation contexts: which FQI variant and
//! iteration, which fixed α, which trust-region δ, which HOOF bound. The report shows the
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
pub const FAMILIES: [Family; 4] = [
    Family {
        label: "the learned rule (FQI variant and iteration)",
        key: "fqi",
        member: |n| n.starts_with("fqi"),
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
