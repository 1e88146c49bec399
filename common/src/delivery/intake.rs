//! The learner's side of delivery as one decision per payload: what the tuples service
//! brought is a new tuple to log, a duplicate, a sampler's notice, or something to reject.
//!
//! The learner process drives it over iceoryx2 (and the bridge over zenoh); the delivery
//! simulator drives the same code over a simulated network, so what the simulator checks is
//! what the learner does.

use super::SeqState;
use crate::wire::{self, Notice, SamplerAck, Uplink, MAX_OUTBOX};
use metastep_method::tuple::MetaTuple;
use std::collections::BTreeMap;

/// How far past its acknowledged prefix a sampler's sequence number may be: a real sampler
/// never runs further ahead than its outbox, so a number beyond the window is forged and
/// would only grow the learner's state.
pub const SEQ_WINDOW: u64 = 2 * MAX_OUTBOX as u64;

/// What one payload of the tuples service was.
#[derive(Debug, Clone, PartialEq)]
pub enum Taken {
    /// A tuple not held before: the caller logs it, and only then acknowledges it.
    Tuple(MetaTuple),
    /// A tuple held already (a resend, a repeat of the network).
    Duplicate,
    /// A sampler's notice, taken into the state (a resume, the end of a round).
    Notice,
    /// Bytes that are no tuple of this run, with the kind of their fault.
    Rejected {
        /// The kind, as the rejection counters name it.
        kind: &'static str,
        /// What was wrong.
        detail: String,
    },
}

/// What the learner knows of every sampler's sequence, and of the rounds they finished.
#[derive(Debug, Default)]
pub struct Intake {
    seqs: BTreeMap<u32, SeqState>,
    rounds_done: BTreeMap<u32, (u64, u64)>,
    dim: usize,
    window: u64,
}

impl Intake {
    /// An intake of tuples whose meta state has `dim` components.
    pub fn new(dim: usize) -> Self {
        Intake {
            dim,
            window: SEQ_WINDOW,
            ..Intake::default()
        }
    }

    /// The same with another sequence window than [`SEQ_WINDOW`] (the delivery simulator
    /// widens it to show what the check guards against).
    pub fn with_window(self, window: u64) -> Self {
        Intake { window, ..self }
    }

    /// Decides what `bytes` are; a new tuple's sequence number is taken as held.
    pub fn take(&mut self, bytes: &[u8]) -> Taken {
        let reject = |kind: &'static str, detail: String| Taken::Rejected { kind, detail };
        match wire::uplink_of(bytes) {
            Ok(Uplink::Tuple { .. }) => {}
            Ok(Uplink::Notice { .. }) => {
                return match wire::decode_notice(bytes) {
                    Ok((id, notice)) => {
                        self.take_notice(id, notice);
                        Taken::Notice
                    }
                    Err(e) => reject(e.kind(), e.to_string()),
                }
            }
            Err(e) => return reject(e.kind(), e.to_string()),
        }
        let tuple = match wire::decode_tuple(bytes) {
            Ok(t) if t.x.len() == self.dim => t,
            Ok(t) => {
                let detail = format!("dimension {} for {}", t.x.len(), self.dim);
                return reject("wrong_dimension", detail);
            }
            Err(e) => return reject(e.kind(), e.to_string()),
        };
        let p = tuple.provenance;
        let contiguous = self.contiguous(p.sampler_id);
        if p.seq >= contiguous.saturating_add(self.window) {
            let detail = format!("seq {} with {contiguous} acknowledged", p.seq);
            return reject("out_of_window", detail);
        }
        if self.accept(&tuple) {
            Taken::Tuple(tuple)
        } else {
            Taken::Duplicate
        }
    }

    /// Takes a tuple read back from the log (a restarted learner); false if its sequence
    /// number is held already, which a log of this run never has.
    pub fn accept(&mut self, tuple: &MetaTuple) -> bool {
        let p = tuple.provenance;
        self.seqs
            .entry(p.sampler_id)
            .or_default()
            .accept(p.seq, p.meta_episode, p.step)
    }

    fn take_notice(&mut self, sampler_id: u32, notice: Notice) {
        match notice {
            Notice::Resume { from_seq } => {
                tracing::info!(sampler_id, from_seq, "sampler resumed");
                self.seqs.entry(sampler_id).or_default().resume_at(from_seq);
            }
            Notice::RoundDone { round, next_seq } => {
                let latest = self
                    .rounds_done
                    .entry(sampler_id)
                    .or_insert((round, next_seq));
                if round >= latest.0 {
                    *latest = (round, next_seq);
                }
            }
        }
    }

    /// Every sequence number of `sampler_id` below this is held (or given up).
    pub fn contiguous(&self, sampler_id: u32) -> u64 {
        self.seqs.get(&sampler_id).map_or(0, |s| s.contiguous)
    }

    /// The acknowledgement of every sampler heard from, by id.
    pub fn acks(&self) -> Vec<SamplerAck> {
        self.seqs.iter().map(|(&id, s)| s.ack(id)).collect()
    }

    /// The newest round sampler `sampler_id` said it finished, with its next sequence number.
    pub fn round_done(&self, sampler_id: u32) -> Option<(u64, u64)> {
        self.rounds_done.get(&sampler_id).copied()
    }
}
