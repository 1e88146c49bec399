//! CartPole against trajectories recorded from gymnasium 1.4.0's `CartPole-v1` dynamics with
//! the seed's context variation. Every state must match bit for bit and every termination
//! exactly. Set `METASTEP_CARTPOLE_FIXTURE` to check another recording of the same format.

use metastep_method::env::{cartpole, CartPole};
use serde::Deserialize;
use std::path::PathBuf;

#[derive(Deserialize)]
struct Record {
    gravity: f64,
    masspole: f64,
    masscart: f64,
    length: f64,
    force_mag: f64,
    tau: f64,
    initial_state: [f64; 4],
    actions: Vec<u8>,
    states: Vec<[f64; 4]>,
    rewards: Vec<f64>,
    terminated_at: Option<usize>,
}

fn fixture_path() -> PathBuf {
    std::env::var_os("METASTEP_CARTPOLE_FIXTURE")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("testdata/cartpole_gymnasium.jsonl")
        })
}

#[test]
fn replays_gymnasium_states_and_terminations() {
    let path = fixture_path();
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut checked_steps = 0;
    let mut records = 0;
    for (line_no, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let r: Record =
            serde_json::from_str(line).unwrap_or_else(|e| panic!("line {}: {e}", line_no + 1));
        let at = format!("{} line {}", path.display(), line_no + 1);
        // The constants that are not part of the context must be ours.
        assert_eq!(r.masscart, cartpole::MASS_CART, "{at}: masscart");
        assert_eq!(r.length, cartpole::HALF_LENGTH, "{at}: length");
        assert_eq!(r.force_mag, cartpole::FORCE_MAG, "{at}: force_mag");
        assert_eq!(r.tau, cartpole::TAU, "{at}: tau");
        assert_eq!(
            r.actions.len(),
            r.states.len(),
            "{at}: one state per action"
        );
        let mut env = CartPole::new();
        env.set_context(&[r.gravity, r.masspole]);
        env.set_state(r.initial_state);
        for (t, (&a, expected)) in r.actions.iter().zip(&r.states).enumerate() {
            let tr = env.push(a == 1);
            let got = env.state();
            for k in 0..4 {
                assert!(
                    got[k] == expected[k],
                    "{at} step {t} component {k}: ours {} gymnasium {}",
                    got[k],
                    expected[k]
                );
            }
            assert_eq!(tr.reward, r.rewards[t], "{at} step {t}: reward");
            assert_eq!(
                tr.done,
                r.terminated_at == Some(t),
                "{at} step {t}: termination"
            );
            checked_steps += 1;
        }
        if let Some(end) = r.terminated_at {
            assert_eq!(
                end + 1,
                r.actions.len(),
                "{at}: the recording stops at termination"
            );
        }
        records += 1;
    }
    assert!(
        records > 0 && checked_steps > 0,
        "the fixture holds no trajectory"
    );
}
