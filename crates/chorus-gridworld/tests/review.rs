//! Independent review cases for the grid worlds: the climbing grid game (thesis §4.7.1, §4.7.3,
//! seed-code §1.1), Predator-Prey in the thesis variant (thesis §5.5.1, seed-code §1.5,
//! peer-envs §7) and its oracle language (thesis §5.4.1, seed-code §2.4). Derived by hand from
//! the facts files, using only the public API; the arithmetic is in the comments.

use chorus_env::{Env, EnvError, Oracle};
use chorus_gridworld::{
    ClimbingGrid, ClimbingGridConfig, PredatorPrey, PredatorPreyConfig, PreyOracle,
};
use serde_json::{json, Value};

// ---------------------------------------------------------------------------------------------
// Climbing grid game
// ---------------------------------------------------------------------------------------------

fn climbing(preset: &str) -> (ClimbingGrid, Vec<f32>, Vec<f32>) {
    let env = ClimbingGrid::from_preset(preset).unwrap();
    let obs = vec![0.0; env.spec().obs_len()];
    let rew = vec![0.0; env.spec().n_agents];
    (env, obs, rew)
}

/// The code's reward, recomputed independently: x = 10p/D, x+ = ⌊D/k⌋·10/D, x− = 10 − x+.
fn code_reward(pos: &[usize], d: usize, c_plus: f64) -> f64 {
    let unit = 10.0 / d as f64;
    let ks = [4, 5, 6, 5, 4];
    let mut sp = 0.0;
    let mut sm = 0.0;
    for (i, &p) in pos.iter().enumerate() {
        let x = p as f64 * unit;
        let xp = (d / ks[i]) as f64 * unit;
        sp += (x - xp) * (x - xp);
        sm += (x - (10.0 - xp)) * (x - (10.0 - xp));
    }
    (12.0 - c_plus * sp).max(-0.08 * sm)
}

#[test]
fn climbing_presets_and_spec() {
    for (name, n, c) in [
        ("2a-c30", 2, 30.0),
        ("2a-c40", 2, 40.0),
        ("2a-c50", 2, 50.0),
        ("4a-c0.9", 4, 0.9),
    ] {
        let cfg = ClimbingGridConfig::preset(name).unwrap();
        assert_eq!(cfg.n_agents, n, "{name}");
        assert_eq!(cfg.c_plus, c, "{name}");
        assert_eq!(cfg.c_minus, 0.08, "{name}");
        assert_eq!(cfg.d, 40, "{name}");
        assert_eq!(cfg.r_plus, 12.0);
        assert_eq!(cfg.r_minus, 0.0);
        let (env, _, _) = climbing(name);
        let s = env.spec();
        assert_eq!(s.n_agents, n);
        assert_eq!(s.obs_dims, vec![40; n]);
        assert_eq!(s.n_actions, vec![3; n]);
        assert_eq!(s.max_steps, 40);
        assert_eq!(s.state_dim, 40 * n);
    }
    let (env4, _, _) = climbing("4a-c0.9");
    assert_eq!(env4.spike_cells(), &[10, 8, 6, 8]);
    assert!(ClimbingGridConfig::preset("2a-c60").is_err());
}

#[test]
fn climbing_reward_code_form_hand_computed() {
    // (D = 40, unit 0.25; spike x+ = (2.5, 2.0), plateau x− = (7.5, 8.0).)
    let cases: [(&str, &[usize], f64); 16] = [
        // (12, 8): x = (3, 2): opt = 12 − c+·0.25; sub = −0.08·(20.25 + 36) = −4.5.
        ("2a-c30", &[12, 8], 4.5),
        ("2a-c40", &[12, 8], 2.0),
        ("2a-c50", &[12, 8], -0.5),
        // (9, 9): x = (2.25, 2.25): Σ = 0.0625·2 = 0.125: 12 − 3.75, 12 − 5, 12 − 6.25.
        ("2a-c30", &[9, 9], 8.25),
        ("2a-c40", &[9, 9], 7.0),
        ("2a-c50", &[9, 9], 5.75),
        // Spike and plateau.
        ("2a-c50", &[10, 8], 12.0),
        ("2a-c30", &[30, 32], 0.0),
        // (31, 32): sub = −0.08·0.0625 = −0.005.
        ("2a-c30", &[31, 32], -0.005),
        // (20, 20): x = (5, 5): sub = −0.08·(6.25 + 9) = −1.22; opt = 12 − 30·15.25 = −445.5.
        ("2a-c30", &[20, 20], -1.22),
        // (39, 39): x = 9.75: sub = −0.08·(5.0625 + 3.0625) = −0.65.
        ("2a-c40", &[39, 39], -0.65),
        // (0, 39): x = (0, 9.75): opt = 12 − 30·(6.25 + 60.0625) = −1977.375;
        // sub = −0.08·(56.25 + 3.0625) = −4.745.
        ("2a-c30", &[0, 39], -4.745),
        // Four agents, spike cells (10, 8, 6, 8), plateau (30, 32, 34, 32).
        ("4a-c0.9", &[10, 8, 6, 8], 12.0),
        // (0,0,0,0): opt = 12 − 0.9·(6.25 + 4 + 2.25 + 4) = −2.85; sub = −0.08·256.5 = −20.52.
        ("4a-c0.9", &[0, 0, 0, 0], -2.85),
        // (20,20,20,20): opt = 12 − 0.9·36.5 = −20.85; sub = −0.08·36.5 = −2.92.
        ("4a-c0.9", &[20, 20, 20, 20], -2.92),
        // (14, 8, 6, 8): opt = 12 − 0.9·1 = 11.1.
        ("4a-c0.9", &[14, 8, 6, 8], 11.1),
    ];
    for (preset, pos, want) in cases {
        let (mut env, mut obs, mut rew) = climbing(preset);
        let c_plus = env.config().c_plus;
        assert!(
            (code_reward(pos, 40, c_plus) - want).abs() < 1e-9,
            "my arithmetic for {preset} {pos:?}"
        );
        assert!(
            (env.reward_at(pos) as f64 - want).abs() < 1e-5,
            "{preset} {pos:?}: reward_at {} expected {want}",
            env.reward_at(pos)
        );
        // The same value through a step: reset there and everyone stays.
        env.reset_to_json(&json!({"agents": pos}), 0, &mut obs)
            .unwrap();
        let stay = vec![2usize; pos.len()];
        let out = env.step(&stay, &mut obs, &mut rew);
        assert!(
            (out.team_reward as f64 - want).abs() < 1e-5,
            "{preset} {pos:?} step"
        );
        assert!(rew.iter().all(|&r| r == out.team_reward), "shared reward");
        assert_eq!(env.positions(), pos);
    }
}

