//! The process system end to end: the launcher, the learner, the evaluator and samplers as
//! separate processes over shared memory, on small budgets. (One file past 600 lines: each
//! test is a whole job, and they share one set of helpers.)

mod support;

use metastep_common::run::tfevents::read_event_file;
use metastep_common::run::{read_metrics, read_scores, read_tuple_log, RunDir, Who};
use metastep_common::wire;
use metastep_method::config::{Config, Explore, ValidConfig};
use metastep_method::fqi::FqiModel;
use metastep_method::pipeline::{self, EpisodeStreams};
use metastep_method::rng::{self, purpose};
use metastep_method::schedule::{EpsilonGreedy, Greedy, Uniform};
use metastep_method::tuple::Dataset;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use support::*;

/// One metric's `(step, value)` points, in the order written.
type Series = Vec<(u64, f64)>;

fn models_published(run: &RunDir) -> u64 {
    summary(run).learner.model_versions
}

/// Each sampler's logged tuples (in sequence order) are exactly those the in-process
/// Phase 1 makes for its first `per_sampler` meta-episodes.
fn assert_tuples_are_phase_one(logged: &wire::DecodedLog, config: &ValidConfig, per_sampler: u64) {
    for id in 0..config.run.samplers as u32 {
        let mut from_log: Vec<_> = logged
            .tuples
            .iter()
            .filter(|t| t.provenance.sampler_id == id)
            .cloned()
            .collect();
        from_log.sort_by_key(|t| t.provenance.seq);
        let expected = pipeline::generate(config, id, 0..per_sampler);
        assert_eq!(from_log, expected.tuples, "sampler {id}");
    }
}

/// Model version `last` of `run` is, bit for bit, the in-process fit of the `logged` tuples
/// with that version's seed; returns it.
fn assert_final_model_is_an_in_process_fit(
    run: &RunDir,
    logged: &wire::DecodedLog,
    config: &Config,
    last: u64,
) -> wire::ModelBlob {
    let blob = wire::decode_model(&std::fs::read(run.model_path(last)).unwrap()).unwrap();
    let data = Dataset::from_tuples(&logged.tuples).unwrap().canonical();
    let seed = rng::derive_seed(config.seed, &[purpose::MODEL, last]);
    let refit = FqiModel::fit(&data, &config.fqi, config.meta.action_range(), seed).unwrap();
    assert!(
        refit == blob.model,
        "the learner's final model differs from an in-process fit"
    );
    blob
}

#[test]
fn end_to_end_accounting_adds_up_and_the_processes_carry_the_method() {
    let base = scratch("e2e");
    let config = write_config(&base, 10, "[run]\nrefit_every = 150");
    let mut launch = Launch::with_config(&base, &config, 60, &["--seed", "7"]);
    let run = launch.run_dir();
    let status = launch.wait();
    assert!(status.success(), "launcher failed: {}", launch.log());

    let s = summary(&run);
    assert_eq!(s.samplers.len(), 2);
    assert!(
        s.samplers
            .iter()
            .all(|x| x.finished && x.tuples_sent == 30 * 5),
        "{:?}",
        s.samplers
    );
    assert_eq!(s.learner.tuples_accepted, s.tuples_acked);
    assert_eq!(s.tuples_acked, s.tuples_sent);
    assert_eq!(s.tuples_sent, 300);
    assert_eq!(s.rejected.total(), 0);
    assert!(s.evaluator.versions_scored >= 1);
    assert!(s.problems.is_empty(), "{:?}", s.problems);
    for f in [
        "config.toml",
        "tuples.log",
        "scores.csv",
        "summary.json",
        "logs/learner.log",
        "logs/evaluator.log",
        "logs/sampler-0.log",
    ] {
        assert!(run.root().join(f).exists(), "{f} missing");
    }
    // The processes' logs are plain text: colours only on a terminal.
    for entry in std::fs::read_dir(run.root().join("logs"))
        .unwrap()
        .flatten()
    {
        let text = std::fs::read_to_string(entry.path()).unwrap();
        assert!(
            !text.contains('\u{1b}'),
            "{} has escape codes",
            entry.path().display()
        );
    }
    let config: ValidConfig = run.config().unwrap();

    // Every sampler's tuples are exactly those of the in-process Phase 1 for that sampler.
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert_eq!(logged.torn_tail_at, None);
    assert_eq!(logged.tuples.len(), 300);
    assert_tuples_are_phase_one(&logged, &config, 30);

    // The final model is the in-process fit on the logged tuples, bit for bit.
    let last = s.learner.model_versions;
    let blob = assert_final_model_is_an_in_process_fit(&run, &logged, &config, last);
    assert_eq!(blob.version, last);
    assert_eq!(blob.dataset_size, 300);

    // The evaluator scored the final version; the baselines are there once each.
    let scores = std::fs::read_to_string(run.scores_csv()).unwrap();
    assert!(
        scores
            .lines()
            .any(|l| l.starts_with(&format!("fqi,{last},300,"))),
        "{scores}"
    );
    assert_eq!(
        scores.lines().filter(|l| l.starts_with("fixed(")).count(),
        config.eval.fixed_alphas.len()
    );
    assert_eq!(s.evaluator.latest.as_ref().unwrap().version, last);
    let report = std::fs::read_to_string(run.root().join("report.md")).unwrap();
    assert!(
        report.contains(&format!("FQI greedy, model v{last}")) && report.contains("(best fixed)"),
        "{report}"
    );
    assert_no_leftovers(&run);
}

