//! The receiver half: what the learner knows of each sampler's sequence, dedup by sequence
//! number, and the contiguous prefix it acknowledges.

use crate::wire::SamplerAck;
use std::collections::BTreeSet;

/// What the learner knows of one sampler's sequence.
#[derive(Debug, Default)]
pub struct SeqState {
    /// Every sequence number below this is accepted or given up.
    pub contiguous: u64,
    /// Accepted sequence numbers above `contiguous` (arrived after a gap).
    above: BTreeSet<u64>,
    /// Tuples accepted.
    accepted: u64,
    /// The highest sequence number accepted, with its meta-episode and meta-step.
    last: Option<(u64, u64, u32)>,
}

impl SeqState {
    /// Records tuple `seq`, meta-step `step` of meta-episode `episode`; false when it is not
    /// new.
    pub fn accept(&mut self, seq: u64, episode: u64, step: u32) -> bool {
        if seq < self.contiguous || !self.above.insert(seq) {
            return false;
        }
        while self.above.remove(&self.contiguous) {
            self.contiguous += 1;
        }
        self.accepted += 1;
        if self.last.is_none_or(|(s, _, _)| seq > s) {
            self.last = Some((seq, episode, step));
        }
        true
    }

    /// A restarted sampler continues at `from_seq`: gaps below it are given up.
    pub fn resume_at(&mut self, from_seq: u64) {
        if from_seq > self.contiguous {
            self.contiguous = from_seq;
            self.above.retain(|&s| s >= from_seq);
            while self.above.remove(&self.contiguous) {
                self.contiguous += 1;
            }
        }
    }

    /// The acknowledgement of this sequence for sampler `sampler_id`: its contiguous prefix,
    /// what was accepted, and where a restarted sampler continues.
    pub fn ack(&self, sampler_id: u32) -> SamplerAck {
        SamplerAck {
            sampler_id,
            contiguous: self.contiguous,
            accepted: self.accepted,
            next_seq: self.last.map_or(0, |(s, _, _)| s + 1).max(self.contiguous),
            next_episode: self.last.map_or(0, |(_, e, _)| e + 1),
            last_step: self.last.map_or(0, |(_, _, t)| t),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::SeqState;

    #[test]
    fn sequence_state_dedups_and_tracks_the_contiguous_prefix() {
        let mut s = SeqState::default();
        assert!(s.accept(0, 0, 0));
        assert!(s.accept(2, 0, 2));
        assert_eq!(s.contiguous, 1);
        assert!(!s.accept(2, 0, 2), "duplicate above the prefix");
        assert!(!s.accept(0, 0, 0), "duplicate below the prefix");
        assert!(s.accept(1, 0, 1));
        assert_eq!(s.contiguous, 3);
        assert!(s.above.is_empty());
        assert_eq!(s.accepted, 3);
    }

    #[test]
    fn a_resumed_sampler_gives_up_its_gaps() {
        let mut s = SeqState::default();
        for (seq, ep, step) in [(0, 0, 0), (1, 0, 1), (4, 1, 0), (5, 1, 1)] {
            assert!(s.accept(seq, ep, step));
        }
        let a = s.ack(7);
        assert_eq!(
            (
                a.contiguous,
                a.accepted,
                a.next_seq,
                a.next_episode,
                a.last_step
            ),
            (2, 4, 6, 2, 1)
        );
        s.resume_at(6);
        assert_eq!(s.contiguous, 6);
        assert!(s.accept(6, 1, 2));
        assert_eq!(s.ack(7).contiguous, 7);
        assert_eq!(s.ack(7).accepted, 5);
        assert!(!s.accept(3, 0, 3), "a given-up gap stays closed");
    }
}
