//! Round trips and rejection of bad bytes for every format of the `wire` module.

use metastep_common::wire::{self, ModelBlob, SamplerAck};
use metastep_common::WireError;
use metastep_method::config::{FqiConfig, FqiTarget, MetaReward};
use metastep_method::fqi::FqiModel;
use metastep_method::trees::{ExtraTreesParams, MinSamplesSplit};
use metastep_method::tuple::{Dataset, MetaTuple, Provenance};
use proptest::prelude::*;

fn sample_tuple() -> MetaTuple {
    MetaTuple {
        x: vec![0.1, -2.5, 1e-300, 3.0],
        h: 4.25,
        x_next: vec![0.2, -2.0, 0.0, -7.5],
        reward: -0.125,
        j_next: -4.5,
        guarded: true,
        provenance: Provenance {
            sampler_id: 3,
            meta_episode: 17,
            step: 4,
            seq: 1234,
            model_version: Some(9),
        },
    }
}

fn sample_model() -> FqiModel {
    let tuples: Vec<MetaTuple> = (0..40u64)
        .map(|i| {
            let mut t = sample_tuple();
            t.provenance.meta_episode = i / 5;
            t.x[0] = i as f64 / 40.0;
            t.h = (i % 7) as f64;
            t.reward = (i as f64).sin();
            t
        })
        .collect();
    let data = Dataset::from_tuples(&tuples).unwrap();
    let cfg = FqiConfig {
        iterations: 2,
        lambda: 0.75,
        gamma: 0.5,
        reward: MetaReward::Gain,
        target: FqiTarget::Thesis,
        trees: ExtraTreesParams {
            n_trees: 4,
            min_samples_split: MinSamplesSplit::Count(2),
            max_features: None,
        },
    };
    FqiModel::fit(&data, &cfg, (0.0, 8.0), 1).unwrap()
}

#[test]
fn tuple_round_trip() {
    let t = sample_tuple();
    assert_eq!(wire::decode_tuple(&wire::encode_tuple(&t)).unwrap(), t);
}

#[test]
fn model_round_trip_keeps_header_and_predictions() {
    let blob = ModelBlob {
        version: 42,
        dataset_size: 40,
        model: sample_model(),
    };
    let bytes = wire::encode_model(&blob);
    let back = wire::decode_model(&bytes).unwrap();
    assert_eq!(back, blob);
    assert_eq!(
        back.model.greedy(1, &[0.3, -2.5, 0.0, 3.0]),
        blob.model.greedy(1, &[0.3, -2.5, 0.0, 3.0])
    );
}

#[test]
fn tuple_rejections_say_why() {
    let good = wire::encode_tuple(&sample_tuple());
    assert!(matches!(
        wire::decode_tuple(&good[..3]),
        Err(WireError::Truncated { .. })
    ));
    assert!(matches!(
        wire::decode_tuple(&good[..good.len() - 1]),
        Err(WireError::Decode(_))
    ));
    let mut bad = good.clone();
    bad[0] = b'X';
    assert!(matches!(
        wire::decode_tuple(&bad),
        Err(WireError::BadMagic(_))
    ));
    let mut bad = good.clone();
    bad[4] = 99;
    assert!(matches!(
        wire::decode_tuple(&bad),
        Err(WireError::Version { got: 99, .. })
    ));
    let mut long = good.clone();
    long.push(0);
    assert!(matches!(
        wire::decode_tuple(&long),
        Err(WireError::Trailing(1))
    ));
    let huge = vec![0u8; wire::MAX_TUPLE_BYTES + 1];
    assert!(matches!(
        wire::decode_tuple(&huge),
        Err(WireError::Oversized { .. })
    ));
    // Read from the header alone, the size is checked first too.
    assert!(matches!(
        wire::uplink_of(&huge),
        Err(WireError::Oversized { .. })
    ));
    let mut nan = sample_tuple();
    nan.reward = f64::NAN;
    assert!(matches!(
        wire::decode_tuple(&wire::encode_tuple(&nan)),
        Err(WireError::Invalid(_))
    ));
    let mut ragged = sample_tuple();
    ragged.x_next.pop();
    assert!(matches!(
        wire::decode_tuple(&wire::encode_tuple(&ragged)),
        Err(WireError::Invalid(_))
    ));
    // A vector length prefix claiming far more elements than the bytes hold.
    let mut lying = good[..18].to_vec();
    lying.extend_from_slice(&[0xfd, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x0f]);
    assert!(wire::decode_tuple(&lying).is_err());
}

