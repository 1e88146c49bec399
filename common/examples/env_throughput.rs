//! Environment stepping speed on one thread, for `envs_vs_gymnasium.py`.
//!
//! ```text
//! cargo run --release -q -p metastep-common --example env_throughput -- --env cartpole --steps 2000000
//! ```
//! Steps the environment with uniformly random actions, resetting on termination or at the
//! horizon (a fresh context each episode), and prints `{"steps": N, "seconds": …}` as the last
//! line, timed inside the process.

use clap::Parser;
use metastep_common::env::{self, cartpole, CartPole, Env, EnvKind, EnvParams};
use metastep_common::rng::{self, Rng};
use rand::RngCore;
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// nav2d, minigolf or cartpole.
    #[arg(long, default_value = "cartpole")]
    env: EnvKind,
    /// Steps to take.
    #[arg(long, default_value_t = 2_000_000)]
    steps: u64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// CartPole through its concrete type, drawing 64 actions per random word.
fn cartpole(steps: u64, rng: &mut Rng) -> (u64, u64) {
    let mut env = CartPole::new();
    let space = env.context_space();
    env.reset(&space.sample(rng), rng);
    let (mut t, mut episodes, mut bits, mut left) = (0usize, 0u64, 0u64, 0u32);
    let mut checksum = 0u64;
    for _ in 0..steps {
        if left == 0 {
            bits = rng.next_u64();
            left = 64;
        }
        let tr = env.push(bits & 1 == 1);
        bits >>= 1;
        left -= 1;
        t += 1;
        if tr.done || t == cartpole::HORIZON {
            checksum = checksum.wrapping_add(t as u64);
            env.reset(&space.sample(rng), rng);
            t = 0;
            episodes += 1;
        }
    }
    (episodes, checksum)
}

/// Any environment through the `Env` trait object.
fn main() {
    let args = Args::parse();
    let mut rng = rng::derive(args.seed, &[]);
    let start = Instant::now();
    let (episodes, checksum) = match args.env {
        EnvKind::Cartpole => cartpole(args.steps, &mut rng),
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
