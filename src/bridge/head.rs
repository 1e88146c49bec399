//! The head's half: a thread of the launcher of `metastep run --listen` between the run's
//! shared memory and zenoh.

use super::{ListenArgs, MetricsChunk, ACKS_AGAIN, POLL, STATS_EVERY};
use anyhow::Context;
use metastep_common::ipc::remote::{self, Inbox, Link};
use metastep_common::ipc::{Bus, Receiver, Rejects, Role, Sender};
use metastep_common::run::{
    metric_rows, read_json, write_json, Metrics, RunDir, SamplerStats, Who,
};
use metastep_common::wire::{self, JoinMessage};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What the head's bridge counted: `bridge.json` in the run folder.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct HeadBridgeStats {
    /// The endpoint it listens on.
    pub endpoint: String,
    /// Frames of tuples received.
    pub frames: u64,
    /// Messages of those frames put on the `tuples` service.
    pub forwarded: u64,
    /// Messages the learner's buffer had no room for (the samplers resend them).
    pub not_delivered: u64,
    /// Joins answered, and the sampler ids each host holds.
    pub hosts: BTreeMap<String, Vec<u32>>,
    /// Joins refused (the job was finishing).
    pub joins_refused: u64,
    /// Remote connections zenoh refused for a wrong or missing user or password, or for a
    /// client certificate it does not trust (TLS with `enable_mtls`).
    pub auth_refused: u64,
    /// Frames, stats and queries refused as malformed or forged.
    pub rejected: Rejects,
    /// Remote samplers' metric rows written into the head's `metrics.csv` and `tb/`.
    pub metric_rows: u64,
    /// The hosts whose bridges were alive at the last look (every 500 ms).
    pub alive: Vec<String>,
    /// Whether it is serving (false once the launcher stopped it).
    pub serving: bool,
    /// Why it stopped serving before the launcher stopped it, if it did.
    pub error: Option<String>,
}

