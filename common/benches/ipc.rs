//! IPC throughput between two nodes over iceoryx2 (the samplers → learner path: encode,
//! publish, receive, decode) and a 10 MB model to one and to four subscribers (a notice over
//! shared memory, the bytes from the run folder's file, as the processes do). See
//! BENCHMARKS.md.

mod support;

use criterion::measurement::WallTime;
use criterion::{criterion_group, criterion_main, BenchmarkGroup, Criterion, Throughput};
use metastep_common::ipc::{self, Bus};
use metastep_common::wire::{self, ModelNotice};
use std::time::Duration;
use support::tuple;

fn tuples(c: &mut Criterion) {
    let run_id = format!("bench{:x}", std::process::id());
    let learner = Bus::join(&run_id, "bench-learner").unwrap();
    let _services = learner.create_services().unwrap();
    let rx = learner.tuple_receiver().unwrap();
    let sampler = Bus::join(&run_id, "bench-sampler").unwrap();
    let tx = sampler.tuple_sender(wire::max_tuple_bytes(14)).unwrap();
    // Connect: the first samples of a new publisher are dropped until the subscriber sees it.
    while tx.send(&wire::encode_tuple(&tuple(0))).unwrap() == 0 {
        rx.update_connections();
        std::thread::sleep(Duration::from_millis(1));
    }
    rx.drain(|_, _| {}).unwrap();
    let batch = 2000u64; // below the learner's buffer of 4096
    let mut g = c.benchmark_group("ipc");
    g.throughput(Throughput::Elements(batch));
    g.bench_function("tuples_encode_send_receive_decode", |b| {
        b.iter(|| {
            for s in 0..batch {
                tx.send(&wire::encode_tuple(&tuple(s))).unwrap();
            }
            let mut got = 0u64;
            while got < batch {
                rx.drain(|bytes, _| {
                    wire::decode_tuple(bytes).unwrap();
                    got += 1;
                })
                .unwrap();
            }
        })
    });
    models(&mut g, &run_id, &learner);
    g.finish();
    drop((tx, rx, sampler, _services, learner));
    ipc::remove_run_files(&run_id);
}

/// The learner's model to every subscriber: one (a lone sampler) and four (samplers and the
/// evaluator of a bigger job). The learner has written the file; the notice travels over
/// shared memory and each subscriber reads the file, one after another on this thread, so
/// the time is until the last of them holds the model's bytes.
fn models(g: &mut BenchmarkGroup<'_, WallTime>, run_id: &str, learner: &Bus) {
    let models = learner.model_sender().unwrap();
    let folder = std::env::temp_dir().join(format!("metastep-bench-model-{}", std::process::id()));
    std::fs::create_dir_all(&folder).unwrap();
    let file = folder.join("v1.bin");
    metastep_common::run::write_atomic(&file, &vec![7u8; 10 << 20]).unwrap();
    let notice = wire::encode_message(&ModelNotice {
        version: 1,
        dataset_size: 10_000,
    });
    g.throughput(Throughput::Bytes(10 << 20));
    g.sample_size(20);
    let mut nodes = Vec::new();
    for subscribers in [1usize, 4] {
        let receivers: Vec<_> = (0..subscribers)
            .map(|k| {
                let node = Bus::join(run_id, &format!("bench-models-{subscribers}-{k}")).unwrap();
                let rx = node.model_receiver().unwrap();
                nodes.push(node);
                rx
            })
            .collect();
        let mut connected = vec![false; subscribers];
        while !connected.iter().all(|&c| c) {
            models.send(&notice).unwrap();
            for (rx, c) in receivers.iter().zip(&mut connected) {
                rx.update_connections();
                *c |= rx.drain(|_, _| {}).unwrap() > 0;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        receivers.iter().for_each(|rx| {
            rx.drain(|_, _| {}).unwrap();
        });
        let plural = if subscribers == 1 { "" } else { "s" };
        g.bench_function(
            format!("model_10MB_to_{subscribers}_subscriber{plural}"),
            |b| {
                b.iter(|| {
                    models.send(&notice).unwrap();
                    for rx in &receivers {
                        let mut got = 0;
                        while got == 0 {
                            got = rx
                                .drain(|bytes, _| {
                                    assert!(wire::decode_message::<ModelNotice>(bytes).is_ok());
                                    let model = std::fs::read(&file).unwrap();
                                    assert_eq!(model.len(), 10 << 20);
                                })
                                .unwrap();
                        }
                    }
                })
            },
        );
    }
    let _ = std::fs::remove_dir_all(&folder);
}

criterion_group!(benches, tuples);
criterion_main!(benches);
