//! The quick run of the delivery simulator: thousands of histories, each invariant after
//! every event; and each defect put in on purpose is found within the same run.

use metastep_sim::{simulate, Invariant, Mutation, Options, Outcome};

/// Histories of the quick run.
const SEEDS: u64 = 10_000;

/// Runs `seeds` on both cores; the first failing seed (lowest) with its outcome.
fn search(seeds: std::ops::Range<u64>, options: &Options) -> (u64, Option<(u64, Outcome)>) {
    let threads = 2u64;
    let results: Vec<(u64, Option<(u64, Outcome)>)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let seeds = seeds.clone();
                scope.spawn(move || {
                    let mut events = 0;
                    for seed in seeds.filter(|s| s % threads == k) {
                        let outcome = simulate(seed, options);
                        events += outcome.events;
                        if outcome.violation.is_some() {
                            return (events, Some((seed, outcome)));
                        }
                    }
                    (events, None)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let events = results.iter().map(|r| r.0).sum();
    let failure = results
        .into_iter()
        .filter_map(|r| r.1)
        .min_by_key(|(seed, _)| *seed);
    (events, failure)
}

#[test]
fn ten_thousand_histories_keep_every_invariant() {
    let (events, failure) = search(0..SEEDS, &Options::default());
    if let Some((seed, _)) = failure {
        let trace = simulate(
            seed,
            &Options {
                trace: true,
                ..Options::default()
            },
        );
        panic!(
            "seed {seed}: {:?}\n{}",
            trace.violation,
            trace.trace[trace.trace.len().saturating_sub(60)..].join("\n")
        );
    }
    assert!(
        events > SEEDS * 50,
        "{events} events: the histories are too short to mean much"
    );
}

/// The defect `mutation` is found in the quick run, as a violation of `expected`.
fn found(mutation: Mutation, expected: &[Invariant]) {
    let options = Options {
        mutation: Some(mutation),
        ..Options::default()
    };
    let (_, failure) = search(0..SEEDS, &options);
    let (seed, outcome) =
        failure.unwrap_or_else(|| panic!("{mutation:?} not found in {SEEDS} seeds"));
    let v = outcome.violation.unwrap();
    assert!(
        expected.contains(&v.invariant),
        "{mutation:?} at seed {seed}: {v:?}"
    );
    // The seed reproduces it, event for event.
    let again = simulate(seed, &options);
    assert_eq!(again.violation, Some(v));
}

#[test]
fn a_learner_without_dedup_is_found_logging_twice() {
    found(Mutation::NoDedup, &[Invariant::LoggedTwice]);
}

#[test]
fn a_sampler_that_does_not_replay_is_found_losing_its_gap() {
    found(
        Mutation::NoReplay,
        &[Invariant::AcknowledgedMissing, Invariant::BudgetNotExact],
    );
}

#[test]
fn a_learner_without_the_window_check_is_found_logging_a_forged_tuple() {
    found(Mutation::NoWindow, &[Invariant::NotMade]);
}