#[test]
fn each_services_messages_round_trip_and_other_services_bytes_are_refused() {
    use metastep_common::wire::{AckTable, Control, ModelNotice, Notice, ScoreReport, Uplink};
    let table = AckTable {
        entries: vec![SamplerAck {
            sampler_id: 3,
            contiguous: 10,
            accepted: 12,
            next_seq: 14,
            next_episode: 2,
            last_step: 4,
        }],
        dataset_size: 40,
        model_version: Some(2),
    };
    let acks = wire::encode_message(&table);
    assert_eq!(wire::decode_message::<AckTable>(&acks).unwrap(), table);
    for c in [
        Control::EvaluatorFinish {
            final_version: Some(4),
        },
        Control::LearnerFinish,
    ] {
        assert_eq!(
            wire::decode_message::<Control>(&wire::encode_message(&c)).unwrap(),
            c
        );
    }
    let score = ScoreReport {
        version: 1,
        dataset_size: 9,
        mean_j: -3.5,
        final_j: -2.0,
    };
    let scores = wire::encode_message(&score);
    assert_eq!(wire::decode_message::<ScoreReport>(&scores).unwrap(), score);
    let notice = ModelNotice {
        version: 7,
        dataset_size: 700,
    };
    let models = wire::encode_message(&notice);
    assert_eq!(
        wire::decode_message::<ModelNotice>(&models).unwrap(),
        notice
    );
    for n in [
        Notice::Resume { from_seq: 77 },
        Notice::RoundDone {
            round: 2,
            next_seq: 1250,
        },
    ] {
        let bytes = wire::encode_notice(5, &n);
        assert_eq!(wire::decode_notice(&bytes).unwrap(), (5, n));
        assert_eq!(
            wire::uplink_of(&bytes).unwrap(),
            Uplink::Notice { sampler_id: 5 }
        );
        assert_eq!(wire::sampler_of(&bytes).unwrap(), 5);
    }
    let nan = ScoreReport {
        mean_j: f64::NAN,
        ..score
    };
    assert!(matches!(
        wire::decode_message::<ScoreReport>(&wire::encode_message(&nan)),
        Err(WireError::Invalid(_))
    ));
    // Bytes of one service read on another are refused by their magic, whatever they are.
    let tuple = wire::encode_tuple(&sample_tuple());
    for other in [&acks, &scores, &tuple] {
        assert!(matches!(
            wire::decode_message::<ModelNotice>(other),
            Err(WireError::BadMagic(_))
        ));
    }
    assert!(matches!(
        wire::decode_message::<AckTable>(&models),
        Err(WireError::BadMagic(_))
    ));
    assert!(matches!(
        wire::uplink_of(&acks),
        Err(WireError::BadMagic(_))
    ));
}

#[test]
fn a_tuples_header_names_its_sampler_and_must_agree_with_its_payload() {
    use metastep_common::wire::Uplink;
    let t = sample_tuple();
    let mut bytes = wire::encode_tuple(&t);
    assert_eq!(
        wire::uplink_of(&bytes).unwrap(),
        Uplink::Tuple {
            sampler_id: 3,
            seq: 1234
        }
    );
    // A header that claims another sampler than the payload is forged.
    bytes[6..10].copy_from_slice(&4u32.to_le_bytes());
    assert_eq!(wire::sampler_of(&bytes).unwrap(), 4);
    assert!(matches!(
        wire::decode_tuple(&bytes),
        Err(WireError::Invalid(_))
    ));
}

