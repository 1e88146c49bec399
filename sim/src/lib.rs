//! # metastep-sim
//!
//! The delivery protocol of metastep under a deterministic simulator, as the most trusted
//! data systems check theirs: one seed draws a whole history — samplers, a learner and a
//! bridge exchanging payloads over a network that drops, repeats, reorders and delays them,
//! a learner's buffer that overflows, and crashes and restarts of every process at any
//! event — and the invariants of delivery are checked after every event.
//!
//! What runs is the processes' own code, not a model of it: the sampler half
//! ([`Outbox`], [`delivery::resume_point`]), the learner's decision per payload
//! ([`Intake`]), the wire format of tuples, notices, acknowledgement tables and bridge
//! frames, and the tuple log's records read back by [`wire::decode_log`] after a learner
//! restart (with a torn last record where a crash hit a write). Only the transport and the
//! processes' loops around that code are simulated, in virtual time.
//!
//! Invariants (each a [`Invariant`]):
//! - nothing acknowledged is missing from the log (every sequence number below a published
//!   acknowledgement is in the durable log);
//! - no `(sampler, seq)` is logged twice, and every logged tuple is one its sampler made;
//! - acknowledgements never go back, and the log read back after a restart is the log
//!   written;
//! - a sampler that finishes has exactly its budget logged;
//! - outboxes stay within their window, and every sampler finishes once faults stop.

mod world;

pub use world::{simulate, Invariant, Mutation, Options, Outcome, Violation};

use metastep_common::delivery::{self, Intake, Outbox};
use metastep_common::wire;
