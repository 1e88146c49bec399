//! The ports a process holds on a run's services: a [`Sender`] that publishes and wakes, a
//! [`Receiver`] that reads (and finds the newest model notice), and the event pair
//! [`Waker`] / [`Listener`]. [`super::Bus`] opens them.

use super::{err, Rejects, Svc};
use crate::error::IpcError;
use crate::wire::{self, ModelNotice, ServiceMessage};
use crate::Result;
use iceoryx2::port::listener::Listener as IoxListener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use std::time::Duration;

/// Publishes byte messages and wakes their readers.
pub struct Sender {
    pub(super) publisher: Publisher<Svc, [u8], ()>,
    pub(super) notifiers: Vec<Notifier<Svc>>,
}

impl Sender {
    pub(super) fn new(
        publisher: Publisher<Svc, [u8], ()>,
        notifier: Notifier<Svc>,
    ) -> Result<Self, IpcError> {
        Self::with_extra(publisher, vec![notifier])
    }
    pub(super) fn with_extra(
        publisher: Publisher<Svc, [u8], ()>,
        notifiers: Vec<Notifier<Svc>>,
    ) -> Result<Self, IpcError> {
        Ok(Sender {
            publisher,
            notifiers,
        })
    }

    /// Publishes `bytes`; returns how many subscribers it reached (0 when none is connected
    /// yet or every buffer is full: the caller's protocol resends). Does not wake anyone.
    pub fn send(&self, bytes: &[u8]) -> Result<usize, IpcError> {
        let sample = ipc_try!(self.publisher.loan_slice_uninit(bytes.len()), "loan sample");
        let sample = sample.write_from_slice(bytes);
        Ok(ipc_try!(sample.send(), "send sample"))
    }

    /// Wakes the readers (one event after a burst of sends, not one per message).
    pub fn wake(&self) {
        for n in &self.notifiers {
            let _ = n.notify();
        }
    }

    /// Connects to subscribers that appeared since the last send.
    pub fn update_connections(&self) {
        let _ = self.publisher.update_connections();
    }
}

/// The publisher a message came from: what a rejected payload is counted against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Source(pub(super) u128);

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "publisher-{:032x}", self.0)
    }
}

/// What [`Receiver::newest_model`] found.
#[derive(Debug, Default)]
pub struct NewestModel {
    /// The newest model version above the one asked about, if any was announced (the model
    /// itself is in the run folder).
    pub version: Option<u64>,
    /// Newer models than that version which it overtook.
    pub skipped: u64,
}

/// Reads byte messages.
pub struct Receiver(pub(super) Subscriber<Svc, [u8], ()>);

impl Receiver {
    /// Calls `f` on every waiting message with its source (the sending publisher's id);
    /// returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(&[u8], Source)) -> Result<usize, IpcError> {
        let mut n = 0;
        while let Some(sample) = ipc_try!(self.0.receive(), "receive") {
            f(
                sample.payload(),
                Source(sample.header().publisher_id().value()),
            );
            n += 1;
        }
        Ok(n)
    }

    /// Decodes every waiting message of `service` (of the one kind it carries) and hands it
    /// to `take`; undecodable ones, and those of another service, are counted in `rejects`.
    pub fn drain_messages<M: ServiceMessage>(
        &self,
        service: &str,
        rejects: &mut Rejects,
        mut take: impl FnMut(M),
    ) -> Result<usize, IpcError> {
        self.drain(|bytes, source| match wire::decode_message::<M>(bytes) {
            Ok(m) => take(m),
            Err(e) => rejects.record(service, e.kind(), &source, &e),
        })
    }

    /// Takes every waiting model notice and keeps the newest version above `after`; the
    /// older ones it overtook are counted as skipped, undecodable ones in `rejects`. A reader
    /// acts only on the newest model, so a slow one never works through a backlog.
    pub fn newest_model(
        &self,
        after: Option<u64>,
        rejects: &mut Rejects,
    ) -> Result<NewestModel, IpcError> {
        let mut out = NewestModel::default();
        self.drain_messages("models", rejects, |m: ModelNotice| {
            if Some(m.version) > after {
                out.skipped += 1;
                out.version = out.version.max(Some(m.version));
            }
        })?;
        out.skipped = out.skipped.saturating_sub(1);
        Ok(out)
    }

    /// Connects to publishers that appeared since the last receive.
    pub fn update_connections(&self) {
        let _ = self.0.update_connections();
    }
}

/// Wakes the processes of one role (the notifying side, as [`std::task::Waker`] is).
pub struct Waker(pub(super) Notifier<Svc>);

impl Waker {
    /// Sends the wake-up.
    pub fn wake(&self) {
        let _ = self.0.notify();
    }
}

/// Waits for a wake-up of its role.
pub struct Listener(pub(super) IoxListener<Svc>);

impl Listener {
    /// Blocks until woken or `timeout` passes; returns whether it was woken. Every pending
    /// wake-up is consumed.
    pub fn wait(&self, timeout: Duration) -> bool {
        matches!(self.0.timed_wait(|_| {}, timeout), Ok(n) if n > 0)
    }
}
