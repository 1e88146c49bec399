//! Whole jobs of the process system, for the targets only a job shows: the default job's wall
//! time, and the sampling throughput of one and of two samplers on the same cores (the
//! learner refits only at the end, so sampling is all that runs at first). The sampling time
//! of a job is the slowest sampler's `seconds` in its `summary.json`. See BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Runs `metastep run <args> --out <dir>` and returns the run's summary.
fn run_job(args: &[&str], dir: &Path) -> serde_json::Value {
    let _ = std::fs::remove_dir_all(dir);
    let out = Command::new(env!("CARGO_BIN_EXE_metastep"))
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(dir)
        .output()
        .expect("starting metastep");
    assert!(
        out.status.success(),
        "metastep run {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = std::fs::read_dir(dir)
        .expect("the run folder")
        .map(|e| e.expect("a run folder entry").path())
        .find(|p| p.join("summary.json").exists())
        .expect("a run with a summary");
    let text = std::fs::read_to_string(run.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).expect("summary.json is JSON")
}

fn scratch(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("metastep-bench-{name}-{}", std::process::id()))
}

fn jobs(c: &mut Criterion) {
    let mut g = c.benchmark_group("jobs");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(20));
    let dir = scratch("default");
    g.bench_function("default_job_wall", |b| {
        b.iter_custom(|iters| {
            let start = Instant::now();
            for _ in 0..iters {
                run_job(&[], &dir);
            }
            start.elapsed()
        })
    });
    let _ = std::fs::remove_dir_all(&dir);
    // 4000 Nav2D meta-episodes of 10 meta-steps: 40 000 tuples.
    let tuples = 40_000u64;
    g.throughput(Throughput::Elements(tuples));
    for samplers in ["1", "2"] {
        let dir = scratch(&format!("samplers{samplers}"));
        let args = [
            "--samplers",
            samplers,
            "--meta-episodes",
            "4000",
            "--refit-every",
            "100000000",
        ];
        let plural = if samplers == "1" { "" } else { "s" };
        g.bench_function(
            format!("sampling_40k_tuples_{samplers}_sampler{plural}"),
            |b| {
                b.iter_custom(|iters| {
                    (0..iters)
                        .map(|_| {
                            let summary = run_job(&args, &dir);
                            let slowest = summary["samplers"]
                                .as_array()
                                .expect("samplers in the summary")
                                .iter()
                                .map(|s| s["seconds"].as_f64().expect("a sampler's seconds"))
                                .fold(0.0, f64::max);
                            Duration::from_secs_f64(slowest)
                        })
                        .sum()
                })
            },
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
    g.finish();
}

criterion_group!(benches, jobs);
criterion_main!(benches);
