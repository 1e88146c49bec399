//! What the benches share.

use metastep_method::tuple::{MetaTuple, Provenance};

/// A Nav2D-sized meta-tuple (14 features) of sampler 0 with sequence number `seq`.
pub fn tuple(seq: u64) -> MetaTuple {
    MetaTuple {
        x: vec![0.25; 14],
        h: 3.0,
        x_next: vec![0.5; 14],
        reward: -0.5,
        j_next: -3.0,
        guarded: false,
        provenance: Provenance {
            sampler_id: 0,
            meta_episode: seq / 10,
            step: (seq % 10) as u32,
            seq,
            model_version: None,
        },
    }
}
