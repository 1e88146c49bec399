//! Every inter-process call of metastep, over iceoryx2 shared memory. (One file past 600
//! lines on purpose: the services' names and shapes, the bus that makes and opens them and the
//! shared-memory budget they add up to are read together; the ports are `ports`.)
//!
//! No other module names iceoryx2: moving a run across hosts (iceoryx2's own zenoh tunnel) or
//! to another transport touches this file only. What travels is bytes made by [`crate::wire`]; what a reader refuses is counted in
//! [`Rejects`].
//!
//! A run is one iceoryx2 *prefix* (`ms<run id>_`), so runs and parallel tests never see each
//! other's services. The launcher creates every service first, with headroom (64 samplers),
//! and keeps it open; processes only open. Services:
//!
//! | service | pattern | from → to |
//! | --- | --- | --- |
//! | `tuples` | pub/sub bytes | samplers → learner |
//! | `acks` | pub/sub bytes, history 1 | learner → samplers, launcher |
//! | `models` | pub/sub bytes, history 1: which version is in `models/` | learner → evaluator, samplers |
//! | `control` | pub/sub bytes, history 4 | launcher → learner, evaluator |
//! | `scores` | pub/sub bytes | evaluator → launcher |
//! | `wake/<role>` | event | anyone → the processes of a role |
//!
//! No service overwrites: a message either lands in a reader's buffer, where the reader will
//! see (and, if bad, count) it, or is refused at send when that buffer is full, which the
//! sender sees. Acknowledgement tables are cumulative and republished, and a model notice names a
//! file of the run folder, where every version stays, so a refused one costs only latency.
//!
//! Delivery is made reliable above this module (sequence numbers, acknowledgements, an
//! outbox, dedup): iceoryx2 drops a new publisher's samples until the subscriber has
//! connected to it, and a full subscriber buffer discards (never blocks) here, so that no
//! sampler can hang on a dead learner.

mod rejects;
#[cfg(feature = "remote")]
pub mod remote;

pub use rejects::Rejects;

use crate::error::IpcError;
use crate::wire;
use crate::{Error, Result};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Duration;

type Svc = ipc::Service;

fn err(action: impl Into<String>) -> impl FnOnce(&dyn std::fmt::Debug) -> IpcError {
    let action = action.into();
    move |e| IpcError {
        action,
        detail: format!("{e:?}"),
    }
}

macro_rules! ipc_try {
    ($e:expr, $what:expr) => {
        $e.map_err(|e| err($what)(&e))?
    };
}

mod ports;
pub use ports::{Listener, NewestModel, Receiver, Sender, Source, Waker};

/// How many processes of each kind a run's services admit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Samplers at once (each is one tuples publisher).
    pub max_samplers: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_samplers: metastep_method::config::MAX_SAMPLERS as usize,
        }
    }
}

impl Limits {
    /// Nodes that may open a service: every sampler, learner, evaluator, launcher, one attach
    /// launcher, and spares for tools and restarts.
    fn max_nodes(self) -> usize {
        self.max_samplers + 8
    }
}

/// The processes a wake-up event addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The learner: new tuples or a control message.
    Learner,
    /// The evaluator: a new model or a control message.
    Evaluator,
    /// Samplers: new acknowledgements or a new model.
    Samplers,
    /// The launcher: progress to show.
    Launcher,
}

impl Role {
    fn service(self) -> &'static str {
        match self {
            Role::Learner => "metastep/wake/learner",
            Role::Evaluator => "metastep/wake/evaluator",
            Role::Samplers => "metastep/wake/samplers",
            Role::Launcher => "metastep/wake/launcher",
        }
    }
}

const TUPLES: &str = "metastep/tuples";
const ACKS: &str = "metastep/acks";
const MODELS: &str = "metastep/models";
const CONTROL: &str = "metastep/control";
const SCORES: &str = "metastep/scores";
/// Tuples a learner may hold unread before senders see discards (and resend).
const TUPLE_BUFFER: usize = 4096;

/// The iceoryx2 prefix of a run.
pub fn prefix(run_id: &str) -> String {
    format!("ms{run_id}_")
}

