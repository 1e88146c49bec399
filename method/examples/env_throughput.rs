//! Environment stepping speed on one thread, for `envs_vs_gymnasium.py`.
//!
//! ```text
//! cargo run --release -q -p metastep-method --example env_throughput -- --env cartpole --steps 2000000
//! ```
//! Steps the environment with uniformly random actions, resetting on termination or at the
//! horizon (a fresh context each episode), and prints `{"steps": N, "seconds": …}` as the last
//! line, timed inside the process.

use clap::Parser;
use metastep_method::env::{self, cartpole, EnvKind, EnvParams};
use metastep_method::rng;
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// nav2d, minigolf or cartpole.
    #[arg(long, default_value = "cartpole")]
    env: EnvKind,
    /// Steps to take.
    #[arg(long, default_value_t = 2_000_000)]
    steps: u64,
    /// CartPoles stepped side by side (CartPole only): 1 is a single environment.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    lanes: u16,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn main() {
    let args = Args::parse();
    let mut rng = rng::derive(args.seed, &[]);
    let start = Instant::now();
    let (episodes, checksum) = match args.env {
        EnvKind::Cartpole => cartpole::random_pushes(args.steps, args.lanes.into(), &mut rng),
        kind => env::random_steps(&mut *kind.make(&EnvParams::default()), args.steps, &mut rng),
    };
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "env": args.env.name(),
            "steps": args.steps,
            "seconds": seconds,
            "steps_per_s": args.steps as f64 / seconds,
            "episodes": episodes,
            "checksum": checksum,
        })
    );
}