#[test]
fn a_finished_run_has_every_processs_series_in_metrics_csv_and_tensorboard() {
    let base = scratch("metrics");
    let config = write_config(
        &base,
        10,
        "[run]\nrefit_every = 100\nrounds = 2\nexplore = \"epsilon-greedy:0.5\"",
    );
    // Under rounds the second half of each sampler's meta-episodes acts with model v1,
    // whatever the timing.
    let mut launch = Launch::with_config(&base, &config, 40, &[]);
    let run = launch.run_dir();
    assert!(launch.wait().success(), "launcher failed: {}", launch.log());
    let s = summary(&run);
    let config = run.config().unwrap();
    let (rows, skipped) = read_metrics(&run.metrics_path()).unwrap();
    assert_eq!(skipped, 0);
    let mut series: BTreeMap<&str, BTreeMap<&str, Series>> = BTreeMap::new();
    for r in &rows {
        let by_name = series.entry(r.process.as_str()).or_default();
        by_name
            .entry(r.name.as_str())
            .or_default()
            .push((r.step, r.value));
    }
    let names = |p: &str| -> BTreeSet<&str> { series[p].keys().copied().collect() };
    assert_eq!(
        series.keys().copied().collect::<Vec<_>>(),
        ["evaluator", "learner", "sampler/0", "sampler/1"]
    );
    // The learner: every refit's duration and every FQI iteration's residual, per version.
    let versions: Vec<u64> = (1..=s.learner.model_versions).collect();
    assert!(versions.len() >= 2, "{s:?}");
    for k in 1..=config.fqi.iterations {
        let residual = &series["learner"][format!("fqi/bellman_residual/it{k}").as_str()];
        assert_eq!(residual.iter().map(|r| r.0).collect::<Vec<_>>(), versions);
        assert!(residual.iter().all(|r| r.1.is_finite() && r.1 >= 0.0));
    }
    let refits = &series["learner"]["refit_seconds"];
    assert_eq!(refits.iter().map(|r| r.0).collect::<Vec<_>>(), versions);
    let size = series["learner"]["dataset_size"].last().unwrap();
    assert_eq!(
        *size,
        (s.learner.tuples_accepted, s.learner.tuples_accepted as f64)
    );
    // The evaluator: the score of every version it scored, as in scores.csv.
    let scored: Vec<(u64, f64)> = read_scores(&run.scores_csv())
        .unwrap()
        .iter()
        .filter_map(|r| Some((r.version?, r.mean_j)))
        .collect();
    assert_eq!(series["evaluator"]["mean_j"], scored);
    let baselines = names("evaluator")
        .iter()
        .filter(|n| n.starts_with("baseline/"))
        .count();
    assert_eq!(baselines, config.eval.fixed_alphas.len() + 1);
    // Each sampler: throughput, its meta-episodes (the last value is its count), and the
    // model its ε-greedy rule acts with with the lag behind the newest.
    for stats in &s.samplers {
        let p = format!("sampler/{}", stats.id);
        let last = series[p.as_str()]["meta_episodes"].last().unwrap();
        assert_eq!(*last, (stats.tuples_sent, stats.meta_episodes as f64));
        for n in [
            "tuples_per_s",
            "model_version",
            "policy_lag",
            "policy_lag_tuples",
        ] {
            assert!(names(&p).contains(n), "{p} has no {n}: {:?}", names(&p));
        }
    }
    // tb/: one event file a process, holding the same series under `{process}/{name}`.
    for (process, by_name) in &series {
        let dir = run.tb_dir(process);
        let files: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
        assert_eq!(files.len(), 1, "{}", dir.display());
        let scalars = read_event_file(&files[0].path()).unwrap();
        let tags: BTreeSet<String> = scalars.iter().map(|x| x.tag.clone()).collect();
        let expected: BTreeSet<String> = by_name.keys().map(|n| format!("{process}/{n}")).collect();
        assert_eq!(tags, expected);
        let csv_points: usize = by_name.values().map(Vec::len).sum();
        assert_eq!(scalars.len(), csv_points, "{process}");
    }
    let mean_j = read_event_file(
        &std::fs::read_dir(run.tb_dir("evaluator"))
            .unwrap()
            .flatten()
            .next()
            .unwrap()
            .path(),
    )
    .unwrap()
    .into_iter()
    .filter(|x| x.tag == "evaluator/mean_j")
    .map(|x| (x.step as u64, x.value))
    .collect::<Vec<_>>();
    let as_f32: Vec<(u64, f32)> = scored.iter().map(|&(v, j)| (v, j as f32)).collect();
    assert_eq!(mean_j, as_f32);
    assert_no_leftovers(&run);
}

