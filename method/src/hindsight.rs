//! The best step-size schedule in hindsight: a ceiling for every step-size rule of this
//! NPG direction, on one held-out context.
//!
//! Under common random numbers a meta-episode's training and scoring batches do not depend
//! on the step sizes chosen (every batch has its fixed size and its own sub-streams), so a
//! schedule h₁…h_T determines the whole curve J(θ₀), …, J(θ_T). A beam search over the
//! candidate grid keeps, after each meta-step, the `beam` prefixes with the highest sum of
//! scored J so far, branching each by every candidate (a meta-episode forks with its random
//! streams, [`MetaEpisode::fork`]). Every constant schedule of the grid is carried along
//! beside the beam and competes with it, so the schedule found is at least as good as every
//! fixed step of the grid by construction (on the search's scores). The search ranks
//! schedules by scoring batches of its own: ranked on the rules' scoring batches, the
//! maximum over thousands of noisy branches would be biased upward by that noise (a first
//! version scored above the best linear policy of its contexts). The schedule found is then
//! replayed under the rules' own streams, the same training batches and scoring batches every
//! rule faces, and that curve is what is reported: an unbiased score of a schedule chosen
//! with hindsight of the training batches, a lower bound of the best schedule, and a
//! reference no rule that sees only the past can be expected to reach. It is no rule: it is
//! reported apart, on test contexts only, with its cost.

use crate::config::ValidConfig;
use crate::npg::{MetaEpisode, StepEffect};
use crate::pipeline::{score_meta_episode, EpisodeStreams, Split};
use crate::rng::Rng;
use crate::schedule::{StepChoice, StepSizeRule};
use crate::Result;

/// The schedule found on one context and the curve it gives.
#[derive(Debug, Clone, PartialEq)]
pub struct Hindsight {
    /// J(θ₀), J(θ₁), … from the scoring batches (the search's own in [`best_schedule`], the
    /// rules' in [`on_held_out`]).
    pub scores: Vec<f64>,
    /// h₁ … h_T.
    pub step_sizes: Vec<f64>,
    /// What each step did.
    pub effects: Vec<StepEffect>,
    /// Trajectories the search drew in all (training and scoring batches of every branch).
    pub trajectories: u64,
}

/// One prefix of the beam: the meta-episode after its steps, its scoring stream, and what
/// it made so far.
struct Branch<'c> {
    ep: MetaEpisode<'c>,
    score_rng: Rng,
    sum: f64,
    found: Hindsight,
}

/// The beam search for the best schedule over `grid` on the context of `streams`, for
/// `meta_horizon` meta-steps. A branch that hits a non-finite estimate is dropped; if every
/// branch does, the error is returned.
pub fn best_schedule<'c>(
    config: &'c ValidConfig,
    streams: EpisodeStreams,
    grid: &[f64],
    beam: usize,
    meta_horizon: usize,
) -> Result<Hindsight> {
    let _span = tracing::info_span!("hindsight", beam, candidates = grid.len()).entered();
    let mut search = Search::new(config);
    let root = Branch::root(config, streams)?;
    let mut constants = search.constants(&root, grid);
    let mut beams: Vec<Branch<'c>> = constants.iter().map(|(_, b)| b.fork(config)).collect();
    for _ in 1..meta_horizon {
        let mut children: Vec<Child> = Vec::with_capacity(beams.len() * grid.len());
        for (parent, b) in beams.iter_mut().enumerate() {
            // Under the guard every h makes the same step: one branch is enough.
            let tried = if b.ep.guarded() { &grid[..1] } else { grid };
            children.extend(tried.iter().filter_map(|&h| search.score(b, parent, h)));
        }
        constants = search.step_constants(&constants);
        let forks = constants.iter().map(|(_, b)| b.fork(config)).collect();
        beams = search.cut(&beams, children, forks, beam);
    }
    search.best(beams, constants)
}

