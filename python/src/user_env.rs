//! A gymnasium environment of the user's as a metastep [`Env`]: every step calls back into
//! Python (holding the GIL only for that call); the method around it runs in Rust.
//!
//! The contract holds if the user's environment is a function of its `reset` seed and the
//! context `configure` gave it: the seed comes from the episode's random stream, so every
//! method of an evaluation faces the same tasks and trajectories. An exception in the
//! user's code ends the episode (reward NaN, which the method refuses as non-finite) and is
//! kept, to be raised when the pipeline returns.

use metastep_method::env::{ActionSpace, ContextSpace, Env, Transition};
use metastep_method::rng::Rng;
use numpy::{IntoPyArray, PyReadonlyArray1};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rand::Rng as _;
use std::sync::{Arc, Mutex};

/// The first exception the user's code raised, shared by every instance of one pipeline.
pub type Raised = Arc<Mutex<Option<PyErr>>>;

/// What is fixed of the user's environment: its shapes, horizon, discount, context box.
#[derive(Debug, Clone)]
pub struct Shape {
    pub obs_dim: usize,
    pub action: ActionSpace,
    pub horizon: usize,
    pub discount: f64,
    pub context: ContextSpace,
}

impl Shape {
    /// The shapes of `env`'s spaces: a 1-D `Box` observation, a 1-D `Box` or a `Discrete`
    /// action space.
    pub fn probe(env: &Bound<'_, PyAny>) -> PyResult<(usize, ActionSpace)> {
        let err = |what: String| pyo3::exceptions::PyValueError::new_err(what);
        let obs_shape: Vec<usize> = env
            .getattr("observation_space")?
            .getattr("shape")?
            .extract()?;
        let [obs_dim] = obs_shape[..] else {
            return Err(err(format!(
                "the observation space must be a 1-D Box, its shape is {obs_shape:?}"
            )));
        };
        let space = env.getattr("action_space")?;
        let action = match space.getattr("n") {
            Ok(n) => ActionSpace::Discrete { n: n.extract()? },
            Err(_) => match space.getattr("shape")?.extract::<Vec<usize>>()?[..] {
                [dim] => ActionSpace::Continuous { dim },
                ref other => {
                    return Err(err(format!(
                        "the action space must be a 1-D Box or Discrete, its shape is {other:?}"
                    )))
                }
            },
        };
        Ok((obs_dim, action))
    }
}

/// One instance of the user's environment.
pub struct UserEnv {
    env: Py<PyAny>,
    configure: Py<PyAny>,
    shape: Shape,
    obs: Vec<f64>,
    raised: Raised,
}

impl UserEnv {
    /// A fresh instance from the user's `make_env()`.
    pub fn make(
        make_env: &Py<PyAny>,
        configure: &Py<PyAny>,
        shape: &Shape,
        raised: &Raised,
    ) -> Self {
        let env = Python::attach(|py| match make_env.call0(py) {
            Ok(env) => env,
            Err(e) => {
                keep(raised, e);
                py.None()
            }
        });
        UserEnv {
            env,
            configure: Python::attach(|py| configure.clone_ref(py)),
            obs: vec![f64::NAN; shape.obs_dim],
            shape: shape.clone(),
            raised: Arc::clone(raised),
        }
    }

    /// The observation of a `reset` or `step` result, of the declared length.
    fn take_obs(&mut self, obs: &Bound<'_, PyAny>) -> PyResult<()> {
        let np = obs.py().import("numpy")?;
        let array = np
            .call_method1("asarray", (obs, "float64"))?
            .call_method0("ravel")?;
        let array: PyReadonlyArray1<f64> = array.extract()?;
        let v = array.as_array().to_vec();
        if v.len() != self.shape.obs_dim {
            return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "the environment returned an observation of {} values, its space has {}",
                v.len(),
                self.shape.obs_dim
            )));
        }
        self.obs = v;
        Ok(())
    }

    fn fail(&mut self, e: PyErr) -> Transition {
        keep(&self.raised, e);
        self.obs.fill(f64::NAN);
        Transition {
            reward: f64::NAN,
            done: true,
        }
    }
}

fn keep(raised: &Raised, e: PyErr) {
    let mut first = raised.lock().unwrap_or_else(|p| p.into_inner());
    first.get_or_insert(e);
}

impl Env for UserEnv {
    fn obs_dim(&self) -> usize {
        self.shape.obs_dim
    }
    fn action_space(&self) -> ActionSpace {
        self.shape.action
    }
    fn horizon(&self) -> usize {
        self.shape.horizon
    }
    fn discount(&self) -> f64 {
        self.shape.discount
    }
    fn context_space(&self) -> ContextSpace {
        self.shape.context.clone()
    }
    fn reset(&mut self, context: &[f64], rng: &mut Rng) {
        let seed: u64 = rng.random::<u64>() >> 1;
        let result = Python::attach(|py| -> PyResult<()> {
            let env = self.env.bind(py);
            self.configure
                .call1(py, (env, context.to_vec().into_pyarray(py)))?;
            let kwargs = PyDict::new(py);
            kwargs.set_item("seed", seed)?;
            let out = env.call_method("reset", (), Some(&kwargs))?;
            let obs = out.get_item(0)?;
            self.take_obs(&obs)
        });
        if let Err(e) = result {
            self.fail(e);
        }
    }
    fn step(&mut self, action: &[f64], _rng: &mut Rng) -> Transition {
        let result = Python::attach(|py| -> PyResult<Transition> {
            let a: Py<PyAny> = match self.shape.action {
                ActionSpace::Discrete { .. } => {
                    (action[0] as i64).into_pyobject(py)?.into_any().unbind()
                }
                ActionSpace::Continuous { .. } => {
                    action.to_vec().into_pyarray(py).into_any().unbind()
                }
            };
            let out = self.env.bind(py).call_method1("step", (a,))?;
            let reward: f64 = out.get_item(1)?.extract()?;
            let done = out.get_item(2)?.is_truthy()? || out.get_item(3)?.is_truthy()?;
            self.take_obs(&out.get_item(0)?)?;
            Ok(Transition { reward, done })
        });
        result.unwrap_or_else(|e| self.fail(e))
    }
    fn observation(&self) -> &[f64] {
        &self.obs
    }
}