#[test]
fn climbing_reward_matches_the_code_formula_everywhere() {
    for preset in ["2a-c30", "2a-c40", "2a-c50"] {
        let (env, _, _) = climbing(preset);
        let c = env.config().c_plus;
        for a in 0..40 {
            for b in 0..40 {
                let want = code_reward(&[a, b], 40, c);
                let got = env.reward_at(&[a, b]) as f64;
                assert!(
                    (got - want).abs() <= 1e-6 * want.abs().max(1.0),
                    "{preset} ({a},{b}): {got} vs {want}"
                );
            }
        }
    }
    // Other D: D = 10, unit 1: spike cells ⌊10/4⌋ = 2, ⌊10/5⌋ = 2; (2,2) = 12, (8,8) = 0.
    let env = ClimbingGrid::new(ClimbingGridConfig {
        d: 10,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(env.spike_cells(), &[2, 2]);
    assert_eq!(env.reward_at(&[2, 2]), 12.0);
    assert_eq!(env.reward_at(&[8, 8]), 0.0);
    // (3, 2): opt = 12 − 30·1 = −18; sub = −0.08·(25 + 36) = −4.88.
    assert!((env.reward_at(&[3, 2]) - (-4.88)).abs() < 1e-5);
}

#[test]
fn climbing_three_actions_with_clamping() {
    let (mut env, mut obs, mut rew) = climbing("4a-c0.9");
    env.reset_to_json(&json!({"agents": [0, 39, 20, 1]}), 0, &mut obs)
        .unwrap();
    // 0 = +1, 1 = −1, 2 = stay. Agent 0 at 0 going −1 stays at 0; agent 1 at 39 going +1 stays.
    env.step(&[1, 0, 2, 1], &mut obs, &mut rew);
    assert_eq!(env.positions(), &[0, 39, 20, 0]);
    env.step(&[0, 1, 0, 1], &mut obs, &mut rew);
    assert_eq!(env.positions(), &[1, 38, 21, 0]);
    env.step(&[2, 2, 1, 0], &mut obs, &mut rew);
    assert_eq!(env.positions(), &[1, 38, 20, 1]);
    // Agents move independently and may share a cell.
    env.reset_to_json(&json!({"agents": [5, 5, 5, 5]}), 0, &mut obs)
        .unwrap();
    env.step(&[2, 2, 2, 2], &mut obs, &mut rew);
    assert_eq!(env.positions(), &[5, 5, 5, 5]);
    // Out-of-range actions through the validated entry point are errors, not panics.
    assert!(matches!(
        env.try_step(&[3, 0, 0, 0], &mut obs, &mut rew),
        Err(EnvError::ActionOutOfRange { .. })
    ));
    assert!(matches!(
        env.try_step(&[0, 0], &mut obs, &mut rew),
        Err(EnvError::WrongActionCount { .. })
    ));
}

#[test]
fn climbing_one_hot_observations_and_global_state() {
    let (mut env, mut obs, mut rew) = climbing("2a-c30");
    env.reset_to_json(&json!({"agents": [7, 33]}), 0, &mut obs)
        .unwrap();
    let check = |obs: &[f32], pos: [usize; 2]| {
        for (i, &p) in pos.iter().enumerate() {
            for k in 0..40 {
                let want = if k == p { 1.0 } else { 0.0 };
                assert_eq!(obs[i * 40 + k], want, "agent {i} cell {k}");
            }
        }
    };
    check(&obs, [7, 33]);
    env.step(&[0, 1], &mut obs, &mut rew);
    check(&obs, [8, 32]);
    let mut g = vec![0.0; env.spec().state_dim];
    env.global_state(&obs, &mut g);
    assert_eq!(g, obs, "global state = joint observation");
}

#[test]
fn climbing_episode_is_exactly_d_steps() {
    let (mut env, mut obs, mut rew) = climbing("2a-c40");
    env.reset(5, &mut obs);
    for t in 1..=40 {
        let out = env.step(&[t % 3, (t + 1) % 3], &mut obs, &mut rew);
        assert!(!out.terminated, "never terminated");
        assert_eq!(out.truncated, t == 40, "step {t}");
    }
    // From a state at step 39 the next step truncates.
    env.reset_to_json(&json!({"agents": [1, 2], "step": 39}), 0, &mut obs)
        .unwrap();
    assert!(env.step(&[2, 2], &mut obs, &mut rew).truncated);
    // D = 6: six steps.
    let mut e6 = ClimbingGrid::new(ClimbingGridConfig {
        d: 6,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(e6.spec().max_steps, 6);
    let mut o6 = vec![0.0; 12];
    e6.reset(1, &mut o6);
    for t in 1..=6 {
        assert_eq!(e6.step(&[0, 0], &mut o6, &mut rew).truncated, t == 6);
    }
    // After 6 pushes right from anywhere every agent sits on the last cell.
    assert_eq!(e6.positions(), &[5, 5]);
}

#[test]
fn climbing_reset_uniform_independent_over_all_cells() {
    let (mut env, mut obs, _) = climbing("4a-c0.9");
    let mut counts = [[0usize; 40]; 4];
    let mut shared = 0;
    let n = 8000;
    for seed in 0..n {
        env.reset(seed, &mut obs);
        let p = env.positions().to_vec();
        for (i, &c) in p.iter().enumerate() {
            assert!(c < 40);
            counts[i][c] += 1;
            assert_eq!(obs[i * 40 + c], 1.0);
        }
        assert_eq!(obs.iter().sum::<f32>(), 4.0);
        if p[0] == p[1] {
            shared += 1;
        }
        assert_eq!(env.step_count(), 0);
    }
    // Each cell 200 ± 80 for every agent, both ends included.
    for (i, c) in counts.iter().enumerate() {
        assert!(
            c.iter().all(|&k| (120..=280).contains(&k)),
            "agent {i}: {c:?}"
        );
    }
    // Agents 0 and 1 share a cell with probability 1/40 (≈ 200 of 8000).
    assert!((120..=280).contains(&shared), "shared {shared}");
}

#[test]
fn climbing_bad_states_are_errors() {
    let (mut env, mut obs, _) = climbing("2a-c30");
    for bad in [
        json!({"agents": [1]}),
        json!({"agents": [1, 2, 3]}),
        json!({"agents": [1, 40]}),
        json!({"agents": [-1, 3]}),
        json!({"agents": [1.5, 3]}),
        json!({"agents": ["a", 3]}),
        json!({"agents": [1, 2], "step": 41}),
        json!({"agents": [1, 2], "preys": []}),
        json!({"positions": [1, 2]}),
        json!([1, 2]),
        json!(null),
    ] {
        assert!(
            matches!(
                env.reset_to_json(&bad, 0, &mut obs),
                Err(EnvError::BadState { .. })
            ),
            "{bad}"
        );
    }
    // A wrong-size observation buffer is an error too.
    let mut short = vec![0.0; 10];
    assert!(env
        .reset_to_json(&json!({"agents": [1, 2]}), 0, &mut short)
        .is_err());
}

// ---------------------------------------------------------------------------------------------
// Predator-Prey
// ---------------------------------------------------------------------------------------------

fn pp(preset: &str) -> (PredatorPrey, Vec<f32>, Vec<f32>) {
    let env = PredatorPrey::from_preset(preset).unwrap();
    let obs = vec![0.0; env.spec().obs_len()];
    let rew = vec![0.0; env.spec().n_agents];
    (env, obs, rew)
}

fn pp_at(preset: &str, state: Value) -> (PredatorPrey, Vec<f32>, Vec<f32>) {
    let (mut env, mut obs, rew) = pp(preset);
    env.reset_to_json(&state, 0, &mut obs).unwrap();
    (env, obs, rew)
}

/// A 25-cell window with the given (window row, window col, value) entries.
fn window(cells: &[(usize, usize, f32)]) -> Vec<f32> {
    let mut w = vec![0.0; 25];
    for &(r, c, v) in cells {
        w[r * 5 + c] = v;
    }
    w
}

#[test]
fn predator_prey_presets_and_spec() {
    for (name, side, n, m, dim) in [
        ("thesis-9x9", 9, 4, 2, 27),
        ("thesis-15x15", 15, 4, 2, 27),
        ("thesis-15x15-2a", 15, 2, 2, 27),
        ("magym-5x5", 5, 2, 1, 28),
        ("magym-7x7", 7, 4, 2, 28),
    ] {
        let cfg = PredatorPreyConfig::preset(name).unwrap();
        assert_eq!(cfg.grid_shape, [side, side], "{name}");
        assert_eq!((cfg.n_agents, cfg.n_preys), (n, m), "{name}");
        let (env, _, _) = pp(name);
        let s = env.spec();
        assert_eq!(s.obs_dims, vec![dim; n], "{name}");
        assert_eq!(s.n_actions, vec![5; n]);
        assert_eq!(s.max_steps, 100);
        assert!(env.oracle().is_some());
        assert_eq!(env.oracle().unwrap().max_len(), 6);
    }
}

#[test]
fn thesis_observation_marks_predators_2_and_preys_1() {
    // 9×9: agents (4,4), (4,5), (2,2), (8,8); preys (3,3), (6,6).
    let st = json!({"agents": [[4, 4], [4, 5], [2, 2], [8, 8]], "preys": [[3, 3], [6, 6]]});
    let (env, obs, _) = pp_at("thesis-9x9", st.clone());
    let row = |i: usize| &obs[i * 27..(i + 1) * 27];
    // Agent 0 at (4,4): window rows/cols 2..6. Agent 1 (4,5) -> w(2,3) = 2; agent 2 (2,2) ->
    // w(0,0) = 2; prey (3,3) -> w(1,1) = 1; prey (6,6) -> w(4,4) = 1; own cell w(2,2) = 0.
    let mut want = vec![0.5, 0.5];
    want.extend(window(&[
        (2, 3, 2.0),
        (0, 0, 2.0),
        (1, 1, 1.0),
        (4, 4, 1.0),
    ]));
    assert_eq!(row(0), &want[..], "agent 0");
    // Agent 1 at (4,5): rows 2..6, cols 3..7: agent 0 -> w(2,1) = 2, prey (3,3) -> w(1,0),
    // prey (6,6) -> w(4,3).
    let mut want = vec![0.5, 0.625];
    want.extend(window(&[(2, 1, 2.0), (1, 0, 1.0), (4, 3, 1.0)]));
    assert_eq!(row(1), &want[..], "agent 1");
    // Agent 2 at (2,2): rows/cols 0..4: agent 0 -> w(4,4) = 2; prey (3,3) -> w(3,3) = 1.
    let mut want = vec![0.25, 0.25];
    want.extend(window(&[(4, 4, 2.0), (3, 3, 1.0)]));
    assert_eq!(row(2), &want[..], "agent 2");
    // Agent 3 at (8,8): rows/cols 6..10 (off-grid = 0): prey (6,6) -> w(0,0) = 1.
    let mut want = vec![1.0, 1.0];
    want.extend(window(&[(0, 0, 1.0)]));
    assert_eq!(row(3), &want[..], "agent 3");

    // The same state with see_agents off: no 2s.
    let mut env2 = PredatorPrey::new(PredatorPreyConfig {
        see_agents: false,
        ..PredatorPreyConfig::preset("thesis-9x9").unwrap()
    })
    .unwrap();
    let mut obs2 = vec![0.0; 108];
    env2.reset_to_json(&st, 0, &mut obs2).unwrap();
    assert!(obs2.iter().all(|&v| v != 2.0));
    let mut want = vec![0.5, 0.5];
    want.extend(window(&[(1, 1, 1.0), (4, 4, 1.0)]));
    assert_eq!(&obs2[..27], &want[..]);
    assert_eq!(env.prey_alive(), &[true, true]);
}

#[test]
fn magym_observation_has_time_feature_and_no_agents() {
    // 7×7 ma-gym: agents (3,3), (3,4), (0,0), (5,1); preys (1,1), (5,5).
    let st = json!({"agents": [[3, 3], [3, 4], [0, 0], [5, 1]], "preys": [[1, 1], [5, 5]]});
    let (mut env, mut obs, mut rew) = pp_at("magym-7x7", st);
    // Agent 0 (3,3): [0.5, 0.5], window rows/cols 1..5: prey (1,1) w(0,0), prey (5,5) w(4,4);
    // time 0.
    let mut want = vec![0.5, 0.5];
    want.extend(window(&[(0, 0, 1.0), (4, 4, 1.0)]));
    want.push(0.0);
    assert_eq!(&obs[..28], &want[..]);
    // Agent 2 (0,0): [0, 0]; window rows/cols −2..2: prey (1,1) -> w(3,3).
    let mut want = vec![0.0, 0.0];
    want.extend(window(&[(3, 3, 1.0)]));
    want.push(0.0);
    assert_eq!(&obs[56..84], &want[..]);
    // After 3 steps (all NOOP, preys scripted NOOP) the time feature is 0.03.
    for _ in 0..3 {
        env.step_scripted(&[4; 4], &[4, 4], &mut obs, &mut rew)
            .unwrap();
    }
    for i in 0..4 {
        assert!((obs[i * 28 + 27] - 0.03).abs() < 1e-7);
    }
}

#[test]
fn predators_move_sequentially_in_index_order() {
    // 9×9, preys far away in the corner region and scripted to stay.
    let pre = [[7, 0], [7, 2]];
    // Agent 0 at (4,4) moves RIGHT into agent 1's (4,5), which moves RIGHT later: blocked.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[4, 4], [4, 5], [0, 0], [0, 8]], "preys": pre}),
    );
    env.step_scripted(&[3, 3, 4, 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!(env.agent_pos(0), [4, 4]);
    assert_eq!(env.agent_pos(1), [4, 6]);
    // Reversed roles: agent 1 behind agent 0 follows into the vacated cell.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[4, 5], [4, 4], [0, 0], [0, 8]], "preys": pre}),
    );
    env.step_scripted(&[3, 3, 4, 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!(env.agent_pos(0), [4, 6]);
    assert_eq!(env.agent_pos(1), [4, 5]);
    // No swaps: agents 0 (4,4) RIGHT and 1 (4,5) LEFT both stay.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[4, 4], [4, 5], [0, 0], [0, 8]], "preys": pre}),
    );
    env.step_scripted(&[3, 1, 4, 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!((env.agent_pos(0), env.agent_pos(1)), ([4, 4], [4, 5]));
    // Off-grid moves are ignored: (0,0) UP and LEFT, (0,8) UP and RIGHT.
    env.step_scripted(&[4, 4, 2, 3], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    env.step_scripted(&[4, 4, 1, 2], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!((env.agent_pos(2), env.agent_pos(3)), ([0, 0], [0, 8]));
    // Every direction: DOWN row+1, LEFT col−1, UP row−1, RIGHT col+1.
    env.step_scripted(&[0, 4, 0, 1], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!((env.agent_pos(2), env.agent_pos(3)), ([1, 0], [0, 7]));
    env.step_scripted(&[4, 4, 3, 0], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!((env.agent_pos(2), env.agent_pos(3)), ([1, 1], [1, 7]));
    env.step_scripted(&[4, 4, 2, 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!(env.agent_pos(2), [0, 1]);
    // A predator cannot enter a prey's cell: agent at (6,0) DOWN onto prey (7,0) stays. The
    // prey then has exactly one adjacent predator: −0.01 − 0.5.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[6, 0], [4, 4], [0, 4], [2, 8]], "preys": [[7, 0], [0, 0]]}),
    );
    let out = env
        .step_scripted(&[0, 4, 4, 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!(env.agent_pos(0), [6, 0]);
    assert!((out.team_reward - (-0.51)).abs() < 1e-6);
}

#[test]
fn predator_prey_rewards_penalty_capture_termination() {
    // Step cost only.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[0, 0], [0, 2], [0, 4], [0, 6]], "preys": [[5, 5], [7, 1]]}),
    );
    let out = env
        .step_scripted(&[4; 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert!((out.team_reward - (-0.01)).abs() < 1e-7);
    assert!(rew.iter().all(|&r| r == out.team_reward));
    assert!(!out.terminated && !out.truncated);

    // One adjacent predator: −0.5 every step it lasts (prey scripted to stay), prey survives.
    // A diagonal predator does not count.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[4, 3], [3, 3], [0, 8], [8, 8]], "preys": [[4, 4], [7, 0]]}),
    );
    for _ in 0..3 {
        let out = env
            .step_scripted(&[4; 4], &[4, 4], &mut obs, &mut rew)
            .unwrap();
        assert!(
            (out.team_reward - (-0.51)).abs() < 1e-6,
            "{}",
            out.team_reward
        );
        assert_eq!(env.prey_alive(), &[true, true]);
    }

    // Capture: agent 1 moves from (3,3) RIGHT to (3,4), above the prey; with agent 0 at (4,3)
    // that makes two adjacent: +5 − 0.01. The other prey, next to agent 3 only, costs −0.5.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[4, 3], [3, 3], [0, 8], [7, 1]], "preys": [[4, 4], [7, 0]]}),
    );
    let out = env
        .step_scripted(&[4, 3, 4, 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert!((out.team_reward - 4.49).abs() < 1e-6, "{}", out.team_reward);
    assert_eq!(env.prey_alive(), &[false, true]);
    assert!(!out.terminated);
    // The captured prey has vanished from every window: agent 0 at (4,3) saw it at w(2,3).
    assert_eq!(obs[2 + 2 * 5 + 3], 0.0);
    // Last live prey captured (the other already dead): +5 − 0.01 and the episode terminates.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[6, 0], [7, 1], [0, 8], [0, 6]], "preys": [[7, 0], [3, 3]],
               "prey_alive": [true, false], "step": 10}),
    );
    let out = env
        .step_scripted(&[4; 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert!((out.team_reward - 4.99).abs() < 1e-6);
    assert!(out.terminated, "all preys caught");
    assert!(!out.truncated);
    assert_eq!(env.prey_alive(), &[false, false]);

    // Two captures in one step: 10 − 0.01, terminated.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[0, 1], [1, 0], [8, 7], [7, 8]], "preys": [[0, 0], [8, 8]]}),
    );
    let out = env
        .step_scripted(&[4; 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert!((out.team_reward - 9.99).abs() < 1e-6);
    assert!(out.terminated);

    // Truncation at step 100 with preys alive.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[0, 0], [0, 2], [0, 4], [0, 6]], "preys": [[5, 5], [7, 1]], "step": 99}),
    );
    let out = env
        .step_scripted(&[4; 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    assert!(out.truncated && !out.terminated);
    assert_eq!(env.step_count(), 100);
}

#[test]
fn prey_moves_under_the_usual_rule() {
    // Scripted prey moves are executed only into in-grid empty cells.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[0, 0], [0, 2], [8, 0], [4, 6]], "preys": [[4, 4], [0, 8]]}),
    );
    // Prey 0 RIGHT to (4,5) (now next to agent 3 at (4,6): executed anyway); prey 1 UP off-grid.
    env.step_scripted(&[4; 4], &[3, 2], &mut obs, &mut rew)
        .unwrap();
    assert_eq!(env.prey_pos(0), [4, 5]);
    assert_eq!(env.prey_pos(1), [0, 8]);
    // Prey 0 RIGHT into agent 3's cell: blocked. (It has one adjacent predator: −0.51.)
    let out = env
        .step_scripted(&[4; 4], &[3, 1], &mut obs, &mut rew)
        .unwrap();
    assert_eq!(env.prey_pos(0), [4, 5]);
    assert_eq!(env.prey_pos(1), [0, 7]);
    assert!((out.team_reward - (-0.51)).abs() < 1e-6);
    // Preys block each other: prey 1 at (0,7), prey 0 brought next to it.
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[8, 0], [8, 2], [8, 4], [8, 6]], "preys": [[0, 6], [0, 7]]}),
    );
    env.step_scripted(&[4; 4], &[3, 4], &mut obs, &mut rew)
        .unwrap();
    assert_eq!(env.prey_pos(0), [0, 6]);
    // Later preys see the cell a captured prey just left: prey 0 at (4,4) is captured by
    // (4,3) and (3,4); prey 1 at (4,5) (neighbours (3,5), (5,5), (4,4), (4,6): no predator)
    // then moves LEFT into the freed (4,4).
    let (mut env, mut obs, mut rew) = pp_at(
        "thesis-9x9",
        json!({"agents": [[4, 3], [3, 4], [0, 8], [8, 8]], "preys": [[4, 4], [4, 5]]}),
    );
    let out = env
        .step_scripted(&[4; 4], &[4, 1], &mut obs, &mut rew)
        .unwrap();
    assert_eq!(env.prey_alive(), &[false, true]);
    assert_eq!(env.prey_pos(1), [4, 4]);
    // Prey 1 had no adjacent predator before moving ((4,4) was a prey): +5 − 0.01.
    assert!((out.team_reward - 4.99).abs() < 1e-6);
}

#[test]
fn predator_prey_reset_never_uses_last_row_or_column() {
    let (mut env, mut obs, _) = pp("thesis-9x9");
    let mut rows = [0usize; 9];
    let mut cols = [0usize; 9];
    for seed in 0..2000 {
        env.reset(seed, &mut obs);
        let mut cells = Vec::new();
        for i in 0..4 {
            cells.push(env.agent_pos(i));
        }
        for j in 0..2 {
            let p = env.prey_pos(j);
            for i in 0..4 {
                let a = env.agent_pos(i);
                let manhattan = a[0].abs_diff(p[0]) + a[1].abs_diff(p[1]);
                assert!(
                    manhattan != 1,
                    "seed {seed}: prey {j} {p:?} next to agent {a:?}"
                );
            }
            cells.push(p);
        }
        for (k, c) in cells.iter().enumerate() {
            assert!(c[0] < 8 && c[1] < 8, "seed {seed}: {c:?}");
            rows[c[0]] += 1;
            cols[c[1]] += 1;
            for d in &cells[..k] {
                assert_ne!(c, d, "seed {seed}: shared cell");
            }
        }
        assert_eq!(env.prey_alive(), &[true, true]);
        assert_eq!(env.step_count(), 0);
    }
    assert_eq!(rows[8], 0);
    assert_eq!(cols[8], 0);
    assert!(rows[..8].iter().all(|&k| k > 1000), "{rows:?}");
    assert!(cols[..8].iter().all(|&k| k > 1000), "{cols:?}");
}

#[test]
fn predator_prey_bad_states_are_errors() {
    let (mut env, mut obs, _) = pp("thesis-9x9");
    let bads = [
        json!({"agents": [[0, 0], [0, 1], [0, 2]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3], [0, 4]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5]]}),
        json!({"agents": [[9, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 9]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 10]]}),
        json!({"agents": [[-1, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0], [0, 0], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [5, 5]]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [5, 5]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0.5, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]]}),
        json!({"preys": [[5, 5], [6, 6]]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]], "prey_alive": [true]}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]], "step": 101}),
        json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]], "wall": 1}),
        json!("agents"),
        json!(42),
    ];
    for (k, bad) in bads.iter().enumerate() {
        match env.reset_to_json(bad, 0, &mut obs) {
            Err(EnvError::BadState { .. }) => {}
            other => panic!("case {k}: expected BadState, got {other:?} for {bad}"),
        }
    }
    // A dead prey's stale cell may coincide with a live entity.
    let ok = json!({"agents": [[0, 0], [0, 1], [0, 2], [5, 5]], "preys": [[5, 5], [6, 6]],
                    "prey_alive": [false, true]});
    assert!(env.reset_to_json(&ok, 0, &mut obs).is_ok());
    // Bad prey moves and bad actions are errors.
    let mut rew = vec![0.0; 4];
    assert!(env
        .step_scripted(&[4; 4], &[4], &mut obs, &mut rew)
        .is_err());
    assert!(env
        .step_scripted(&[4; 4], &[4, 7], &mut obs, &mut rew)
        .is_err());
    assert!(env
        .step_scripted(&[5, 4, 4, 4], &[4, 4], &mut obs, &mut rew)
        .is_err());
    assert!(env.try_step(&[4; 3], &mut obs, &mut rew).is_err());
}

