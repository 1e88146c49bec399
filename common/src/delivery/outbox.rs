//! The sender half: a sampler's unacknowledged tuples, in sequence order, and when to send
//! them again.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// A tuple unacknowledged this long is sent again, at least: the delay grows with the
/// round trip the acknowledgements show (a learner on another host, see [`RoundTrip`]).
pub const RESEND_AFTER: Duration = Duration::from_millis(400);
/// The longest resend delay, however slow the round trip.
pub const RESEND_AFTER_MAX: Duration = Duration::from_secs(10);

/// The smoothed time from a tuple's send to its acknowledgement (TCP's estimator, RFC 6298,
/// with Karn's rule: a resent tuple gives no sample, as its acknowledgement may be the first
/// send's), so that a learner behind a network link is not flooded with resends of tuples
/// still on their way. On one host it stays far below [`RESEND_AFTER`].
#[derive(Debug, Default, Clone, Copy)]
pub struct RoundTrip {
    smoothed: Option<Duration>,
    variation: Duration,
}

impl RoundTrip {
    /// Takes one send-to-acknowledgement time into the estimate.
    pub fn sample(&mut self, rtt: Duration) {
        match self.smoothed {
            None => {
                self.smoothed = Some(rtt);
                self.variation = rtt / 2;
            }
            Some(s) => {
                let diff = s.abs_diff(rtt);
                self.variation = (self.variation * 3 + diff) / 4;
                self.smoothed = Some((s * 7 + rtt) / 8);
            }
        }
    }

    /// How long an unacknowledged tuple waits before it is sent again.
    pub fn resend_after(&self) -> Duration {
        let rto = self
            .smoothed
            .map_or(Duration::ZERO, |s| s + self.variation * 4);
        rto.clamp(RESEND_AFTER, RESEND_AFTER_MAX)
    }
}

#[derive(Debug)]
struct Pending {
    seq: u64,
    bytes: Vec<u8>,
    sent_at: Instant,
    /// Sent more than once (its acknowledgement gives no round-trip sample).
    resent: bool,
}

/// A sampler's tuples from the first one not yet acknowledged, each with its encoded bytes.
#[derive(Debug, Default)]
pub struct Outbox {
    pending: VecDeque<Pending>,
    /// The sequence number of the next tuple.
    next_seq: u64,
    /// Every sequence number below this is acknowledged.
    contiguous: u64,
    round_trip: RoundTrip,
}

impl Outbox {
    /// An empty outbox whose next tuple is `next_seq`, with everything below `contiguous`
    /// acknowledged (a resumed sampler continues where the learner's table says).
    pub fn resume_at(next_seq: u64, contiguous: u64) -> Self {
        Outbox {
            next_seq,
            contiguous,
            ..Outbox::default()
        }
    }

    /// The sequence number the next tuple must carry.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Every sequence number below this is acknowledged.
    pub fn contiguous(&self) -> u64 {
        self.contiguous
    }

    /// Tuples awaiting acknowledgement.
    pub fn len(&self) -> usize {
        self.pending.len()
    }

    /// Whether every tuple sent is acknowledged.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// Records tuple [`Outbox::next_seq`], just sent as `bytes`, and moves to the next.
    ///
    /// A tuple below the acknowledged prefix is held by the learner already (a replaying
    /// sampler makes again what its previous process sent, and the learner may acknowledge
    /// past it before it is made): it is not kept, or no later table would ever free it.
    pub fn sent(&mut self, bytes: Vec<u8>, now: Instant) {
        if self.next_seq >= self.contiguous {
            self.pending.push_back(Pending {
                seq: self.next_seq,
                bytes,
                sent_at: now,
                resent: false,
            });
        }
        self.next_seq += 1;
    }

    /// The learner holds every tuple below `contiguous`: they leave the outbox (an older
    /// table, arriving late, changes nothing). Returns whether the prefix grew.
    pub fn acknowledged(&mut self, contiguous: u64, now: Instant) -> bool {
        if contiguous <= self.contiguous {
            return false;
        }
        self.contiguous = contiguous;
        while self.pending.front().is_some_and(|p| p.seq < contiguous) {
            let p = self.pending.pop_front().expect("a front");
            if !p.resent {
                self.round_trip.sample(now - p.sent_at);
            }
        }
        true
    }

