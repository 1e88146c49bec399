//! Tests of the parent module.

use super::*;

#[test]
fn a_frame_carries_its_messages_and_refuses_damage() {
    let a = encode_notice(3, &Notice::Resume { from_seq: 9 });
    let b = vec![7u8; 300];
    let frame = encode_frame([a.as_slice(), b.as_slice()]);
    assert_eq!(
        decode_frame(&frame).unwrap(),
        vec![a.as_slice(), b.as_slice()]
    );
    assert!(decode_frame(&encode_frame([])).unwrap().is_empty());
    // Cut short, one byte too many, a count beyond the bytes, not a frame.
    assert_eq!(
        decode_frame(&frame[..frame.len() - 1]).unwrap_err().kind(),
        "truncated"
    );
    let mut long = frame.clone();
    long.push(0);
    assert_eq!(decode_frame(&long).unwrap_err().kind(), "trailing_bytes");
    let mut forged = frame.clone();
    forged[6..10].copy_from_slice(&u32::MAX.to_le_bytes());
    assert_eq!(decode_frame(&forged).unwrap_err().kind(), "invalid_content");
    assert_eq!(decode_frame(&[b'X'; 32]).unwrap_err().kind(), "bad_magic");
}

#[test]
fn frames_split_by_count_and_by_bytes_and_keep_the_order() {
    let messages: Vec<Vec<u8>> = (0..10u8).map(|i| vec![i; 1000]).collect();
    let by_count = encode_frames(&messages, 4);
    assert_eq!(by_count.len(), 3);
    let back: Vec<Vec<u8>> = by_count
        .iter()
        .flat_map(|f| decode_frame(f).unwrap().into_iter().map(<[u8]>::to_vec))
        .collect();
    assert_eq!(back, messages);
    // Large messages: each frame stays within the limit a reader accepts.
    let large: Vec<Vec<u8>> = (0..100).map(|_| vec![1u8; MAX_TUPLE_BYTES]).collect();
    let frames = encode_frames(&large, usize::MAX);
    assert!(frames.len() > 1);
    assert!(frames
        .iter()
        .all(|f| f.len() <= MAX_FRAME_BYTES && decode_frame(f).is_ok()));
    assert!(encode_frames(&[], 4).is_empty());
}

#[test]
fn a_join_round_trips_and_a_forged_one_is_refused() {
    let m = JoinMessage::Request {
        host: "b".into(),
        samplers: 2,
    };
    assert_eq!(decode_join(&encode_join(&m)).unwrap(), m);
    let zero = JoinMessage::Request {
        host: "b".into(),
        samplers: 0,
    };
    assert_eq!(
        decode_join(&encode_join(&zero)).unwrap_err().kind(),
        "invalid_content"
    );
    let mut junk = b"MSTJ".to_vec();
    junk.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    junk.extend_from_slice(b"junk");
    assert_eq!(decode_join(&junk).unwrap_err().kind(), "undecodable");
}
