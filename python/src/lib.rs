//! `metastep._native`: the Python package's native module, a thin layer over the method
//! crate. Every function reads its arrays as numpy would (`arrays`), checks their shapes and
//! values (a wrong shape or a NaN is a `ValueError` naming the argument, never a crash), and
//! calls the crate; long work (a fit, a batch of greedy steps) runs with the GIL released.
//! The Python side (`metastep/`) adds gymnasium's interfaces on top. (One file past 600
//! lines: one class or function per Python name, each a few lines of conversion around a
//! call into the crate.)

use metastep_common::run::RunDir;
use metastep_common::wire::{self, ModelBlob};
use metastep_method::config::{meta_step_value, FqiConfig, FqiTarget, MetaReward, MetaStateKind};
use metastep_method::env::ActionSpace;
use metastep_method::fqi::FqiModel as Model;
use metastep_method::matrix::Matrix;
use metastep_method::registry;
use metastep_method::rng::{derive, Rng};
use metastep_method::trees::{ExtraTreesParams, MinSamplesSplit};
use metastep_method::tuple::Dataset;
use numpy::{IntoPyArray, PyArray1};
use pyo3::exceptions::{PyIOError, PyValueError};
use pyo3::prelude::*;
use std::path::PathBuf;
use std::sync::Arc;

mod arrays;
mod pipeline;
mod user_env;

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A registered environment (`nav2d`, `minigolf`, `cartpole`) stepped from Python: the
/// Rust environment itself, with the random stream of its episode.
#[pyclass(name = "Env", module = "metastep._native", unsendable)]
struct Env {
    name: String,
    env: Box<dyn metastep_method::env::Env>,
    rng: Option<Rng>,
}

#[pymethods]
impl Env {
    #[new]
    fn new(name: &str) -> PyResult<Self> {
        let spec = registry::lookup(name).map_err(value_error)?;
        Ok(Env {
            name: name.to_string(),
            env: spec.make(&Default::default()),
            rng: None,
        })
    }

    #[getter]
    fn name(&self) -> &str {
        &self.name
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.env.obs_dim()
    }
    #[getter]
    fn horizon(&self) -> usize {
        self.env.horizon()
    }
    #[getter]
    fn discount(&self) -> f64 {
        self.env.discount()
    }
    /// `("continuous", dim)` or `("discrete", n)`.
    #[getter]
    fn action_space(&self) -> (&'static str, usize) {
        match self.env.action_space() {
            ActionSpace::Continuous { dim } => ("continuous", dim),
            ActionSpace::Discrete { n } => ("discrete", n),
        }
    }
    #[getter]
    fn context_low<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.env.context_space().low.into_pyarray(py)
    }
    #[getter]
    fn context_high<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.env.context_space().high.into_pyarray(py)
    }

    /// A context drawn uniformly in the box from the stream of `seed`.
    fn sample_context<'py>(&self, py: Python<'py>, seed: u64) -> Bound<'py, PyArray1<f64>> {
        let mut rng = derive(seed, &[]);
        self.env.context_space().sample(&mut rng).into_pyarray(py)
    }

    /// Starts an episode of `context` whose random stream is the one of `seed` (the Rust
    /// side's `rng::derive(seed, [])`): the same seed, context and actions give the same
    /// trajectory to the bit.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        context: &Bound<'_, PyAny>,
        seed: u64,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let context = arrays::finite("context", context)?;
        Ok(self.reset_slice(&context, seed)?.to_vec().into_pyarray(py))
    }

    /// Applies `action` (continuous: its components; discrete: the index as one number);
    /// returns the observation, the reward and whether the episode ended.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: &Bound<'_, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool)> {
        let action = arrays::finite("action", action)?;
        let (obs, reward, done) = self.step_slice(&action)?;
        Ok((obs.to_vec().into_pyarray(py), reward, done))
    }
}

impl Env {
    /// Starts an episode of `context` with the stream of `seed`, checked.
    fn reset_slice(&mut self, context: &[f64], seed: u64) -> PyResult<&[f64]> {
        if let Some(i) = context.iter().position(|c| !c.is_finite()) {
            return Err(value_error(format!(
                "context[{i}] is {}, not finite",
                context[i]
            )));
        }
        let space = self.env.context_space();
        if context.len() != space.dim() {
            return Err(value_error(format!(
                "context has {} components, {} needs {}",
                context.len(),
                self.name,
                space.dim()
            )));
        }
        let mut rng = derive(seed, &[]);
        self.env.reset(context, &mut rng);
        self.rng = Some(rng);
        Ok(self.env.observation())
    }