#[test]
fn a_run_that_fits_no_models_collects_every_tuple_and_writes_no_model() {
    // An experiment's uniform run: its tuples are what it is for, its learned rules are fit
    // elsewhere.
    let base = scratch("collect-only");
    let config = write_config(&base, 10, "[run]\nrefit_every = 50\nfit_models = false");
    let mut launch = Launch::with_config(&base, &config, 40, &["--seed", "3"]);
    let run = launch.run_dir();
    let status = launch.wait();
    assert!(status.success(), "launcher failed: {}", launch.log());

    let s = summary(&run);
    assert_eq!(s.tuples_sent, 200);
    assert_eq!(s.tuples_acked, s.tuples_sent);
    assert_eq!(s.learner.tuples_accepted, s.tuples_acked);
    assert!(s.learner.finished && s.evaluator.finished);
    assert_eq!(s.learner.model_versions, 0, "refit_every would have fit 4");
    assert_eq!(run.latest_model_version(), None);
    assert_eq!(s.evaluator.versions_scored, 0);
    assert!(s.problems.is_empty(), "{:?}", s.problems);
    // The tuples are those a run that fits models collects: uniform exploration reads none.
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    assert_tuples_are_phase_one(&logged, &run.config().unwrap(), 20);
    // Its reports say there is no model rather than fail.
    for cmd in ["status", "report"] {
        metastep_ok(&[cmd, "--run", run.root().to_str().unwrap()]);
    }
    assert_no_leftovers(&run);
}