/// A child of a beam branch, scored but not stepped. Ranking needs only its score; its
/// training batch at θ′, and the direction solved from it, only a child that survives the
/// cut needs. Under common random numbers that batch comes from the child's own stream (its
/// parent's, forked), so drawing it after the cut gives the bits drawing it before would.
struct Child {
    /// Its branch in the beam it was scored from.
    parent: usize,
    h: f64,
    /// J(θ′) from the search's scoring batch, and the scoring stream after it.
    j: f64,
    score_rng: Rng,
    sum: f64,
}

/// A candidate of the cut: a child of the beam, or a constant schedule's branch (boxed, so
/// that the sort moves pointers: a child holds a random stream, a branch a meta-episode).
enum Candidate<'c> {
    Child(Box<Child>),
    Constant(Box<Branch<'c>>),
}

impl Candidate<'_> {
    fn sum(&self) -> f64 {
        match self {
            Candidate::Child(c) => c.sum,
            Candidate::Constant(b) => b.sum,
        }
    }

    /// Whether its schedule is `schedule`.
    fn follows(&self, beams: &[Branch<'_>], schedule: &[f64]) -> bool {
        match self {
            Candidate::Child(c) => schedule.split_last().is_some_and(|(&h, prefix)| {
                h == c.h && prefix == beams[c.parent].found.step_sizes.as_slice()
            }),
            Candidate::Constant(b) => b.found.step_sizes == schedule,
        }
    }
}

/// What a search has spent, and its last failure.
struct Search<'c> {
    config: &'c ValidConfig,
    /// Trajectories one branch draws: a training batch and a scoring batch.
    per_branch: u64,
    drawn: u64,
    last_error: Option<crate::Error>,
}

impl<'c> Search<'c> {
    fn new(config: &'c ValidConfig) -> Self {
        Search {
            config,
            per_branch: (config.npg.batch_size + config.eval.score_batch) as u64,
            drawn: 0,
            last_error: None,
        }
    }

    /// The constant schedules' first steps from `root`, one per candidate of `grid` (dropped
    /// if theirs breaks).
    fn constants(&mut self, root: &Branch<'c>, grid: &[f64]) -> Vec<(f64, Branch<'c>)> {
        grid.iter()
            .filter_map(|&h| self.step(root, h).map(|b| (h, b)))
            .collect()
    }

