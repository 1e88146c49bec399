//! # metastep-common
//!
//! The contract metastep's processes share, over the method of `metastep-method`: the byte
//! formats ([`wire`]), the delivery protocol's two halves ([`delivery`]), every inter-process
//! call ([`ipc`]), the run folder ([`run`]) and the plumbing every process binary uses
//! ([`process`]). The processes themselves live in the
//! crates `metastep-sampler`, `metastep-learner` and `metastep-evaluator`, which depend on
//! this crate and on the method, never on each other.
#![warn(missing_docs)]

pub mod delivery;
mod error;
pub mod experiment;
pub mod ipc;
pub mod pretrained;
pub mod process;
pub mod run;
pub mod wire;

pub use error::{Error, IpcError, Result, WireError};