    /// Whether the oldest tuple has waited past the resend delay.
    pub fn resend_is_due(&self, now: Instant) -> bool {
        let after = self.round_trip.resend_after();
        self.pending
            .front()
            .is_some_and(|p| now.saturating_duration_since(p.sent_at) >= after)
    }

    /// Sends again, through `send`, every tuple that has waited past the resend delay, in
    /// sequence order; returns how many. A failed send ends the round with its error (the
    /// tuples not yet sent again stay due).
    pub fn resend_due<E>(
        &mut self,
        now: Instant,
        mut send: impl FnMut(&[u8]) -> Result<(), E>,
    ) -> Result<u64, E> {
        let after = self.round_trip.resend_after();
        let mut resent = 0;
        for p in self
            .pending
            .iter_mut()
            .filter(|p| now.saturating_duration_since(p.sent_at) >= after)
        {
            send(&p.bytes)?;
            p.sent_at = now;
            p.resent = true;
            resent += 1;
        }
        Ok(resent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_resend_delay_follows_a_slow_round_trip_and_never_drops_below_the_local_one() {
        let mut rt = RoundTrip::default();
        assert_eq!(rt.resend_after(), RESEND_AFTER);
        // On one host acknowledgements come back in milliseconds: the floor holds.
        for _ in 0..20 {
            rt.sample(Duration::from_millis(3));
        }
        assert_eq!(rt.resend_after(), RESEND_AFTER);
        // Behind a link of a few hundred milliseconds the delay grows past it ...
        for _ in 0..50 {
            rt.sample(Duration::from_millis(300));
        }
        let slow = rt.resend_after();
        assert!(
            slow > Duration::from_millis(300) && slow < Duration::from_secs(1),
            "{slow:?}"
        );
        // ... and is capped, however slow.
        rt.sample(Duration::from_secs(3600));
        assert_eq!(rt.resend_after(), RESEND_AFTER_MAX);
    }

    #[test]
    fn acknowledged_tuples_leave_and_only_the_overdue_are_sent_again() {
        let t0 = Instant::now();
        let mut outbox = Outbox::resume_at(5, 5);
        for k in 0..4u8 {
            assert_eq!(outbox.next_seq(), 5 + u64::from(k));
            outbox.sent(vec![k], t0 + Duration::from_millis(u64::from(k) * 200));
        }
        assert!(!outbox.resend_is_due(t0 + Duration::from_millis(399)));
        // At 500 ms only the tuple sent at 0 ms (seq 5) has waited 400 ms.
        let mut sent = Vec::new();
        let at = t0 + Duration::from_millis(500);
        assert!(outbox.resend_is_due(at));
        let n = outbox
            .resend_due(at, |b| {
                sent.push(b[0]);
                Ok::<(), ()>(())
            })
            .unwrap();
        assert_eq!((n, sent), (1, vec![0]));
        // A table holding 5 and 6 frees them; a stale one changes nothing.
        assert!(outbox.acknowledged(7, at));
        assert!(!outbox.acknowledged(6, at));
        assert_eq!((outbox.len(), outbox.contiguous()), (2, 7));
        assert!(outbox.acknowledged(9, at));
        assert!(outbox.is_empty());
    }

    #[test]
    fn a_tuple_made_again_below_the_acknowledged_prefix_is_not_kept() {
        // A replaying sampler resumed at 5; the learner held 7 and 8 from its previous
        // process and acknowledges up to 9 as soon as 5 and 6 arrive.
        let t0 = Instant::now();
        let mut outbox = Outbox::resume_at(5, 5);
        outbox.sent(vec![5], t0);
        outbox.sent(vec![6], t0);
        assert!(outbox.acknowledged(9, t0));
        outbox.sent(vec![7], t0);
        outbox.sent(vec![8], t0);
        assert!(
            outbox.is_empty(),
            "7 and 8 are held: nothing would free them"
        );
        outbox.sent(vec![9], t0);
        assert_eq!((outbox.len(), outbox.next_seq()), (1, 10));
    }
}
