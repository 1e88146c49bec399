//! Samplers on other hosts (feature `remote`): the two halves of the bridge between a run's
//! shared memory and zenoh, and `metastep attach --connect`.
//!
//! - The **head** half runs in the launcher of `metastep run --listen EP`: it answers joins
//!   (claiming sampler ids in the run folder, recording the host of each), puts remote
//!   tuples on the run's `tuples` service as one more publisher and wakes the learner,
//!   carries acknowledgement tables and model files out, writes remote samplers' stats into
//!   the run folder, and marks a host's samplers lost when its bridge has been gone longer
//!   than the run's acknowledgement timeout.
//! - The **remote** half is the process `metastep bridge` that `metastep attach --connect`
//!   starts (and restarts, should it die) beside its samplers. The samplers run unchanged
//!   in a *mirror* of the run folder under their own iceoryx2 prefix; the bridge is their
//!   learner: it takes their tuples out of shared memory, sends them to the head in frames,
//!   and publishes the head's acknowledgements and models to them.
//!
//! Nothing is acknowledged before the learner holds it, so a frame lost with a broken link
//! or a killed bridge is sent again by the samplers' outboxes; every zenoh call is in
//! `metastep_common::ipc::remote`.
//!
//! Without the feature, [`shell`] stands in with the same names: its flags are hidden and
//! say how to get the feature, so that no call site carries a `cfg`.

#[cfg(feature = "remote")]
use std::time::Duration;

#[cfg(feature = "remote")]
mod args;
#[cfg(feature = "remote")]
mod attach;
#[cfg(feature = "remote")]
mod head;
#[cfg(feature = "remote")]
mod remote;
#[cfg(not(feature = "remote"))]
mod shell;

#[cfg(feature = "remote")]
pub use self::{
    args::{BridgeArgs, ConnectArgs, ListenArgs, RemoteAttachArgs},
    attach::attach_remote,
    head::{HeadBridge, HeadBridgeStats},
    remote::{bridge, save_model},
};
#[cfg(not(feature = "remote"))]
pub use shell::{
    attach_remote, bridge, BridgeArgs, ConnectArgs, HeadBridge, ListenArgs, RemoteAttachArgs,
};

/// How often each half looks at zenoh between shared-memory wake-ups.
#[cfg(feature = "remote")]
const POLL: Duration = Duration::from_millis(2);
/// The newest acknowledgement table is put again this often, so that a remote bridge that
/// (re)connects learns where its samplers stand without waiting for new tuples.
#[cfg(feature = "remote")]
const ACKS_AGAIN: Duration = Duration::from_millis(250);
/// Remote samplers' stats are forwarded, and the head's bridge stats written, this often.
#[cfg(feature = "remote")]
const STATS_EVERY: Duration = Duration::from_millis(500);
/// Tuples per frame at most (≈ 300 bytes each for Nav2D: a frame well under a MiB).
#[cfg(feature = "remote")]
const FRAME_TUPLES: usize = 2048;

/// A piece of a remote mirror's `metrics.csv`, whole lines from byte `offset` on: its
/// samplers' metrics on their way into the head's run folder. The head appends what it
/// has not had from that mirror yet, so a chunk put twice (a bridge restarted between its
/// put and its note of it) is written once.
#[cfg(feature = "remote")]
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct MetricsChunk {
    /// The mirror's run id (a host that comes back makes a new mirror, counted from 0).
    mirror: String,
    /// Where `text` starts in the mirror's `metrics.csv`.
    offset: u64,
    /// Whole lines.
    text: String,
}

/// The most of a mirror's `metrics.csv` one chunk carries.
#[cfg(feature = "remote")]
const METRICS_CHUNK_BYTES: u64 = 1 << 20;

/// What a flag of the feature `remote` says in a build without it.
pub fn needs_remote_feature(flag: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "{flag} needs samplers on other hosts, which this build leaves out: build with \
         `cargo build --release --features remote`"
    )
}