    /// One step with `action`, checked: its length, a discrete index in range, finite values.
    fn step_slice(&mut self, action: &[f64]) -> PyResult<(&[f64], f64, bool)> {
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(value_error(format!(
                "action[{i}] is {}, not finite",
                action[i]
            )));
        }
        let want = match self.env.action_space() {
            ActionSpace::Continuous { dim } => dim,
            ActionSpace::Discrete { n } => {
                if action.len() == 1
                    && (action[0] < 0.0 || action[0] >= n as f64 || action[0].fract() != 0.0)
                {
                    return Err(value_error(format!(
                        "action {} is not one of 0..{n}",
                        action[0]
                    )));
                }
                1
            }
        };
        if action.len() != want {
            return Err(value_error(format!(
                "action has {} components, {} needs {want}",
                action.len(),
                self.name
            )));
        }
        let rng = self
            .rng
            .as_mut()
            .ok_or_else(|| value_error("step before reset"))?;
        let t = self.env.step(action, rng);
        Ok((self.env.observation(), t.reward, t.done))
    }
}

/// Many environments of one registered kind stepped in one call (one context and stream
/// each): the native half of `metastep.vector.ContextualVectorEnv`.
#[pyclass(name = "VecEnv", module = "metastep._native", unsendable)]
struct VecEnv {
    envs: Vec<Env>,
}

#[pymethods]
impl VecEnv {
    #[new]
    fn new(name: &str, n: usize) -> PyResult<Self> {
        if n == 0 {
            return Err(value_error("a vector of 0 environments"));
        }
        let envs = (0..n).map(|_| Env::new(name)).collect::<PyResult<_>>()?;
        Ok(VecEnv { envs })
    }

    /// Resets the environments `indices` to the rows of `contexts`, each with the stream of
    /// its `seeds` entry, in one call; returns their observations (one row each, flat).
    fn reset_many<'py>(
        &mut self,
        py: Python<'py>,
        indices: Vec<usize>,
        contexts: &Bound<'_, PyAny>,
        seeds: Vec<u64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let contexts = arrays::matrix("contexts", contexts)?;
        if contexts.rows() != indices.len() || seeds.len() != indices.len() {
            return Err(value_error(format!(
                "{} indices with {} contexts and {} seeds",
                indices.len(),
                contexts.rows(),
                seeds.len()
            )));
        }
        let mut obs = Vec::new();
        for (k, &i) in indices.iter().enumerate() {
            let n = self.envs.len();
            let env = self
                .envs
                .get_mut(i)
                .ok_or_else(|| value_error(format!("environment {i} of {n}")))?;
            obs.extend_from_slice(env.reset_slice(contexts.row(k), seeds[k])?);
        }
        Ok(obs.into_pyarray(py))
    }

    /// Steps every environment with its row of `actions`; returns the observations (one row
    /// each), the rewards and the ends.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'_, PyAny>,
    ) -> PyResult<Rollout<'py>> {
        let actions = arrays::matrix("actions", actions)?;
        if actions.rows() != self.envs.len() {
            return Err(value_error(format!(
                "actions has {} rows for {} environments",
                actions.rows(),
                self.envs.len()
            )));
        }
        let (mut obs, mut rewards, mut dones) = (Vec::new(), Vec::new(), Vec::new());
        for (env, a) in self.envs.iter_mut().zip(actions.iter_rows()) {
            let (o, r, d) = env.step_slice(a)?;
            obs.extend_from_slice(o);
            rewards.push(r);
            dones.push(d);
        }
        Ok((obs.into_pyarray(py), rewards.into_pyarray(py), dones))
    }
}

/// Observations after each step (flat), rewards, ends: a rollout's columns.
type Rollout<'py> = (
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Vec<bool>,
);

/// The Rust environment `name` run on `actions` (one row per step) from `context` and the
/// stream of `seed`, in Rust alone: the reference the gymnasium wrapper is checked against.
/// Returns the observations after each step, the rewards and the ends.
#[pyfunction]
fn rollout<'py>(
    py: Python<'py>,
    name: &str,
    context: &Bound<'_, PyAny>,
    seed: u64,
    actions: &Bound<'_, PyAny>,
) -> PyResult<Rollout<'py>> {
    // The same checked reset and step as the gymnasium environment's: a context or an
    // action of the wrong length is a ValueError naming it.
    let mut env = Env::new(name)?;
    let context = arrays::finite("context", context)?;
    let actions = arrays::matrix("actions", actions)?;
    env.reset_slice(&context, seed)?;
    let (mut obs, mut rewards, mut dones) = (Vec::new(), Vec::new(), Vec::new());
    for a in actions.iter_rows() {
        let (o, reward, done) = env.step_slice(a)?;
        obs.extend_from_slice(o);
        rewards.push(reward);
        dones.push(done);
        if done {
            break;
        }
    }
    Ok((obs.into_pyarray(py), rewards.into_pyarray(py), dones))
}

