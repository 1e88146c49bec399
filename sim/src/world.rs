//! One simulated history: the processes, the network, the fault schedule, the invariants.

use super::{wire, Intake, Outbox};
use metastep_common::delivery::Taken;
use metastep_common::wire::SamplerAck;
use metastep_method::rng::{derive, Rng};
use metastep_method::tuple::{MetaTuple, Provenance};
use rand::Rng as _;
use std::cmp::Reverse;
use std::collections::{BTreeSet, BinaryHeap};
use std::time::{Duration, Instant};

/// Components of a simulated tuple's meta state.
const DIM: usize = 2;
/// Tuples a simulated sampler keeps unacknowledged at most (the processes' `MAX_OUTBOX`,
/// scaled down so that a short history reaches it).
const WINDOW: usize = 8;
/// Payloads the learner's subscriber buffer holds (iceoryx2 discards past it).
const INBOX: usize = 24;
/// Messages a bridge frame carries at most (small, so that histories see many frames).
const FRAME_MESSAGES: usize = 4;
/// The learner publishes its table again at least this often (as the process does).
const ACK_EVERY_MS: u64 = 250;
/// After the last fault, every sampler must finish within this much virtual time.
const SETTLE_MS: u64 = 60_000;

/// A defect put into the protocol on purpose: the simulator must find each.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mutation {
    /// The learner logs a tuple it holds already.
    NoDedup,
    /// A restarted sampler never replays: it continues past the newest tuple held.
    NoReplay,
    /// The learner accepts any sequence number, however far past the acknowledged prefix.
    NoWindow,
}

/// What to simulate.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// A defect to put in, if any.
    pub mutation: Option<Mutation>,
    /// Record every event (for the reproduction of a failing seed).
    pub trace: bool,
}

/// An invariant of delivery.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Invariant {
    /// A sequence number below a published acknowledgement is not in the durable log.
    AcknowledgedMissing,
    /// A `(sampler, seq)` is in the log twice.
    LoggedTwice,
    /// The log holds a tuple no sampler made (forged, or past a sampler's budget).
    NotMade,
    /// An acknowledgement went back.
    AckWentBack,
    /// The log read back after a restart is not the log written.
    LogDiffers,
    /// A sampler finished without exactly its budget in the log.
    BudgetNotExact,
    /// An outbox grew past its window.
    Unbounded,
    /// A sampler had not finished long after the last fault.
    NotFinished,
}

/// An invariant broken, with when.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    /// Which.
    pub invariant: Invariant,
    /// The index of the event after which it was seen.
    pub event: u64,
    /// What was seen.
    pub detail: String,
}

/// How a history ended.
#[derive(Debug, Clone, Default)]
pub struct Outcome {
    /// Events simulated.
    pub events: u64,
    /// The first invariant broken, if any.
    pub violation: Option<Violation>,
    /// Every event, when [`Options::trace`] asked for it.
    pub trace: Vec<String>,
    /// Counts of what happened: payloads sent and dropped, crashes, resends, duplicates.
    pub counts: Counts,
}

/// What a history did, for the reader of a long run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// Payloads put on the network.
    pub sent: u64,
    /// Payloads the network dropped (or a full buffer, or a dead receiver).
    pub dropped: u64,
    /// Crashes of any process.
    pub crashes: u64,
    /// Tuples the learner saw again.
    pub duplicates: u64,
    /// Payloads the learner rejected.
    pub rejected: u64,
}

/// Where a payload goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum To {
    Learner,
    /// A frame from the bridge to the learner's side.
    LearnerFrame,
    Bridge,
    Sampler(usize),
}

/// Who crashes and restarts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Who {
    Learner,
    Bridge,
    Sampler(usize),
}

#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    Tick(Who),
    Deliver(To, Vec<u8>),
    Crash(Who),
    Restart(Who),
    Forge(u32),
}

/// The fault rates of one history, drawn from its seed.
#[derive(Debug, Clone, Copy)]
struct Faults {
    drop: f64,
    repeat: f64,
    max_delay_ms: u64,
    /// Virtual time after which nothing fails any more.
    until_ms: u64,
}

#[derive(Debug)]
enum Phase {
    /// Started again: waits for a table to learn where it stands.
    Resuming,
    Producing,
    Done,
}

#[derive(Debug)]
struct Sampler {
    id: u32,
    budget: u64,
    via_bridge: bool,
    alive: bool,
    phase: Phase,
    outbox: Outbox,
    /// This sampler's entry of the newest table heard since its (re)start, and whether
    /// a table was heard at all.
    heard: Option<Option<SamplerAck>>,
    /// A resume notice not yet confirmed by a table: where it continues, and when it
    /// was last said.
    announced: Option<(u64, u64)>,
}

