//! The sampler process: meta-episodes on tasks of the CMDP, each meta-tuple published as soon
//! as it is made, kept in an outbox until the learner acknowledges it.
//!
//! Delivery is the sender half of `metastep_common::delivery`: every tuple carries the
//! sampler's dense sequence number and stays in the [`Outbox`] until the learner's table
//! acknowledges it; what stays unacknowledged for a while is sent again. The meta-episodes are
//! the method's own loop (`pipeline::run_meta_episode_with`); this process publishes each
//! meta-step from its hook.

use metastep_common::delivery::{self, Outbox, RESEND_AFTER};
use metastep_common::ipc::{Bus, Listener, Receiver, Role, Sender};
use metastep_common::run::{read_json, write_json, Metrics, RateMeter, RunDir, SamplerStats, Who};
use metastep_common::wire::{self, AckTable, Notice, SamplerAck, MAX_OUTBOX};
use metastep_common::{Error, Result};
use metastep_method::config::{Explore, ValidConfig};
use metastep_method::npg::MetaStep;
use metastep_method::pipeline::{self, EpisodeStreams, MetaStepHook};
use metastep_method::schedule::{EpsilonGreedy, StepChoice, StepSizeRule, Uniform};
use metastep_method::tuple::Provenance;
use std::time::{Duration, Instant};
/// A sampler logs its progress this often (its log file shows a running job).
const LOG_EVERY: Duration = Duration::from_secs(10);
/// The learner is woken at most this often while tuples flow.
const WAKE_EVERY: Duration = Duration::from_millis(2);
/// Stats are written at least this often, so a killed sampler leaves recent counts.
const STATS_EVERY: Duration = Duration::from_millis(500);

/// What a sampler process is asked to do.
#[derive(Debug, Clone)]
pub struct SamplerOptions {
    /// The sampler id (claimed in the run folder).
    pub id: u32,
    /// How to pick h; `None` takes the run's setting.
    pub explore: Option<Explore>,
    /// Meta-episodes to run; `None` takes the run's per-sampler share.
    pub meta_episodes: Option<u64>,
    /// Continue where a previous sampler of this id stopped (after a crash): the learner
    /// says which sequence number and meta-episode come next.
    pub resume: bool,
}

/// What the learner's acknowledgement tables have said of this sampler so far.
#[derive(Debug, Clone, Copy)]
enum Heard {
    /// No table has arrived yet.
    Nothing,
    /// Tables arrive, but without this sampler: the learner holds none of its tuples.
    Unknown,
    /// The learner's count for this sampler.
    Acked(SamplerAck),
}

impl Heard {
    fn entry(self) -> Option<SamplerAck> {
        match self {
            Heard::Acked(a) => Some(a),
            Heard::Nothing | Heard::Unknown => None,
        }
    }
}

/// Where a sampler starts: a meta-episode, and how many of its steps an earlier sampler of
/// this id already sent.
#[derive(Debug, Default, Clone, Copy)]
struct Start {
    episode: u64,
    replayed_steps: u32,
}

enum Rule {
    Uniform(Uniform),
    EpsilonGreedy(EpsilonGreedy),
}

impl Rule {
    fn as_rule(&self) -> &dyn StepSizeRule {
        match self {
            Rule::Uniform(u) => u,
            Rule::EpsilonGreedy(e) => e,
        }
    }
}

struct Sampler<'a> {
    run: &'a RunDir,
    config: &'a ValidConfig,
    bus: Bus,
    tuples: Sender,
    acks: Receiver,
    models: Receiver,
    listener: Listener,
    outbox: Outbox,
    stats: SamplerStats,
    rule: Rule,
    started: Instant,
    last_wake: Instant,
    last_stats: Instant,
    last_progress: Instant,
    /// When the last acknowledgement table arrived (the learner is alive, even while a
    /// long refit keeps it from acknowledging anything new).
    last_heard: Instant,
    /// Under rounds, the model version the rule acts with (0: none yet).
    round_model: u64,
    /// What the last acknowledgement table said of this sampler.
    heard: Heard,
    /// A resume announcement not yet taken into account by the learner.
    resume_pending: Option<(u64, Instant)>,
    metrics: Metrics,
    rate: RateMeter,
    last_log: Instant,
    /// Tuples the learner holds, as its last acknowledgement table said.
    learner_dataset: u64,
    /// Tuples the model the rule acts with was fit with (the learner's dataset then).
    acting_dataset: u64,
}

