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

use crate::children::{self, OwnSampler, Proc};
use anyhow::{bail, Context};
use clap::Args;
use metastep_common::ipc::remote::{self, Credentials, Inbox, Link};
use metastep_common::ipc::{self, Bus, Receiver, Rejects, Role, Sender};
use metastep_common::run::{read_json, write_json, RunDir, SamplerStats, Who};
use metastep_common::wire::{self, JoinMessage, ModelNotice};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How often each half looks at zenoh between shared-memory wake-ups.
const POLL: Duration = Duration::from_millis(2);
/// The newest acknowledgement table is put again this often, so that a remote bridge that
/// (re)connects learns where its samplers stand without waiting for new tuples.
const ACKS_AGAIN: Duration = Duration::from_millis(250);
/// Remote samplers' stats are forwarded, and the head's bridge stats written, this often.
const STATS_EVERY: Duration = Duration::from_millis(500);
/// Tuples per frame at most (≈ 300 bytes each for Nav2D: a frame well under a MiB).
const FRAME_TUPLES: usize = 2048;

/// The zenoh flags of the head: `metastep run --listen`.
#[derive(Debug, Clone, Args, Default)]
pub struct ListenArgs {
    /// Let samplers on other hosts join this run through a zenoh endpoint, e.g.
    /// `tcp/0.0.0.0:7447` (anything beyond loopback needs `--credentials` or TLS).
    #[arg(long)]
    pub listen: Option<String>,
    /// A zenoh user/password dictionary, `user:password` per line: remotes must present
    /// one of its pairs.
    #[arg(long, requires = "listen")]
    pub credentials: Option<PathBuf>,
    /// A zenoh configuration file laid under ours (TLS certificates, say).
    #[arg(long, requires = "listen")]
    pub zenoh_config: Option<PathBuf>,
    /// Do not end the sampling phase before this many remote samplers have joined.
    #[arg(long, default_value_t = 0, requires = "listen")]
    pub wait_for_remote: usize,
}

impl ListenArgs {
    /// Refuses, before anything is made, a listen the run could not honour: an
    /// experiment's (its runs are one after another), or one beyond loopback without
    /// authentication.
    pub fn check(&self, experiment: bool) -> anyhow::Result<()> {
        let Some(endpoint) = &self.listen else {
            return Ok(());
        };
        if experiment {
            bail!("--listen applies to a single run, not to an experiment (--preset, --seeds)");
        }
        remote::check_listen_is_authenticated(endpoint, &self.credentials())?;
        Ok(())
    }

    fn credentials(&self) -> Credentials {
        Credentials {
            dictionary: self.credentials.clone(),
            user: None,
            zenoh_config: self.zenoh_config.clone(),
        }
    }
}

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
    /// When each host's bridge was last seen alive.
    seen: BTreeMap<String, Instant>,
}

