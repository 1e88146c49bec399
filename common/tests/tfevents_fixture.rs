//! Our TensorBoard writer against an event file TensorBoard's own writer made
//! (`testdata/tfevents/`, copied from the reference fixtures): given the same scalars, the
//! same bytes.

use metastep_common::run::tfevents::EventWriter;
use serde::Deserialize;
use std::path::PathBuf;

#[derive(Deserialize)]
struct Line {
    wall_time: f64,
    file_version: Option<String>,
    step: Option<i64>,
    tag: Option<String>,
    value: Option<f64>,
}

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("testdata/tfevents")
        .join(name)
}

#[test]
fn our_event_file_is_tensorboards_byte_for_byte() {
    let text = std::fs::read_to_string(fixture("scalars.jsonl")).unwrap();
    let lines: Vec<Line> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines[0].file_version.as_deref(), Some("brain.Event:2"));
    let mut w = EventWriter::new(Vec::new(), lines[0].wall_time).unwrap();
    for l in &lines[1..] {
        let (step, tag, value) = (l.step.unwrap(), l.tag.as_deref().unwrap(), l.value.unwrap());
        w.scalar(l.wall_time, step, tag, value).unwrap();
    }
    let ours = w.into_inner();
    let theirs = std::fs::read(fixture("events.out.tfevents.1797000000.metastep")).unwrap();
    assert_eq!(ours.len(), theirs.len(), "file lengths differ");
    if let Some(at) = ours.iter().zip(&theirs).position(|(a, b)| a != b) {
        panic!("first differing byte at offset {at}");
    }
}