#[test]
fn a_run_that_scores_nothing_and_reports_no_fit_fits_the_same_models() {
    // An experiment's job: the experiment scores every rule itself, on its own splits, and
    // reads none of the job's metrics.
    let base = scratch("score-nothing");
    let extra = "[run]\nrefit_every = 50\nevaluate = false\nfit_stats = false";
    let config = write_config(&base, 10, extra);
    let mut launch = Launch::with_config(&base, &config, 40, &["--seed", "3"]);
    let run = launch.run_dir();
    let status = launch.wait();
    assert!(status.success(), "launcher failed: {}", launch.log());

    let s = summary(&run);
    assert_eq!(s.tuples_acked, 200);
    assert!(s.learner.finished && s.evaluator.finished);
    assert!(s.learner.model_versions >= 1, "the final fit at least");
    assert!(run.latest_model_version().is_some());
    // No baseline and no version scored, not one environment step: every version the
    // evaluator was sent, the final one among them, counted as skipped.
    assert_eq!(s.evaluator.versions_scored, 0);
    assert!(s.evaluator.versions_skipped >= 1, "{:?}", s.evaluator);
    assert!(s.evaluator.latest.is_none());
    assert_eq!(s.evaluator.env_steps, 0);
    assert!(read_scores(&run.scores_csv()).unwrap().is_empty());
    assert!(s.problems.is_empty(), "{:?}", s.problems);
    // The tuples are those of a run that scores: no sampler reads a score.
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    let config = run.config().unwrap();
    assert_tuples_are_phase_one(&logged, &config, 20);
    // The final model is the in-process fit of the logged tuples, bit for bit, though no
    // refit reported its iterations: the metrics have each refit's time and no residual.
    assert_final_model_is_an_in_process_fit(&run, &logged, &config, s.learner.model_versions);
    let (metrics, _) = read_metrics(&run.metrics_path()).unwrap();
    let learner: BTreeSet<&str> = metrics
        .iter()
        .filter(|r| r.process == "learner")
        .map(|r| r.name.as_str())
        .collect();
    assert!(learner.contains("refit_seconds"), "{learner:?}");
    assert!(
        !learner.iter().any(|n| n.starts_with("fqi/")),
        "{learner:?}"
    );
    let report = std::fs::read_to_string(run.report_path()).unwrap();
    assert!(
        report.contains("scored nothing (`run.evaluate = false`)"),
        "{report}"
    );
    for cmd in ["status", "report"] {
        metastep_ok(&[cmd, "--run", run.root().to_str().unwrap()]);
    }
    assert_no_leftovers(&run);
}

#[test]
fn an_attached_sampler_contributes_and_the_totals_still_add_up() {
    let base = scratch("attach");
    // Heavy batches keep the launcher's samplers busy for seconds: the job is still running
    // when the sampler is attached.
    let config = write_config(&base, 150, "[run]\nrefit_every = 100000");
    let mut launch = Launch::with_config(&base, &config, 6000, &[]);
    let run = launch.run_dir();
    // Attach once the job is flowing.
    wait_until("the first acknowledged tuples", || {
        sampler_stats(&run, 0).filter(|s| s.tuples_acked > 0)
    });
    let attach = attach_one_sampler(&run, 20).output().unwrap();
    assert!(
        attach.status.success(),
        "attach failed: {}",
        String::from_utf8_lossy(&attach.stderr)
    );
    let status = launch.wait();
    assert!(status.success(), "launcher failed: {}", launch.log());

    let s = summary(&run);
    assert_eq!(s.samplers.len(), 3, "{:?}", s.samplers);
    let attached = s
        .samplers
        .iter()
        .find(|x| x.id == 2)
        .expect("the attached sampler is in the summary");
    assert_eq!(attached.tuples_sent, 20 * 5);
    assert_eq!(attached.tuples_acked, 20 * 5);
    assert_eq!(s.learner.accepted_by_sampler.get(&2), Some(&100));
    assert_eq!(s.learner.tuples_accepted, s.tuples_acked);
    assert_eq!(s.tuples_acked, s.tuples_sent);
    assert!(models_published(&run) >= 1);
    // `status` counts each sampler's own budget: the attached one's 20 meta-episodes, not
    // a third share of the run's.
    let status = metastep_ok(&["status", "--run", run.root().to_str().unwrap()]);
    let status = String::from_utf8_lossy(&status.stdout);
    let want = format!("progress: {0}/{0} tuples (100%)", s.tuples_acked);
    assert!(status.contains(&want), "no {want:?} in\n{status}");
    assert_no_leftovers(&run);
}