fn head_loop(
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
        ack_timeout: Duration::from_secs_f64(config.run.ack_timeout_s),
        last_acks: None,
        acks_put: Instant::now(),
        model: None,
        seen: BTreeMap::new(),
    };
    // The hosts of a resumed run hold their ids still (the claims are the record).
    for (id, _) in run.claimed_samplers()? {
        if let Some((host, _)) = run.remote_sampler(id) {
            stats.hosts.entry(host).or_default().push(id);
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
    fn forward_tuples(&mut self, stats: &mut HeadBridgeStats) -> anyhow::Result<()> {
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
    fn forward_acks(&mut self) -> anyhow::Result<()> {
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
    fn forward_models(&mut self, stats: &mut HeadBridgeStats) -> anyhow::Result<()> {
        let newest = self.models.newest_model(self.model, &mut stats.rejected)?;
        if let Some(version) = newest.version {
            let bytes = self.run.model_bytes(version)?;
            self.link.put("models", bytes)?;
            self.model = Some(version);
        }
        Ok(())
    }

    fn newest_model_file(&self) -> Option<Vec<u8>> {
        let version = self.run.latest_model_version()?;
        self.run.model_bytes(version).ok()
    }

    /// A join: ids claimed in the run folder, recorded as the host's; refused once the job
    /// is finishing.
    fn answer_join(&mut self, request: &[u8], stats: &mut HeadBridgeStats) -> Vec<u8> {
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

    fn claim(&mut self, host: &str, samplers: u32, stats: &mut HeadBridgeStats) -> JoinMessage {
        let host = remote::key_chunk(host);
        if self.run.is_finishing() || self.run.summary_path().exists() {
            return refused("the job is finishing: its sampling phase is over");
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
    fn unfinished_of(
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
        for &id in held {
            let path = self.run.stats_path(Who::Sampler(id));
            let last = std::fs::read_to_string(&path).unwrap_or_default();
            let finished = serde_json::from_str::<SamplerStats>(&last).is_ok_and(|s| s.finished);
            if !finished {
                out.push((id, last));
            }
        }
        Ok(out)
    }

    /// Remote samplers' stats into the run folder, where the launcher and `status` read
    /// them; only for ids a remote host holds.
    fn take_stats(&mut self, stats: &mut HeadBridgeStats) {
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
    /// host joins again and resumes them). Returns the hosts alive now.
    fn watch_hosts(&mut self, stats: &HeadBridgeStats) -> anyhow::Result<Vec<String>> {
        let alive = self.link.alive_hosts(Duration::from_millis(200))?;
        for host in &alive {
            self.seen.insert(host.clone(), Instant::now());
        }
        for (host, ids) in &stats.hosts {
            if self
                .seen
                .get(host)
                .is_some_and(|t| t.elapsed() < self.ack_timeout)
            {
                continue;
            }
            for &id in ids {
                let finished = read_json::<SamplerStats>(&self.run.stats_path(Who::Sampler(id)))
                    .is_ok_and(|s| s.finished);
                if !finished && self.run.remote_sampler(id).is_some_and(|(_, lost)| !lost) {
                    tracing::warn!(%host, id, "remote host gone: sampler marked lost");
                    self.run.record_remote_sampler(id, host, true)?;
                }
            }
        }
        Ok(alive)
    }
}

fn refused(reason: &str) -> JoinMessage {
    JoinMessage::Refused {
        reason: reason.to_string(),
    }
}

/// How a remote reaches the head: the flags `attach --connect` and `bridge` share.
#[derive(Debug, Clone, Args)]
pub struct ConnectArgs {
    /// Join the job whose head listens at this zenoh endpoint (`metastep run --listen`),
    /// e.g. `tcp/head.example:7447`, instead of one in a local folder.
    #[arg(long)]
    pub connect: Option<String>,
    /// A file with one line `user:password`, presented to the head.
    #[arg(long)]
    pub user_file: Option<PathBuf>,
    /// A zenoh configuration file laid under ours (TLS certificates, say).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

impl ConnectArgs {
    fn endpoint(&self) -> anyhow::Result<&str> {
        self.connect
            .as_deref()
            .context("--connect ENDPOINT is needed")
    }

    fn credentials(&self) -> anyhow::Result<Credentials> {
        Ok(Credentials {
            dictionary: None,
            user: self
                .user_file
                .as_deref()
                .map(remote::read_user_password)
                .transpose()?,
            zenoh_config: self.zenoh_config.clone(),
        })
    }

    fn to_args(&self) -> Vec<std::ffi::OsString> {
        let mut out: Vec<std::ffi::OsString> = Vec::new();
        if let Some(e) = &self.connect {
            out.extend(["--connect".into(), e.into()]);
        }
        if let Some(f) = &self.user_file {
            out.extend(["--user-file".into(), f.clone().into_os_string()]);
        }
        if let Some(f) = &self.zenoh_config {
            out.extend(["--zenoh-config".into(), f.clone().into_os_string()]);
        }
        out
    }
}

/// `metastep bridge`: the remote half, for the mirror folder `attach --connect` made.
#[derive(Debug, Clone, Args)]
pub struct BridgeArgs {
    /// The mirror run folder.
    #[arg(long)]
    pub run: PathBuf,
    /// The run id on the head (the keys' prefix).
    #[arg(long)]
    pub head_run_id: String,
    /// This host's name, as it joined.
    #[arg(long)]
    pub host: String,
    /// The sampler ids this host holds.
    #[arg(long, value_delimiter = ',')]
    pub ids: Vec<u32>,
    #[command(flatten)]
    pub link: ConnectArgs,
}

/// Drops every k-th frame of tuples instead of sending it (`METASTEP_BRIDGE_DROP_EVERY`):
/// a test knob that shows the outboxes repair what a link loses.
fn drop_every() -> Option<u64> {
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
    tracing::info!(ids = ?args.ids, "bridge up");
    loop {
        let stopping = bus.wait(&listener, POLL).is_err();
        let mut batch: Vec<Vec<u8>> = Vec::new();
        tuples.drain(|bytes, _| batch.push(bytes.to_vec()))?;
        for frame in wire::encode_frames(&batch, FRAME_TUPLES) {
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
            forward_stats(&mirror, &link, &args.ids)?;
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
fn relay_acks(inbox: &Inbox, acks: &Sender, rejected: &mut Rejects) -> anyhow::Result<()> {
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
fn relay_models(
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

fn forward_stats(mirror: &RunDir, link: &Link, ids: &[u32]) -> anyhow::Result<()> {
    for &id in ids {
        if let Ok(bytes) = std::fs::read(mirror.stats_path(Who::Sampler(id))) {
            link.put(&format!("stats/{id}"), bytes)?;
        }
    }
    Ok(())
}

/// `metastep attach --connect`: samplers on this host for a job running on another.
#[derive(Debug, Clone, Args)]
pub struct RemoteAttachArgs {
    /// Where the mirror of the run is made (models, samplers' stats and logs).
    #[arg(long, default_value = "remote-runs")]
    pub workdir: PathBuf,
    /// This host's name, as the head records it (default: the machine's host name).
    #[arg(long)]
    pub host: Option<String>,
    /// The run to join, when the endpoint serves more than one.
    #[arg(long)]
    pub run_id: Option<String>,
}

/// Joins the run behind `link_args`, runs `samplers` samplers in a mirror folder with a
/// bridge beside them (restarted if it dies), and cleans this host's shared memory at the
/// end.
pub fn attach_remote(
    args: &RemoteAttachArgs,
    link_args: &ConnectArgs,
    samplers: usize,
    meta_episodes: Option<u64>,
) -> anyhow::Result<()> {
    let host = remote::key_chunk(&args.host.clone().unwrap_or_else(host_name));
    let link = Link::connect(
        link_args.endpoint()?,
        &link_args.credentials()?,
        args.run_id.as_deref(),
    )?;
    let run_id = link.run_id().to_string();
    let (config_toml, ids, resume) =
        match link.join(&host, samplers as u32, Duration::from_secs(10))? {
            JoinMessage::Accepted {
                config_toml,
                sampler_ids,
                resume,
                ..
            } => (config_toml, sampler_ids, resume),
            JoinMessage::Refused { reason } => bail!("the head refused the join: {reason}"),
            JoinMessage::Request { .. } => bail!("the head answered a join with a join"),
        };
    let resumed: Vec<u32> = resume.iter().map(|(id, _)| *id).collect();
    eprintln!("metastep attach: joined run {run_id} as {host} with samplers {ids:?} (resuming {resumed:?})");
    let local_id = format!("{run_id}r{:x}", std::process::id());
    let root = metastep_common::run::unused_path(&args.workdir, &format!("{run_id}__{host}"));
    metastep_common::run::private_dir(&args.workdir)?;
    let mirror = RunDir::create_mirror(&root, &local_id, &config_toml)?;
    // A resumed sampler continues its counts from its last stats on the head.
    for (id, last) in &resume {
        if !last.is_empty() {
            metastep_common::run::write_atomic(
                &mirror.stats_path(Who::Sampler(*id)),
                last.as_bytes(),
            )?;
        }
    }
    // A late joiner acts with the newest model from its start, as a local one does.
    if let Some(bytes) = link.ask("model", Vec::new(), Duration::from_secs(10))? {
        save_model(&mirror, &bytes)?;
    }
    link.close();
    let config = mirror.config()?;
    ipc::check_shm_space(samplers, wire::max_tuple_bytes(config.meta_state_dim()))?;
    let bus = Bus::join(mirror.run_id(), "attach")?;
    let services = bus.create_services()?;
    let result = supervise_remote(
        &mirror,
        &run_id,
        &host,
        &ids,
        &resumed,
        link_args,
        meta_episodes,
    );
    drop(services);
    drop(bus);
    let removed = ipc::remove_run_files(mirror.run_id());
    tracing::debug!(removed, "this host's shared memory of the run removed");
    result
}

fn supervise_remote(
    mirror: &RunDir,
    run_id: &str,
    host: &str,
    ids: &[u32],
    resumed: &[u32],
    link_args: &ConnectArgs,
    meta_episodes: Option<u64>,
) -> anyhow::Result<()> {
    let config = mirror.config()?;
    let ids_s = ids.iter().map(u32::to_string).collect::<Vec<_>>().join(",");
    let mut bridge_args: Vec<std::ffi::OsString> = vec![
        "bridge".into(),
        "--run".into(),
        mirror.root().as_os_str().into(),
        "--head-run-id".into(),
        run_id.into(),
        "--host".into(),
        host.into(),
        "--ids".into(),
        ids_s.into(),
    ];
    bridge_args.extend(link_args.to_args());
    let spawn_bridge = || -> anyhow::Result<Proc> {
        let args: Vec<&std::ffi::OsStr> = bridge_args.iter().map(|a| a.as_os_str()).collect();
        let p = Proc::spawn("bridge", &args, &mirror.log_path("bridge"))?;
        metastep_common::run::write_atomic(
            &mirror.root().join("bridge.pid"),
            p.pid().to_string().as_bytes(),
        )?;
        Ok(p)
    };
    let mut bridge = spawn_bridge()?;
    let mut samplers = ids
        .iter()
        .map(|&id| match resumed.contains(&id) {
            true => OwnSampler::resume_for(mirror, id, meta_episodes),
            false => OwnSampler::start(mirror, id, meta_episodes),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut bridge_restarts = 0u32;
    while !samplers.iter_mut().all(|p| p.proc.poll().is_some()) {
        if ipc::termination_requested() {
            return Err(metastep_common::Error::Stopped.into());
        }
        for p in &mut samplers {
            p.restart_if_crashed(mirror, config.run.sampler_restarts)?;
        }
        if let Some(status) = bridge.poll() {
            if bridge_restarts >= children::MAX_RESTARTS {
                bail!(
                    "the bridge ended ({}) and was restarted {bridge_restarts} times; see {}",
                    children::describe(status),
                    mirror.log_path("bridge").display()
                );
            }
            tracing::warn!(status = %children::describe(status), "restarting the bridge");
            bridge_restarts += 1;
            bridge = spawn_bridge()?;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    // The bridge forwards the samplers' last stats as it stops.
    bridge.terminate();
    bridge.wait_or_kill(Duration::from_secs(10));
    children::check_samplers_ended_well(&mut samplers)
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "remote".into())
}