/// The directory iceoryx2 keeps node and service files in.
fn root_dir() -> PathBuf {
    PathBuf::from(Config::default().global.root_path().to_string())
}

/// Files of a run's prefix in `/dev/shm` and iceoryx2's directory: after a clean end of a
/// run there are none.
pub fn leftover_files(run_id: &str) -> Vec<PathBuf> {
    let p = prefix(run_id);
    let mut out = Vec::new();
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let path = e.path();
            if e.file_name().to_string_lossy().starts_with(prefix) {
                out.push(path);
            } else if e.file_type().is_ok_and(|t| t.is_dir()) {
                walk(&path, prefix, out);
            }
        }
    }
    walk(Path::new("/dev/shm"), &p, &mut out);
    walk(&root_dir(), &p, &mut out);
    out
}

/// Removes what a run's prefix left behind (iceoryx2 keeps one management file per prefix
/// even after every node has ended cleanly, and everything after a `kill -9`). Call it only
/// when no process of the run is alive.
pub fn remove_run_files(run_id: &str) -> usize {
    let files = leftover_files(run_id);
    let n = files.len();
    for f in files {
        let _ = if f.is_dir() {
            std::fs::remove_dir_all(&f)
        } else {
            std::fs::remove_file(&f)
        };
    }
    n
}

type PubSub = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ()>;

/// The limits of one byte service.
struct Shape {
    publishers: usize,
    subscribers: usize,
    buffer: usize,
    history: usize,
    overflow: bool,
}

/// iceoryx2 0.10's defaults, which metastep does not change: samples a subscriber may hold
/// while it reads them, and a publisher while it writes them.
const BORROWED: usize = 2;
const LOANED: usize = 2;
/// iceoryx2's header in front of each sample's bytes, rounded up (the sample header is a few
/// ids and a length).
const SAMPLE_HEADER: usize = 64;
/// Slot size of the small-message services (model notices, control, scores).
const SMALL_SLICE: usize = 256;

impl Shape {
    /// Samples each publisher of the service preallocates: iceoryx2 sizes a publisher's data
    /// segment for the service's limits, max subscribers × (buffer + borrowed) + history +
    /// loaned, whatever subscribers are really there.
    fn samples(&self) -> u64 {
        (self.subscribers * (self.buffer + BORROWED) + self.history + LOANED) as u64
    }

    /// Bytes of one publisher's data segment with `slice`-byte payloads.
    fn segment_bytes(&self, slice: usize) -> u64 {
        self.samples() * (slice + SAMPLE_HEADER).next_multiple_of(8) as u64
    }
}

/// Bytes of one publisher–subscriber connection of a publisher with `samples` samples:
/// iceoryx2 keeps a record per sample of the publisher's segment in each connection
/// (measured: 264–267 bytes a sample for the large ones, plus up to 37 KiB).
fn connection_bytes(samples: u64) -> u64 {
    272 * samples + (40 << 10)
}

/// The shared memory a run reserves: every publisher's data segment at its full size and
/// every connection to a subscriber, for `samplers` samplers whose tuples encode to at most
/// `tuple_bytes`, one learner, evaluator and launcher (and room for a restarted learner's
/// subscription). Segments are sparse files, so this is the most the run can write, not what
/// it writes (a default job touches a few MiB); models travel as files of the run folder
/// and take none of it.
pub fn shm_reserved(samplers: usize, tuple_bytes: usize) -> u64 {
    let l = Limits::default();
    let n = samplers as u64;
    // (service, slot bytes, publishers, subscribers each publisher connects to)
    let services = [
        (TUPLES, tuple_bytes, n, 2),
        (ACKS, ack_slice(), 1, n + 2),
        (MODELS, SMALL_SLICE, 1, n + 2),
        (CONTROL, SMALL_SLICE, 1, 3),
        (SCORES, SMALL_SLICE, 1, 2),
    ];
    let ports: u64 = services
        .iter()
        .map(|&(name, slice, publishers, subscribers)| {
            let shape = shape(name, l);
            let one = shape.segment_bytes(slice) + subscribers * connection_bytes(shape.samples());
            publishers * one
        })
        .sum();
    // Event services and iceoryx2's management files (measured: about 200 KiB).
    ports + (256 << 10)
}

