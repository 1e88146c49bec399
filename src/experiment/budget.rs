//! Where an experiment's time goes: per phase (the per-context optimum, generation, refits,
//! scoring, the hindsight ceiling, reports) its wall seconds, the CPU seconds of this
//! process and of the jobs' processes, and the environment steps it made; and the
//! environment's own speed on the same machine, so that any experiment folder tells how far
//! it ran from its floor (every step at that speed on every core).

use metastep_method::config::Config;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// What one phase cost.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PhaseCost {
    /// Wall seconds.
    pub seconds: f64,
    /// CPU seconds of this process and of the job processes it started (user and system).
    pub cpu_seconds: f64,
    /// Environment steps made, in this process and in the jobs' samplers and evaluators.
    pub env_steps: u64,
}

impl PhaseCost {
    /// Adds `other` to this cost.
    pub fn add(&mut self, other: PhaseCost) {
        self.seconds += other.seconds;
        self.cpu_seconds += other.cpu_seconds;
        self.env_steps += other.env_steps;
    }

    /// CPU seconds per wall second and core: 1 when every core was busy throughout.
    pub fn utilisation(&self, cores: usize) -> f64 {
        self.cpu_seconds / (self.seconds * cores.max(1) as f64)
    }
}

/// An experiment's budget as `experiment.json` records it, summed over its seeds (and over
/// the launches of a resumed experiment).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// Environment steps in all.
    pub env_steps: u64,
    /// Each phase's cost, by name.
    pub phases: BTreeMap<String, PhaseCost>,
    /// The cores the experiment ran on.
    pub cores: usize,
    /// The environment's own speed on one core of this machine, in steps per second
    /// (uniformly random actions through the environment's interface, measured when the
    /// last seed was scored).
    pub env_steps_per_s: Option<f64>,
}

impl Budget {
    /// Adds `cost` to phase `phase`.
    pub fn add(&mut self, phase: &str, cost: PhaseCost) {
        self.env_steps += cost.env_steps;
        self.phases.entry(phase.to_string()).or_default().add(cost);
    }

    /// The floor of `env_steps`: each at the environment's own speed, on every core.
    pub fn floor_seconds(&self, env_steps: u64) -> Option<f64> {
        let speed = self.env_steps_per_s?;
        (speed > 0.0).then(|| env_steps as f64 / (speed * self.cores.max(1) as f64))
    }
}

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
