//! The remote half, the process `metastep bridge`: the mirror's learner, as far as its
//! samplers can tell.

use super::{BridgeArgs, MetricsChunk, FRAME_TUPLES, METRICS_CHUNK_BYTES, POLL, STATS_EVERY};
use metastep_common::ipc::remote::{self, Inbox, Link};
use metastep_common::ipc::{Bus, Rejects, Role, Sender};
use metastep_common::run::{write_atomic, RunDir, Who};
use metastep_common::wire::{self, ModelNotice};
use std::io::{Read, Seek, SeekFrom};
use std::path::PathBuf;
use std::time::Instant;

/// Drops every k-th frame of tuples instead of sending it (`METASTEP_BRIDGE_DROP_EVERY`):
/// a test knob that shows the outboxes repair what a link loses.
pub(super) fn drop_every() -> Option<u64> {
    std::env::var("METASTEP_BRIDGE_DROP_EVERY")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&k| k > 0)
}

/// The remote half: the mirror's learner, as far as its samplers can tell.
pub fn bridge(args: BridgeArgs) -> anyhow::Result<()> {
    let mirror = RunDir::open(&args.run)?;
    let _span = tracing::info_span!("bridge", side = "remote", host = %args.host).entered();
    let link = Link::connect(
        args.link.endpoint()?,
        &args.link.credentials()?,
        Some(&args.head_run_id),
    )?;
    let _alive = link.alive_token(&args.host)?;
    let bus = Bus::join(mirror.run_id(), "bridge")?;
    bus.cleanup_dead_nodes(); // a bridge killed before this one left its ports
    let tuples = bus.tuple_receiver()?;
    let acks = bus.ack_sender()?;
    let models = bus.model_sender()?;
    let listener = bus.listener(Role::Learner)?;
    let acks_in = link.subscribe("acks")?;
    let models_in = link.subscribe("models")?;
    let tuples_key = format!("tuples/{}", remote::key_chunk(&args.host));
    let knob = drop_every();
    let (mut frames, mut dropped) = (0u64, 0u64);
    let mut rejected = Rejects::default();
    let mut last_stats = Instant::now();
    let metrics_key = format!("metrics/{}", remote::key_chunk(&args.host));
    let mut metrics_out = MetricsOut::open(&mirror);
    tracing::info!(ids = ?args.ids, "bridge up");
    loop {
        let stopping = bus.wait(&listener, POLL).is_err();
        // Each tuple copied once, out of shared memory into its frame.
        let mut packer = wire::FramePacker::new(FRAME_TUPLES);
        tuples.drain(|bytes, _| packer.push(bytes))?;
        for frame in packer.finish() {
            frames += 1;
            if knob.is_some_and(|k| frames % k == 0) {
                dropped += 1;
                continue;
            }
            link.put(&tuples_key, frame)?;
        }
        relay_acks(&acks_in, &acks, &mut rejected)?;
        relay_models(&mirror, &models_in, &models, &mut rejected)?;
        if stopping || last_stats.elapsed() >= STATS_EVERY {
            last_stats = Instant::now();
            // Stats read first and put last: a sampler flushes its metrics before it writes
            // its stats, so the head has every metric of a sampler it sees finished.
            let stats = read_stats(&mirror, &args.ids);
            metrics_out.forward(&mirror, &link, &metrics_key)?;
            for (id, bytes) in stats {
                link.put(&format!("stats/{id}"), bytes)?;
            }
        }
        if stopping {
            tracing::info!(
                frames,
                dropped,
                rejected = rejected.total(),
                "bridge stopped"
            );
            link.close();
            return Ok(());
        }
    }
}