// ---------------------------------------------------------------------------------------------
// Oracle (seed-code §2.4)
// ---------------------------------------------------------------------------------------------

/// A thesis-variant observation on an `n×n` grid: agent at `agent`, preys at absolute cells.
fn thesis_obs(
    n: usize,
    agent: [usize; 2],
    preys: &[[usize; 2]],
    agents: &[[usize; 2]],
) -> Vec<f32> {
    let mut o = vec![0.0f32; 27];
    o[0] = (agent[0] as f64 / (n - 1) as f64) as f32;
    o[1] = (agent[1] as f64 / (n - 1) as f64) as f32;
    let mut put = |cell: [usize; 2], v: f32| {
        let dr = cell[0] as i64 - agent[0] as i64 + 2;
        let dc = cell[1] as i64 - agent[1] as i64 + 2;
        assert!(
            (0..5).contains(&dr) && (0..5).contains(&dc),
            "{cell:?} not in view"
        );
        o[2 + (dr * 5 + dc) as usize] = v;
    };
    for &p in preys {
        put(p, 1.0);
    }
    for &a in agents {
        put(a, 2.0);
    }
    o
}

/// Agent cell, prey cells, expected sentence.
type SentenceCase = ([usize; 2], &'static [[usize; 2]], &'static str);

fn tokens(text: &str) -> Vec<u32> {
    let mut t: Vec<u32> = text
        .split_whitespace()
        .map(|w| match w {
            "Prey" => 2,
            "Center" => 3,
            "North" => 4,
            "South" => 5,
            "East" => 6,
            "West" => 7,
            _ => panic!("bad word {w}"),
        })
        .collect();
    t.push(1);
    t.resize(7, 0);
    t
}