/// Runs a sampler of the run in `run` until its meta-episodes are done and acknowledged,
/// a signal arrives, or the learner stays silent for `run.ack_timeout_s`.
pub fn run(run: &RunDir, options: &SamplerOptions) -> Result<SamplerStats> {
    let config = run.config()?;
    let _span = tracing::info_span!("sampler", id = options.id).entered();
    let bus = Bus::join(run.run_id(), &format!("sampler-{}", options.id))?;
    let (h_min, h_max) = config.meta.action_range();
    let uniform = Uniform { h_min, h_max };
    let rule = match options.explore.unwrap_or(config.run.explore) {
        Explore::Uniform => Rule::Uniform(uniform),
        Explore::EpsilonGreedy(epsilon) => Rule::EpsilonGreedy(EpsilonGreedy {
            epsilon,
            uniform,
            greedy: None,
        }),
    };
    let now = Instant::now();
    let mut s = Sampler {
        run,
        config: &config,
        tuples: bus.tuple_sender(wire::max_tuple_bytes(config.meta_state_dim()))?,
        acks: bus.ack_receiver()?,
        models: bus.model_receiver()?,
        listener: bus.listener(Role::Samplers)?,
        bus,
        outbox: Outbox::default(),
        stats: SamplerStats {
            id: options.id,
            ..SamplerStats::default()
        },
        rule,
        started: now,
        last_wake: now,
        last_stats: now,
        last_progress: now,
        last_heard: now,
        round_model: 0,
        heard: Heard::Nothing,
        resume_pending: None,
        metrics: Metrics::open(run, &format!("sampler/{}", options.id)),
        rate: RateMeter::new(0),
        last_log: now,
        learner_dataset: 0,
        acting_dataset: 0,
    };
    let episodes = options
        .meta_episodes
        .unwrap_or_else(|| config.run.episodes_per_sampler(config.data.meta_episodes));
    let start = if options.resume {
        s.resume()?
    } else {
        Start::default()
    };
    s.stats.meta_episodes_budget = episodes;
    s.rate = RateMeter::new(s.stats.tuples_sent);
    s.start_with_newest_model();
    let outcome = s
        .produce(start.episode..episodes, start.replayed_steps)
        .and_then(|()| s.drain());
    if let Err(e) = &outcome {
        tracing::error!(%e, "sampler stopped");
        s.stats.error = Some(e.to_string());
    }
    s.stats.finished = outcome.is_ok();
    s.write_stats()?;
    tracing::info!(
        sent = s.stats.tuples_sent,
        acked = s.stats.tuples_acked,
        "sampler done"
    );
    outcome.map(|()| s.stats)
}