#[test]
fn a_run_in_rounds_refuses_an_attached_sampler_and_goes_on() {
    // Round k acts with the model fit on exactly the job's own rounds before it: a sampler
    // that joined would change that, so attach says why and claims nothing.
    let (mut launch, run) = start_heavy("attach-rounds", "[run]\nrounds = 2", 100_000);
    wait_until("the first acknowledged tuples", || {
        sampler_stats(&run, 0).filter(|s| s.tuples_acked > 0)
    });
    let attach = attach_one_sampler(&run, 5).output().unwrap();
    let err = String::from_utf8_lossy(&attach.stderr);
    assert!(!attach.status.success(), "attach must be refused: {err}");
    assert!(
        err.contains("`run.rounds` = 2") && err.contains("--samplers"),
        "{err}"
    );
    assert_eq!(
        run.claimed_samplers().unwrap().len(),
        2,
        "only the job's own two samplers hold ids"
    );
    // Still running (a stop, not a crash): the refusal touched nothing of the job.
    signal(launch.pid(), libc::SIGINT);
    assert_eq!(launch.wait().code(), Some(130), "{}", launch.log());
    assert_no_leftovers(&run);
}

#[test]
fn a_sampler_that_joins_late_acts_with_the_newest_model_from_its_start() {
    // ε = 0: with a model every h is greedy and names its model; without one, uniform.
    let (mut launch, run) = start_heavy(
        "late-joiner",
        "[run]\nrefit_every = 50\nexplore = \"epsilon-greedy:0\"",
        100_000,
    );
    // A model is published before the sampler joins: its notice went out before then.
    let first = wait_until("a published model", || run.latest_model_version());
    let attach = attach_one_sampler(&run, 20).output().unwrap();
    assert!(
        attach.status.success(),
        "{}",
        String::from_utf8_lossy(&attach.stderr)
    );
    signal(launch.pid(), libc::SIGINT);
    assert_eq!(launch.wait().code(), Some(130), "{}", launch.log());
    // Every h of the late sampler was chosen by a model at least as new as the one there
    // when it joined, from its first meta-step on.
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    let mut late: Vec<_> = logged
        .tuples
        .iter()
        .filter(|t| t.provenance.sampler_id == 2)
        .collect();
    late.sort_by_key(|t| t.provenance.seq);
    assert_eq!(late.len(), 100);
    let versions: Vec<Option<u64>> = late.iter().map(|t| t.provenance.model_version).collect();
    assert!(versions.iter().all(|v| *v >= Some(first)), "{versions:?}");
    let stats = sampler_stats(&run, 2).unwrap();
    assert!(stats.acting_model_version >= Some(first), "{stats:?}");
    assert_no_leftovers(&run);
}

#[test]
fn a_killed_sampler_loses_nothing_it_had_acknowledged() {
    let base = scratch("kill");
    // Heavy batches keep sampler 0 busy for seconds after its first acknowledgement; with
    // no restarts configured the launcher leaves it ended.
    let config = write_config(
        &base,
        150,
        "[run]\nrefit_every = 100000\nsampler_restarts = 0",
    );
    let mut launch = Launch::with_config(&base, &config, 6000, &[]);
    let run = launch.run_dir();
    let pid = wait_until("sampler 0 to have acknowledged tuples", || {
        let acked = sampler_stats(&run, 0)?.tuples_acked;
        let claims = run.claimed_samplers().ok()?;
        (acked > 0)
            .then(|| claims.iter().find(|c| c.0 == 0).and_then(|c| c.1))
            .flatten()
    });
    // SAFETY: signalling the sampler the launcher started (its pid from the claim file).
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) }, 0);
    let status = launch.wait();
    assert!(
        status.success(),
        "the run must complete without the sampler: {}",
        launch.log()
    );

    let s = summary(&run);
    let killed = s.samplers.iter().find(|x| x.id == 0).unwrap();
    assert!(!killed.finished);
    assert!(
        s.problems.iter().any(|p| p.contains("sampler 0")),
        "{:?}",
        s.problems
    );
    // Everything sampler 0 had acknowledged (the learner's count for it, as of the
    // sampler's last stats) is in the log, each tuple once. (The accepted sequence numbers
    // need not form a prefix: a new publisher's first samples are dropped and resent.)
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    let mut seqs: Vec<u64> = logged
        .tuples
        .iter()
        .filter(|t| t.provenance.sampler_id == 0)
        .map(|t| t.provenance.seq)
        .collect();
    seqs.sort_unstable();
    let n = seqs.len();
    seqs.dedup();
    assert_eq!(seqs.len(), n, "a sequence number twice in the log");
    assert!(
        n as u64 >= killed.tuples_acked,
        "{n} in the log, {} acknowledged",
        killed.tuples_acked
    );
    assert_eq!(
        s.learner.accepted_by_sampler.get(&0).copied().unwrap_or(0),
        seqs.len() as u64
    );
    // The other sampler is unaffected.
    let other = s.samplers.iter().find(|x| x.id == 1).unwrap();
    assert!(other.finished && other.tuples_acked == other.tuples_sent);
    assert_eq!(s.learner.tuples_accepted, logged.tuples.len() as u64);
    assert_no_leftovers(&run);
}

