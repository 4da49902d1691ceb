//! Equivalence with the real ma-gym 0.0.14 `PredatorPrey` (issue 2, "Equivalence with the real
//! peers").
//!
//! The fixtures in `tests/fixtures/magym*.json` were dumped by `tools/peers/dump_magym.py` from
//! the Python package, each episode started from an explicit state, with every prey's executed
//! move recorded. Each episode is replayed here through [`Env::step_scripted`] with those moves;
//! observations and rewards must be EXACTLY ma-gym's values (as `f32`), and ma-gym's single done
//! flag must equal `terminated || truncated`, with `terminated` meaning "no prey alive". The
//! state after every step (positions, stale cells of dead preys, alive flags) must match too.
//! Regenerate with the commands in `tools/peers/README.md`; no Python is needed to run this.

use chorus_env::Env;
use chorus_gridworld::{PredatorPrey, PredatorPreyConfig};
use serde_json::Value;
use std::path::PathBuf;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// All `magym*.json` fixtures, sorted by name.
fn fixtures() -> Vec<(String, Value)> {
    let mut out: Vec<(String, Value)> = std::fs::read_dir(fixture_dir())
        .expect("fixture folder")
        .filter_map(|e| {
            let path = e.ok()?.path();
            let name = path.file_name()?.to_str()?.to_string();
            (name.starts_with("magym") && name.ends_with(".json")).then_some((name, path))
        })
        .map(|(name, path)| {
            let text = std::fs::read_to_string(&path).expect("readable fixture");
            (name, serde_json::from_str(&text).expect("valid JSON"))
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

fn f32_rows(v: &Value) -> Vec<Vec<f32>> {
    v.as_array()
        .expect("rows")
        .iter()
        .map(|row| {
            row.as_array()
                .expect("row")
                .iter()
                .map(|x| x.as_f64().expect("number") as f32)
                .collect()
        })
        .collect()
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .expect("list")
        .iter()
        .map(|x| x.as_u64().expect("index") as usize)
        .collect()
}

/// Compares our observation buffer with the peer's rows exactly; returns the first mismatch.
fn obs_mismatch(got: &[f32], stride: usize, want: &[Vec<f32>]) -> Option<String> {
    for (i, row) in want.iter().enumerate() {
        if row.len() != stride {
            return Some(format!(
                "agent {i}: peer obs has {} values, ours {stride}",
                row.len()
            ));
        }
        for (k, &w) in row.iter().enumerate() {
            let g = got[i * stride + k];
            if g.to_bits() != w.to_bits() {
                return Some(format!("agent {i} obs[{k}]: expected {w}, got {g}"));
            }
        }
    }
    None
}

/// Replays one fixture; returns a description of every mismatch (empty when equal).
fn replay(name: &str, fx: &Value) -> (Vec<String>, usize) {
    let mut errors = Vec::new();
    let preset = fx["preset"].as_str().expect("preset");
    let cfg = PredatorPreyConfig::preset(preset).expect("known preset");
    let peer_cfg: PredatorPreyConfig =
        serde_json::from_value(fx["config"].clone()).expect("config in our keys");
    assert_eq!(
        cfg, peer_cfg,
        "{name}: preset {preset} differs from ma-gym's registered constructor arguments"
    );
    let mut env = PredatorPrey::new(cfg).expect("preset builds");
    let spec = env.spec().clone();
    assert_eq!(
        spec.obs_stride, 28,
        "{name}: ma-gym observation is 28 values"
    );
    let mut obs = vec![0.0f32; spec.obs_len()];
    let mut rewards = vec![0.0f32; spec.n_agents];
    env.reset_to_json(&fx["initial_state"], 7, &mut obs)
        .unwrap_or_else(|e| panic!("{name}: initial state rejected: {e}"));
    if let Some(m) = obs_mismatch(&obs, spec.obs_stride, &f32_rows(&fx["initial_obs"])) {
        errors.push(format!("{name} initial obs: {m}"));
    }
    let steps = fx["steps"].as_array().expect("steps");
    for (t, st) in steps.iter().enumerate() {
        let s = t + 1;
        let actions = usizes(&st["actions"]);
        let moves = usizes(&st["prey_moves"]);
        let out = env
            .step_scripted(&actions, &moves, &mut obs, &mut rewards)
            .unwrap_or_else(|e| panic!("{name} step {s}: step_scripted failed: {e}"));
        if let Some(m) = obs_mismatch(&obs, spec.obs_stride, &f32_rows(&st["obs"])) {
            errors.push(format!("{name} step {s}: {m}"));
        }
        for (i, w) in st["rewards"]
            .as_array()
            .expect("rewards")
            .iter()
            .enumerate()
        {
            let w = w.as_f64().expect("reward") as f32;
            if rewards[i].to_bits() != w.to_bits() {
                errors.push(format!(
                    "{name} step {s}: reward[{i}] expected {w}, got {}",
                    rewards[i]
                ));
            }
        }
        let want_team = st["rewards"][0].as_f64().expect("reward") as f32;
        if out.team_reward.to_bits() != want_team.to_bits() {
            errors.push(format!(
                "{name} step {s}: team reward expected {want_team}, got {}",
                out.team_reward
            ));
        }
        let done = st["done"].as_bool().expect("done");
        let alive: Vec<bool> = st["prey_alive"]
            .as_array()
            .expect("prey_alive")
            .iter()
            .map(|b| b.as_bool().expect("bool"))
            .collect();
        let want_terminated = !alive.iter().any(|&a| a);
        if out.done() != done {
            errors.push(format!(
                "{name} step {s}: ma-gym done = {done}, ours terminated {} truncated {}",
                out.terminated, out.truncated
            ));
        }
        if out.terminated != want_terminated {
            errors.push(format!(
                "{name} step {s}: terminated expected {want_terminated} (prey_alive {alive:?}), got {}",
                out.terminated
            ));
        }
        if out.terminated != st["terminated"].as_bool().expect("terminated")
            || out.truncated != st["truncated"].as_bool().expect("truncated")
        {
            errors.push(format!(
                "{name} step {s}: flags expected terminated {} truncated {}, got {} {}",
                st["terminated"], st["truncated"], out.terminated, out.truncated
            ));
        }
        let ours = env.state_json();
        let want = &st["state"];
        for key in ["agents", "preys"] {
            if ours[key] != want[key] {
                errors.push(format!(
                    "{name} step {s}: state {key} expected {}, got {}",
                    want[key], ours[key]
                ));
            }
        }
        if ours["prey_alive"] != st["prey_alive"] {
            errors.push(format!(
                "{name} step {s}: prey_alive expected {}, got {}",
                st["prey_alive"], ours["prey_alive"]
            ));
        }
        if ours["step"].as_u64() != Some(s as u64) {
            errors.push(format!("{name} step {s}: step counter {}", ours["step"]));
        }
        if !errors.is_empty() {
            break; // later steps diverge anyway; the first mismatch is the informative one
        }
        if out.done() {
            assert_eq!(
                t + 1,
                steps.len(),
                "{name}: episode ended before the fixture"
            );
        }
    }
    (errors, steps.len())
}

#[test]
fn magym_fixtures_replay_exactly() {
    let fxs = fixtures();
    assert!(fxs.len() >= 8, "expected the 8 committed ma-gym fixtures");
    let mut all = Vec::new();
    let mut total = 0;
    for (name, fx) in &fxs {
        let (errors, n) = replay(name, fx);
        total += n;
        all.extend(errors);
    }
    assert!(
        all.is_empty(),
        "mismatches with ma-gym:\n{}",
        all.join("\n")
    );
    assert!(total >= 100, "only {total} replayed steps");
}

/// The fixtures must exercise what the issue and the README claim, so that passing means
/// something and a regenerated set that lost those events fails: 8 episodes over both grid
/// presets, 10 captures, more than 50 missed-capture steps (a prey with exactly one adjacent
/// predator, −0.5), a 100-step truncation and blocked moves, all counted from the fixture data.
#[test]
fn magym_fixtures_cover_the_rules() {
    let fxs = fixtures();
    let (mut captures, mut penalties, mut penalty_steps) = (0, 0, 0);
    let (mut truncations, mut terminations, mut steps, mut blocked) = (0, 0, 0, 0);
    let mut presets = std::collections::BTreeSet::new();
    for (name, fx) in &fxs {
        presets.insert(fx["preset"].as_str().unwrap().to_string());
        let n_preys = fx["initial_state"]["preys"].as_array().unwrap().len();
        let mut alive_before = vec![true; n_preys];
        let mut agents_before = fx["initial_state"]["agents"].clone();
        for (t, st) in fx["steps"].as_array().unwrap().iter().enumerate() {
            steps += 1;
            let alive: Vec<bool> = st["prey_alive"]
                .as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_bool().unwrap())
                .collect();
            let caught = alive_before
                .iter()
                .zip(&alive)
                .filter(|(b, a)| **b && !**a)
                .count();
            captures += caught;
            // Team reward = −0.01 + 5·caught − 0.5·(#preys with one adjacent predator).
            let r = st["rewards"][0].as_f64().unwrap();
            let halves_f = (-0.01 + 5.0 * caught as f64 - r) / 0.5;
            let halves = halves_f.round() as i64;
            assert!(
                halves >= 0 && (halves_f - halves as f64).abs() < 1e-6,
                "{name} step {}: reward {r} not explained by {caught} captures",
                t + 1
            );
            penalties += halves;
            if halves > 0 {
                penalty_steps += 1;
            }
            if st["truncated"].as_bool().unwrap() {
                truncations += 1;
                assert_eq!(t + 1, 100, "{name}: truncated before step 100");
            }
            if st["terminated"].as_bool().unwrap() {
                terminations += 1;
            }
            for (i, a) in st["actions"].as_array().unwrap().iter().enumerate() {
                // action 4 is NOOP; any other move that leaves the agent in place was blocked
                if a.as_u64().unwrap() != 4 && st["state"]["agents"][i] == agents_before[i] {
                    blocked += 1;
                }
            }
            alive_before = alive;
            agents_before = st["state"]["agents"].clone();
        }
    }
    eprintln!(
        "ma-gym fixtures: {} episodes, {steps} steps, {captures} captures, {penalty_steps} \
         missed-capture steps ({penalties} events), {truncations} truncations, \
         {terminations} terminations, {blocked} blocked moves",
        fxs.len()
    );
    assert!(
        fxs.len() >= 8,
        "README: 8 ma-gym episodes, found {}",
        fxs.len()
    );
    assert!(presets.contains("magym-5x5") && presets.contains("magym-7x7"));
    assert!(captures >= 10, "README: 10 captures, found {captures}");
    assert!(
        penalty_steps > 50,
        "README: more than 50 missed-capture steps, found {penalty_steps}"
    );
    assert!(
        truncations >= 1,
        "README: a 100-step truncation, found none"
    );
    assert!(terminations >= 1, "no episode ends with every prey caught");
    assert!(blocked >= 5, "README: blocked moves, found {blocked}");
    assert!(steps >= 100, "steps {steps}");
}