/// The meta state x of `kind` (`theta-grad-context`, …) from θ, ∇J and the context, and
/// with `t` the meta-step feature last, as a meta-episode under `meta.meta_step_feature`
/// builds it.
#[pyfunction]
#[pyo3(signature = (kind, theta, grad, context, t=None))]
fn meta_state<'py>(
    py: Python<'py>,
    kind: &str,
    theta: &Bound<'_, PyAny>,
    grad: &Bound<'_, PyAny>,
    context: &Bound<'_, PyAny>,
    t: Option<usize>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let kind: MetaStateKind = kind.parse().map_err(value_error)?;
    if kind == MetaStateKind::TaskFree {
        return Err(value_error(
            "kind: the task-free meta state is read off a batch of trajectories, not built from theta, grad and context",
        ));
    }
    let (theta, grad) = (arrays::finite("theta", theta)?, arrays::finite("grad", grad)?);
    let context = arrays::finite("context", context)?;
    if theta.len() != grad.len() {
        return Err(value_error(format!(
            "theta has {} components and grad {}: one gradient component per parameter",
            theta.len(),
            grad.len()
        )));
    }
    let mut x = kind.build(&theta, &grad, &context);
    x.extend(t.map(meta_step_value));
    Ok(x.into_pyarray(py))
}

/// A double-clipped FQI model on ExtraTrees (the method's), fitted from numpy arrays or
/// read from a model file.
#[pyclass(name = "FqiModel", module = "metastep._native", frozen)]
pub(crate) struct FqiModel {
    pub(crate) model: Arc<Model>,
    pub(crate) version: u64,
    pub(crate) dataset_size: u64,
}

