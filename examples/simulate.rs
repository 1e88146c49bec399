//! The long run of the delivery simulator: `cargo run --release --example simulate --
//! --seeds N` simulates histories `--from`..`--from + N` on every core and prints the
//! throughput in histories per second; on a failure, the seed, the invariant and the event
//! trace that reproduces it (`--seed S` prints one history's trace).

use clap::Parser;
use metastep_sim::{simulate, Mutation, Options};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// Histories to simulate.
    #[arg(long, default_value_t = 100_000)]
    seeds: u64,
    /// The first seed.
    #[arg(long, default_value_t = 0)]
    from: u64,
    /// Print the trace of this one seed instead.
    #[arg(long)]
    seed: Option<u64>,
    /// Put a defect in: no-dedup, no-replay or no-window (the simulator must find it).
    #[arg(long, value_parser = mutation)]
    mutation: Option<Mutation>,
    /// Threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
}

fn mutation(s: &str) -> Result<Mutation, String> {
    match s {
        "no-dedup" => Ok(Mutation::NoDedup),
        "no-replay" => Ok(Mutation::NoReplay),
        "no-window" => Ok(Mutation::NoWindow),
        _ => Err(format!("one of no-dedup, no-replay, no-window, not `{s}`")),
    }
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let options = Options {
        mutation: args.mutation,
        trace: false,
    };
    if let Some(seed) = args.seed {
        let outcome = simulate(
            seed,
            &Options {
                trace: true,
                ..options
            },
        );
        println!("{}", outcome.trace.join("\n"));
        println!(
            "seed {seed}: {} events, {:?}, {:?}",
            outcome.events, outcome.counts, outcome.violation
        );
        return std::process::ExitCode::from(u8::from(outcome.violation.is_some()));
    }
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let (next, events, failed) = (
        AtomicU64::new(args.from),
        AtomicU64::new(0),
        AtomicBool::new(false),
    );
    let end = args.from + args.seeds;
    let started = Instant::now();
    let first_failure = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| loop {
                    let seed = next.fetch_add(1, Ordering::Relaxed);
                    if seed >= end || failed.load(Ordering::Relaxed) {
                        return None;
                    }
                    let outcome = simulate(seed, &options);
                    events.fetch_add(outcome.events, Ordering::Relaxed);
                    if outcome.violation.is_some() {
                        failed.store(true, Ordering::Relaxed);
                        return Some(seed);
                    }
                })
            })
            .collect();
        workers.into_iter().filter_map(|w| w.join().unwrap()).min()
    });
    let seconds = started.elapsed().as_secs_f64();
    let done = next.load(Ordering::Relaxed).min(end) - args.from;
    println!(
        "{done} histories, {} events in {seconds:.1} s on {threads} threads: {:.0} histories/s, {:.2} M events/s",
        events.load(Ordering::Relaxed),
        done as f64 / seconds,
        events.load(Ordering::Relaxed) as f64 / seconds / 1e6
    );
    match first_failure {
        None => std::process::ExitCode::SUCCESS,
        Some(seed) => {
            let outcome = simulate(
                seed,
                &Options {
                    trace: true,
                    ..options
                },
            );
            let tail = outcome.trace.len().saturating_sub(200);
            println!("{}", outcome.trace[tail..].join("\n"));
            println!("FAILED seed {seed}: {:?}", outcome.violation);
            println!("reproduce: cargo run --release --example simulate -- --seed {seed}");
            std::process::ExitCode::FAILURE
        }
    }
}
