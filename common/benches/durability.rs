//! The learner's tuple log under both durabilities: append a batch of tuples, then flush
//! (`os`) or flush and fsync (`fsync`), as the learner does before it acknowledges the batch.
//! One fsync covers the batch (group commit), so the cost per tuple falls with the batch.
//! See BENCHMARKS.md.

mod support;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use metastep_common::run::TupleLog;
use metastep_common::wire;
use metastep_method::config::Durability;
use support::tuple;

fn durability(c: &mut Criterion) {
    // Beside the project's run folders (the disk a run writes to), not in a tmpfs.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../target")
        .join(format!("bench-durability-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let encoded: Vec<Vec<u8>> = (0..512).map(|s| wire::encode_tuple(&tuple(s))).collect();
    let mut g = c.benchmark_group("tuple_log");
    g.sample_size(20);
    for (name, mode) in [("os", Durability::Os), ("fsync", Durability::Fsync)] {
        let path = dir.join(format!("{name}.log"));
        let mut log = TupleLog::open(&path, mode).unwrap();
        for batch in [1usize, 64, 512] {
            g.throughput(Throughput::Elements(batch as u64));
            g.bench_with_input(BenchmarkId::new(name, batch), &batch, |b, &batch| {
                b.iter(|| {
                    for t in &encoded[..batch] {
                        log.append(t).unwrap();
                    }
                    log.flush().unwrap();
                })
            });
        }
    }
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, durability);
criterion_main!(benches);