/// The slot an acknowledgement table needs: one entry for every sampler a run admits.
fn ack_slice() -> usize {
    wire::max_ack_bytes(metastep_method::config::MAX_SAMPLERS as usize)
}

/// Sets iceoryx2's own log level to the most verbose level `hint` asks for (warnings at
/// least): iceoryx2 drops messages below its level before they reach `tracing`.
pub fn set_transport_log_level(hint: Option<tracing::level_filters::LevelFilter>) {
    use tracing::level_filters::LevelFilter;
    let level = match hint.unwrap_or(LevelFilter::WARN) {
        LevelFilter::TRACE => LogLevel::Trace,
        LevelFilter::DEBUG => LogLevel::Debug,
        LevelFilter::INFO => LogLevel::Info,
        _ => LogLevel::Warn,
    };
    iceoryx2::prelude::set_log_level(level);
}

/// Free bytes of `/dev/shm`.
pub fn shm_free() -> Result<u64, IpcError> {
    let path = std::ffi::CString::new("/dev/shm").expect("no NUL");
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: statvfs writes into the struct we own; the path is NUL-terminated.
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        return Err(IpcError {
            action: "check /dev/shm".into(),
            detail: std::io::Error::last_os_error().to_string(),
        });
    }
    Ok(st.f_bavail as u64 * st.f_frsize as u64)
}

/// Fails, before anything is allocated, when `/dev/shm` has less room than the run may
/// write (iceoryx2 would otherwise die of SIGBUS on a page it cannot back); returns what the
/// run reserves and what is free.
pub fn check_shm_space(samplers: usize, tuple_bytes: usize) -> Result<(u64, u64), IpcError> {
    let need = shm_reserved(samplers, tuple_bytes);
    let free = shm_free()?;
    enough_shm(free, need, samplers)?;
    Ok((need, free))
}

fn enough_shm(free: u64, need: u64, samplers: usize) -> Result<(), IpcError> {
    if free < need {
        return Err(IpcError {
            action: "check /dev/shm".into(),
            detail: format!(
                "{} MiB free, a run with {samplers} samplers reserves {} MiB: enlarge /dev/shm (mount -o remount,size=…, or docker run --shm-size) or run fewer samplers",
                free >> 20,
                need.div_ceil(1 << 20)
            ),
        });
    }
    Ok(())
}

/// The limits of each byte service. A publisher preallocates subscribers × (buffer +
/// borrowed) samples, so headroom on the wrong side costs shared memory (and, on a small
/// /dev/shm, a SIGBUS): each service admits the ports it really has.
fn shape(service: &str, l: Limits) -> Shape {
    let n = l.max_samplers;
    let (publishers, subscribers, buffer, history) = match service {
        // Samplers (and tools) publish; the learner, and a restarted one beside the old.
        TUPLES => (n + 4, 2, TUPLE_BUFFER, 0),
        // The learner (and a restarted one) to samplers, the launcher and tools.
        ACKS => (2, n + 8, 8, 1),
        MODELS => (2, n + 8, 2, 1),
        CONTROL => (4, 8, 16, 4),
        SCORES => (2, 4, 64, 0),
        other => unreachable!("no service {other}"),
    };
    Shape {
        publishers,
        subscribers,
        buffer,
        history,
        overflow: false,
    }
}

/// Where launchers register their live runs: one file per run id holding the launcher's
/// process id, so that a later launcher can clean what a killed run left behind (iceoryx2
/// cleans dead nodes only within a prefix, and every run has its own).
fn registry_dir() -> PathBuf {
    // One per user: a folder another user made (private to them) would refuse this one.
    // SAFETY: getuid(2) cannot fail.
    let uid = unsafe { libc::getuid() };
    std::env::temp_dir().join(format!("metastep-runs-{uid}"))
}

/// Registers run `run_id` as owned by this process.
pub fn register_run(run_id: &str) -> std::io::Result<()> {
    std::fs::create_dir_all(registry_dir())?;
    std::fs::write(registry_dir().join(run_id), std::process::id().to_string())
}