#[pymethods]
impl FqiModel {
    /// Fits on the tuples (x, h, x′, L); `episode` keys the meta-episode of each tuple
    /// (the two Q ensembles are fit on disjoint episodes; default: one tuple an episode).
    /// The settings are the config's `fqi` section and the step-size range.
    #[staticmethod]
    #[pyo3(signature = (x, h, x_next, reward, episode=None, *, iterations=5, lam=0.75, gamma=0.9,
        n_trees=50, min_samples_split=0.01, max_features=None, h_min=0.0, h_max=1.0, target="thesis", seed=0))]
    #[allow(clippy::too_many_arguments)]
    fn fit(
        py: Python<'_>,
        x: &Bound<'_, PyAny>,
        h: &Bound<'_, PyAny>,
        x_next: &Bound<'_, PyAny>,
        reward: &Bound<'_, PyAny>,
        episode: Option<&Bound<'_, PyAny>>,
        iterations: usize,
        lam: f64,
        gamma: f64,
        n_trees: usize,
        min_samples_split: f64,
        max_features: Option<usize>,
        h_min: f64,
        h_max: f64,
        target: &str,
        seed: u64,
    ) -> PyResult<Self> {
        let config = FqiConfig {
            iterations,
            lambda: lam,
            gamma,
            reward: MetaReward::Gain,
            target: match target {
                "thesis" => FqiTarget::Thesis,
                "residual" => FqiTarget::Residual,
                other => {
                    return Err(value_error(format!(
                        "target must be thesis or residual, got `{other}`"
                    )))
                }
            },
            trees: ExtraTreesParams {
                n_trees,
                min_samples_split: if min_samples_split < 1.0 {
                    MinSamplesSplit::Fraction(min_samples_split)
                } else {
                    MinSamplesSplit::Count(min_samples_split as usize)
                },
                max_features,
            },
        };
        config.validate().map_err(value_error)?;
        if !(h_min.is_finite() && h_max.is_finite() && h_min < h_max) {
            return Err(value_error(format!(
                "need finite h_min < h_max, got {h_min} and {h_max}"
            )));
        }
        let x = arrays::matrix("x", x)?;
        let n = x.rows() as u64;
        let episode = match episode {
            Some(e) => arrays::whole_numbers("episode", e)?,
            None => (0..n).collect(),
        };
        let data = Dataset::from_columns(
            x,
            arrays::floats("h", h)?,
            arrays::floats("reward", reward)?,
            arrays::matrix("x_next", x_next)?,
            episode,
        )
        .map_err(value_error)?;
        let model = py
            .detach(|| Model::fit(&data, &config, (h_min, h_max), seed))
            .map_err(value_error)?;
        Ok(FqiModel {
            model: Arc::new(model),
            version: 0,
            dataset_size: n,
        })
    }

    /// Reads a model file (`models/vN.bin` of a run folder, or one [`FqiModel::save`] wrote).
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        let bytes = std::fs::read(&path)
            .map_err(|e| PyIOError::new_err(format!("{}: {e}", path.display())))?;
        let blob = wire::decode_model(&bytes)
            .map_err(|e| value_error(format!("{}: {e}", path.display())))?;
        Ok(FqiModel::from_blob(blob))
    }

    /// Writes the model file, in the run folder's format.
    fn save(&self, path: PathBuf) -> PyResult<()> {
        let bytes = wire::encode_model(&ModelBlob {
            version: self.version,
            dataset_size: self.dataset_size,
            model: (*self.model).clone(),
        });
        std::fs::write(&path, bytes)
            .map_err(|e| PyIOError::new_err(format!("{}: {e}", path.display())))
    }

    /// Q(x, h) of FQI iteration `iteration` (default the last) at each row of `x` with its h.
    #[pyo3(signature = (x, h, iteration=None))]
    fn q<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'_, PyAny>,
        h: &Bound<'_, PyAny>,
        iteration: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let x = self.states(x)?;
        let h = arrays::finite("h", h)?;
        if h.len() != x.rows() {
            return Err(value_error(format!(
                "h has {} values for {} rows of x",
                h.len(),
                x.rows()
            )));
        }
        let q = &self.model.iterations()[self.iteration(iteration)?];
        let lambda = self.model.lambda();
        let values: Vec<f64> =
            py.detach(|| (0..x.rows()).map(|i| q.q(lambda, x.row(i), h[i])).collect());
        Ok(values.into_pyarray(py))
    }

    /// h* = argmax_h Q(x, h) (the exact max over the step-size range) for each row of `x`,
    /// with iteration `iteration`'s Q (default the last: the rule the evaluator scores).
    #[pyo3(signature = (x, iteration=None))]
    fn greedy_h<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'_, PyAny>,
        iteration: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let x = self.states(x)?;
        let it = self.iteration(iteration)?;
        let model = &self.model;
        let h: Vec<f64> = py.detach(|| x.iter_rows().map(|row| model.greedy(it, row).h).collect());
        Ok(h.into_pyarray(py))
    }

    /// max_h Q(x, h) of the model's target for each row of `x` (the values the side-by-side
    /// benchmark compares).
    fn values<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let x = self.states(x)?;
        let model = &self.model;
        Ok(py.detach(|| model.values(&x)).into_pyarray(py))
    }

    /// Feature importances of iteration `iteration` (default the last); the last is h's.
    #[pyo3(signature = (iteration=None))]
    fn feature_importances<'py>(
        &self,
        py: Python<'py>,
        iteration: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let it = self.iteration(iteration)?;
        Ok(self.model.feature_importances(it).into_pyarray(py))
    }

    #[getter]
    fn meta_state_dim(&self) -> usize {
        self.model.meta_state_dim()
    }
    #[getter]
    fn iterations(&self) -> usize {
        self.model.iterations().len()
    }
    #[getter]
    fn h_range(&self) -> (f64, f64) {
        self.model.h_range()
    }
    #[getter]
    fn version(&self) -> u64 {
        self.version
    }
    #[getter]
    fn dataset_size(&self) -> u64 {
        self.dataset_size
    }
}

impl FqiModel {
    fn from_blob(blob: ModelBlob) -> Self {
        FqiModel {
            model: Arc::new(blob.model),
            version: blob.version,
            dataset_size: blob.dataset_size,
        }
    }

    fn iteration(&self, iteration: Option<usize>) -> PyResult<usize> {
        let n = self.model.iterations().len();
        match iteration {
            None => Ok(n - 1),
            Some(i) if i < n => Ok(i),
            Some(i) => Err(value_error(format!(
                "iteration {i} of a model of {n} (0-based)"
            ))),
        }
    }

    /// Meta states of the model's dimension, every value finite.
    fn states(&self, x: &Bound<'_, PyAny>) -> PyResult<Matrix> {
        let m = arrays::matrix("x", x)?;
        let dim = self.model.meta_state_dim();
        if m.cols() != dim {
            return Err(value_error(format!(
                "x has {} columns, the model's meta state {dim}",
                m.cols()
            )));
        }
        if let Some(i) = m.row_block(0..m.rows()).iter().position(|v| !v.is_finite()) {
            return Err(value_error(format!(
                "x[{}, {}] is not finite",
                i / dim,
                i % dim
            )));
        }
        Ok(m)
    }
}

