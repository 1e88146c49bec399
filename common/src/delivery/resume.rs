//! Where a restarted sampler continues, from its entry in the learner's acknowledgement table.

use crate::wire::SamplerAck;

/// Where a sampler continues after a restart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ResumePoint {
    /// The sequence number of the next tuple it sends (and says in its resume notice).
    pub next_seq: u64,
    /// The meta-episode it makes first.
    pub episode: u64,
    /// Steps of that meta-episode made again without sending: the learner holds them.
    pub replayed_steps: u32,
    /// Steps of the interrupted meta-episode that are never made (a sampler that cannot
    /// replay starts the next meta-episode instead).
    pub steps_not_made: u64,
}

/// Where a sampler whose meta-episodes have `horizon` steps continues, given the learner's
/// `entry` for it (none: it never heard of the sampler).
///
/// A sampler that can replay (its meta-episodes are fixed by their streams, so a tuple made
/// again is the tuple sent before) continues at the first tuple the learner does not hold
/// contiguously: what it had sent past a gap comes again and is deduplicated, and the gap is
/// filled, so its whole budget reaches the log. One that cannot replay (ε-greedy on whichever
/// model reached it) continues past the newest tuple held: the tuples of a gap, never
/// acknowledged, are given up, and the rest of an interrupted meta-episode is not made.
pub fn resume_point(entry: Option<&SamplerAck>, horizon: u64, can_replay: bool) -> ResumePoint {
    let Some(a) = entry else {
        return ResumePoint::default();
    };
    if can_replay {
        return ResumePoint {
            next_seq: a.contiguous,
            episode: a.contiguous / horizon,
            replayed_steps: (a.contiguous % horizon) as u32,
            steps_not_made: 0,
        };
    }
    let ends_episode = u64::from(a.last_step) + 1 >= horizon || a.next_seq == 0;
    ResumePoint {
        next_seq: a.next_seq,
        episode: a.next_episode,
        replayed_steps: 0,
        steps_not_made: if ends_episode {
            0
        } else {
            horizon - u64::from(a.last_step) - 1
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ack(contiguous: u64, next_seq: u64, last_step: u32) -> SamplerAck {
        SamplerAck {
            sampler_id: 0,
            contiguous,
            accepted: 0,
            next_seq,
            next_episode: (next_seq - 1) / 5 + 1,
            last_step,
        }
    }

    #[test]
    fn a_replaying_sampler_fills_its_gap_and_one_that_cannot_gives_it_up() {
        // Horizon 5; held 0..7 and 9, so 7 and 8 are a gap; the newest held is 9 (episode 1, step 4).
        let a = ack(7, 10, 4);
        let replay = resume_point(Some(&a), 5, true);
        assert_eq!(
            replay,
            ResumePoint {
                next_seq: 7,
                episode: 1,
                replayed_steps: 2,
                steps_not_made: 0
            }
        );
        let past = resume_point(Some(&a), 5, false);
        assert_eq!(
            (past.next_seq, past.episode, past.steps_not_made),
            (10, 2, 0)
        );
        // Interrupted mid-episode at step 1 of episode 2 (seq 11).
        let mid = resume_point(Some(&ack(12, 12, 1)), 5, false);
        assert_eq!((mid.next_seq, mid.episode, mid.steps_not_made), (12, 3, 3));
        assert_eq!(resume_point(None, 5, true), ResumePoint::default());
    }
}