/// The head's half, a thread of the launcher; stopped and joined on drop.
pub struct HeadBridge {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl HeadBridge {
    /// Listens on the endpoint of `args` for run `run`; fails at once on an endpoint that
    /// cannot be used or that would accept remotes without authentication.
    pub fn start(run: &RunDir, args: &ListenArgs) -> anyhow::Result<HeadBridge> {
        let endpoint = args.listen.clone().expect("started only with --listen");
        let link = Link::listen(&endpoint, &args.credentials(), run.run_id())?;
        eprintln!("metastep: listening for remote samplers on {endpoint}");
        let stop = Arc::new(AtomicBool::new(false));
        let (run, flag) = (run.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("bridge".into())
            .spawn(move || {
                let _span = tracing::info_span!("bridge", side = "head").entered();
                let mut stats = HeadBridgeStats {
                    endpoint,
                    serving: true,
                    ..HeadBridgeStats::default()
                };
                if let Err(e) = head_loop(&run, &link, &flag, &mut stats) {
                    tracing::error!(%e, "the head's bridge stopped");
                    stats.error = Some(format!("{e:#}"));
                }
                stats.serving = false;
                stats.auth_refused = remote::auth_refusals();
                let _ = write_json(&run.bridge_path(), &stats);
                link.close();
            })
            .context("starting the bridge thread")?;
        Ok(HeadBridge {
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for HeadBridge {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The head's ports: the run's shared memory on one side, zenoh on the other.
struct Head<'a> {
    run: &'a RunDir,
    link: &'a Link,
    tuples: Sender,
    acks: Receiver,
    models: Receiver,
    tuples_in: Inbox,
    stats_in: Inbox,
    ack_timeout: Duration,
    last_acks: Option<Vec<u8>>,
    acks_put: Instant,
    model: Option<u64>,
    /// Why every join is refused, decided once from the run's config (a run in rounds).
    refusal: Option<String>,
    /// When each host's bridge was last seen alive.
    seen: BTreeMap<String, Instant>,
    metrics_in: Inbox,
    /// How far each remote mirror's `metrics.csv` has been written here, by (host, mirror).
    metrics_at: BTreeMap<(String, String), u64>,
    /// A metrics writer per remote sampler: its rows go where a local sampler's would.
    metrics: BTreeMap<u32, Metrics>,
    /// The hosts that held samplers before the run was resumed and have not come back since:
    /// if one stays away for the run's acknowledgement timeout, its unfinished samplers are
    /// handed to the launcher to run here (on a live run a host that goes is marked lost).
    resumed: BTreeSet<String>,
}

pub(super) fn head_loop(
    run: &RunDir,
    link: &Link,
    stop: &AtomicBool,
    stats: &mut HeadBridgeStats,
) -> anyhow::Result<()> {
    let config = run.config()?;
    let bus = Bus::join(run.run_id(), "bridge")?;
    let listener = bus.listener(Role::Launcher)?;
    let join = link.queryable("join")?;
    let model_q = link.queryable("model")?;
    let mut head = Head {
        run,
        link,
        tuples: bus.tuple_sender(wire::max_tuple_bytes(config.meta_state_dim()))?,
        acks: bus.ack_receiver()?,
        models: bus.model_receiver()?,
        tuples_in: link.subscribe("tuples/*")?,
        stats_in: link.subscribe("stats/*")?,
        metrics_in: link.subscribe("metrics/*")?,
        metrics_at: BTreeMap::new(),
        metrics: BTreeMap::new(),
        ack_timeout: Duration::from_secs_f64(config.run.ack_timeout_s),
        last_acks: None,
        acks_put: Instant::now(),
        model: None,
        refusal: crate::attach::refusal_under_rounds(&config),
        seen: BTreeMap::new(),
        resumed: BTreeSet::new(),
    };
    // The hosts of a resumed run hold their ids still (the claims are the record), and are
    // waited for from now.
    for (id, _) in run.claimed_samplers()? {
        if let Some((host, _)) = run.remote_sampler(id) {
            stats.hosts.entry(host.clone()).or_default().push(id);
            head.seen.insert(host.clone(), Instant::now());
            head.resumed.insert(host);
        }
    }
    let mut last_stats = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        listener.wait(POLL);
        head.forward_tuples(stats)?;
        head.forward_acks()?;
        head.forward_models(stats)?;
        link.queries("join", &join, |q| Some(head.answer_join(q, stats)));
        link.queries("model", &model_q, |_| head.newest_model_file());
        head.take_metrics(stats);
        head.take_stats(stats);
        if last_stats.elapsed() >= STATS_EVERY {
            last_stats = Instant::now();
            stats.alive = head.watch_hosts(stats)?;
            stats.auth_refused = remote::auth_refusals();
            write_json(&run.bridge_path(), stats)?;
        }
    }
    Ok(())
}

impl Head<'_> {
    /// Remote tuples onto the `tuples` service, as one more publisher; wakes the learner.
    pub(super) fn forward_tuples(&mut self, stats: &mut HeadBridgeStats) -> anyhow::Result<()> {
        let mut failed = None;
        let n = Link::poll(&self.tuples_in, |host, frame| {
            let messages = match wire::decode_frame(&frame) {
                Ok(m) => m,
                Err(e) => return stats.rejected.record("bridge", e.kind(), &host, &e),
            };
            stats.frames += 1;
            let held = stats.hosts.get(host).cloned().unwrap_or_default();
            for m in messages {
                // A host speaks only for the samplers it holds: anything else is forged.
                match wire::sampler_of(m) {
                    Ok(id) if held.contains(&id) => {}
                    Ok(id) => {
                        let why = format!("sampler {id} is not one of the host's");
                        stats
                            .rejected
                            .record("bridge", "foreign_sampler", &host, &why);
                        continue;
                    }
                    Err(e) => {
                        stats.rejected.record("bridge", e.kind(), &host, &e);
                        continue;
                    }
                }
                match self.tuples.send(m) {
                    Ok(0) => stats.not_delivered += 1,
                    Ok(_) => stats.forwarded += 1,
                    Err(e) => failed = Some(e),
                }
            }
        });
        if let Some(e) = failed {
            return Err(e.into());
        }
        if n > 0 {
            self.tuples.update_connections();
            self.tuples.wake();
        }
        Ok(())
    }

    /// The newest acknowledgement table out, when it changed and every [`ACKS_AGAIN`].
    pub(super) fn forward_acks(&mut self) -> anyhow::Result<()> {
        let mut newest = None;
        self.acks.drain(|bytes, _| newest = Some(bytes.to_vec()))?;
        let changed = newest.is_some();
        if changed {
            self.last_acks = newest;
        }
        if let Some(bytes) = &self.last_acks {
            if changed || self.acks_put.elapsed() >= ACKS_AGAIN {
                self.link
                    .put("acks", wire::encode_frame([bytes.as_slice()]))?;
                self.acks_put = Instant::now();
            }
        }
        Ok(())
    }

    /// Each newly announced model file out, as the learner wrote it.
    pub(super) fn forward_models(&mut self, stats: &mut HeadBridgeStats) -> anyhow::Result<()> {
        let newest = self.models.newest_model(self.model, &mut stats.rejected)?;
        if let Some(version) = newest.version {
            let bytes = self.run.model_bytes(version)?;
            self.link.put("models", bytes)?;
            self.model = Some(version);
        }
        Ok(())
    }

    pub(super) fn newest_model_file(&self) -> Option<Vec<u8>> {
        let version = self.run.latest_model_version()?;
        self.run.model_bytes(version).ok()
    }

    /// A join: ids claimed in the run folder, recorded as the host's; refused once the job
    /// is finishing.
    pub(super) fn answer_join(&mut self, request: &[u8], stats: &mut HeadBridgeStats) -> Vec<u8> {
        if request.is_empty() {
            return Vec::new(); // a probe: which runs listen here
        }
        let answer = match wire::decode_join(request) {
            Ok(JoinMessage::Request { host, samplers }) => self.claim(&host, samplers, stats),
            Ok(_) => refused("not a join request"),
            Err(e) => {
                stats.rejected.record("join", e.kind(), &"a join query", &e);
                refused(&format!("unreadable join request: {e}"))
            }
        };
        if matches!(answer, JoinMessage::Refused { .. }) {
            stats.joins_refused += 1;
        }
        wire::encode_join(&answer)
    }

    pub(super) fn claim(
        &mut self,
        host: &str,
        samplers: u32,
        stats: &mut HeadBridgeStats,
    ) -> JoinMessage {
        let host = remote::key_chunk(host);
        if self.run.is_finishing() || self.run.summary_path().exists() {
            return refused("the job is finishing: its sampling phase is over");
        }
        if let Some(why) = &self.refusal {
            return refused(why);
        }
        let config_toml = match std::fs::read_to_string(self.run.config_path()) {
            Ok(t) => t,
            Err(e) => return refused(&format!("the head cannot read its config: {e}")),
        };
        let resume = match self.unfinished_of(&host, stats) {
            Ok(r) => r,
            Err(e) => {
                return refused(&format!(
                    "the head could not look up {host}'s samplers: {e}"
                ))
            }
        };
        let mut ids: Vec<u32> = resume
            .iter()
            .map(|(id, _)| *id)
            .take(samplers as usize)
            .collect();
        let resume: Vec<(u32, String)> = resume.into_iter().take(ids.len()).collect();
        while ids.len() < samplers as usize {
            match self.run.claim_sampler_id() {
                Ok(id) => ids.push(id),
                Err(e) => return refused(&format!("the head could not claim an id: {e}")),
            }
        }
        for &id in &ids {
            if let Err(e) = self.run.record_remote_sampler(id, &host, false) {
                return refused(&format!("the head could not record sampler {id}: {e}"));
            }
        }
        tracing::info!(%host, ?ids, resumed = resume.len(), "remote samplers joined");
        let held = stats.hosts.entry(host.clone()).or_default();
        held.extend(
            ids.iter()
                .filter(|id| !held.contains(id))
                .collect::<Vec<_>>(),
        );
        self.seen.insert(host, Instant::now());
        JoinMessage::Accepted {
            run_id: self.run.run_id().to_string(),
            config_toml,
            sampler_ids: ids,
            resume,
        }
    }

    /// The samplers `host` held and left unfinished, with their last stats, when its
    /// earlier bridge is gone (a host that joins again while its first attach still runs
    /// gets new ids).
    pub(super) fn unfinished_of(
        &self,
        host: &str,
        stats: &HeadBridgeStats,
    ) -> anyhow::Result<Vec<(u32, String)>> {
        let Some(held) = stats.hosts.get(host) else {
            return Ok(Vec::new());
        };
        if self
            .link
            .alive_hosts(Duration::from_millis(200))?
            .iter()
            .any(|h| h == host)
        {
            return Ok(Vec::new());
        }
        let mut out = Vec::new();
        // Not one the launcher has taken over.
        for &id in held
            .iter()
            .filter(|&&id| self.run.remote_sampler(id).is_some())
        {
            let path = self.run.stats_path(Who::Sampler(id));
            let last = std::fs::read_to_string(&path).unwrap_or_default();
            let finished = serde_json::from_str::<SamplerStats>(&last).is_ok_and(|s| s.finished);
            if !finished {
                out.push((id, last));
            }
        }
        Ok(out)
    }

    /// Remote samplers' metric rows into the run's `metrics.csv` and `tb/sampler-{id}/`, as
    /// a local sampler's are: only rows of samplers the host holds, each chunk's lines once.
    pub(super) fn take_metrics(&mut self, stats: &mut HeadBridgeStats) {
        let mut chunks = Vec::new();
        Link::poll(
            &self.metrics_in,
            |host, bytes| match serde_json::from_slice::<MetricsChunk>(&bytes) {
                Ok(c) => chunks.push((host.to_string(), c)),
                Err(e) => stats
                    .rejected
                    .record("metrics", "invalid_content", &host, &e),
            },
        );
        if chunks.is_empty() {
            return;
        }
        for (host, chunk) in chunks {
            let at = self
                .metrics_at
                .entry((host.clone(), chunk.mirror))
                .or_insert(0);
            let end = chunk.offset + chunk.text.len() as u64;
            // Both ends fall on line breaks: what was had is whole lines at the start.
            let Some(new) = usize::try_from(at.saturating_sub(chunk.offset))
                .ok()
                .and_then(|skip| chunk.text.get(skip..))
            else {
                continue; // all of it had already
            };
            *at = (*at).max(end);
            let held = stats.hosts.get(&host).cloned().unwrap_or_default();
            let (rows, unreadable) = metric_rows(new);
            for _ in 0..unreadable {
                stats
                    .rejected
                    .record("metrics", "invalid_content", &host, &"an unreadable row");
            }
            for row in rows {
                let id = row
                    .process
                    .strip_prefix("sampler/")
                    .and_then(|i| i.parse().ok());
                let Some(id) = id.filter(|id| held.contains(id)) else {
                    let why = format!("{} is not one of the host's samplers", row.process);
                    stats
                        .rejected
                        .record("metrics", "foreign_sampler", &host, &why);
                    continue;
                };
                let run = self.run;
                self.metrics
                    .entry(id)
                    .or_insert_with(|| Metrics::open(run, &row.process))
                    .record(&row);
                stats.metric_rows += 1;
            }
        }
        for m in self.metrics.values_mut() {
            m.flush();
        }
    }

    /// Remote samplers' stats into the run folder, where the launcher and `status` read
    /// them; only for ids a remote host holds.
    pub(super) fn take_stats(&mut self, stats: &mut HeadBridgeStats) {
        let run = self.run;
        Link::poll(&self.stats_in, |key, bytes| {
            let parsed = key.parse::<u32>().ok().and_then(|id| {
                let s: SamplerStats = serde_json::from_slice(&bytes).ok()?;
                (s.id == id && run.remote_sampler(id).is_some()).then_some(s)
            });
            match parsed {
                Some(s) => {
                    if let Err(e) = write_json(&run.stats_path(Who::Sampler(s.id)), &s) {
                        tracing::warn!(%e, "remote sampler stats not written");
                    }
                }
                None => stats.rejected.record(
                    "stats",
                    "invalid_content",
                    &key,
                    &"not the stats of a remote sampler",
                ),
            }
        });
    }

    /// Marks lost the unfinished samplers of a host whose bridge has not been alive for the
    /// run's acknowledgement timeout: the launcher then stops waiting for them (until the
    /// host joins again and resumes them). A host that held samplers before the run was
    /// resumed and has not come back within that time has them taken over instead: the
    /// launcher runs them here, so the resumed run still makes its whole budget. Returns the
    /// hosts alive now.
    pub(super) fn watch_hosts(
        &mut self,
        stats: &mut HeadBridgeStats,
    ) -> anyhow::Result<Vec<String>> {
        let alive = self.link.alive_hosts(Duration::from_millis(200))?;
        for host in &alive {
            self.seen.insert(host.clone(), Instant::now());
            self.resumed.remove(host);
        }
        for (host, ids) in &mut stats.hosts {
            if self
                .seen
                .get(host)
                .is_some_and(|t| t.elapsed() < self.ack_timeout)
            {
                continue;
            }
            let take_over = self.resumed.remove(host);
            let mut taken = Vec::new();
            for &id in ids.iter() {
                let finished = read_json::<SamplerStats>(&self.run.stats_path(Who::Sampler(id)))
                    .is_ok_and(|s| s.finished);
                match self.run.remote_sampler(id) {
                    Some(_) if !finished && take_over => {
                        tracing::warn!(%host, id, "remote host not back: sampler taken over");
                        self.run.record_takeover(id, host)?;
                        taken.push(id);
                    }
                    Some((_, false)) if !finished => {
                        tracing::warn!(%host, id, "remote host gone: sampler marked lost");
                        self.run.record_remote_sampler(id, host, true)?;
                    }
                    _ => {}
                }
            }
            // The host speaks for them no more.
            ids.retain(|id| !taken.contains(id));
        }
        Ok(alive)
    }
}

pub(super) fn refused(reason: &str) -> JoinMessage {
    JoinMessage::Refused {
        reason: reason.to_string(),
    }
}
