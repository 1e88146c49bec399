//! The sampler's loop around the processes' own code: the outbox, the resume point, the
//! resume notice, tuples made as a function of (sampler, sequence).

use super::{tuple, Invariant, Mutation, Phase, To, World, WINDOW};
use crate::{delivery, wire, Outbox};
use metastep_common::delivery::RESEND_AFTER;
use metastep_common::wire::{AckTable, Notice};
use rand::Rng as _;

impl World {
    pub(super) fn sampler_tick(&mut self, i: usize) {
        match self.samplers[i].phase {
            Phase::Done => {}
            Phase::Resuming => self.resume(i),
            Phase::Producing => {
                self.produce(i);
                self.resend(i);
                self.finish_if_done(i);
            }
        }
    }

    /// Once a table was heard: where to continue ([`delivery::resume_point`]), said in a
    /// resume notice.
    fn resume(&mut self, i: usize) {
        let Some(entry) = self.samplers[i].heard else {
            return;
        };
        let can_replay = self.mutation != Some(Mutation::NoReplay);
        let at = delivery::resume_point(entry.as_ref(), self.horizon, can_replay);
        let s = &mut self.samplers[i];
        s.outbox = Outbox::resume_at(at.next_seq, entry.map_or(0, |a| a.contiguous));
        s.announced = Some((at.next_seq, self.now_ms));
        s.phase = Phase::Producing;
        let notice = wire::encode_notice(
            s.id,
            &Notice::Resume {
                from_seq: at.next_seq,
            },
        );
        let id = s.id;
        self.note(|| format!("        sampler {id} resumes at {at:?}"));
        self.uplink(i, notice);
    }

    /// Up to three new tuples, while the window allows.
    fn produce(&mut self, i: usize) {
        for _ in 0..self.rng.random_range(1..=3) {
            let s = &self.samplers[i];
            if s.outbox.len() >= WINDOW || s.outbox.next_seq() >= s.budget {
                return;
            }
            let bytes = wire::encode_tuple(&tuple(s.id, s.outbox.next_seq(), self.horizon));
            let now = self.instant();
            self.samplers[i].outbox.sent(bytes.clone(), now);
            self.uplink(i, bytes);
        }
    }

    /// An unconfirmed resume notice goes again after the resend delay (as the sampler
    /// process does); so does what waited past it in the outbox.
    fn resend(&mut self, i: usize) {
        let (now, now_ms) = (self.instant(), self.now_ms);
        let mut again = Vec::new();
        let s = &mut self.samplers[i];
        if let Some((from, at)) = s.announced {
            if s.outbox.contiguous() >= from {
                s.announced = None;
            } else if now_ms >= at + RESEND_AFTER.as_millis() as u64 {
                again.push(wire::encode_notice(
                    s.id,
                    &Notice::Resume { from_seq: from },
                ));
                s.announced = Some((from, now_ms));
            }
        }
        let _ = s.outbox.resend_due(now, |b| {
            again.push(b.to_vec());
            Ok::<(), ()>(())
        });
        for bytes in again {
            self.uplink(i, bytes);
        }
    }

    fn finish_if_done(&mut self, i: usize) {
        let s = &self.samplers[i];
        if s.outbox.next_seq() < s.budget || !s.outbox.is_empty() || s.announced.is_some() {
            return;
        }
        let logged = self.disk.held.range((s.id, 0)..(s.id + 1, 0)).count() as u64;
        let dense = (0..s.budget).all(|q| self.disk.held.contains(&(s.id, q)));
        if logged != s.budget || !dense {
            let detail = format!(
                "sampler {} finished with {logged} of {} logged",
                s.id, s.budget
            );
            self.broken
                .get_or_insert((Invariant::BudgetNotExact, detail));
        }
        self.samplers[i].phase = Phase::Done;
    }

    /// A payload of sampler `i` toward the learner, through the bridge if it is remote.
    fn uplink(&mut self, i: usize, bytes: Vec<u8>) {
        let to = if self.samplers[i].via_bridge {
            To::Bridge
        } else {
            To::Learner
        };
        self.send(to, bytes);
    }

    /// A table reached sampler `i`: its prefix leaves the outbox; a resuming sampler learns
    /// where it stands.
    pub(super) fn hear_table(&mut self, i: usize, bytes: &[u8]) {
        let Ok(table) = wire::decode_message::<AckTable>(bytes) else {
            self.counts.rejected += 1;
            return;
        };
        let now = self.instant();
        let s = &mut self.samplers[i];
        let entry = table.entries.iter().find(|e| e.sampler_id == s.id).copied();
        if let Some(e) = entry {
            s.outbox.acknowledged(e.contiguous, now);
        }
        let (id, left) = (s.id, s.outbox.len());
        self.note(|| {
            format!(
                "        sampler {id} hears {:?}, {left} unacknowledged",
                entry.map(|e| e.contiguous)
            )
        });
        let s = &mut self.samplers[i];
        // The newest entry heard: a table delayed past a newer one says less.
        let newer = match (&s.heard, &entry) {
            (Some(Some(old)), Some(e)) => e.contiguous >= old.contiguous,
            (Some(Some(_)), None) => false,
            _ => true,
        };
        if newer {
            s.heard = Some(entry);
        }
    }
}
