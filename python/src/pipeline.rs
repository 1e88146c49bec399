//! The three phases on a user's gymnasium task: meta-episodes of the method's NPG (the
//! environment's steps in Python, the rest in Rust with the GIL released), FQI on the
//! meta-tuples, and the evaluation against the method's baselines (fixed α, α/t, the trust
//! region, TRPO's line search, the KL-adaptive step, HOOF) on held-out contexts under
//! common random numbers.

use crate::user_env::{Raised, Shape, UserEnv};
use crate::{value_error, FqiModel};
use metastep_common::pretrained::{Shipped, DEFAULT, METHOD};
use metastep_method::config::{Config, ValidConfig};
use metastep_method::env::ContextSpace;
use metastep_method::fqi::FqiModel as Model;
use metastep_method::pipeline::{self, Evaluation};
use metastep_method::registry::{self, EnvSpec, MethodDefaults};
use metastep_method::schedule::{self, Greedy, MetaStateRule, StepSizeRule};
use metastep_method::tuple::Dataset;
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Settings of [`learn_step_size`] that are the config's (the rest keep the method's
/// defaults for the step-size range).
#[derive(Debug, Clone, FromPyObject)]
#[pyo3(from_item_all)]
pub struct Settings {
    pub h_max: f64,
    pub sigma: f64,
    pub meta_episodes: usize,
    pub meta_horizon: usize,
    pub batch_size: usize,
    pub iterations: usize,
    pub n_trees: usize,
    pub contexts: usize,
    pub eval_meta_horizon: usize,
    pub score_batch: usize,
    pub fixed_alphas: Option<Vec<f64>>,
    pub trust_region_deltas: Vec<f64>,
    pub line_search_deltas: Vec<f64>,
    pub kl_targets: Vec<f64>,
    pub hoof_kl_bounds: Vec<f64>,
    pub baseline_h_max: Option<f64>,
    pub importance_steps: Vec<f64>,
    pub progress_features: bool,
    pub meta_step_feature: bool,
    pub seed: u64,
    /// `learned` (meta-train on the task) or `pretrained` (the shipped rule, no
    /// meta-training).
    pub rule: String,
}

/// Registers the user's environment under a fresh name in this process's registry.
fn register(
    make_env: Py<PyAny>,
    configure: Py<PyAny>,
    shape: Shape,
    raised: &Raised,
) -> PyResult<&'static str> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let name: &'static str =
        Box::leak(format!("python-{}", NEXT.fetch_add(1, Ordering::Relaxed)).into_boxed_str());
    let raised = Arc::clone(raised);
    let spec = EnvSpec::new(
        name,
        move |_| Box::new(UserEnv::make(&make_env, &configure, &shape, &raised)),
        MethodDefaults::for_h_max(1.0),
    );
    let registry = (*registry::installed())
        .clone()
        .with(spec)
        .map_err(value_error)?;
    registry::install(registry);
    Ok(name)
}

fn config(name: &str, s: &Settings) -> PyResult<ValidConfig> {
    let mut c = Config::for_registered(name).map_err(value_error)?;
    c.seed = s.seed;
    c.policy.sigma = s.sigma;
    c.meta.h_max = s.h_max;
    c.data.meta_episodes = s.meta_episodes;
    c.data.meta_horizon = s.meta_horizon;
    c.npg.batch_size = s.batch_size;
    c.fqi.iterations = s.iterations;
    c.fqi.trees.n_trees = s.n_trees;
    c.eval.contexts = s.contexts;
    c.eval.meta_horizon = s.eval_meta_horizon;
    c.eval.score_batch = s.score_batch;
    c.eval.fixed_alphas = s
        .fixed_alphas
        .clone()
        .unwrap_or_else(|| MethodDefaults::for_h_max(s.h_max).fixed_alphas);
    c.eval.decreasing_alpha = s.h_max;
    c.eval.trust_region_deltas = s.trust_region_deltas.clone();
    c.eval.line_search_deltas = s.line_search_deltas.clone();
    c.eval.kl_targets = s.kl_targets.clone();
    c.eval.hoof_kl_bounds = s.hoof_kl_bounds.clone();
    c.eval.baseline_h_max = s.baseline_h_max;
    c.meta.importance_steps = s.importance_steps.clone();
    c.meta.progress_features = s.progress_features;
    c.meta.meta_step_feature = s.meta_step_feature;
    c.check().map_err(value_error)
}