fn check_sentence(o: &PreyOracle, obs: &[f32], text: &str, what: &str) {
    let mut buf = [99u32; 7];
    let n = o.describe(obs, &mut buf);
    assert_eq!(
        buf.to_vec(),
        tokens(text),
        "{what}: tokens (expected \"{text}\")"
    );
    assert_eq!(n, text.split_whitespace().count(), "{what}: length");
    assert_eq!(o.decode(&buf), text, "{what}: decode");
    assert_eq!(o.describe_text(obs), text, "{what}: describe_text");
}

#[test]
fn oracle_vocabulary_and_ids() {
    let o = PreyOracle::new(9, 9, 2);
    assert_eq!(
        o.vocab(),
        &["<SOS>", "<EOS>", "Prey", "Center", "North", "South", "East", "West"]
    );
    assert_eq!(o.max_len(), 6);
    // max_len = 3·max(2, n_preys).
    assert_eq!(PreyOracle::new(9, 9, 1).max_len(), 6);
    assert_eq!(PreyOracle::new(9, 9, 3).max_len(), 9);
}

#[test]
fn oracle_sentences_on_9x9() {
    // (H − 1) = 8: North rows 0..=2 (r/8 <= 0.25), South rows 6..=8 (>= 0.75); same for
    // West/East on columns.
    let o = PreyOracle::new(9, 9, 2);
    let cases: &[SentenceCase] = &[
        ([0, 0], &[[0, 1]], "Prey North West"),
        ([0, 8], &[[2, 6]], "Prey North East"),
        ([8, 8], &[[7, 8]], "Prey South East"),
        ([8, 0], &[[6, 2]], "Prey South West"),
        ([4, 4], &[[2, 4]], "Prey North"),
        ([4, 4], &[[6, 4]], "Prey South"),
        ([4, 4], &[[4, 2]], "Prey West"),
        ([4, 4], &[[4, 6]], "Prey East"),
        ([4, 4], &[[5, 3]], "Prey Center"),
        ([3, 3], &[[5, 5]], "Prey Center"),
        ([2, 5], &[[0, 7]], "Prey North East"),
        // Rows 3 and 5 are not North/South (0.375, 0.625); cols 3 and 5 neither.
        ([4, 4], &[[3, 5]], "Prey Center"),
        ([4, 4], &[[3, 6]], "Prey East"),
        ([4, 4], &[[6, 3]], "Prey South"),
        // Exactly on the thresholds 0.25 and 0.75.
        ([4, 4], &[[2, 2]], "Prey North West"),
        ([4, 4], &[[6, 6]], "Prey South East"),
        // (2,3): row 2 -> North, col 3 -> nothing; Center only when neither applies.
        ([1, 1], &[[2, 3]], "Prey North"),
        // Two preys, row-major order: (2,6) at window index 4 before (6,2) at index 20 — the
        // thesis' own example sentence.
        ([4, 4], &[[6, 2], [2, 6]], "Prey North East Prey South West"),
        ([4, 4], &[[3, 5], [3, 3]], "Prey Center Prey Center"),
        // (6,4) at window index 7 comes before (8,6) at index 19.
        ([7, 4], &[[8, 6], [6, 4]], "Prey South Prey South East"),
        ([4, 4], &[], ""),
    ];
    for &(agent, preys, text) in cases {
        check_sentence(
            &o,
            &thesis_obs(9, agent, preys, &[]),
            text,
            &format!("9x9 agent {agent:?} preys {preys:?}"),
        );
    }
    // Other predators (value 2) are never described.
    check_sentence(
        &o,
        &thesis_obs(9, [4, 4], &[[2, 2]], &[[4, 5], [6, 6], [3, 3]]),
        "Prey North West",
        "with predators in view",
    );
    check_sentence(
        &o,
        &thesis_obs(9, [4, 4], &[], &[[4, 5]]),
        "",
        "only predators",
    );
}