/// Removes the registration of run `run_id` (at its clean end).
pub fn unregister_run(run_id: &str) {
    let _ = std::fs::remove_file(registry_dir().join(run_id));
}

/// Removes the shared-memory files of every registered run whose launcher is dead (its
/// processes die with it), and their registrations; returns the run ids cleaned.
pub fn reap_dead_runs() -> Vec<String> {
    let Ok(entries) = std::fs::read_dir(registry_dir()) else {
        return Vec::new();
    };
    let mut reaped = Vec::new();
    for e in entries.flatten() {
        let run_id = e.file_name().to_string_lossy().to_string();
        let pid: Option<i32> = std::fs::read_to_string(e.path())
            .ok()
            .and_then(|t| t.trim().parse().ok());
        // SAFETY: kill with signal 0 only asks whether the process exists.
        let alive = pid.is_some_and(|p| unsafe { libc::kill(p, 0) } == 0);
        if !alive {
            remove_run_files(&run_id);
            let _ = std::fs::remove_file(e.path());
            reaped.push(run_id);
        }
    }
    reaped
}

/// Set once SIGINT or SIGTERM has been seen: iceoryx2 reports a signal once (it swaps its
/// record of the last signal out), and every later check must still see the stop.
static TERMINATION_SEEN: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Installs the handlers of SIGINT and SIGTERM that [`Bus::termination_requested`] reads.
/// iceoryx2 installs them lazily, at the first look, not when a node is made: until then a
/// signal takes its default action and kills the process without a flush. Every process
/// calls this first thing.
pub fn handle_termination_signals() {
    termination_requested();
}

/// Whether SIGINT or SIGTERM arrived since [`handle_termination_signals`] (for a loop that
/// holds no bus, such as a status display).
pub fn termination_requested() -> bool {
    use std::sync::atomic::Ordering;
    if iceoryx2_bb_posix::signal::SignalHandler::termination_requested() {
        TERMINATION_SEEN.store(true, Ordering::Relaxed);
    }
    TERMINATION_SEEN.load(Ordering::Relaxed)
}

/// One process's membership of a run: its iceoryx2 node.
pub struct Bus {
    node: Node<Svc>,
    limits: Limits,
}

impl Bus {
    /// Joins run `run_id` as a node named `name`. Dead nodes of the run are cleaned on the
    /// way in (iceoryx2 does it on node creation).
    pub fn join(run_id: &str, name: &str) -> Result<Bus, IpcError> {
        // Built-in defaults, never a config file found in the working directory.
        let mut config = Config::default();
        config.global.prefix = ipc_try!(
            FileName::new(prefix(run_id).as_bytes()),
            "run id as a file prefix"
        );
        let node = ipc_try!(
            NodeBuilder::new()
                .name(&ipc_try!(NodeName::new(name), "node name"))
                .config(&config)
                .create::<Svc>(),
            "create node"
        );
        Ok(Bus {
            node,
            limits: Limits::default(),
        })
    }

    /// Whether SIGINT or SIGTERM arrived (see [`handle_termination_signals`]). A flag read,
    /// no system call: cheap enough to ask between meta-steps.
    pub fn termination_requested(&self) -> bool {
        termination_requested()
    }

    /// Removes the resources of dead nodes of the run (a `kill -9`ed sampler, say), which
    /// also unblocks anything waiting on them.
    pub fn cleanup_dead_nodes(&self) {
        let _ = self.node.try_cleanup_dead_nodes();
    }

    fn service_name(name: &str) -> Result<ServiceName, IpcError> {
        Ok(ipc_try!(ServiceName::new(name), "service name"))
    }