/// The model of a job's run folder: version `version`, or the newest.
#[pyfunction]
#[pyo3(signature = (run_dir, version=None))]
fn load_model(run_dir: PathBuf, version: Option<u64>) -> PyResult<FqiModel> {
    let run = RunDir::open(&run_dir).map_err(|e| PyIOError::new_err(e.to_string()))?;
    let version = match version.or_else(|| run.latest_model_version()) {
        Some(v) => v,
        None => {
            return Err(value_error(format!(
                "{} holds no model yet",
                run_dir.display()
            )))
        }
    };
    let blob = run.load_model(version).map_err(value_error)?;
    Ok(FqiModel::from_blob(blob))
}

/// The model of the rule shipped with metastep (`name`: `suite`, meta-trained once on the
/// cross-task suite): it reads the task-free meta state and chooses a log-KL budget.
#[pyfunction]
#[pyo3(signature = (name="suite"))]
fn load_pretrained(name: &str) -> PyResult<FqiModel> {
    let shipped = metastep_common::pretrained::Shipped::load(name).map_err(value_error)?;
    Ok(FqiModel {
        model: shipped.model,
        version: 1,
        dataset_size: shipped.card.tuples,
    })
}

/// The tuples a job's learner logged, as columns: `x` and `x_next` (2-D), `h`, `reward`,
/// and their provenance `sampler`, `seq`, `episode`, `step`, `model_version` (−1 where h
/// was drawn at random).
#[pyfunction]
fn read_tuples(py: Python<'_>, run_dir: PathBuf) -> PyResult<Bound<'_, pyo3::types::PyDict>> {
    let run = RunDir::open(&run_dir).map_err(|e| PyIOError::new_err(e.to_string()))?;
    let log = metastep_common::run::read_tuple_log(&run.tuple_log()).map_err(value_error)?;
    let dim = log.tuples.first().map_or(0, |t| t.x.len());
    let rows = log.tuples.len();
    let flat = |f: &dyn Fn(&metastep_method::tuple::MetaTuple) -> &[f64]| -> Vec<f64> {
        log.tuples
            .iter()
            .flat_map(|t| f(t).iter().copied())
            .collect()
    };
    let as_2d = |v: Vec<f64>| {
        numpy::ndarray::Array2::from_shape_vec((rows, dim), v).expect("rows of one dimension")
    };
    let d = pyo3::types::PyDict::new(py);
    d.set_item("x", as_2d(flat(&|t| &t.x)).into_pyarray(py))?;
    d.set_item("x_next", as_2d(flat(&|t| &t.x_next)).into_pyarray(py))?;
    let col = |f: &dyn Fn(&metastep_method::tuple::MetaTuple) -> f64| -> Vec<f64> {
        log.tuples.iter().map(f).collect()
    };
    d.set_item("h", col(&|t| t.h).into_pyarray(py))?;
    d.set_item("reward", col(&|t| t.reward).into_pyarray(py))?;
    let int = |f: &dyn Fn(&metastep_method::tuple::Provenance) -> i64| -> Vec<i64> {
        log.tuples.iter().map(|t| f(&t.provenance)).collect()
    };
    d.set_item(
        "sampler",
        int(&|p| i64::from(p.sampler_id)).into_pyarray(py),
    )?;
    d.set_item("seq", int(&|p| p.seq as i64).into_pyarray(py))?;
    d.set_item("episode", int(&|p| p.meta_episode as i64).into_pyarray(py))?;
    d.set_item("step", int(&|p| i64::from(p.step)).into_pyarray(py))?;
    d.set_item(
        "model_version",
        int(&|p| p.model_version.map_or(-1, |v| v as i64)).into_pyarray(py),
    )?;
    Ok(d)
}

/// The registered environments.
#[pyfunction]
fn env_names() -> Vec<&'static str> {
    registry::installed().names()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<FqiModel>()?;
    m.add_function(wrap_pyfunction!(rollout, m)?)?;
    m.add_function(wrap_pyfunction!(meta_state, m)?)?;
    m.add_function(wrap_pyfunction!(load_model, m)?)?;
    m.add_function(wrap_pyfunction!(load_pretrained, m)?)?;
    m.add_function(wrap_pyfunction!(env_names, m)?)?;
    m.add_function(wrap_pyfunction!(read_tuples, m)?)?;
    m.add_function(wrap_pyfunction!(pipeline::learn_step_size, m)?)?;
    Ok(())
}
