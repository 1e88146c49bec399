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

/// The hparams fixture's input (`hparams.json`, which `make_hparams_fixture.py` turned into
/// TensorBoard's bytes).
#[derive(Deserialize)]
struct HParamsSpec {
    file_version_wall_time: f64,
    start: Start,
    end: End,
}

#[derive(Deserialize)]
struct Start {
    wall_time: f64,
    group_name: String,
    start_time_secs: f64,
    hparams: serde_json::Map<String, serde_json::Value>,
}

#[derive(Deserialize)]
struct End {
    wall_time: f64,
    status: String,
    end_time_secs: f64,
}

#[test]
fn our_hparams_session_is_tensorboards_byte_for_byte() {
    use metastep_common::run::tfevents::{
        session_end_event, session_start_event, HParamValue, SessionStatus,
    };
    let text = std::fs::read_to_string(fixture("hparams.json")).unwrap();
    let spec: HParamsSpec = serde_json::from_str(&text).unwrap();
    let hparams = spec
        .start
        .hparams
        .iter()
        .map(|(k, v)| {
            let v = match v {
                serde_json::Value::Bool(b) => HParamValue::Bool(*b),
                serde_json::Value::Number(n) => HParamValue::Number(n.as_f64().unwrap()),
                serde_json::Value::String(s) => HParamValue::Text(s.clone()),
                other => panic!("{k}: {other} is no hyperparameter value"),
            };
            (k.clone(), v)
        })
        .collect();
    let status = match spec.end.status.as_str() {
        "success" => SessionStatus::Success,
        "failure" => SessionStatus::Failure,
        other => panic!("status {other}"),
    };
    let mut w = EventWriter::new(Vec::new(), spec.file_version_wall_time).unwrap();
    let s = &spec.start;
    w.event(&session_start_event(
        s.wall_time,
        &s.group_name,
        s.start_time_secs,
        &hparams,
    ))
    .unwrap();
    w.event(&session_end_event(
        spec.end.wall_time,
        status,
        spec.end.end_time_secs,
    ))
    .unwrap();
    let ours = w.into_inner();
    let theirs = std::fs::read(fixture("events.out.tfevents.1797000000.metastep.hparams")).unwrap();
    assert_eq!(ours.len(), theirs.len(), "file lengths differ");
    if let Some(at) = ours.iter().zip(&theirs).position(|(a, b)| a != b) {
        panic!("first differing byte at offset {at}");
    }
}
