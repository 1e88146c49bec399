//! # metastep-method
//!
//! The method of metastep, with nothing of the process system: learning the step size of
//! natural policy gradient by meta reinforcement learning ("Meta Learning the Step Size in
//! Policy Gradient Methods", Chapters 4–5). Contextual MDPs ([`env`]) with their policies
//! ([`policy`], [`task`]), one natural policy gradient meta-step ([`npg`]), the meta-tuples
//! ([`tuple`]), ExtraTrees ([`trees`]), double-clipped Fitted Q Iteration ([`fqi`]), the
//! step-size rules ([`schedule`]), and the three phases end to end ([`pipeline`]). The data
//! path is one line:
//!
//! [`pipeline::generate`] ([`npg::MetaEpisode`]) → [`tuple::MetaTuple`] →
//! [`tuple::Dataset`] → [`fqi::FqiModel::fit`] → greedy rule ([`schedule::Greedy`]) →
//! [`pipeline::evaluate`].
//!
//! The processes that run it as a job (`metastep-common` and the sampler, learner and
//! evaluator crates) depend on this crate; it depends on none of them.
//!
//! ```
//! use metastep_method::{config::Config, env::EnvKind, fqi::FqiModel, pipeline, schedule, tuple::Dataset};
//! use std::sync::Arc;
//!
//! let mut config = Config::for_env(EnvKind::Nav2d);
//! config.data.meta_episodes = 8;
//! config.data.meta_horizon = 3;
//! config.npg.batch_size = 5;
//! config.fqi.iterations = 2;
//! config.fqi.trees.n_trees = 5;
//! config.eval.contexts = 2;
//! config.eval.meta_horizon = 3;
//! let config = config.check()?; // the method takes only a checked configuration
//!
//! let generated = pipeline::generate(&config, 0, 0..config.data.meta_episodes as u64);
//! let data = Dataset::from_tuples(&generated.tuples)?;
//! let model = Arc::new(FqiModel::fit(&data, &config.fqi, (config.meta.h_min, config.meta.h_max), config.seed)?);
//! let greedy = schedule::Greedy::last(model);
//! let fixed = schedule::Fixed(5.0);
//! let eval = pipeline::evaluate(&config, &[&greedy, &fixed]);
//! assert_eq!(eval.curves[0].returns.len(), 2);
//! println!("{}", eval.table());
//! # Ok::<(), metastep_method::Error>(())
//! ```
#![warn(missing_docs)]

mod block;
mod check;
pub mod config;
pub mod env;
mod error;
pub mod fqi;
pub mod hindsight;
pub mod matrix;
pub mod npg;
pub mod optimum;
pub mod pipeline;
pub mod policy;
pub mod registry;
pub mod rng;
pub mod schedule;
pub mod suite;
pub mod task;
pub mod trees;
pub mod tuple;

pub use error::{Error, Result};