#[test]
fn a_model_reaches_the_evaluator_and_the_samplers_with_the_same_version() {
    let base = scratch("models");
    let config = write_config(
        &base,
        10,
        "[run]\nrefit_every = 200\nexplore = \"epsilon-greedy:0.5\"",
    );
    let mut launch = Launch::with_config(&base, &config, 4000, &["--samplers", "1"]);
    let run = launch.run_dir();
    let status = launch.wait();
    assert!(status.success(), "launcher failed: {}", launch.log());
    let s = summary(&run);
    let sampler = &s.samplers[0];
    let v = sampler
        .latest_model_version
        .expect("the sampler received a model");
    // The version the sampler holds is a published one, as the file says.
    let blob = wire::decode_model(&std::fs::read(run.model_path(v)).unwrap()).unwrap();
    assert_eq!(blob.version, v);
    // The sampler chose steps with the models it received: its tuples record published
    // versions, none newer than the last it holds. (That last one may have arrived after
    // its final meta-step, so it need not appear in a tuple.)
    let logged = read_tuple_log(&run.tuple_log()).unwrap();
    let used = logged
        .tuples
        .iter()
        .filter_map(|t| t.provenance.model_version)
        .max()
        .expect("some tuples were chosen with a model");
    assert!(
        used <= v,
        "a tuple names version {used}, the sampler's last is {v}"
    );
    let blob = wire::decode_model(&std::fs::read(run.model_path(used)).unwrap()).unwrap();
    assert_eq!(blob.version, used);
    assert!(logged
        .tuples
        .iter()
        .all(|t| t.provenance.model_version <= Some(s.learner.model_versions)));
    // The evaluator scored versions of the same numbering, the last one included.
    let scores = std::fs::read_to_string(run.scores_csv()).unwrap();
    let scored: Vec<u64> = scores
        .lines()
        .filter_map(|l| l.strip_prefix("fqi,")?.split(',').next()?.parse().ok())
        .collect();
    assert!(scored.contains(&s.learner.model_versions), "{scored:?}");
    assert!(scored
        .iter()
        .all(|&x| x >= 1 && x <= s.learner.model_versions));
    assert_eq!(s.learner.tuples_accepted, s.tuples_sent);
    assert_no_leftovers(&run);
}