/// The head's acknowledgement tables onto the mirror's `acks` service (waking samplers).
pub(super) fn relay_acks(
    inbox: &Inbox,
    acks: &Sender,
    rejected: &mut Rejects,
) -> anyhow::Result<()> {
    let mut any = false;
    let mut failed = None;
    Link::poll(inbox, |_, frame| match wire::decode_frame(&frame) {
        Ok(messages) => {
            for m in messages {
                if let Err(e) = acks.send(m) {
                    failed = Some(e);
                }
                any = true;
            }
        }
        Err(e) => rejected.record("acks", e.kind(), &"the head", &e),
    });
    if let Some(e) = failed {
        return Err(e.into());
    }
    if any {
        acks.update_connections();
        acks.wake();
    }
    Ok(())
}

/// Each model file from the head into the mirror's `models/` (checked whole before it is
/// written), then its notice to the samplers, as the learner does on the head.
pub(super) fn relay_models(
    mirror: &RunDir,
    inbox: &Inbox,
    models: &Sender,
    rejected: &mut Rejects,
) -> anyhow::Result<()> {
    let mut newest = None;
    let mut failed = None;
    Link::poll(inbox, |_, bytes| match save_model(mirror, &bytes) {
        Ok(notice) => newest = Some(notice),
        Err(e @ metastep_common::Error::Wire(_)) => {
            rejected.record("models", "invalid_model", &"the head", &e)
        }
        Err(e) => failed = Some(e),
    });
    if let Some(e) = failed {
        return Err(e.into());
    }
    if let Some(notice) = newest {
        models.update_connections();
        models.send(&wire::encode_message(&notice))?;
        models.wake();
    }
    Ok(())
}

/// Writes a model file from the head into `mirror` and returns its notice.
pub fn save_model(mirror: &RunDir, bytes: &[u8]) -> metastep_common::Result<ModelNotice> {
    let (version, dataset_size) = mirror.save_model_bytes(bytes)?;
    Ok(ModelNotice {
        version,
        dataset_size,
    })
}

/// The samplers' stats files, as they are now.
fn read_stats(mirror: &RunDir, ids: &[u32]) -> Vec<(u32, Vec<u8>)> {
    ids.iter()
        .filter_map(|&id| Some((id, std::fs::read(mirror.stats_path(Who::Sampler(id))).ok()?)))
        .collect()
}

/// How much of the mirror's `metrics.csv` has gone to the head; noted in the mirror, so that
/// a restarted bridge goes on from there.
struct MetricsOut {
    offset: u64,
    note: PathBuf,
}

impl MetricsOut {
    fn open(mirror: &RunDir) -> MetricsOut {
        let note = mirror.root().join("metrics.forwarded");
        let offset = std::fs::read_to_string(&note)
            .ok()
            .and_then(|t| t.trim().parse().ok())
            .unwrap_or(0);
        MetricsOut { offset, note }
    }

    /// Puts the whole lines added to the mirror's `metrics.csv` since the last put (at most
    /// [`METRICS_CHUNK_BYTES`]; the rest next time).
    fn forward(&mut self, mirror: &RunDir, link: &Link, key: &str) -> anyhow::Result<()> {
        let path = mirror.metrics_path();
        let Ok(mut file) = std::fs::File::open(&path) else {
            return Ok(()); // no sampler has written one yet
        };
        file.seek(SeekFrom::Start(self.offset))?;
        let mut bytes = Vec::new();
        file.take(METRICS_CHUNK_BYTES).read_to_end(&mut bytes)?;
        let Some(end) = bytes.iter().rposition(|&b| b == b'\n') else {
            return Ok(());
        };
        bytes.truncate(end + 1);
        let chunk = MetricsChunk {
            mirror: mirror.run_id().to_string(),
            offset: self.offset,
            text: String::from_utf8_lossy(&bytes).into_owned(),
        };
        link.put(key, serde_json::to_vec(&chunk)?)?;
        self.offset += bytes.len() as u64;
        if let Err(e) = write_atomic(&self.note, self.offset.to_string().as_bytes()) {
            tracing::warn!(%e, "how far the metrics went not noted");
        }
        Ok(())
    }
}