#[derive(Debug, Default)]
struct Learner {
    alive: bool,
    intake: Intake,
    inbox: Vec<Vec<u8>>,
    last_ack_ms: u64,
}

#[derive(Debug, Default)]
struct Bridge {
    alive: bool,
    buffer: Vec<Vec<u8>>,
}

/// What is on the learner's disk, and what the checker knows of it.
#[derive(Debug, Default)]
struct Disk {
    /// The tuple log's bytes, as a restarted learner reads them.
    log: Vec<u8>,
    /// `(sampler, seq)` of every record of the log.
    held: BTreeSet<(u32, u64)>,
    /// The highest contiguous prefix ever published, per sampler.
    acked: Vec<u64>,
}

struct World {
    rng: Rng,
    now_ms: u64,
    base: Instant,
    order: u64,
    queue: BinaryHeap<Reverse<(u64, u64, Event)>>,
    faults: Faults,
    mutation: Option<Mutation>,
    horizon: u64,
    samplers: Vec<Sampler>,
    learner: Learner,
    bridge: Bridge,
    disk: Disk,
    counts: Counts,
    trace: Option<Vec<String>>,
    /// An invariant a handler saw broken while it ran (the rest are checked after it).
    broken: Option<(Invariant, String)>,
}

/// The tuple sampler `id` makes as its `seq`-th: a function of the two alone, as a
/// replaying sampler's tuples are of their streams.
fn tuple(id: u32, seq: u64, horizon: u64) -> MetaTuple {
    MetaTuple {
        x: vec![id as f64, seq as f64],
        h: (seq % 7) as f64 / 7.0,
        x_next: vec![id as f64, seq as f64 + 1.0],
        reward: -(seq as f64),
        j_next: seq as f64,
        guarded: false,
        provenance: Provenance {
            sampler_id: id,
            meta_episode: seq / horizon,
            step: (seq % horizon) as u32,
            seq,
            model_version: None,
        },
    }
}

/// Simulates the history of `seed`.
pub fn simulate(seed: u64, options: &Options) -> Outcome {
    let mut world = World::new(seed, options);
    let mut events = 0u64;
    let deadline = world.faults.until_ms + SETTLE_MS;
    let mut violation = None;
    while let Some(Reverse((at, _, event))) = world.queue.pop() {
        world.now_ms = at;
        events += 1;
        world.note(|| format!("{at:>6} ms  {}", describe(&event)));
        world.handle(event);
        if let Err((invariant, detail)) = world.check() {
            violation = Some(Violation {
                invariant,
                event: events,
                detail,
            });
            break;
        }
        if world.all_done() {
            break;
        }
        if at > deadline {
            let waiting: Vec<u32> = world
                .samplers
                .iter()
                .filter(|s| !matches!(s.phase, Phase::Done))
                .map(|s| s.id)
                .collect();
            violation = Some(Violation {
                invariant: Invariant::NotFinished,
                event: events,
                detail: format!("samplers {waiting:?} unfinished at {at} ms"),
            });
            break;
        }
    }
    Outcome {
        events,
        violation,
        trace: world.trace.unwrap_or_default(),
        counts: world.counts,
    }
}

fn describe(event: &Event) -> String {
    let payload = |b: &[u8]| match wire::uplink_of(b) {
        Ok(wire::Uplink::Tuple { sampler_id, seq }) => format!("tuple {sampler_id}:{seq}"),
        Ok(wire::Uplink::Notice { sampler_id }) => format!("notice of {sampler_id}"),
        Err(_) => format!("{} bytes", b.len()),
    };
    match event {
        Event::Deliver(to, b) => format!("deliver to {to:?}: {}", payload(b)),
        other => format!("{other:?}"),
    }
}

