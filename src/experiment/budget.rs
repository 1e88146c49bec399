//! Measuring where an experiment's time goes: a phase's wall seconds, the CPU seconds of this
//! process and of the jobs' processes, and the environment steps it made; and the
//! environment's own speed on the same machine, so that any experiment folder tells how far
//! it ran from its floor (every step at that speed on every core). What is measured is
//! recorded as `metastep_common::experiment::Budget`.

use metastep_common::experiment::PhaseCost;
use metastep_method::config::Config;
use std::time::{Duration, Instant};

/// Measures a phase from its start.
pub struct Meter {
    started: Instant,
    cpu: f64,
    env_steps: u64,
}

impl Meter {
    /// Starts measuring now.
    pub fn start() -> Meter {
        Meter {
            started: Instant::now(),
            cpu: cpu_seconds(),
            env_steps: metastep_method::npg::env_steps(),
        }
    }

    /// The cost since the start: this process's steps and `job_env_steps` that the jobs'
    /// processes reported.
    pub fn stop(&self, job_env_steps: u64) -> PhaseCost {
        PhaseCost {
            seconds: self.started.elapsed().as_secs_f64(),
            cpu_seconds: cpu_seconds() - self.cpu,
            env_steps: metastep_method::npg::env_steps() - self.env_steps + job_env_steps,
        }
    }
}

/// User and system CPU seconds of this process and of its children that have ended.
fn cpu_seconds() -> f64 {
    let of = |who| {
        // SAFETY: getrusage writes one `rusage` into the zeroed struct it is given.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        if unsafe { libc::getrusage(who, &mut usage) } != 0 {
            return 0.0;
        }
        let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        secs(usage.ru_utime) + secs(usage.ru_stime)
    };
    of(libc::RUSAGE_SELF) + of(libc::RUSAGE_CHILDREN)
}

/// The environment's own speed on one core: uniformly random actions through its
/// interface for about `duration`, the best of a few rounds (the floor is what the
/// environment allows, so a round slowed by the machine should not set it).
pub fn env_speed(config: &Config, duration: Duration) -> f64 {
    let mut env = config.task().env;
    let mut rng = metastep_method::rng::derive(config.seed, &[u64::MAX]);
    let mut best: f64 = 0.0;
    let mut steps = 10_000u64;
    let deadline = Instant::now() + duration;
    while Instant::now() < deadline {
        let started = Instant::now();
        metastep_method::env::random_steps(env.as_mut(), steps, &mut rng);
        let seconds = started.elapsed().as_secs_f64();
        best = best.max(steps as f64 / seconds.max(1e-9));
        if seconds < 0.05 {
            steps *= 2;
        }
    }
    best
}

/// The cores this process may run on.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
