//! The environment contract (`env::conformance`): the three built-in environments keep it,
//! and environments that break one property each are caught, the message naming it.

use metastep_method::env::conformance::{self, Broken, Options};
use metastep_method::env::{ActionSpace, ContextSpace, Env, EnvKind, EnvParams, Transition};
use metastep_method::rng::Rng;
use rand::Rng as _;
use std::sync::atomic::{AtomicU64, Ordering};

#[test]
fn the_built_in_environments_keep_the_contract() {
    let params = EnvParams::default();
    for kind in EnvKind::ALL {
        conformance::check(&|| kind.make(&params), &Options::default())
            .unwrap_or_else(|e| panic!("{kind}: {e}"));
    }
}

/// A one-dimensional point pushed by its action towards the context; `fault` breaks one
/// property of the contract.
struct Point {
    x: [f64; 1],
    goal: f64,
    fault: Fault,
    /// Carried across episodes by the leaky variant.
    carried: f64,
}

#[derive(Clone, Copy)]
enum Fault {
    None,
    /// Draws noise from a process-wide counter instead of the stream it is given.
    OwnRandomness,
    /// Forgets to clear part of its state on reset.
    LeaksState,
    /// Returns NaN from the sixth step of an episode on.
    NanReward,
}

static OUTSIDE: AtomicU64 = AtomicU64::new(1);

impl Env for Point {
    fn obs_dim(&self) -> usize {
        1
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous { dim: 1 }
    }
    fn horizon(&self) -> usize {
        20
    }
    fn discount(&self) -> f64 {
        0.99
    }
    fn context_space(&self) -> ContextSpace {
        ContextSpace {
            low: vec![-1.0],
            high: vec![1.0],
        }
    }
    fn reset(&mut self, context: &[f64], rng: &mut Rng) {
        self.goal = context[0];
        self.x = [rng.random_range(-0.1..0.1)];
        if !matches!(self.fault, Fault::LeaksState) {
            self.carried = 0.0;
        }
    }
    fn step(&mut self, action: &[f64], rng: &mut Rng) -> Transition {
        let noise = match self.fault {
            Fault::OwnRandomness => (OUTSIDE.fetch_add(1, Ordering::Relaxed) % 7) as f64 * 1e-3,
            _ => rng.random_range(-0.01..0.01),
        };
        self.carried += 0.01;
        self.x[0] += action[0].clamp(-1.0, 1.0) * 0.1 + noise + self.carried * 1e-3;
        let reward = -(self.x[0] - self.goal).abs();
        let reward = match self.fault {
            Fault::NanReward if self.carried > 0.055 => f64::NAN,
            _ => reward,
        };
        Transition {
            reward,
            done: (self.x[0] - self.goal).abs() < 0.01,
        }
    }
    fn observation(&self) -> &[f64] {
        &self.x
    }
}

fn point(fault: Fault) -> impl Fn() -> Box<dyn Env> {
    move || {
        Box::new(Point {
            x: [0.0],
            goal: 0.0,
            fault,
            carried: 0.0,
        })
    }
}

#[test]
fn a_well_behaved_environment_of_ones_own_keeps_the_contract() {
    conformance::check(&point(Fault::None), &Options::default()).unwrap();
}

#[test]
fn an_environment_with_randomness_of_its_own_is_not_deterministic() {
    let err = conformance::check(&point(Fault::OwnRandomness), &Options::default()).unwrap_err();
    assert!(matches!(err, Broken::NonDeterministic(_)), "{err}");
    let message = err.to_string();
    assert!(
        message.contains("not deterministic given (context, stream)"),
        "{message}"
    );
    assert!(message.contains("two fresh instances differ"), "{message}");
}

#[test]
fn an_environment_that_keeps_state_across_resets_is_caught() {
    let err = conformance::check(&point(Fault::LeaksState), &Options::default()).unwrap_err();
    assert!(
        err.to_string().contains("state leaks across episodes"),
        "{err}"
    );
}

#[test]
fn a_non_finite_reward_is_caught_with_its_step() {
    let err = conformance::check(&point(Fault::NanReward), &Options::default()).unwrap_err();
    assert!(matches!(err, Broken::NonFinite(_)), "{err}");
    assert!(err.to_string().contains("reward NaN at step"), "{err}");
}