#[test]
fn oracle_sentences_on_15x15() {
    // (H − 1) = 14: North r <= 3.5 -> rows 0..=3; South r >= 10.5 -> rows 11..=14.
    let o = PreyOracle::new(15, 15, 2);
    let cases: &[SentenceCase] = &[
        ([5, 5], &[[3, 7]], "Prey North"),
        ([5, 5], &[[4, 4]], "Prey Center"),
        ([12, 12], &[[11, 10]], "Prey South"),
        ([12, 12], &[[10, 11]], "Prey East"),
        ([1, 13], &[[3, 14]], "Prey North East"),
        ([13, 2], &[[14, 0]], "Prey South West"),
        ([7, 7], &[[9, 9]], "Prey Center"),
        ([2, 2], &[[0, 4]], "Prey North"),
        ([2, 2], &[[4, 0]], "Prey West"),
        ([3, 12], &[[1, 14], [5, 10]], "Prey North East Prey Center"),
        // (10,5) at window index 4 comes before (14,1) at index 20.
        ([12, 3], &[[14, 1], [10, 5]], "Prey Center Prey South West"),
        ([11, 11], &[[9, 9], [13, 13]], "Prey Center Prey South East"),
        ([4, 4], &[[2, 2]], "Prey North West"),
        ([4, 4], &[[6, 6]], "Prey Center"),
        ([10, 10], &[[10, 12], [12, 10]], "Prey East Prey South"),
    ];
    for &(agent, preys, text) in cases {
        check_sentence(
            &o,
            &thesis_obs(15, agent, preys, &[]),
            text,
            &format!("15x15 agent {agent:?} preys {preys:?}"),
        );
    }
}