    /// Each constant schedule's next step (dropped if it breaks).
    fn step_constants(&mut self, constants: &[(f64, Branch<'c>)]) -> Vec<(f64, Branch<'c>)> {
        constants
            .iter()
            .filter_map(|(h, b)| self.step(b, *h).map(|b| (*h, b)))
            .collect()
    }

    /// The schedule of highest sum among the beam's and the constants' (the later among
    /// equals), with every trajectory the search drew; the last error if every branch broke.
    fn best(self, beams: Vec<Branch<'c>>, constants: Vec<(f64, Branch<'c>)>) -> Result<Hindsight> {
        let best = beams
            .into_iter()
            .chain(constants.into_iter().map(|(_, b)| b))
            .max_by(|a, b| a.sum.total_cmp(&b.sum).then(std::cmp::Ordering::Greater));
        let Some(best) = best else {
            return Err(self
                .last_error
                .expect("every branch broke, so one was tried"));
        };
        let mut found = best.found;
        found.trajectories += self.drawn;
        Ok(found)
    }

    /// `b` stepped by `h` and scored; `None` (the error kept) when an estimate broke.
    fn step(&mut self, b: &Branch<'c>, h: f64) -> Option<Branch<'c>> {
        self.drawn += self.per_branch;
        branch(self.config, b, h)
            .map_err(|e| self.last_error = Some(e))
            .ok()
    }

    /// Beam branch `parent`, `b`, scored at step `h` without stepping; `None` (the error
    /// kept) when the score broke.
    fn score(&mut self, b: &mut Branch<'c>, parent: usize, h: f64) -> Option<Child> {
        let m = self.config.eval.score_batch;
        self.drawn += m as u64;
        let mut score_rng = b.score_rng.clone();
        match b.ep.score_step(h, m, &mut score_rng) {
            Ok(j) => Some(Child {
                parent,
                h,
                j,
                score_rng,
                sum: b.sum + j,
            }),
            Err(e) => {
                self.last_error = Some(e);
                None
            }
        }
    }

    /// The `beam` candidates of highest sum, one per schedule, stepped: among equals the
    /// earlier (children in beam and grid order, then the constants: the stable sort keeps
    /// it). A child that breaks when stepped leaves its place to the next, as it would have
    /// had no place had it been stepped before the cut.
    fn cut(
        &mut self,
        beams: &[Branch<'c>],
        children: Vec<Child>,
        constants: Vec<Branch<'c>>,
        beam: usize,
    ) -> Vec<Branch<'c>> {
        let mut candidates: Vec<Candidate<'c>> = children
            .into_iter()
            .map(|c| Candidate::Child(Box::new(c)))
            .chain(
                constants
                    .into_iter()
                    .map(|b| Candidate::Constant(Box::new(b))),
            )
            .collect();
        candidates.sort_by(|a, b| b.sum().total_cmp(&a.sum()));
        let mut kept: Vec<Branch<'c>> = Vec::with_capacity(beam);
        for c in candidates {
            if kept.len() == beam {
                break;
            }
            if kept.iter().any(|k| c.follows(beams, &k.found.step_sizes)) {
                continue;
            }
            let stepped = match c {
                Candidate::Constant(b) => *b,
                Candidate::Child(child) => {
                    self.drawn += self.config.npg.batch_size as u64;
                    match stepped(self.config, &beams[child.parent], *child) {
                        Ok(b) => b,
                        Err(e) => {
                            self.last_error = Some(e);
                            continue;
                        }
                    }
                }
            };
            kept.push(stepped);
        }
        kept
    }
}

impl<'c> Branch<'c> {
    /// The start of every schedule: θ₀ and its first batch, J(θ₀) scored.
    fn root(config: &'c ValidConfig, streams: EpisodeStreams) -> Result<Branch<'c>> {
        let (n, m) = (config.npg.batch_size as u64, config.eval.score_batch);
        let mut ep = MetaEpisode::start(config, streams.context, streams.env_rng)?;
        let mut score_rng = streams
            .score_rng
            .expect("held-out streams have a scoring stream");
        let j0 = ep.score(m, &mut score_rng)?;
        Ok(Branch {
            ep,
            score_rng,
            sum: 0.0,
            found: Hindsight {
                scores: vec![j0],
                step_sizes: Vec::new(),
                effects: Vec::new(),
                trajectories: n + m as u64,
            },
        })
    }

    /// A copy of this branch (a fork of its meta-episode).
    fn fork(&self, config: &'c ValidConfig) -> Branch<'c> {
        Branch {
            ep: self.ep.fork(config.task()),
            score_rng: self.score_rng.clone(),
            sum: self.sum,
            found: self.found.clone(),
        }
    }
}

/// [`best_schedule`] on every held-out context of `split`, in parallel, over the candidate
/// grid of `eval.hindsight` ([h_min, the baselines' largest step]), ranked on the search's
/// own scoring batches, each schedule then replayed under the rules' own streams (its
/// `scores` and `effects` are that replay's); none when the configuration asks for no such
/// search.
pub fn on_held_out(config: &ValidConfig, split: Split) -> Option<Result<Vec<Hindsight>>> {
    use rayon::prelude::*;
    let search = config.eval.hindsight.as_ref()?;
    let top = config.eval.baseline_h_max(config.meta.h_max);
    let grid = crate::schedule::grid(config.meta.h_min, top, search.candidates);
    Some(
        (0..split.contexts(config))
            .into_par_iter()
            .map(|k| {
                let t = config.eval.meta_horizon;
                let mut streams = EpisodeStreams::held_out_in(config, split, k);
                streams.score_rng = Some(crate::rng::derive(
                    config.seed,
                    &[crate::rng::purpose::HINDSIGHT, split as u64, k as u64],
                ));
                let found = best_schedule(config, streams, &grid, search.beam, t)?;
                let own = EpisodeStreams::held_out_in(config, split, k);
                let replay = score_meta_episode(config, own, &Replay(found.step_sizes.clone()), t);
                if let Some(e) = replay.error {
                    return Err(e);
                }
                Ok(Hindsight {
                    scores: replay.scores,
                    effects: replay.steps.iter().map(|s| s.effect).collect(),
                    ..found
                })
            })
            .collect(),
    )
}

/// A rule that replays a schedule (h₁ at meta-step 1, …).
struct Replay(Vec<f64>);

impl StepSizeRule for Replay {
    fn name(&self) -> String {
        "replay".into()
    }
    fn choose_at(&self, t: usize, _: &mut MetaEpisode<'_>, _: &mut Rng) -> Result<StepChoice> {
        Ok(StepChoice::plain(self.0[t - 1]))
    }
    fn deterministic(&self) -> bool {
        true
    }
}

/// `child` of `parent` stepped: its training batch drawn and its next direction solved.
fn stepped<'c>(config: &'c ValidConfig, parent: &Branch<'c>, child: Child) -> Result<Branch<'c>> {
    let mut ep = parent.ep.fork(config.task());
    let step = ep.advance(child.h)?;
    let mut found = parent.found.clone();
    found.scores.push(child.j);
    found.step_sizes.push(child.h);
    found.effects.push(step.effect);
    Ok(Branch {
        ep,
        score_rng: child.score_rng,
        sum: child.sum,
        found,
    })
}

/// `b` stepped by `h` and scored.
fn branch<'c>(config: &'c ValidConfig, b: &Branch<'c>, h: f64) -> Result<Branch<'c>> {
    let mut ep = b.ep.fork(config.task());
    let mut score_rng = b.score_rng.clone();
    let step = ep.advance(h)?;
    let j = ep.score(config.eval.score_batch, &mut score_rng)?;
    let mut found = b.found.clone();
    found.scores.push(j);
    found.step_sizes.push(h);
    found.effects.push(step.effect);
    Ok(Branch {
        ep,
        score_rng,
        sum: b.sum + j,
        found,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::env::EnvKind;
    use crate::pipeline::run_meta_episode;
    use crate::schedule::Fixed;

    fn config() -> ValidConfig {
        let mut c = Config::for_env(EnvKind::Nav2d);
        c.npg.batch_size = 10;
        c.eval.score_batch = 12;
        c.check().unwrap()
    }

    #[test]
    fn the_schedule_found_replays_to_its_curve_and_beats_every_fixed_step_of_its_grid() {
        let c = config();
        let grid = [0.0, 1.0, 2.0, 4.0, 8.0];
        let streams = || EpisodeStreams::held_out_in(&c, Split::Test, 0);
        let found = best_schedule(&c, streams(), &grid, 3, 5).unwrap();
        assert_eq!((found.scores.len(), found.step_sizes.len()), (6, 5));
        // Replayed as a rule under the same streams, the schedule gives the same curve: the
        // curve is a function of the schedule alone.
        let replay = run_meta_episode(&c, streams(), &Replay(found.step_sizes.clone()), 5);
        assert_eq!(replay.scores, found.scores);
        // Every constant schedule of the grid competes with the beam to the end: none scores
        // higher than the schedule found.
        let mean = |s: &[f64]| s[1..].iter().sum::<f64>() / (s.len() - 1) as f64;
        for &h in &grid {
            let fixed = run_meta_episode(&c, streams(), &Fixed(h), 5);
            assert!(
                mean(&fixed.scores) <= mean(&found.scores) + 1e-12,
                "fixed({h}) {} above {}",
                mean(&fixed.scores),
                mean(&found.scores)
            );
        }
        // Deterministic.
        assert_eq!(best_schedule(&c, streams(), &grid, 3, 5).unwrap(), found);
    }
}

#[cfg(test)]
mod lazy {
    use super::*;
    use crate::config::Config;
    use crate::env::EnvKind;

    /// The search as it was, every child stepped before the cut: the slow form the search
    /// is held to.
    fn eager<'c>(
        config: &'c ValidConfig,
        streams: EpisodeStreams,
        grid: &[f64],
        beam: usize,
        meta_horizon: usize,
    ) -> Hindsight {
        let mut search = Search::new(config);
        let root = Branch::root(config, streams).unwrap();
        let mut constants = search.constants(&root, grid);
        let mut beams: Vec<Branch<'c>> = constants.iter().map(|(_, b)| b.fork(config)).collect();
        for _ in 1..meta_horizon {
            let mut next = Vec::new();
            for b in &beams {
                let tried = if b.ep.guarded() { &grid[..1] } else { grid };
                next.extend(tried.iter().filter_map(|&h| search.step(b, h)));
            }
            constants = search.step_constants(&constants);
            next.extend(constants.iter().map(|(_, b)| b.fork(config)));
            next.sort_by(|a, b| b.sum.total_cmp(&a.sum));
            beams = Vec::new();
            for b in next {
                if beams.len() < beam
                    && !beams
                        .iter()
                        .any(|u: &Branch<'_>| u.found.step_sizes == b.found.step_sizes)
                {
                    beams.push(b);
                }
            }
        }
        search.best(beams, constants).unwrap()
    }

    #[test]
    fn the_search_finds_what_stepping_every_child_found_drawing_fewer_batches() {
        for (kind, grid) in [
            (EnvKind::Nav2d, vec![0.0, 0.5, 1.0, 2.0, 4.0, 8.0]),
            (EnvKind::Minigolf, vec![0.0, 1.0, 2.0, 4.0, 8.0, 16.0]),
            (EnvKind::Cartpole, vec![0.0, 2.0, 5.0, 10.0, 20.0]),
        ] {
            let mut c = Config::for_env(kind);
            c.npg.batch_size = 8;
            c.eval.score_batch = 6;
            c.eval.contexts = 2;
            for k in 0..2 {
                let streams = || {
                    let mut s = EpisodeStreams::held_out_in(&c, Split::Test, k);
                    s.score_rng = Some(crate::rng::derive(99, &[k as u64]));
                    s
                };
                let c = c.clone().check().unwrap();
                let want = eager(&c, streams(), &grid, 2, 5);
                let got = best_schedule(&c, streams(), &grid, 2, 5).unwrap();
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(got.step_sizes, want.step_sizes, "{kind:?} context {k}");
                assert_eq!(
                    bits(&got.scores),
                    bits(&want.scores),
                    "{kind:?} context {k}"
                );
                assert_eq!(got.effects, want.effects, "{kind:?} context {k}");
                // The children cut away drew their scoring batch and no training batch.
                assert!(
                    got.trajectories < want.trajectories,
                    "{kind:?}: {} against {}",
                    got.trajectories,
                    want.trajectories
                );
            }
        }
    }
}

#[cfg(test)]
mod replayed {
    use super::*;
    use crate::config::{Config, HindsightConfig};
    use crate::env::EnvKind;
    use crate::pipeline::run_meta_episode;

    /// What is reported is the schedule's curve under the rules' own streams: replaying the
    /// schedule as a rule gives exactly those scores.
    #[test]
    fn the_reported_curve_is_the_schedule_under_the_rules_streams() {
        let mut c = Config::for_env(EnvKind::Nav2d);
        c.npg.batch_size = 10;
        c.eval.score_batch = 12;
        c.eval.contexts = 2;
        c.eval.meta_horizon = 4;
        c.eval.hindsight = Some(HindsightConfig {
            beam: 2,
            candidates: 5,
        });
        let c = c.check().unwrap();
        let found = on_held_out(&c, Split::Test).unwrap().unwrap();
        for (k, f) in found.iter().enumerate() {
            let streams = EpisodeStreams::held_out_in(&c, Split::Test, k);
            let replay = run_meta_episode(&c, streams, &Replay(f.step_sizes.clone()), 4);
            assert_eq!(replay.scores, f.scores, "context {k}");
        }
    }
}