impl Sampler<'_> {
    /// Learns from the learner where this sampler's sequence stands, announces that it
    /// continues from there, and returns where to start ([`delivery::resume_point`]): the
    /// meta-episode of the first tuple the learner does not hold contiguously is made again
    /// from its start, its steps before that tuple replayed without sending, and what the
    /// previous sampler had sent past a gap is sent again (and deduplicated), so that the
    /// run's budget holds exactly. Only an ε-greedy sampler without rounds cannot replay
    /// (its model is whichever has reached it): it continues past the newest tuple held and
    /// counts the steps not made.
    fn resume(&mut self) -> Result<Start> {
        let previous: Option<SamplerStats> =
            read_json(&self.run.stats_path(Who::Sampler(self.stats.id))).ok();
        if let Some(p) = previous {
            self.stats = SamplerStats {
                finished: false,
                error: None,
                ..p
            };
        }
        while matches!(self.heard, Heard::Nothing) {
            self.wait_for_acks()?;
        }
        let entry = self.heard.entry();
        let horizon = self.config.data.meta_horizon as u64;
        let at = delivery::resume_point(entry.as_ref(), horizon, self.can_replay());
        self.stats.steps_not_made += at.steps_not_made;
        let (next_seq, start) = (
            at.next_seq,
            Start {
                episode: at.episode,
                replayed_steps: at.replayed_steps,
            },
        );
        tracing::info!(
            next_seq,
            episode = start.episode,
            replayed = start.replayed_steps,
            "resuming"
        );
        self.outbox = Outbox::resume_at(next_seq, entry.map_or(0, |a| a.contiguous));
        self.stats.tuples_sent = next_seq;
        self.stats.meta_episodes = start.episode;
        self.announce_resume(next_seq)?;
        Ok(start)
    }

    /// Whether a meta-episode made again takes the same steps: its streams are fixed by
    /// (sampler, meta-episode), and so is its rule unless it acts with whichever model
    /// reached the sampler.
    fn can_replay(&self) -> bool {
        matches!(self.rule, Rule::Uniform(_)) || self.config.run.rounds > 0
    }

    fn announce_resume(&mut self, from_seq: u64) -> Result<()> {
        let bytes = wire::encode_notice(self.stats.id, &Notice::Resume { from_seq });
        self.tuples.send(&bytes)?;
        self.wake_learner();
        self.resume_pending = Some((from_seq, Instant::now()));
        Ok(())
    }

    /// Makes meta-episodes `episodes`, sending each tuple; the first `replayed` steps of the
    /// first one were sent by the sampler before this one and are made again, not sent.
    fn produce(&mut self, episodes: std::ops::Range<u64>, mut replayed: u32) -> Result<()> {
        for e in episodes {
            if let Some(version) = self
                .config
                .run
                .round_model(self.config.data.meta_episodes, e)
            {
                self.enter_round(version)?;
            }
            let streams = EpisodeStreams::new(self.config, self.stats.id, e);
            let (config, horizon) = (self.config, self.config.data.meta_horizon);
            let mut publish = Publish {
                sampler: self,
                episode: e,
                skip: std::mem::take(&mut replayed) as usize,
            };
            let trace = pipeline::run_meta_episode_with(
                config,
                config.task(),
                streams,
                horizon,
                &mut publish,
            )?;
            if let Some(err) = trace.error {
                tracing::warn!(episode = e, steps = trace.steps.len(), %err, "meta-episode cut short");
                self.stats.failed_episodes += 1;
            }
            // A meta-episode that could not start (no estimate at θ₀) is not counted as made.
            if !trace.returns.is_empty() {
                self.stats.meta_episodes += 1;
            }
        }
        Ok(())
    }

    /// The metrics, with the stats: throughput since they were last written, and which
    /// model the rule acts with against the newest there is (the policy lag).
    fn record_metrics(&mut self) {
        let (episodes, sent) = (self.stats.meta_episodes, self.stats.tuples_sent);
        let rate = self.rate.per_s(sent);
        if self.last_log.elapsed() >= LOG_EVERY {
            self.last_log = Instant::now();
            let acked = self.stats.tuples_acked;
            tracing::info!(
                sent,
                acked,
                episodes,
                tuples_per_s = rate.round(),
                "sampling"
            );
        }
        let m = &mut self.metrics;
        m.scalar("tuples_per_s", sent, rate);
        m.scalar("meta_episodes", sent, episodes as f64);
        self.stats.acting_model_version = match &self.rule {
            Rule::EpsilonGreedy(eg) => eg.greedy.as_ref().and_then(|g| g.version),
            Rule::Uniform(_) => None,
        };
        if let Some(acting) = self.stats.acting_model_version {
            let latest = self.stats.latest_model_version.unwrap_or(acting);
            m.scalar("model_version", sent, acting as f64);
            m.scalar("policy_lag", sent, latest.saturating_sub(acting) as f64);
            // How stale the rule is in data: tuples the learner holds that its model has
            // not seen (this grows when refits fall behind the samplers).
            let unseen = self.learner_dataset.saturating_sub(self.acting_dataset);
            m.scalar("policy_lag_tuples", sent, unseen as f64);
        }
    }

    /// Under rounds: makes the rule act with model `version`, the one fit on the rounds
    /// before this one. At a round's end that model does not exist yet: the sampler says
    /// the round is done and waits until the learner has written it (every sampler of the
    /// job has to finish the round first). A sampler resumed inside a round finds its model
    /// in the run folder.
    fn enter_round(&mut self, version: u64) -> Result<()> {
        if version == self.round_model {
            return Ok(());
        }
        let path = self.run.model_path(version);
        let mut said: Option<Instant> = None;
        while !path.exists() {
            if said.is_none_or(|at| at.elapsed() >= RESEND_AFTER) {
                let notice = Notice::RoundDone {
                    round: version,
                    next_seq: self.outbox.next_seq(),
                };
                let bytes = wire::encode_notice(self.stats.id, &notice);
                self.tuples.send(&bytes)?;
                self.wake_learner();
                said = Some(Instant::now());
            }
            self.bus.wait(&self.listener, Duration::from_millis(100))?;
            self.service()?;
            let silent = self.last_heard.elapsed().as_secs_f64();
            if silent > self.config.run.ack_timeout_s {
                return Err(Error::Unresponsive(format!(
                    "no word from the learner for {silent:.0} s while waiting for the model of round {}",
                    version + 1
                )));
            }
        }
        let model = self.run.greedy_rule(version)?;
        tracing::info!(version, round = version + 1, "round model loaded");
        if let Rule::EpsilonGreedy(eg) = &mut self.rule {
            self.acting_dataset = model.dataset_size;
            eg.greedy = Some(model.rule);
        }
        self.round_model = version;
        Ok(())
    }

    /// Waits until every tuple is acknowledged (bounded by the ack timeout).
    fn drain(&mut self) -> Result<()> {
        self.wake_learner();
        while !self.outbox.is_empty() || self.resume_pending.is_some() {
            self.wait_for_acks()?;
        }
        Ok(())
    }

    fn wait_for_acks(&mut self) -> Result<()> {
        self.bus.wait(&self.listener, Duration::from_millis(100))?;
        self.service()?;
        let silent = self.last_progress.elapsed().as_secs_f64();
        let waiting = !self.outbox.is_empty()
            || matches!(self.heard, Heard::Nothing)
            || self.resume_pending.is_some();
        if waiting && silent > self.config.run.ack_timeout_s {
            return Err(Error::Unresponsive(format!(
                "no acknowledgement from the learner for {silent:.0} s ({} tuples unacknowledged)",
                self.outbox.len()
            )));
        }
        Ok(())
    }

    /// Sends meta-step `step` of meta-episode `episode` as the next tuple of the sequence,
    /// and keeps it until it is acknowledged (waiting while the outbox is full).
    fn publish(
        &mut self,
        episode: u64,
        step: u32,
        choice: &StepChoice,
        made: &MetaStep,
    ) -> Result<()> {
        self.stats.guarded += u64::from(made.guarded);
        let tuple = made.clone().into_tuple(Provenance {
            sampler_id: self.stats.id,
            meta_episode: episode,
            step,
            seq: self.outbox.next_seq(),
            model_version: choice.model_version,
        });
        let bytes = wire::encode_tuple(&tuple);
        self.tuples.send(&bytes)?;
        self.outbox.sent(bytes, Instant::now());
        self.stats.tuples_sent = self.outbox.next_seq();
        self.service()?;
        while self.outbox.len() >= MAX_OUTBOX {
            self.wait_for_acks()?;
        }
        Ok(())
    }

    fn wake_learner(&mut self) {
        self.tuples.wake();
        self.last_wake = Instant::now();
    }

    /// Acknowledgements, models, resends, wake-ups and stats: the bookkeeping between steps.
    fn service(&mut self) -> Result<()> {
        if self.bus.termination_requested() {
            return Err(Error::Stopped);
        }
        self.read_acks()?;
        self.read_models()?;
        if let Some((from, at)) = self.resume_pending {
            if self.outbox.contiguous() >= from {
                self.resume_pending = None;
            } else if at.elapsed() >= RESEND_AFTER {
                self.announce_resume(from)?;
            }
        }
        let now = Instant::now();
        if self.outbox.resend_is_due(now) {
            self.tuples.update_connections();
            let tuples = &mut self.tuples;
            self.stats.resends += self
                .outbox
                .resend_due(now, |bytes| tuples.send(bytes).map(drop))?;
            self.wake_learner();
        }
        if self.last_wake.elapsed() >= WAKE_EVERY {
            self.wake_learner();
        }
        if self.last_stats.elapsed() >= STATS_EVERY {
            self.write_stats()?;
        }
        Ok(())
    }

    fn read_acks(&mut self) -> Result<()> {
        let id = self.stats.id;
        let mut latest: Option<Heard> = None;
        let mut learner_dataset = None;
        self.acks
            .drain_messages("acks", &mut self.stats.rejected, |table: AckTable| {
                learner_dataset = Some(table.dataset_size);
                let entry = table.entries.iter().find(|a| a.sampler_id == id);
                latest = Some(entry.map_or(Heard::Unknown, |&a| Heard::Acked(a)));
            })?;
        self.learner_dataset = learner_dataset.unwrap_or(self.learner_dataset);
        let Some(heard) = latest else { return Ok(()) };
        self.heard = heard;
        self.last_heard = Instant::now();
        let Some(a) = heard.entry() else {
            return Ok(());
        };
        let first = self.stats.tuples_acked == 0 && a.accepted > 0;
        let grew = self.outbox.acknowledged(a.contiguous, Instant::now());
        if a.accepted > self.stats.tuples_acked || grew {
            self.last_progress = Instant::now();
        }
        self.stats.tuples_acked = self.stats.tuples_acked.max(a.accepted);
        if first {
            self.write_stats()?; // shows the run is flowing without waiting a period
        }
        Ok(())
    }

    fn read_models(&mut self) -> Result<()> {
        let newest = self
            .models
            .newest_model(self.stats.latest_model_version, &mut self.stats.rejected)?;
        let Some(version) = newest.version else {
            return Ok(());
        };
        if self.acts_with_newest_model() {
            self.act_with(version, "model received");
        } else {
            self.stats.latest_model_version = Some(version);
        }
        Ok(())
    }

    /// Only ε-greedy without rounds acts with the newest model (under rounds the rule
    /// changes model at a round's start, in `enter_round`).
    fn acts_with_newest_model(&self) -> bool {
        matches!(self.rule, Rule::EpsilonGreedy(_)) && self.config.run.rounds == 0
    }

    /// A sampler that joins a running job (attached, or restarted) acts from its start with
    /// the newest model in the run folder: the notices of earlier versions went out before
    /// it subscribed.
    fn start_with_newest_model(&mut self) {
        if let (true, Some(version)) = (
            self.acts_with_newest_model(),
            self.run.latest_model_version(),
        ) {
            self.act_with(version, "starts with the newest model in the run folder");
        }
    }

    /// Makes the ε-greedy rule act with model `version` from the run folder. A forged
    /// notice, or a file damaged since, is counted and the sampler carries on without it.
    fn act_with(&mut self, version: u64, why: &str) {
        let Rule::EpsilonGreedy(eg) = &mut self.rule else {
            return;
        };
        match self.run.greedy_rule(version) {
            Ok(model) => {
                tracing::info!(version, "{why}");
                self.acting_dataset = model.dataset_size;
                eg.greedy = Some(model.rule);
                self.stats.latest_model_version = Some(version);
            }
            Err(e) => {
                let source = "the models/ folder";
                self.stats
                    .rejected
                    .record("models", "unreadable_model", &source, &e);
            }
        }
    }

    fn write_stats(&mut self) -> Result<()> {
        self.last_stats = Instant::now();
        self.record_metrics();
        self.metrics.flush();
        self.stats.seconds = self.started.elapsed().as_secs_f64();
        self.stats.env_steps = metastep_method::npg::env_steps();
        self.stats.tuples_per_s = self.stats.tuples_sent as f64 / self.stats.seconds.max(1e-9);
        write_json(
            &self.run.stats_path(Who::Sampler(self.stats.id)),
            &self.stats,
        )
    }
}

/// The sampler's hook into the meta-episode loop: its rule chooses, and each meta-step is
/// published (a replayed one, sent before a restart, is made again and not sent).
struct Publish<'s, 'a> {
    sampler: &'s mut Sampler<'a>,
    episode: u64,
    skip: usize,
}

impl MetaStepHook for Publish<'_, '_> {
    type Error = Error;

    fn rule(&self) -> &dyn StepSizeRule {
        self.sampler.rule.as_rule()
    }

    fn on_step(&mut self, t: usize, choice: &StepChoice, step: &MetaStep) -> Result<()> {
        if t <= self.skip {
            return Ok(()); // sent before the restart: the learner holds it
        }
        self.sampler
            .publish(self.episode, (t - 1) as u32, choice, step)
    }
}