impl World {
    fn new(seed: u64, options: &Options) -> World {
        let mut rng = derive(seed, &[]);
        let faults = Faults {
            drop: rng.random_range(0.0..0.3),
            repeat: rng.random_range(0.0..0.2),
            max_delay_ms: rng.random_range(1..60),
            until_ms: rng.random_range(200..3000),
        };
        let horizon = rng.random_range(1..6);
        let n = rng.random_range(1..4);
        let samplers = (0..n)
            .map(|id| Sampler {
                id,
                budget: horizon * rng.random_range(1..8),
                via_bridge: rng.random_bool(0.4),
                alive: true,
                phase: Phase::Producing,
                outbox: Outbox::default(),
                heard: None,
                announced: None,
            })
            .collect();
        let mut world = World {
            rng,
            now_ms: 0,
            base: Instant::now(),
            order: 0,
            queue: BinaryHeap::new(),
            faults,
            mutation: options.mutation,
            horizon,
            samplers,
            learner: Learner {
                alive: true,
                intake: World::intake(options.mutation),
                ..Learner::default()
            },
            bridge: Bridge {
                alive: true,
                ..Bridge::default()
            },
            disk: Disk {
                acked: vec![0; n as usize],
                ..Disk::default()
            },
            counts: Counts::default(),
            trace: options.trace.then(Vec::new),
            broken: None,
        };
        world.schedule_start();
        world
    }

    fn intake(mutation: Option<Mutation>) -> Intake {
        let intake = Intake::new(DIM);
        match mutation {
            Some(Mutation::NoWindow) => intake.with_window(u64::MAX),
            _ => intake,
        }
    }

    /// The first ticks, the crashes before the faults stop, and forged payloads.
    fn schedule_start(&mut self) {
        let whos: Vec<Who> = (0..self.samplers.len())
            .map(Who::Sampler)
            .chain([Who::Learner, Who::Bridge])
            .collect();
        for &who in &whos {
            let at = self.rng.random_range(0..5);
            self.at(at, Event::Tick(who));
            for _ in 0..self.rng.random_range(0..3) {
                let at = self.rng.random_range(0..self.faults.until_ms);
                self.at(at, Event::Crash(who));
            }
        }
        for _ in 0..self.rng.random_range(0..3) {
            let at = self.rng.random_range(0..self.faults.until_ms);
            let id = self.rng.random_range(0..self.samplers.len() as u32);
            self.at(at, Event::Forge(id));
        }
    }

    fn at(&mut self, at_ms: u64, event: Event) {
        self.order += 1;
        self.queue.push(Reverse((at_ms, self.order, event)));
    }

    fn after(&mut self, delay_ms: u64, event: Event) {
        self.at(self.now_ms + delay_ms, event);
    }

    fn instant(&self) -> Instant {
        self.base + Duration::from_millis(self.now_ms)
    }

    fn note(&mut self, line: impl FnOnce() -> String) {
        if let Some(t) = &mut self.trace {
            t.push(line());
        }
    }

    fn faulty(&self) -> bool {
        self.now_ms < self.faults.until_ms
    }

    /// Puts `bytes` on the network toward `to`: dropped, repeated and delayed (so
    /// reordered) at the history's rates while faults last.
    fn send(&mut self, to: To, bytes: Vec<u8>) {
        self.counts.sent += 1;
        let (drop, repeat) = if self.faulty() {
            (self.faults.drop, self.faults.repeat)
        } else {
            (0.0, 0.0)
        };
        if self.rng.random_bool(drop) {
            self.counts.dropped += 1;
            return;
        }
        if self.rng.random_bool(repeat) {
            let delay = self.rng.random_range(1..=self.faults.max_delay_ms);
            self.after(delay, Event::Deliver(to, bytes.clone()));
        }
        let delay = self.rng.random_range(1..=self.faults.max_delay_ms);
        self.after(delay, Event::Deliver(to, bytes));
    }

    fn handle(&mut self, event: Event) {
        match event {
            Event::Tick(who) => self.tick(who),
            Event::Deliver(to, bytes) => self.deliver(to, bytes),
            Event::Crash(who) => self.crash(who),
            Event::Restart(who) => self.restart(who),
            Event::Forge(id) => self.forge(id),
        }
    }

    fn tick(&mut self, who: Who) {
        let alive = match who {
            Who::Learner => self.learner.alive,
            Who::Bridge => self.bridge.alive,
            Who::Sampler(i) => self.samplers[i].alive,
        };
        if !alive {
            return; // its restart schedules its ticks again
        }
        match who {
            Who::Learner => self.learner_tick(),
            Who::Bridge => self.bridge_tick(),
            Who::Sampler(i) => self.sampler_tick(i),
        }
        let next = self.rng.random_range(1..20);
        self.after(next, Event::Tick(who));
    }

