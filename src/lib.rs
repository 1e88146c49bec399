//! # metastep
//!
//! The command line and the job supervisor of metastep, with the experiments and their
//! reports. The method and the contract the processes share are `metastep-common`; each
//! process is its own crate (`metastep-sampler`, `metastep-learner`, `metastep-evaluator`).
//! This crate starts them as children of one binary and talks to them only through
//! `metastep_common::ipc` and the run folder.
//!
//! - [`cli`]: `metastep run|attach|report` and the resolved configuration;
//! - [`job`]: one run of the process system: start, supervise, finish, resume;
//! - [`attach`]: more samplers for a running job; [`children`]: the child processes;
//! - [`bridge`] (feature `remote`; a stub without it): samplers on other hosts, through zenoh;
//! - [`progress`], [`summary`]: what the launcher shows and the run's accounting;
//! - [`status`]: what a running (or finished) run or experiment is doing, from its folder;
//! - [`compare`], [`export`]: experiments or runs side by side; a run's data as plain CSV;
//! - [`experiment`]: K runs of a preset, every method scored on the same contexts;
//! - [`report`] (`metastep-report`): the reports of a run and of an experiment, with their plots;
//! - [`main`], [`main_with`]: the binary, on the built-in environments or on a user's
//!   [`Registry`] (an [`Env`] registered with an [`EnvSpec`]).

mod entry;

pub use entry::{main, main_with};
/// The method crate, for a user's own environment: [`method::env::Env`] and the rest.
pub use metastep_method as method;
pub use metastep_method::env::{
    conformance, ActionSpace, ContextSpace, Env, EnvKind, EnvParams, Transition,
};
pub use metastep_method::registry::{EnvSpec, MethodDefaults, Registry};
pub use metastep_method::rng::Rng;

pub mod attach;
pub mod bridge;
pub mod children;
pub mod cli;
pub mod compare;
pub mod experiment;
pub mod export;
pub mod job;
pub mod progress;
/// The reports of a run and of an experiment (the crate `metastep-report`).
pub use metastep_report as report;
pub mod status;
pub mod summary;