#[test]
fn oracle_on_environment_observations() {
    // 15×15 preset, explicit state; the env's own oracle describes each agent's row.
    let st = json!({"agents": [[3, 12], [7, 7], [13, 1], [0, 0]], "preys": [[1, 14], [12, 2]]});
    let (env, obs, _) = pp_at("thesis-15x15", st);
    let o = env.oracle().unwrap();
    let expect = [
        "Prey North East", // agent (3,12) sees (1,14)
        "",                // agent (7,7) sees nothing
        "Prey South West", // agent (13,1) sees (12,2)
        "",                // agent (0,0): window rows/cols 0..2
    ];
    for (i, text) in expect.iter().enumerate() {
        let mut buf = [0u32; 7];
        o.describe(&obs[i * 27..(i + 1) * 27], &mut buf);
        assert_eq!(buf.to_vec(), tokens(text), "agent {i}");
        assert_eq!(o.decode(&buf), *text);
    }
    // ma-gym observation (dim 28, time feature last) on 7×7: agent (3,3) sees (1,1) and (5,5).
    // H−1 = 6: North rows <= 1.5, South >= 4.5.
    let st = json!({"agents": [[3, 3], [3, 4], [0, 0], [5, 1]], "preys": [[1, 1], [5, 5]]});
    let (mut env, mut obs, mut rew) = pp_at("magym-7x7", st);
    env.step_scripted(&[4; 4], &[4, 4], &mut obs, &mut rew)
        .unwrap();
    let o = env.oracle().unwrap();
    let mut buf = [0u32; 7];
    o.describe(&obs[..28], &mut buf);
    assert_eq!(o.decode(&buf), "Prey North West Prey South East");
    assert_eq!(buf, [2, 4, 7, 2, 5, 6, 1]);
}

