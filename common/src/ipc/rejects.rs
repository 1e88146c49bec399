//! Counting what a reader refuses: forged or damaged payloads never crash a process, they
//! are counted by kind, by sender and by service, and logged at most once a second.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Payloads a process rejected, by kind of fault, by the publisher that sent them, and by
/// the service they came on. Logging is rate-limited: a flood of garbage is counted, not
/// echoed.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Rejects {
    /// Count per kind of fault (`bad_magic`, `truncated`, …).
    pub by_kind: BTreeMap<String, u64>,
    /// Count per sending publisher.
    pub by_source: BTreeMap<String, u64>,
    /// Count per service (`tuples`, `acks`, `models`, `control`, `scores`).
    pub by_service: BTreeMap<String, u64>,
    #[serde(skip)]
    last_log: Option<std::time::Instant>,
}

impl Rejects {
    /// Counts one rejected payload, logging at most once a second.
    pub fn record(
        &mut self,
        service: &str,
        kind: &str,
        source: &dyn std::fmt::Display,
        detail: &dyn std::fmt::Display,
    ) {
        *self.by_kind.entry(kind.to_string()).or_default() += 1;
        *self.by_source.entry(source.to_string()).or_default() += 1;
        *self.by_service.entry(service.to_string()).or_default() += 1;
        if self
            .last_log
            .is_none_or(|t| t.elapsed() >= std::time::Duration::from_secs(1))
        {
            self.last_log = Some(std::time::Instant::now());
            tracing::warn!(service, kind, %source, %detail, total = self.total(), "rejected payload");
        }
    }

    /// All rejected payloads.
    pub fn total(&self) -> u64 {
        self.by_kind.values().sum()
    }

    /// Adds `other`'s counts to these.
    pub fn add(&mut self, other: &Rejects) {
        for (mine, theirs) in [
            (&mut self.by_kind, &other.by_kind),
            (&mut self.by_source, &other.by_source),
            (&mut self.by_service, &other.by_service),
        ] {
            for (k, v) in theirs {
                *mine.entry(k.clone()).or_default() += v;
            }
        }
    }
}
