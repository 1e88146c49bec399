//! A contextual linear quadratic regulator: the example of an environment of one's own.
//!
//! A point `x` on a line is pushed by `u` toward a target `g`: `x' = x + u`, with the cost
//! `(x' − g)² + r·u²` of each step. The context is `c = (g, r)`: where the target is, and how
//! much pushing costs. The best linear policy is known in closed form per context
//! ([`optimal_gain`]), so a step-size rule's regret to the optimum is exact, not searched.
//!
//! Nothing here edits metastep: the crate implements [`Env`], describes it in an [`EnvSpec`]
//! ([`spec`]), and its binary (`src/main.rs`) is `metastep::main_with` on a registry that
//! holds it, which makes that binary the launcher and every process of a job.

use metastep::{ActionSpace, ContextSpace, Env, EnvSpec, MethodDefaults, Rng, Transition};
use rand::Rng as _;

/// The name configs and `--env` use.
pub const NAME: &str = "lqr";
/// Steps per episode.
pub const HORIZON: usize = 20;
/// Discount γ of the return.
pub const DISCOUNT: f64 = 0.9;
/// Largest push per step (the environment clips actions, as the contract asks).
pub const U_MAX: f64 = 3.0;
/// The point stays in [−X_MAX, X_MAX], so that every reward is bounded.
pub const X_MAX: f64 = 10.0;

/// The regulator. Observation: the position `x`; action: the push `u`.
#[derive(Debug, Clone, Default)]
pub struct Lqr {
    x: [f64; 1],
    target: f64,
    cost_of_push: f64,
}

impl Env for Lqr {
    fn obs_dim(&self) -> usize {
        1
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous { dim: 1 }
    }
    fn horizon(&self) -> usize {
        HORIZON
    }
    fn discount(&self) -> f64 {
        DISCOUNT
    }
    fn context_space(&self) -> ContextSpace {
        // The target g, the cost r of a push.
        ContextSpace {
            low: vec![-2.0, 0.1],
            high: vec![2.0, 1.0],
        }
    }
    fn reset(&mut self, context: &[f64], rng: &mut Rng) {
        self.target = context[0];
        self.cost_of_push = context[1];
        // The start is drawn from the episode's own stream: deterministic given (c, stream).
        self.x = [rng.random_range(-1.0..1.0)];
    }
    fn step(&mut self, action: &[f64], _rng: &mut Rng) -> Transition {
        let u = action[0].clamp(-U_MAX, U_MAX);
        self.x[0] = (self.x[0] + u).clamp(-X_MAX, X_MAX);
        let e = self.x[0] - self.target;
        Transition {
            reward: -(e * e + self.cost_of_push * u * u),
            done: false,
        }
    }
    fn observation(&self) -> &[f64] {
        &self.x
    }
}

/// How metastep knows the regulator: its name, how to make one, the method's defaults on it.
pub fn spec() -> EnvSpec {
    EnvSpec::new(
        NAME,
        |_params| Box::new(Lqr::default()),
        MethodDefaults::for_h_max(1.0),
    )
}

/// The gain `K` of the optimal control `u = −K (x − g)` for the cost of a push `r`, without
/// the horizon (which 20 steps at γ = 0.9 approach: γ²⁰ ≈ 0.12) and without clipping (which
/// the optimum never reaches from the starts and targets of the box).
///
/// With `e = x − g`, the value is `−P e²` where `P = S r / (S + r)`, `S = 1 + γ P` (the
/// scalar Riccati equation of this cost), and `K = S / (S + r)`.
pub fn optimal_gain(cost_of_push: f64) -> f64 {
    let r = cost_of_push;
    let mut p = 0.0;
    for _ in 0..200 {
        let s = 1.0 + DISCOUNT * p;
        p = s * r / (s + r);
    }
    let s = 1.0 + DISCOUNT * p;
    s / (s + r)
}

/// The optimal policy's parameters θ* in metastep's layout `u = θ₀ x + θ₁` for the context
/// `(g, r)`: `θ₀ = −K`, `θ₁ = K g`.
pub fn optimal_theta(context: &[f64]) -> [f64; 2] {
    let k = optimal_gain(context[1]);
    [-k, k * context[0]]
}