    fn deliver(&mut self, to: To, bytes: Vec<u8>) {
        match to {
            To::Learner => self.buffer_at_learner(bytes),
            To::LearnerFrame => match wire::decode_frame(&bytes) {
                Ok(messages) => {
                    let messages: Vec<Vec<u8>> = messages.into_iter().map(<[u8]>::to_vec).collect();
                    for m in messages {
                        self.buffer_at_learner(m);
                    }
                }
                Err(_) => self.counts.rejected += 1,
            },
            To::Bridge if self.bridge.alive => self.bridge.buffer.push(bytes),
            To::Sampler(i) if self.samplers[i].alive => self.hear_table(i, &bytes),
            _ => self.counts.dropped += 1,
        }
    }

    /// The learner's subscriber buffer: full, or no learner, and the payload is gone.
    fn buffer_at_learner(&mut self, bytes: Vec<u8>) {
        if self.learner.alive && self.learner.inbox.len() < INBOX {
            self.learner.inbox.push(bytes);
        } else {
            self.counts.dropped += 1;
        }
    }

    fn crash(&mut self, who: Who) {
        self.counts.crashes += 1;
        match who {
            Who::Learner => self.crash_learner(),
            Who::Bridge => self.bridge = Bridge::default(),
            Who::Sampler(i) => {
                let s = &mut self.samplers[i];
                if matches!(s.phase, Phase::Done) || !s.alive {
                    return;
                }
                s.alive = false;
            }
        }
        let delay = self.rng.random_range(1..100);
        self.after(delay, Event::Restart(who));
    }

    /// A learner killed, perhaps in the middle of writing a record that was not
    /// acknowledged yet: the log keeps a torn prefix of it.
    fn crash_learner(&mut self) {
        if !self.learner.alive {
            return;
        }
        let inbox = std::mem::take(&mut self.learner.inbox);
        let torn = inbox.iter().find(|b| wire::decode_tuple(b).is_ok());
        if let (Some(bytes), true) = (torn, self.rng.random_bool(0.5)) {
            let mut record = wire::log_record_header(bytes).to_vec();
            record.extend_from_slice(bytes);
            let cut = self.rng.random_range(1..record.len());
            self.disk.log.extend_from_slice(&record[..cut]);
        }
        self.learner = Learner::default();
    }

    fn restart(&mut self, who: Who) {
        match who {
            Who::Learner => self.restart_learner(),
            Who::Bridge => self.bridge.alive = true,
            Who::Sampler(i) => {
                let s = &mut self.samplers[i];
                s.alive = true;
                s.phase = Phase::Resuming;
                s.outbox = Outbox::default();
                s.heard = None;
                s.announced = None;
            }
        }
        self.after(1, Event::Tick(who));
    }

    /// A restarted learner reads the log back: a torn last record is cut off, every
    /// other record is taken again.
    fn restart_learner(&mut self) {
        let mut intake = World::intake(self.mutation);
        let decoded = wire::decode_log(&self.disk.log);
        let mut held = BTreeSet::new();
        match decoded {
            Ok(log) => {
                if let Some(at) = log.torn_tail_at {
                    self.disk.log.truncate(at as usize);
                }
                for t in &log.tuples {
                    intake.accept(t);
                    held.insert((t.provenance.sampler_id, t.provenance.seq));
                }
            }
            Err(damage) => {
                let detail = format!("the log does not read back: {damage:?}");
                self.broken.get_or_insert((Invariant::LogDiffers, detail));
            }
        }
        if held != self.disk.held {
            let detail = format!(
                "read back {} records, {} written",
                held.len(),
                self.disk.held.len()
            );
            self.broken.get_or_insert((Invariant::LogDiffers, detail));
        }
        self.learner = Learner {
            alive: true,
            intake,
            ..Learner::default()
        };
    }
}

mod learner;
mod sampler;

impl World {
    fn all_done(&self) -> bool {
        self.samplers.iter().all(|s| matches!(s.phase, Phase::Done))
    }

    /// Every invariant, after an event.
    fn check(&self) -> Result<(), (Invariant, String)> {
        if let Some(broken) = &self.broken {
            return Err(broken.clone());
        }
        for s in &self.samplers {
            let acked = self.disk.acked[s.id as usize];
            if let Some(missing) = (0..acked).find(|&q| !self.disk.held.contains(&(s.id, q))) {
                return Err((
                    Invariant::AcknowledgedMissing,
                    format!(
                        "sampler {} acknowledged below {acked}, seq {missing} not in the log",
                        s.id
                    ),
                ));
            }
            if s.outbox.len() > WINDOW {
                return Err((
                    Invariant::Unbounded,
                    format!("sampler {} holds {} unacknowledged", s.id, s.outbox.len()),
                ));
            }
        }
        Ok(())
    }
}