    fn bytes_service(&self, name: &str, shape: Shape) -> Result<PubSub, IpcError> {
        let mut last = None;
        // A service being torn down by a previous run's cleanup answers "marked for
        // destruction" for a moment: retry a few times.
        for _ in 0..50 {
            match self
                .node
                .service_builder(&Self::service_name(name)?)
                .publish_subscribe::<[u8]>()
                .max_publishers(shape.publishers)
                .max_subscribers(shape.subscribers)
                .max_nodes(self.limits.max_nodes())
                .history_size(shape.history)
                .subscriber_max_buffer_size(shape.buffer)
                .enable_safe_overflow(shape.overflow)
                .open_or_create()
            {
                Ok(s) => return Ok(s),
                Err(e) => {
                    last = Some(format!("{e:?}"));
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
        Err(IpcError {
            action: format!("open service {name}"),
            detail: last.unwrap_or_default(),
        })
    }

    fn event_service(
        &self,
        role: Role,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Svc>, IpcError> {
        let l = self.limits;
        Ok(ipc_try!(
            self.node
                .service_builder(&Self::service_name(role.service())?)
                .event()
                .max_notifiers(l.max_nodes())
                .max_listeners(l.max_nodes())
                .max_nodes(l.max_nodes())
                .open_or_create(),
            format!("open event {}", role.service())
        ))
    }

    // Each service admits the ports it really has (see `shape`).
    fn tuples(&self) -> Result<PubSub, IpcError> {
        self.bytes_service(TUPLES, shape(TUPLES, self.limits))
    }
    fn acks(&self) -> Result<PubSub, IpcError> {
        self.bytes_service(ACKS, shape(ACKS, self.limits))
    }
    fn models(&self) -> Result<PubSub, IpcError> {
        self.bytes_service(MODELS, shape(MODELS, self.limits))
    }
    fn control(&self) -> Result<PubSub, IpcError> {
        self.bytes_service(CONTROL, shape(CONTROL, self.limits))
    }
    fn scores(&self) -> Result<PubSub, IpcError> {
        self.bytes_service(SCORES, shape(SCORES, self.limits))
    }

    /// Creates every service of the run with its limits; the launcher holds the result for
    /// the run's lifetime, so that the first creator's limits are always ours.
    pub fn create_services(&self) -> Result<Services, IpcError> {
        Ok(Services {
            _pubsub: vec![
                self.tuples()?,
                self.acks()?,
                self.models()?,
                self.control()?,
                self.scores()?,
            ],
            _events: [
                Role::Learner,
                Role::Evaluator,
                Role::Samplers,
                Role::Launcher,
            ]
            .into_iter()
            .map(|r| self.event_service(r))
            .collect::<Result<_, _>>()?,
        })
    }

    fn publisher(
        &self,
        factory: &PubSub,
        initial: usize,
    ) -> Result<Publisher<Svc, [u8], ()>, IpcError> {
        Ok(ipc_try!(
            factory
                .publisher_builder()
                .initial_max_slice_len(initial)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create(),
            "create publisher"
        ))
    }

    fn subscriber(factory: &PubSub, buffer: usize) -> Result<Subscriber<Svc, [u8], ()>, IpcError> {
        Ok(ipc_try!(
            factory.subscriber_builder().buffer_size(buffer).create(),
            "create subscriber"
        ))
    }

    /// A sender of byte messages on the `tuples` service, in slots of `tuple_bytes` (the
    /// run's [`wire::max_tuple_bytes`]: a larger message makes iceoryx2 allocate a new,
    /// larger segment beside the first).
    pub fn tuple_sender(&self, tuple_bytes: usize) -> Result<Sender, IpcError> {
        Sender::new(
            self.publisher(&self.tuples()?, tuple_bytes)?,
            self.notifier(Role::Learner)?,
        )
    }
    /// The learner's receiver of the `tuples` service.
    pub fn tuple_receiver(&self) -> Result<Receiver, IpcError> {
        Ok(Receiver(Self::subscriber(&self.tuples()?, TUPLE_BUFFER)?))
    }
    /// The learner's sender of acknowledgement tables (wakes samplers and the launcher).
    pub fn ack_sender(&self) -> Result<Sender, IpcError> {
        Sender::with_extra(
            self.publisher(&self.acks()?, ack_slice())?,
            vec![
                self.notifier(Role::Samplers)?,
                self.notifier(Role::Launcher)?,
            ],
        )
    }
    /// A receiver of acknowledgement tables.
    pub fn ack_receiver(&self) -> Result<Receiver, IpcError> {
        Ok(Receiver(Self::subscriber(&self.acks()?, 8)?))
    }
    /// The learner's sender of model notices (wakes the evaluator, samplers and the
    /// launcher).
    pub fn model_sender(&self) -> Result<Sender, IpcError> {
        Sender::with_extra(
            self.publisher(&self.models()?, SMALL_SLICE)?,
            vec![
                self.notifier(Role::Evaluator)?,
                self.notifier(Role::Samplers)?,
                self.notifier(Role::Launcher)?,
            ],
        )
    }
    /// A receiver of model notices; a late subscriber gets the latest one (history 1).
    pub fn model_receiver(&self) -> Result<Receiver, IpcError> {
        Ok(Receiver(Self::subscriber(&self.models()?, 2)?))
    }
    /// The launcher's sender of control messages (wakes the learner and the evaluator).
    pub fn control_sender(&self) -> Result<Sender, IpcError> {
        Sender::with_extra(
            self.publisher(&self.control()?, SMALL_SLICE)?,
            vec![
                self.notifier(Role::Learner)?,
                self.notifier(Role::Evaluator)?,
            ],
        )
    }
    /// A receiver of control messages.
    pub fn control_receiver(&self) -> Result<Receiver, IpcError> {
        Ok(Receiver(Self::subscriber(&self.control()?, 16)?))
    }
    /// The evaluator's sender of score reports (wakes the launcher).
    pub fn score_sender(&self) -> Result<Sender, IpcError> {
        Sender::new(
            self.publisher(&self.scores()?, SMALL_SLICE)?,
            self.notifier(Role::Launcher)?,
        )
    }
    /// The launcher's receiver of score reports.
    pub fn score_receiver(&self) -> Result<Receiver, IpcError> {
        Ok(Receiver(Self::subscriber(&self.scores()?, 64)?))
    }

    fn notifier(&self, role: Role) -> Result<Notifier<Svc>, IpcError> {
        Ok(ipc_try!(
            self.event_service(role)?.notifier_builder().create(),
            "create notifier"
        ))
    }

    /// The wake-up listener of `role`, for [`Bus::wait`].
    pub fn listener(&self, role: Role) -> Result<Listener, IpcError> {
        Ok(Listener(ipc_try!(
            self.event_service(role)?.listener_builder().create(),
            "create listener"
        )))
    }

    /// A waker of the processes of `role` (for control flows outside a sender).
    pub fn waker(&self, role: Role) -> Result<Waker, IpcError> {
        Ok(Waker(self.notifier(role)?))
    }

    /// Sleeps until `listener` is woken or `timeout` passes, then fails with
    /// [`Error::Stopped`] if SIGINT or SIGTERM arrived meanwhile: the one call each process
    /// loop makes between rounds, as iceoryx2's `node.wait` is. Returns whether it was woken.
    pub fn wait(&self, listener: &Listener, timeout: Duration) -> Result<bool> {
        let woken = listener.wait(timeout);
        if self.termination_requested() {
            return Err(Error::Stopped);
        }
        Ok(woken)
    }
}

/// The services of a run, held open by the launcher.
pub struct Services {
    _pubsub: Vec<PubSub>,
    _events: Vec<iceoryx2::service::port_factory::event::PortFactory<Svc>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shm_check_names_the_shortfall() {
        assert!(enough_shm(1 << 30, 80 << 20, 2).is_ok());
        let e = enough_shm(10 << 20, 80 << 20, 2).unwrap_err().to_string();
        assert!(
            e.contains("/dev/shm") && e.contains("10 MiB free") && e.contains("80 MiB"),
            "{e}"
        );
        // This machine's /dev/shm holds the default job.
        check_shm_space(2, wire::max_tuple_bytes(14)).unwrap();
    }

    /// The reservation against what iceoryx2 really makes: the apparent size of every file
    /// a run's processes put in /dev/shm, for one publisher of each kind and two samplers.
    #[test]
    fn the_reservation_covers_every_segment_a_run_makes() {
        let run_id = format!("shmsize{:x}", std::process::id());
        let tuple_bytes = wire::max_tuple_bytes(30);
        let launcher = Bus::join(&run_id, "launcher").unwrap();
        let services = launcher.create_services().unwrap();
        // Two samplers' ports, and the subscribers `shm_reserved` allows for: a learner and
        // a restarted one on tuples; samplers, launcher and a spare on acks and models; a
        // learner, an evaluator and a spare on control; a launcher and a spare on scores.
        let senders = (
            launcher.tuple_sender(tuple_bytes).unwrap(),
            launcher.tuple_sender(tuple_bytes).unwrap(),
            launcher.ack_sender().unwrap(),
            launcher.model_sender().unwrap(),
            launcher.control_sender().unwrap(),
            launcher.score_sender().unwrap(),
        );
        let mut receivers = Vec::new();
        for (count, make) in [
            (
                2,
                Bus::tuple_receiver as fn(&Bus) -> Result<Receiver, IpcError>,
            ),
            (4, Bus::ack_receiver),
            (4, Bus::model_receiver),
            (3, Bus::control_receiver),
            (2, Bus::score_receiver),
        ] {
            for _ in 0..count {
                let r = make(&launcher).unwrap();
                r.update_connections();
                receivers.push(r);
            }
        }
        let made: u64 = leftover_files(&run_id)
            .iter()
            .filter(|f| f.starts_with("/dev/shm"))
            .filter_map(|f| std::fs::metadata(f).ok())
            .map(|m| m.len())
            .sum();
        drop(receivers);
        drop(senders);
        drop(services);
        drop(launcher);
        remove_run_files(&run_id);
        let reserved = shm_reserved(2, tuple_bytes);
        assert!(made > 0, "no segment found");
        assert!(reserved >= made, "reserved {reserved}, made {made}");
        assert!(
            reserved <= made + made / 10 + (1 << 20),
            "reserved {reserved} for {made}: more than 10% + 1 MiB of headroom"
        );
    }

    /// iceoryx2's own messages reach our `tracing` subscriber (its `tracing` logger), not
    /// the terminal: an open that asks for more publishers than the service admits is
    /// refused, and iceoryx2 says why (at debug level) through `tracing`.
    #[test]
    fn iceoryx2_reports_through_tracing() {
        #[derive(Clone, Default)]
        struct Captured(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);
        impl std::io::Write for Captured {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                self.0.lock().unwrap().extend_from_slice(b);
                Ok(b.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let captured = Captured::default();
        let writer = captured.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .with_max_level(tracing::Level::TRACE)
            .finish();
        let run_id = format!("logs{:x}", std::process::id());
        // tracing caches each callsite's interest for the whole process, and while a single
        // dispatcher is registered it asks the default of whichever thread reaches the
        // callsite first: a sibling test's thread, which has none, would cache "never" for
        // iceoryx2's callsites and leave this capture empty (seen in CI; tokio-rs/tracing
        // #2874). With a second dispatcher alive, every registered one is asked.
        let _second = tracing::Dispatch::new(tracing_subscriber::registry());
        tracing::subscriber::with_default(subscriber, || {
            tracing::callsite::rebuild_interest_cache();
            iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Trace);
            let bus = Bus::join(&run_id, "launcher").unwrap();
            let services = bus.create_services().unwrap();
            let refused = bus
                .node
                .service_builder(&Bus::service_name(TUPLES).unwrap())
                .publish_subscribe::<[u8]>()
                .max_publishers(100_000)
                .open();
            assert!(refused.is_err());
            drop(services);
            iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Info);
        });
        remove_run_files(&run_id);
        let text = String::from_utf8(captured.0.lock().unwrap().clone()).unwrap();
        assert!(text.contains("iceoryx2_bb_loggers"), "{text}");
    }

    #[test]
    fn the_reservation_grows_with_samplers_and_tuple_size_only() {
        let two = shm_reserved(2, 512);
        assert_eq!(shm_reserved(4, 512) - two, two - shm_reserved(0, 512));
        assert!(shm_reserved(2, 1024) > two);
        // A sampler's tuple publisher alone: 2 subscribers × (4096 + 2) + 2 loaned slots of
        // 576 bytes, then its connections.
        assert!(shm_reserved(1, 512) - shm_reserved(0, 512) > 8198 * 576);
    }
}
