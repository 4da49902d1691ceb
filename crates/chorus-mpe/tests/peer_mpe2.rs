//! Equivalence with the real `mpe2` 1.1.1 scenarios (issue 2, "Equivalence with the real peers").
//!
//! The fixtures in `tests/fixtures/mpe2_*.json` were dumped by `tools/peers/dump_mpe2.py` from
//! the Python package through its Parallel API, each episode started from an explicit state
//! (positions, velocities, goals written onto the live `world`). Each episode is replayed here
//! from the same state with the same discrete actions. Observations (mpe2's float32), per-agent
//! rewards (float64) and mpe2's `state()` must agree within 1e-5 (absolute, relative above 1);
//! the termination and truncation flags exactly. The float64 positions and velocities after every
//! step are compared as well (1e-9), which pins a mismatch to the physics rather than to the
//! observation layout. Regenerate with the commands in `tools/peers/README.md`; no Python is
//! needed to run this.

use chorus_env::Env;
use chorus_mpe::{SimpleReference, SimpleSpread, SpeakerListener};
use serde_json::Value;
use std::path::PathBuf;

const TOL: f64 = 1e-5;
const STATE_TOL: f64 = 1e-9;

fn close(got: f64, want: f64, tol: f64) -> bool {
    scaled_err(got, want) <= tol
}

/// The error the tolerances bound: absolute up to magnitude 1, relative above.
fn scaled_err(got: f64, want: f64) -> f64 {
    (got - want).abs() / want.abs().max(1.0)
}

/// Largest scaled errors seen over all fixtures: observations, rewards, world bodies.
#[derive(Default)]
struct MaxErr {
    obs: f64,
    reward: f64,
    body: f64,
}

impl MaxErr {
    fn obs(&mut self, env: &dyn Env, got: &[f32], want: &[Vec<f64>]) {
        let stride = env.spec().obs_stride;
        for (i, row) in want.iter().enumerate() {
            for (k, &w) in row.iter().enumerate() {
                self.obs = self.obs.max(scaled_err(got[i * stride + k] as f64, w));
            }
        }
    }

    fn bodies(&mut self, ours: &Value, want: &Value) {
        for kind in ["agents", "landmarks"] {
            let (Some(o), Some(w)) = (ours[kind].as_array(), want[kind].as_array()) else {
                continue;
            };
            for (ob, wb) in o.iter().zip(w) {
                for f in ["pos", "vel"] {
                    if wb.get(f).is_none() {
                        continue;
                    }
                    for (g, e) in nums(&ob[f]).iter().zip(nums(&wb[f])) {
                        self.body = self.body.max(scaled_err(*g, e));
                    }
                }
            }
        }
    }
}

