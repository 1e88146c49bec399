//! The learner's loop and the bridge's, around the processes' own code: the intake decides,
//! the log is written before anything is acknowledged, tables go to every sampler.

use super::{tuple, Invariant, Mutation, Taken, To, World, ACK_EVERY_MS, FRAME_MESSAGES};
use crate::{delivery, wire};
use metastep_common::wire::AckTable;

impl World {
    /// Drains the inbox, logs what is new, then publishes the table (when something was
    /// accepted, and at least every [`ACK_EVERY_MS`]).
    pub(super) fn learner_tick(&mut self) {
        let inbox = std::mem::take(&mut self.learner.inbox);
        let mut records = Vec::new();
        for bytes in inbox {
            match self.learner.intake.take(&bytes) {
                Taken::Tuple(t) => records.push((t, bytes)),
                Taken::Duplicate if self.mutation == Some(Mutation::NoDedup) => {
                    let t = wire::decode_tuple(&bytes).expect("a duplicate decodes");
                    records.push((t, bytes));
                }
                Taken::Duplicate => self.counts.duplicates += 1,
                Taken::Notice => {}
                Taken::Rejected { kind, detail } => {
                    self.note(|| format!("        rejected {kind}: {detail}"));
                    self.counts.rejected += 1;
                }
            }
        }
        let accepted = !records.is_empty();
        for (t, bytes) in records {
            self.write_record(&t, &bytes);
        }
        if accepted || self.now_ms >= self.learner.last_ack_ms + ACK_EVERY_MS {
            self.publish_table();
        }
    }

    /// Appends one record to the log (flushed before the table that acknowledges it), and
    /// checks that it is a tuple its sampler made, logged once.
    fn write_record(&mut self, t: &metastep_method::tuple::MetaTuple, bytes: &[u8]) {
        let p = t.provenance;
        self.disk
            .log
            .extend_from_slice(&wire::log_record_header(bytes));
        self.disk.log.extend_from_slice(bytes);
        let made = self
            .samplers
            .get(p.sampler_id as usize)
            .is_some_and(|s| p.seq < s.budget && *t == tuple(s.id, p.seq, self.horizon));
        if !made {
            let detail = format!("sampler {} seq {} was never made", p.sampler_id, p.seq);
            self.broken.get_or_insert((Invariant::NotMade, detail));
        }
        if !self.disk.held.insert((p.sampler_id, p.seq)) {
            let detail = format!("sampler {} seq {} logged again", p.sampler_id, p.seq);
            self.broken.get_or_insert((Invariant::LoggedTwice, detail));
        }
    }

    /// The acknowledgement table to every sampler; what it acknowledges is recorded, and
    /// must never go back.
    fn publish_table(&mut self) {
        self.learner.last_ack_ms = self.now_ms;
        let table = AckTable {
            entries: self.learner.intake.acks(),
            dataset_size: self.disk.held.len() as u64,
            model_version: None,
        };
        for e in &table.entries {
            let Some(acked) = self.disk.acked.get_mut(e.sampler_id as usize) else {
                continue; // a forged id the intake keeps a state for; no sampler hears it
            };
            if e.contiguous < *acked {
                let detail = format!(
                    "sampler {}: {} acknowledged after {}",
                    e.sampler_id, e.contiguous, acked
                );
                self.broken.get_or_insert((Invariant::AckWentBack, detail));
            }
            *acked = (*acked).max(e.contiguous);
        }
        let said: Vec<(u32, u64)> = table
            .entries
            .iter()
            .map(|e| (e.sampler_id, e.contiguous))
            .collect();
        self.note(|| format!("        table (sampler, contiguous): {said:?}"));
        let bytes = wire::encode_message(&table);
        for i in 0..self.samplers.len() {
            self.send(To::Sampler(i), bytes.clone());
        }
    }

    /// The bridge packs what it holds into frames toward the learner's side.
    pub(super) fn bridge_tick(&mut self) {
        let held = std::mem::take(&mut self.bridge.buffer);
        for frame in wire::encode_frames(&held, FRAME_MESSAGES) {
            self.send(To::LearnerFrame, frame);
        }
    }

    /// A payload on the learner's service that no sampler made: sampler `id`'s id with a
    /// sequence number past the window the learner accepts, whenever it arrives (no
    /// prefix ever exceeds the sampler's budget). One inside the window is a sampler's own
    /// word on one host; the bridge checks the ids a remote host speaks for.
    pub(super) fn forge(&mut self, id: u32) {
        let budget = self.samplers[id as usize].budget;
        let seq = budget + delivery::SEQ_WINDOW + self.rng_seq();
        let mut forged = tuple(id, seq, self.horizon);
        forged.reward = 1e9;
        self.send(To::Learner, wire::encode_tuple(&forged));
    }

    fn rng_seq(&mut self) -> u64 {
        use rand::Rng as _;
        self.rng.random_range(0..1000)
    }
}