#[test]
fn prey_random_moves_follow_the_probabilities_and_flee_rule() {
    // Free prey at (4,4) on 9×9, predators in three corners and (8,2): every candidate is free,
    // so the first draw is taken: DOWN, LEFT, UP, RIGHT 0.175 each, NOOP 0.3.
    let st = json!({"agents": [[0, 0], [0, 8], [8, 0], [8, 2]], "preys": [[4, 4], [8, 8]]});
    let (mut env, mut obs, mut rew) = pp("thesis-9x9");
    let n = 4000;
    let mut counts = [0usize; 5];
    for seed in 0..n {
        env.reset_to_json(&st, seed, &mut obs).unwrap();
        env.step(&[4; 4], &mut obs, &mut rew);
        let m = env.last_prey_moves()[0];
        counts[m] += 1;
        let want = match m {
            0 => [5, 4],
            1 => [4, 3],
            2 => [3, 4],
            3 => [4, 5],
            _ => [4, 4],
        };
        assert_eq!(env.prey_pos(0), want, "seed {seed} move {m}");
    }
    for (m, &k) in counts.iter().enumerate() {
        let p = if m == 4 { 0.3 } else { 0.175 };
        let expected = p * n as f64;
        assert!(
            (k as f64 - expected).abs() < 120.0,
            "move {m}: {k} vs {expected}"
        );
    }

    // One predator at (4,3), left of the prey: the NOOP candidate (its own cell) has an
    // adjacent predator and is rejected; LEFT's candidate (4,3) has none (the predator is not
    // its own neighbour), is accepted, but is blocked. So the prey ends on (5,4), (3,4), (4,5)
    // or stays, and NOOP is chosen only after 5 rejections (0.3^5 = 0.24%).
    let st = json!({"agents": [[4, 3], [0, 8], [8, 0], [0, 0]], "preys": [[4, 4], [8, 8]]});
    let mut counts = [0usize; 5];
    for seed in 0..n {
        env.reset_to_json(&st, seed, &mut obs).unwrap();
        let out = env.step(&[4; 4], &mut obs, &mut rew);
        assert!((out.team_reward - (-0.51)).abs() < 1e-6, "k = 1 penalty");
        let m = env.last_prey_moves()[0];
        counts[m] += 1;
        let want = match m {
            0 => [5, 4],
            2 => [3, 4],
            3 => [4, 5],
            _ => [4, 4],
        };
        assert_eq!(env.prey_pos(0), want, "seed {seed} move {m}");
    }
    assert!(counts[4] < 40, "NOOP chosen {} times", counts[4]);
    for m in 0..4 {
        assert!(
            (counts[m] as f64 - 0.25 * n as f64).abs() < 150.0,
            "{counts:?}"
        );
    }
}

