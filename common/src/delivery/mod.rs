//! Delivery of meta-tuples from samplers to the learner, both halves side by side: nothing
//! acknowledged is ever lost, nothing is logged twice.
//!
//! - Every tuple carries its sampler's dense sequence number (0, 1, 2, …).
//! - The **sender half** ([`Outbox`]) keeps each tuple until the learner acknowledges it and
//!   sends again what stays unacknowledged longer than the round trip allows
//!   ([`Outbox::resend_due`]).
//! - The **receiver half** ([`SeqState`], one per sampler) accepts each sequence number once,
//!   and acknowledges the prefix it holds without a gap; a restarted sampler says where it
//!   continues ([`SeqState::resume_at`]); [`Intake`] is the learner's decision per payload
//!   over every sampler's state, and [`resume_point`] where a restarted sampler continues.
//!
//! iceoryx2 loses a new publisher's first samples until the subscriber has connected, and
//! discards when a subscriber's buffer is full; a network link loses, repeats and reorders.
//! The resend repairs loss, the dedup repairs repetition and reordering, and neither blocks.
//! Both halves are plain data with no I/O, so that the processes and a test can drive them
//! alike: the sampler sends what the outbox says, the learner logs what the receiver accepts
//! before it acknowledges it.

mod intake;
mod outbox;
mod receiver;
mod resume;

pub use intake::{Intake, Taken, SEQ_WINDOW};
pub use outbox::{Outbox, RoundTrip, RESEND_AFTER, RESEND_AFTER_MAX};
pub use receiver::SeqState;
pub use resume::{resume_point, ResumePoint};