/// The rules the learned one is compared with (the method's baselines for `c`), then the
/// learned one, named `name`.
fn evaluate(c: &ValidConfig, learned: Box<dyn StepSizeRule>, name: String) -> Evaluation {
    let mut rules = schedule::baselines(c);
    rules.push(learned);
    let refs: Vec<&dyn StepSizeRule> = rules.iter().map(|r| r.as_ref()).collect();
    let mut eval = pipeline::evaluate(c, &refs);
    if let Some(last) = eval.curves.last_mut() {
        last.method = name;
    }
    eval
}

/// The three phases on the user's task; see the Python wrapper `metastep.learn_step_size`.
#[pyfunction]
#[pyo3(signature = (make_env, configure, context_low, context_high, horizon, discount, settings))]
#[allow(clippy::too_many_arguments)]
pub fn learn_step_size<'py>(
    py: Python<'py>,
    make_env: Py<PyAny>,
    configure: Py<PyAny>,
    context_low: &Bound<'py, PyAny>,
    context_high: &Bound<'py, PyAny>,
    horizon: usize,
    discount: f64,
    settings: Settings,
) -> PyResult<Bound<'py, PyDict>> {
    let probe = make_env.call0(py)?;
    let (obs_dim, action) = Shape::probe(probe.bind(py))?;
    let context = ContextSpace {
        low: crate::arrays::finite("context_low", context_low)?,
        high: crate::arrays::finite("context_high", context_high)?,
    };
    let shape = Shape {
        obs_dim,
        action,
        horizon,
        discount,
        context,
    };
    let shipped = match settings.rule.as_str() {
        "learned" => None,
        "pretrained" => Some(Shipped::load(DEFAULT).map_err(value_error)?),
        other => {
            return Err(value_error(format!(
                "rule must be \"learned\" or \"pretrained\", got {other:?}"
            )))
        }
    };
    let raised: Raised = Arc::new(Mutex::new(None));
    let name = register(make_env, configure, shape, &raised)?;
    let mut c = config(name, &settings)?;
    if let Some(rule) = &shipped {
        c = rule.configure(c.into_inner()).map_err(value_error)?;
    }
    let outcome = py.detach(|| -> metastep_method::Result<_> {
        if let Some(rule) = &shipped {
            let eval = evaluate(&c, rule.rule(), METHOD.to_string());
            return Ok((Arc::clone(&rule.model), 0, 0, eval));
        }
        let generated = pipeline::generate(&c, 0, 0..c.data.meta_episodes as u64);
        let data = Dataset::from_tuples(&generated.tuples)?;
        let model = Arc::new(Model::fit(
            &data,
            &c.fqi,
            (c.meta.h_min, c.meta.h_max),
            c.seed,
        )?);
        let greedy = Greedy::last(Arc::clone(&model));
        let name = MetaStateRule::name(&greedy);
        let eval = evaluate(&c, Box::new(greedy), name);
        Ok((model, data.len(), generated.failed_episodes, eval))
    });
    if let Some(e) = raised.lock().unwrap_or_else(|p| p.into_inner()).take() {
        return Err(e);
    }
    let (model, tuples, failed, eval) = outcome.map_err(value_error)?;
    let out = PyDict::new(py);
    let methods: Vec<String> = eval.curves.iter().map(|c| c.method.clone()).collect();
    let mean_j: Vec<f64> = eval
        .curves
        .iter()
        .map(|c| pipeline::mean_after_start(&c.mean_returns()))
        .collect();
    let curves = PyDict::new(py);
    for c in &eval.curves {
        curves.set_item(&c.method, c.mean_returns().into_pyarray(py))?;
    }
    let model = FqiModel {
        model,
        version: 0,
        dataset_size: tuples as u64,
    };
    out.set_item("model", Py::new(py, model)?)?;
    out.set_item("method", methods)?;
    out.set_item("mean_j", mean_j.into_pyarray(py))?;
    out.set_item("curves", curves)?;
    out.set_item("tuples", tuples)?;
    out.set_item("failed_episodes", failed)?;
    out.set_item("contexts", eval.contexts)?;
    Ok(out)
}