#[test]
fn predator_prey_state_round_trip_and_scripted_replay() {
    // Play a random episode, record the preys' moves, then replay it from the initial state with
    // the recorded moves: observations, rewards and flags agree at every step.
    let (mut env, mut obs, mut rew) = pp("thesis-15x15");
    env.reset(21, &mut obs);
    let start = env.state_json();
    let mut log = Vec::new();
    for t in 0..100usize {
        let a = [t % 5, (t * 3 + 1) % 5, (t * 7 + 2) % 5, (t / 3) % 5];
        let out = env.step(&a, &mut obs, &mut rew);
        log.push((a, env.last_prey_moves().to_vec(), obs.clone(), out));
        if out.done() {
            break;
        }
    }
    let (mut env2, mut obs2, mut rew2) = pp("thesis-15x15");
    env2.reset_to_json(&start, 999, &mut obs2).unwrap();
    for (t, (a, moves, o, out)) in log.iter().enumerate() {
        let out2 = env2.step_scripted(a, moves, &mut obs2, &mut rew2).unwrap();
        assert_eq!(&out2, out, "step {t}");
        assert_eq!(&obs2, o, "step {t}");
    }
    assert_eq!(env.state_json(), env2.state_json());

    // magym-5x5 resets: 2 predators and 1 prey in rows/cols 0..=3, prey not next to a predator.
    let (mut env, mut obs, _) = pp("magym-5x5");
    for seed in 0..500 {
        env.reset(seed, &mut obs);
        let p = env.prey_pos(0);
        assert!(p[0] < 4 && p[1] < 4);
        for i in 0..2 {
            let a = env.agent_pos(i);
            assert!(a[0] < 4 && a[1] < 4);
            assert_ne!(a[0].abs_diff(p[0]) + a[1].abs_diff(p[1]), 1);
            assert_ne!(a, p);
        }
        assert_ne!(env.agent_pos(0), env.agent_pos(1));
        assert_eq!(obs[27], 0.0, "time feature at reset");
    }
}