/// Under rounds the tuples and models are a function of the configuration alone: round k's
/// model is the in-process fit on exactly the tuples of the rounds before it, and every
/// meta-episode is the in-process ε-greedy meta-episode with its round's model, whatever
/// the timing of the two samplers and the learner.
#[test]
fn collection_in_rounds_is_a_function_of_the_configuration_alone() {
    let base = scratch("rounds");
    let config = write_config(
        &base,
        10,
        "[run]\nrounds = 3\nexplore = \"epsilon-greedy:0.5\"",
    );
    let mut launch = Launch::with_config(&base, &config, 60, &["--seed", "3"]);
    let run = launch.run_dir();
    let status = launch.wait();
    assert!(status.success(), "launcher failed: {}", launch.log());
    let s = summary(&run);
    let config: ValidConfig = run.config().unwrap();
    assert_eq!(s.tuples_sent, 300);
    // Two round models, then the final refit.
    assert_eq!(s.learner.model_versions, 3);
    let logged = read_tuple_log(&run.tuple_log()).unwrap().tuples;
    let len = config.run.round_length(60).unwrap();
    assert_eq!(len, 10);
    let range = (config.meta.h_min, config.meta.h_max);
    let mut models: Vec<Option<Arc<FqiModel>>> = vec![None];
    for k in 1..=2 {
        let before: Vec<_> = logged
            .iter()
            .filter(|t| t.provenance.meta_episode < k * len)
            .cloned()
            .collect();
        let data = Dataset::from_tuples(&before).unwrap().canonical();
        let fit =
            FqiModel::fit(&data, &config.fqi, range, rng::model_seed(config.seed, k)).unwrap();
        let blob = wire::decode_model(&std::fs::read(run.model_path(k)).unwrap()).unwrap();
        assert_eq!(blob.dataset_size, before.len() as u64, "round model {k}");
        assert!(
            fit == blob.model,
            "round model {k} differs from the in-process fit"
        );
        models.push(Some(Arc::new(fit)));
    }
    let Explore::EpsilonGreedy(epsilon) = config.run.explore else {
        panic!("the test config explores ε-greedily")
    };
    let mut greedy_steps = 0;
    for id in 0..2 {
        for e in 0..30 {
            let k = e / len;
            let rule = EpsilonGreedy {
                epsilon,
                uniform: Uniform {
                    h_min: range.0,
                    h_max: range.1,
                },
                greedy: models[k as usize].clone().map(Greedy::last),
            };
            let streams = EpisodeStreams::new(&config, id, e);
            let trace =
                pipeline::run_meta_episode(&config, streams, &rule, config.data.meta_horizon);
            let mut got: Vec<_> = logged
                .iter()
                .filter(|t| t.provenance.sampler_id == id && t.provenance.meta_episode == e)
                .cloned()
                .collect();
            got.sort_by_key(|t| t.provenance.step);
            assert_eq!(
                got.len(),
                trace.steps.len(),
                "sampler {id} meta-episode {e}"
            );
            for (t, step) in got.iter().zip(trace.steps) {
                let version = t.provenance.model_version;
                assert!(
                    version.is_none() || version == Some(k),
                    "{:?} in round {}",
                    t.provenance,
                    k + 1
                );
                greedy_steps += usize::from(version.is_some());
                assert_eq!(
                    &step.into_tuple(t.provenance),
                    t,
                    "sampler {id} meta-episode {e}"
                );
            }
        }
    }
    assert!(greedy_steps > 0, "no step was chosen by a round's model");
    assert_no_leftovers(&run);
}

/// The default job in Docker's default /dev/shm of 64 MiB, and eight samplers in 256 MiB,
/// each in a mount namespace of its own with a tmpfs of that size on /dev/shm.
#[test]
fn the_default_job_fits_a_64_mib_dev_shm_and_eight_samplers_256_mib() {
    for (mib, samplers) in [(64, "2"), (256, "8")] {
        let base = scratch(&format!("small-shm-{mib}"));
        let mut launch = match Launch::in_small_shm(&base, mib, &["--samplers", samplers]) {
            Ok(l) => l,
            Err(why) => {
                skip_unless_ci(&format!(
                    "no mount namespace with a small /dev/shm here ({why})"
                ));
                return;
            }
        };
        let run = launch.run_dir();
        let status = launch.wait();
        assert!(status.success(), "{mib} MiB: {}", launch.log());
        let s = summary(&run);
        assert_eq!(s.samplers.len(), samplers.parse::<usize>().unwrap());
        assert_eq!(s.tuples_sent, 10_000, "the default job's tuples");
        assert_eq!(s.learner.tuples_accepted, s.tuples_sent);
        assert!(s.evaluator.versions_scored >= 1);
        let log = launch.log();
        let reserved: f64 = log
            .split("the run reserves ")
            .nth(1)
            .and_then(|r| r.split(' ').next()?.parse().ok())
            .unwrap_or_else(|| panic!("no reservation in the start-up lines: {log}"));
        assert!(
            reserved <= f64::from(mib),
            "{reserved} MiB reserved in {mib} MiB"
        );
    }
}