/// All `mpe2_*.json` fixtures, sorted by name.
fn fixtures() -> Vec<(String, Value)> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut out: Vec<(String, Value)> = std::fs::read_dir(dir)
        .expect("fixture folder")
        .filter_map(|e| {
            let path = e.ok()?.path();
            let name = path.file_name()?.to_str()?.to_string();
            (name.starts_with("mpe2_") && name.ends_with(".json")).then_some((name, path))
        })
        .map(|(name, path)| {
            let text = std::fs::read_to_string(&path).expect("readable fixture");
            (name, serde_json::from_str(&text).expect("valid JSON"))
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Builds our environment for a fixture's `env` and `config` (our config keys).
fn build(fx: &Value) -> Box<dyn Env> {
    let cfg = fx["config"].clone();
    let env: Box<dyn Env> = match fx["env"].as_str().expect("env name") {
        "simple_spread" => {
            Box::new(SimpleSpread::new(serde_json::from_value(cfg).unwrap()).unwrap())
        }
        "simple_reference" => {
            Box::new(SimpleReference::new(serde_json::from_value(cfg).unwrap()).unwrap())
        }
        "simple_speaker_listener" => {
            Box::new(SpeakerListener::new(serde_json::from_value(cfg).unwrap()).unwrap())
        }
        other => panic!("fixture for unknown env {other}"),
    };
    env
}

fn nums(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("list")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn rows(v: &Value) -> Vec<Vec<f64>> {
    v.as_array().expect("rows").iter().map(nums).collect()
}

/// Compares our observation buffer (rows of `obs_dims[i]` values, zero padded to the stride)
/// with the peer's rows; returns the first mismatch.
fn obs_mismatch(env: &dyn Env, got: &[f32], want: &[Vec<f64>]) -> Option<String> {
    let spec = env.spec();
    for (i, row) in want.iter().enumerate() {
        if row.len() != spec.obs_dims[i] {
            return Some(format!(
                "agent {i}: peer obs has {} values, ours {}",
                row.len(),
                spec.obs_dims[i]
            ));
        }
        let ours = &got[i * spec.obs_stride..(i + 1) * spec.obs_stride];
        for (k, &w) in row.iter().enumerate() {
            if !close(ours[k] as f64, w, TOL) {
                return Some(format!("agent {i} obs[{k}]: expected {w}, got {}", ours[k]));
            }
        }
        if let Some(k) = ours[row.len()..].iter().position(|&x| x != 0.0) {
            return Some(format!(
                "agent {i}: padding obs[{}] is not 0",
                row.len() + k
            ));
        }
    }
    None
}

/// mpe2's `state()` is the concatenation of every agent's observation.
fn state_mismatch(env: &dyn Env, obs: &[f32], want: &[Vec<f64>]) -> Option<String> {
    let concat: Vec<f64> = want.iter().flatten().copied().collect();
    if env.spec().state_dim != concat.len() {
        return Some(format!(
            "state_dim {} but mpe2 state() has {} values",
            env.spec().state_dim,
            concat.len()
        ));
    }
    let mut out = vec![0.0f32; concat.len()];
    env.global_state(obs, &mut out);
    concat
        .iter()
        .zip(&out)
        .position(|(&w, &g)| !close(g as f64, w, TOL))
        .map(|k| format!("global_state[{k}]: expected {}, got {}", concat[k], out[k]))
}

/// Compares the bodies of our state JSON with the peer's float64 world after a step.
fn bodies_mismatch(ours: &Value, want: &Value) -> Option<String> {
    for (kind, fields) in [("agents", &["pos", "vel"][..]), ("landmarks", &["pos"][..])] {
        let (o, w) = (ours[kind].as_array()?, want[kind].as_array()?);
        if o.len() != w.len() {
            return Some(format!("{kind}: {} bodies, peer {}", o.len(), w.len()));
        }
        for (i, (ob, wb)) in o.iter().zip(w).enumerate() {
            for f in fields {
                let (g, e) = (nums(&ob[*f]), nums(&wb[*f]));
                if g.iter().zip(&e).any(|(&g, &e)| !close(g, e, STATE_TOL)) {
                    return Some(format!("{kind}[{i}].{f}: expected {e:?}, got {g:?}"));
                }
            }
        }
    }
    None
}

/// Replays one fixture; returns every mismatch found up to the first diverging step.
fn replay(name: &str, fx: &Value, max: &mut MaxErr) -> Vec<String> {
    let mut errors = Vec::new();
    let mut env = build(fx);
    let spec = env.spec().clone();
    let mut obs = vec![0.0f32; spec.obs_len()];
    let mut rewards = vec![0.0f32; spec.n_agents];
    env.reset_to_json(&fx["initial_state"], 3, &mut obs)
        .unwrap_or_else(|e| panic!("{name}: initial state rejected: {e}"));
    let init = rows(&fx["initial_obs"]);
    if let Some(m) = obs_mismatch(env.as_ref(), &obs, &init) {
        errors.push(format!("{name} initial obs: {m}"));
    }
    max.obs(env.as_ref(), &obs, &init);
    if let Some(m) = state_mismatch(env.as_ref(), &obs, &init) {
        errors.push(format!("{name} initial state(): {m}"));
    }
    let steps = fx["steps"].as_array().expect("steps");
    for (t, st) in steps.iter().enumerate() {
        let s = t + 1;
        let actions: Vec<usize> = nums(&st["actions"]).iter().map(|&a| a as usize).collect();
        let out = env
            .try_step(&actions, &mut obs, &mut rewards)
            .unwrap_or_else(|e| panic!("{name} step {s}: {e}"));
        let want_obs = rows(&st["obs"]);
        if let Some(m) = obs_mismatch(env.as_ref(), &obs, &want_obs) {
            errors.push(format!("{name} step {s}: {m}"));
        }
        if let Some(m) = state_mismatch(env.as_ref(), &obs, &want_obs) {
            errors.push(format!("{name} step {s} state(): {m}"));
        }
        max.obs(env.as_ref(), &obs, &want_obs);
        let want_r = nums(&st["rewards"]);
        for (i, &w) in want_r.iter().enumerate() {
            max.reward = max.reward.max(scaled_err(rewards[i] as f64, w));
            if !close(rewards[i] as f64, w, TOL) {
                errors.push(format!(
                    "{name} step {s}: reward[{i}] expected {w}, got {}",
                    rewards[i]
                ));
            }
        }
        let mean = want_r.iter().sum::<f64>() / want_r.len() as f64;
        if !close(out.team_reward as f64, mean, TOL) {
            errors.push(format!(
                "{name} step {s}: team reward expected mean {mean}, got {}",
                out.team_reward
            ));
        }
        let (term, trunc) = (
            st["terminated"].as_bool().expect("terminated"),
            st["truncated"].as_bool().expect("truncated"),
        );
        if out.terminated != term || out.truncated != trunc {
            errors.push(format!(
                "{name} step {s}: flags expected terminated {term} truncated {trunc}, got {} {}",
                out.terminated, out.truncated
            ));
        }
        max.bodies(&env.state_json(), &st["state"]);
        if let Some(m) = bodies_mismatch(&env.state_json(), &st["state"]) {
            errors.push(format!("{name} step {s} world: {m}"));
        }
        if !errors.is_empty() {
            break; // later steps diverge anyway; the first mismatch is the informative one
        }
    }
    errors
}

#[test]
fn mpe2_fixtures_replay_within_1e5() {
    let fxs = fixtures();
    assert!(fxs.len() >= 10, "expected the 10 committed mpe2 fixtures");
    let mut all = Vec::new();
    let mut max = MaxErr::default();
    for (name, fx) in &fxs {
        all.extend(replay(name, fx, &mut max));
    }
    eprintln!(
        "mpe2 fixtures: {} episodes, max scaled error obs {:.3e}, rewards {:.3e}, bodies {:.3e}",
        fxs.len(),
        max.obs,
        max.reward,
        max.body
    );
    assert!(all.is_empty(), "mismatches with mpe2:\n{}", all.join("\n"));
}

/// Our spaces equal mpe2's: observation sizes (from the fixtures), discrete action counts
/// (simple_spread 5 per agent; simple_reference 5 moves × 10 words; speaker 3 words, listener 5 moves) and
/// the 25-step truncation.
#[test]
fn mpe2_spaces_match() {
    for (name, fx) in fixtures() {
        let env = build(&fx);
        let spec = env.spec();
        let want_actions: Vec<usize> = match fx["env"].as_str().unwrap() {
            "simple_spread" => vec![5; fx["initial_state"]["agents"].as_array().unwrap().len()],
            "simple_reference" => vec![50; 2],
            _ => vec![3, 5],
        };
        assert_eq!(spec.n_actions, want_actions, "{name}");
        let dims: Vec<usize> = rows(&fx["initial_obs"]).iter().map(|r| r.len()).collect();
        assert_eq!(spec.obs_dims, dims, "{name}");
        assert_eq!(spec.max_steps, 25, "{name}");
        assert!(fx["steps"].as_array().unwrap().len() == 25, "{name}");
    }
}

/// The fixture set must hold what the README lists, so that a regenerated set that lost an
/// episode kind fails: 10 episodes, simple_spread (with N = 4 and local_ratio 0.3 among them),
/// simple_reference and speaker–listener, every one truncated at step 25 and only there.
#[test]
fn mpe2_fixtures_cover_the_listed_episodes() {
    let fxs = fixtures();
    assert!(
        fxs.len() >= 10,
        "README: 10 mpe2 episodes, found {}",
        fxs.len()
    );
    let mut kinds = std::collections::BTreeMap::<String, usize>::new();
    let mut n4_ratio03 = 0;
    for (name, fx) in &fxs {
        let env = fx["env"].as_str().unwrap();
        *kinds.entry(env.to_string()).or_default() += 1;
        if env == "simple_spread"
            && fx["config"]["n_agents"] == 4
            && fx["config"]["local_ratio"].as_f64() == Some(0.3)
        {
            n4_ratio03 += 1;
        }
        let steps = fx["steps"].as_array().unwrap();
        for (t, st) in steps.iter().enumerate() {
            let last = t + 1 == steps.len();
            assert_eq!(st["truncated"], last, "{name} step {}: truncation", t + 1);
            assert_eq!(
                st["terminated"],
                false,
                "{name} step {}: termination",
                t + 1
            );
        }
    }
    for env in [
        "simple_spread",
        "simple_reference",
        "simple_speaker_listener",
    ] {
        assert!(
            kinds.get(env).copied().unwrap_or(0) >= 1,
            "no {env} fixture: {kinds:?}"
        );
    }
    assert!(
        n4_ratio03 >= 1,
        "no simple_spread fixture with N = 4, local_ratio 0.3"
    );
}

/// Collision distance of two simple_spread agents (radius 0.15 each).
const CONTACT: f64 = 0.3;

/// The simple_spread fixtures must contain real contacts, or agreement would prove little. The
/// contacts are counted from the fixture data (agent positions after each step, strict
/// `dist < 0.3` as mpe2's `is_collision`), and every step's rewards are checked against those
/// counts (`r_i − r_j = local_ratio · (c_j − c_i)`), so the counts are mpe2's own. Required:
/// steps where agents overlap, with differing per-agent collision counts, and the head-on
/// episode: a pair exactly at the collision distance (which mpe2 does not count as a contact)
/// that later collides.
#[test]
fn mpe2_spread_fixtures_have_contacts() {
    let (mut overlapping_steps, mut uneven_steps, mut contact_pairs) = (0, 0, 0);
    let (mut boundary_steps, mut headon_episodes) = (0, 0);
    for (name, fx) in fixtures() {
        if fx["env"] != "simple_spread" {
            continue;
        }
        let ratio = fx["config"]["local_ratio"].as_f64().unwrap();
        let positions = |state: &Value| -> Vec<Vec<f64>> {
            state["agents"]
                .as_array()
                .unwrap()
                .iter()
                .map(|a| nums(&a["pos"]))
                .collect()
        };
        let dist = |p: &[Vec<f64>], i: usize, j: usize| {
            ((p[i][0] - p[j][0]).powi(2) + (p[i][1] - p[j][1]).powi(2)).sqrt()
        };
        // pairs seen exactly at the collision distance, waiting for a later contact
        let mut at_boundary = std::collections::BTreeSet::new();
        let mut headon = false;
        let mut states = vec![(0, &fx["initial_state"], None)];
        for (t, st) in fx["steps"].as_array().unwrap().iter().enumerate() {
            states.push((t + 1, &st["state"], Some(nums(&st["rewards"]))));
        }
        for (s, state, rewards) in states {
            let pos = positions(state);
            let n = pos.len();
            let mut counts = vec![0usize; n];
            let mut boundary = false;
            for i in 0..n {
                for j in i + 1..n {
                    let d = dist(&pos, i, j);
                    if d < CONTACT {
                        counts[i] += 1;
                        counts[j] += 1;
                        contact_pairs += usize::from(rewards.is_some());
                        if at_boundary.contains(&(i, j)) {
                            headon = true;
                        }
                    } else if (d - CONTACT).abs() <= 1e-12 {
                        boundary = true;
                        at_boundary.insert((i, j));
                    }
                }
            }
            let Some(r) = rewards else { continue };
            for i in 1..n {
                let want = ratio * (counts[0] as f64 - counts[i] as f64);
                assert!(
                    (r[i] - r[0] - want).abs() < 1e-9,
                    "{name} step {s}: rewards {r:?} disagree with contact counts {counts:?}"
                );
            }
            if counts.iter().any(|&c| c > 0) {
                overlapping_steps += 1;
            }
            if counts.iter().any(|&c| c != counts[0]) {
                uneven_steps += 1;
            }
            if boundary {
                boundary_steps += 1;
            }
        }
        if headon {
            headon_episodes += 1;
        }
    }
    eprintln!(
        "mpe2 spread fixtures: {overlapping_steps} steps with contacts ({contact_pairs} pair \
         contacts), {uneven_steps} uneven, {boundary_steps} steps at exactly the collision \
         distance, {headon_episodes} head-on episodes"
    );
    assert!(
        overlapping_steps >= 8,
        "overlapping steps {overlapping_steps}"
    );
    assert!(
        uneven_steps >= 3,
        "steps with uneven collision counts {uneven_steps}"
    );
    assert!(
        boundary_steps >= 1,
        "no step with a pair exactly at the collision distance 0.3"
    );
    assert!(
        headon_episodes >= 1,
        "no episode where a pair at exactly 0.3 later collides"
    );
}