#[test]
fn model_rejections_say_why() {
    let good = wire::encode_model(&ModelBlob {
        version: 1,
        dataset_size: 40,
        model: sample_model(),
    });
    let mut flipped = good.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 0x55;
    assert!(matches!(
        wire::decode_model(&flipped),
        Err(WireError::Checksum { .. })
    ));
    assert!(matches!(
        wire::decode_model(&good[..good.len() - 10]),
        Err(WireError::Truncated { .. })
    ));
    let mut oversized = good.clone();
    oversized[22..30].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(matches!(
        wire::decode_model(&oversized),
        Err(WireError::Oversized { .. })
    ));
    // A model's tag of the current format with nothing after it: its header is cut short.
    let mut tag = b"MSTQ".to_vec();
    tag.extend_from_slice(&wire::FORMAT_VERSION.to_le_bytes());
    assert!(matches!(
        wire::decode_model(&tag),
        Err(WireError::Truncated { .. })
    ));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = wire::decode_tuple(&bytes);
        let _ = wire::decode_model(&bytes);
        let _ = wire::decode_message::<metastep_common::wire::AckTable>(&bytes);
        let _ = wire::decode_notice(&bytes);
        let _ = wire::uplink_of(&bytes);
        let _ = wire::model_header(&bytes);
    }

    #[test]
    fn random_bytes_after_a_message_header_never_panic(tail in proptest::collection::vec(any::<u8>(), 0..512)) {
        // Headers of the current format, so that the decoders get past the version check.
        let mut m = b"MSTA".to_vec();
        m.extend_from_slice(&wire::FORMAT_VERSION.to_le_bytes());
        m.extend_from_slice(&tail);
        let _ = wire::decode_message::<metastep_common::wire::AckTable>(&m);
        m[..4].copy_from_slice(b"MSTU");
        let _ = wire::decode_notice(&m);
    }

    #[test]
    fn a_random_tuple_log_is_read_or_refused_never_a_panic(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let path = std::env::temp_dir().join(format!("metastep-fuzz-log-{}", std::process::id()));
        std::fs::write(&path, &bytes).unwrap();
        let _ = metastep_common::run::read_tuple_log(&path);
        let _ = metastep_method::matrix::Matrix::read_csv(&path);
        let _ = metastep_method::tuple::Dataset::read_csv(&path);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn random_bytes_after_a_valid_header_never_panic(tail in proptest::collection::vec(any::<u8>(), 0..512)) {
        let version = wire::FORMAT_VERSION.to_le_bytes();
        let mut t = b"MSTT".to_vec();
        t.extend_from_slice(&version);
        t.extend_from_slice(&tail);
        let _ = wire::decode_tuple(&t);
        let mut m = b"MSTQ".to_vec();
        m.extend_from_slice(&version);
        m.extend_from_slice(&[0u8; 16]);
        m.extend_from_slice(&(tail.len() as u64).to_le_bytes());
        m.extend_from_slice(&crc32fast::hash(&tail).to_le_bytes());
        m.extend_from_slice(&tail);
        let _ = wire::decode_model(&m);
    }

    #[test]
    fn mutated_tuples_frames_and_joins_are_refused_or_read_whole(
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..4),
        cut in any::<usize>(),
    ) {
        // Structure-aware: a valid message of each kind with one to three bytes changed past
        // its magic (lengths, counts, ids, floats), and the same cut short, so the decoders'
        // deep paths are reached rather than their first check.
        let tuple = wire::encode_tuple(&sample_tuple());
        let frame = wire::encode_frame([tuple.as_slice(), tuple.as_slice()]);
        let join = wire::encode_join(&wire::JoinMessage::Request { host: "far".into(), samplers: 2 });
        for good in [&tuple, &frame, &join] {
            let mut m = good.clone();
            for &(at, byte) in &edits {
                let i = 4 + at % (m.len() - 4);
                m[i] = byte;
            }
            if let Ok(t) = wire::decode_tuple(&m) {
                // What decodes is a valid tuple that makes the same round trip.
                prop_assert_eq!(wire::decode_tuple(&wire::encode_tuple(&t)).unwrap(), t);
            }
            if let Ok(parts) = wire::decode_frame(&m) {
                for part in parts {
                    let _ = wire::decode_tuple(part);
                    let _ = wire::sampler_of(part);
                }
            }
            let _ = wire::decode_join(&m);
            let short = &m[..cut % m.len()];
            let _ = wire::decode_tuple(short);
            let _ = wire::decode_frame(short);
            let _ = wire::decode_join(short);
        }
    }

    #[test]
    fn corrupted_models_are_rejected_or_safe(pos in 0usize..4096, byte in any::<u8>()) {
        // Flip one payload byte and fix the checksum, as a hostile writer could: the decoder
        // must reject the structure or return a model whose walks are safe.
        let good = wire::encode_model(&ModelBlob { version: 1, dataset_size: 40, model: sample_model() });
        let mut m = good.clone();
        let header = 34;
        let i = header + pos % (m.len() - header);
        m[i] = byte;
        let crc = crc32fast::hash(&m[header..]);
        m[30..34].copy_from_slice(&crc.to_le_bytes());
        if let Ok(blob) = wire::decode_model(&m) {
            let x = [0.3, -2.5, 0.0, 3.0];
            for it in 0..blob.model.iterations().len() {
                let g = blob.model.greedy(it, &x);
                prop_assert!(g.h.is_finite());
            }
        }
    }
}