/// Under `run.durability = "fsync"` the learner fsyncs the log before it acknowledges: the
/// run completes with every tuple acknowledged and in the log, the learner made syncs, and
/// no acknowledgement table went out while an accepted tuple was unsynced. Under the
/// default (`os`) the same counters show tables ahead of the disk and no sync: they
/// observe the order, not the setting.
#[test]
fn a_run_with_fsync_durability_syncs_before_every_acknowledgement() {
    for (durability, synced) in [("fsync", true), ("os", false)] {
        let base = scratch(&format!("durability-{durability}"));
        let extra = format!("[run]\ndurability = \"{durability}\"");
        let config = write_config(&base, 10, &extra);
        let mut launch = Launch::with_config(&base, &config, 60, &[]);
        let run = launch.run_dir();
        assert!(launch.wait().success(), "{}", launch.log());
        let s = summary(&run);
        assert_eq!(s.tuples_sent, 300);
        assert_eq!(s.tuples_acked, s.tuples_sent);
        assert_eq!(s.learner.tuples_accepted, s.tuples_sent);
        assert_eq!(read_tuple_log(&run.tuple_log()).unwrap().tuples.len(), 300);
        let learner: metastep_common::run::LearnerStats =
            metastep_common::run::read_json(&run.stats_path(Who::Learner)).unwrap();
        if synced {
            assert!(learner.log_syncs > 0, "{learner:?}");
            assert_eq!(learner.acks_before_sync, 0, "{learner:?}");
        } else {
            assert_eq!(learner.log_syncs, 0, "{learner:?}");
            assert!(learner.acks_before_sync > 0, "{learner:?}");
        }
        assert_no_leftovers(&run);
    }
}

#[test]
fn invalid_config_exits_2_naming_the_field() {
    let base = scratch("badconfig");
    let config = write_config(&base, 10, "[meta]\nh_min = 3.0\nh_max = 1.0");
    let out = metastep()
        .args(["run", "--config", config.to_str().unwrap(), "--out"])
        .arg(base.join("runs"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("meta.h_max"), "{err}");
    let out = metastep().args(["run", "--env", "pong"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("pong"));
    assert!(
        !base.join("runs").exists(),
        "nothing is created for an invalid config"
    );
}

#[test]
fn every_file_and_folder_a_run_writes_is_private_to_its_user() {
    // The usual umask would leave files readable by every user; the run must not.
    // SAFETY: umask(2) only sets this process's creation mask (inherited by the launcher).
    let old = unsafe { libc::umask(0o022) };
    let base = scratch("private");
    let config = write_config(&base, 10, "[run]\nrefit_every = 100");
    let mut launch = Launch::with_config(&base, &config, 20, &["--seed", "2"]);
    let run = launch.run_dir();
    let status = launch.wait();
    unsafe { libc::umask(old) };
    assert!(status.success(), "launcher failed: {}", launch.log());
    let mut seen = 0;
    let mut stack = vec![base.join("runs")];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap().flatten() {
            let path = entry.path();
            let meta = entry.metadata().unwrap();
            let mode = std::os::unix::fs::PermissionsExt::mode(&meta.permissions()) & 0o777;
            assert_eq!(mode & 0o077, 0, "{} is {mode:o}", path.display());
            seen += 1;
            if meta.is_dir() {
                stack.push(path);
            }
        }
    }
    // The run folder, its subfolders, config, log, models, scores, stats, logs, report.
    assert!(
        seen >= 15,
        "only {seen} entries under {}",
        run.root().display()
    );
    let root_mode = std::fs::metadata(run.root()).unwrap().permissions();
    assert_eq!(
        std::os::unix::fs::PermissionsExt::mode(&root_mode) & 0o777,
        0o700
    );
}
