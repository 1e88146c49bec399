//! `metastep._native`: the Python package's native module, a thin layer over the method
//! crate. Every function converts numpy arrays to the crate's types, checks their shapes and
//! values (a wrong shape or a NaN is a `ValueError` naming the argument, never a crash), and
//! calls the crate; long work (a fit, a batch of greedy steps) runs with the GIL released.
//! The Python side (`metastep/`) adds gymnasium's interfaces on top.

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
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyIOError, PyValueError};
use pyo3::prelude::*;
use std::path::PathBuf;
use std::sync::Arc;

mod pipeline;
mod user_env;

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// The values of a 1-D array, every one finite, or a `ValueError` naming `what`.
fn finite_vec(what: &str, a: &PyReadonlyArray1<f64>) -> PyResult<Vec<f64>> {
    let v = a
        .as_slice()
        .map_or_else(|_| a.as_array().to_vec(), <[f64]>::to_vec);
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(value_error(format!("{what}[{i}] is {}, not finite", v[i]))),
        None => Ok(v),
    }
}

/// A 2-D array as a row-major matrix, or a `ValueError` naming `what` (NaNs are the
/// dataset's to refuse, with the column they are in).
fn matrix(a: &PyReadonlyArray2<f64>) -> Matrix {
    let view = a.as_array();
    let (rows, cols) = view.dim();
    Matrix::from_row_major(rows, cols, view.iter().copied().collect())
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
        context: PyReadonlyArray1<f64>,
        seed: u64,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let context = finite_vec("context", &context)?;
        Ok(self.reset_slice(&context, seed)?.to_vec().into_pyarray(py))
    }

    /// Applies `action` (continuous: its components; discrete: the index as one number);
    /// returns the observation, the reward and whether the episode ended.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<f64>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool)> {
        let action = finite_vec("action", &action)?;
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
        contexts: PyReadonlyArray2<f64>,
        seeds: Vec<u64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let contexts = matrix(&contexts);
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
        actions: PyReadonlyArray2<f64>,
    ) -> PyResult<Rollout<'py>> {
        let actions = matrix(&actions);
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
    context: PyReadonlyArray1<f64>,
    seed: u64,
    actions: PyReadonlyArray2<f64>,
) -> PyResult<Rollout<'py>> {
    let spec = registry::lookup(name).map_err(value_error)?;
    let mut env = spec.make(&Default::default());
    let context = finite_vec("context", &context)?;
    let actions = matrix(&actions);
    let mut rng = derive(seed, &[]);
    env.reset(&context, &mut rng);
    let (mut obs, mut rewards, mut dones) = (Vec::new(), Vec::new(), Vec::new());
    for a in actions.iter_rows() {
        let t = env.step(a, &mut rng);
        obs.extend_from_slice(env.observation());
        rewards.push(t.reward);
        dones.push(t.done);
        if t.done {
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
    theta: PyReadonlyArray1<f64>,
    grad: PyReadonlyArray1<f64>,
    context: PyReadonlyArray1<f64>,
    t: Option<usize>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let kind: MetaStateKind = kind.parse().map_err(value_error)?;
    let (theta, grad) = (finite_vec("theta", &theta)?, finite_vec("grad", &grad)?);
    let context = finite_vec("context", &context)?;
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
        x: PyReadonlyArray2<f64>,
        h: PyReadonlyArray1<f64>,
        x_next: PyReadonlyArray2<f64>,
        reward: PyReadonlyArray1<f64>,
        episode: Option<PyReadonlyArray1<u64>>,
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
        let n = x.as_array().nrows() as u64;
        let episode = match episode {
            Some(e) => e.as_array().to_vec(),
            None => (0..n).collect(),
        };
        let data = Dataset::from_columns(
            matrix(&x),
            h.as_array().to_vec(),
            reward.as_array().to_vec(),
            matrix(&x_next),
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
        x: PyReadonlyArray2<f64>,
        h: PyReadonlyArray1<f64>,
        iteration: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let x = self.states(&x)?;
        let h = finite_vec("h", &h)?;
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
        x: PyReadonlyArray2<f64>,
        iteration: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let x = self.states(&x)?;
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
        x: PyReadonlyArray2<f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let x = self.states(&x)?;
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
    fn states(&self, x: &PyReadonlyArray2<f64>) -> PyResult<Matrix> {
        let m = matrix(x);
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
    m.add_function(wrap_pyfunction!(env_names, m)?)?;
    m.add_function(wrap_pyfunction!(read_tuples, m)?)?;
    m.add_function(wrap_pyfunction!(pipeline::learn_step_size, m)?)?;
    Ok(())
}
