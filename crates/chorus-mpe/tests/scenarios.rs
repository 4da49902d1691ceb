//! Rule tests of every particle scenario against hand-computed cases (thesis §4.7.2–4.7.3,
//! seed-code §1.3–1.4, peer-envs §6 and `mpe2`'s scenario sources).

use chorus_env::{Env, EnvError, Rgb};
use chorus_mpe::*;
use serde_json::json;

fn buffers(env: &dyn Env) -> (Vec<f32>, Vec<f32>) {
    let s = env.spec();
    (vec![f32::NAN; s.obs_len()], vec![f32::NAN; s.n_agents])
}

fn f(x: f64) -> f32 {
    x as f32
}

// ---------------------------------------------------------------- simple_spread

#[test]
fn spread_obs_layout_element_by_element() {
    let mut env = SimpleSpread::new(SimpleSpreadConfig::default()).unwrap();
    let (mut obs, _) = buffers(&env);
    let state = json!({
        "agents": [
            {"pos": [0.1, 0.2], "vel": [0.3, -0.4]},
            {"pos": [-0.5, 0.5]},
            {"pos": [1.5, -1.0], "vel": [0.0, 0.25]}
        ],
        "landmarks": [{"pos": [0.0, 0.0]}, {"pos": [1.0, 1.0]}, {"pos": [-1.0, -1.0]}]
    });
    env.reset_to_json(&state, 0, &mut obs).unwrap();
    assert_eq!(env.spec().obs_dims, vec![18; 3]);
    let o0: Vec<f32> = vec![
        0.3,
        -0.4,
        0.1,
        0.2,
        f(0.0 - 0.1),
        f(0.0 - 0.2),
        f(1.0 - 0.1),
        f(1.0 - 0.2),
        f(-1.0 - 0.1),
        f(-1.0 - 0.2),
        f(-0.5 - 0.1),
        f(0.5 - 0.2),
        f(1.5 - 0.1),
        f(-1.0 - 0.2),
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    assert_eq!(&obs[..18], &o0[..]);
    // Agent 1 sees agent 0 then agent 2.
    let o1 = &obs[18..36];
    assert_eq!(&o1[..4], &[0.0, 0.0, -0.5, 0.5]);
    assert_eq!(&o1[10..14], &[f(0.1 + 0.5), f(0.2 - 0.5), 2.0, -1.5]);
    // Agent 2 sees agent 0 then agent 1.
    let o2 = &obs[36..54];
    assert_eq!(&o2[..2], &[0.0, 0.25]);
    assert_eq!(
        &o2[10..14],
        &[f(0.1 - 1.5), f(0.2 + 1.0), f(-0.5 - 1.5), f(0.5 + 1.0)]
    );
    // state() is the joint observation.
    let mut gs = vec![0.0; env.spec().state_dim];
    env.global_state(&obs, &mut gs);
    assert_eq!(gs, obs);
}

#[test]
fn spread_reward_local_ratio_and_collisions() {
    let mut env = SimpleSpread::new(SimpleSpreadConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    // Agents 0 and 1 overlap (0.29 < 0.3); agent 2 is alone.
    let state = json!({
        "agents": [{"pos": [0.0, 0.0]}, {"pos": [0.29, 0.0]}, {"pos": [2.0, 2.0]}],
        "landmarks": [{"pos": [0.0, 0.0]}, {"pos": [0.29, 0.4]}, {"pos": [2.0, 1.0]}]
    });
    env.reset_to_json(&state, 0, &mut obs).unwrap();
    // mpe2 moves with the old (zero) velocity first, so positions are unchanged this step.
    let out = env.step(&[0, 0, 0], &mut obs, &mut rew);
    // global = −(0 + 0.4 + 1.0) = −1.4; locals −1, −1, 0; r = 0.5·global + 0.5·local.
    let want = [-1.2f64, -1.2, -0.7];
    for (r, w) in rew.iter().zip(want) {
        assert!((*r as f64 - w).abs() < 1e-6, "{rew:?}");
    }
    assert!((out.team_reward as f64 - (-3.1 / 3.0)).abs() < 1e-6);
    assert!(!out.terminated && !out.truncated);
    // The contact pushed agents 0 and 1 apart (velocity only).
    assert!(env.world().entities[0].vel[0] < 0.0 && env.world().entities[1].vel[0] > 0.0);

    // local_ratio = 1: only the collision term.
    let cfg = SimpleSpreadConfig {
        local_ratio: 1.0,
        ..SimpleSpreadConfig::default()
    };
    let mut env = SimpleSpread::new(cfg).unwrap();
    env.reset_to_json(&state, 0, &mut obs).unwrap();
    env.step(&[0, 0, 0], &mut obs, &mut rew);
    assert_eq!(rew, vec![-1.0, -1.0, 0.0]);
}

#[test]
fn spread_collision_is_strict() {
    let mut env = SimpleSpread::new(SimpleSpreadConfig {
        local_ratio: 1.0,
        ..SimpleSpreadConfig::default()
    })
    .unwrap();
    let (mut obs, mut rew) = buffers(&env);
    // Exactly 0.3 apart: not a collision.
    let state = json!({
        "agents": [{"pos": [0.0, 0.0]}, {"pos": [0.3, 0.0]}, {"pos": [2.0, 2.0]}],
        "landmarks": [{"pos": [0.0, 0.0]}, {"pos": [0.3, 0.0]}, {"pos": [2.0, 2.0]}]
    });
    env.reset_to_json(&state, 0, &mut obs).unwrap();
    env.step(&[0, 0, 0], &mut obs, &mut rew);
    assert_eq!(rew, vec![0.0, 0.0, 0.0]);
}

#[test]
fn spread_truncates_at_25_and_never_terminates() {
    let mut env = SimpleSpread::new(SimpleSpreadConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    env.reset(7, &mut obs);
    for t in 1..=25 {
        let out = env.step(&[1, 2, 3], &mut obs, &mut rew);
        assert!(!out.terminated);
        assert_eq!(out.truncated, t == 25, "step {t}");
    }
    assert_eq!(env.state_json()["step"], 25);
}

#[test]
fn spread_actions_follow_mpe2_integer_convention() {
    let mut env = SimpleSpread::new(SimpleSpreadConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    let state = json!({
        "agents": [{"pos": [-3.0, 0.0]}, {"pos": [0.0, 0.0]}, {"pos": [3.0, 0.0]}],
        "landmarks": [{"pos": [0.0, 0.0]}, {"pos": [0.0, 0.0]}, {"pos": [0.0, 0.0]}]
    });
    env.reset_to_json(&state, 0, &mut obs).unwrap();
    env.step(&[1, 4, 2], &mut obs, &mut rew);
    // 1 = −x, 4 = +y, 2 = +x; |v| = 5·0.1 after one step (obs[0..2] is the own velocity).
    assert_eq!(&obs[0..2], &[-0.5, 0.0]);
    assert_eq!(&obs[18..20], &[0.0, 0.5]);
    assert_eq!(&obs[36..38], &[0.5, 0.0]);
}

// ---------------------------------------------------------------- simple_reference

#[test]
fn reference_discrete_50_obs_and_rewards() {
    let mut env = SimpleReference::new(SimpleReferenceConfig::default()).unwrap();
    assert_eq!(env.spec().n_actions, vec![50, 50]);
    assert_eq!(env.spec().obs_dims, vec![21, 21]);
    let (mut obs, mut rew) = buffers(&env);
    let state = json!({
        "agents": [{"pos": [0.0, 0.0]}, {"pos": [0.5, 0.5]}],
        "landmarks": [{"pos": [1.0, 0.0]}, {"pos": [0.0, 1.0]}, {"pos": [-1.0, -1.0]}],
        "goal_landmarks": [2, 0]
    });
    env.reset_to_json(&state, 0, &mut obs).unwrap();
    assert_eq!(&obs[18..21], &[0.0; 3]); // silence at the start
                                         // Agent 0: move 2 (+x), say 7 → 2 + 5·7; agent 1: move 0, say 3 → 15.
    let out = env.step(&[37, 15], &mut obs, &mut rew);
    let mut o0 = vec![0.5, 0.0, 1.0, 0.0, 0.0, 1.0, -1.0, -1.0, 0.25, 0.25, 0.75];
    o0.extend((0..10).map(|k| if k == 3 { 1.0 } else { 0.0 }));
    assert_eq!(&obs[..21], &o0[..]);
    let mut o1 = vec![0.0, 0.0, 0.5, -0.5, -0.5, 0.5, -1.5, -1.5, 0.75, 0.25, 0.25];
    o1.extend((0..10).map(|k| if k == 7 { 1.0 } else { 0.0 }));
    assert_eq!(&obs[21..], &o1[..]);
    // local_0 = −dist(agent 1, landmark 2) = −√4.5; local_1 = −dist(agent 0, landmark 0) = −1.
    let (l0, l1) = (-(4.5f64).sqrt(), -1.0);
    let g = (l0 + l1) / 2.0;
    assert!(
        (rew[0] as f64 - (0.5 * g + 0.5 * l0)).abs() < 1e-6,
        "{rew:?}"
    );
    assert!(
        (rew[1] as f64 - (0.5 * g + 0.5 * l1)).abs() < 1e-6,
        "{rew:?}"
    );
    assert!((out.team_reward as f64 - g).abs() < 1e-6);
    let st = env.state_json();
    assert_eq!(st["comm"][0][7], 1.0);
    assert_eq!(st["goal_landmarks"], json!([2, 0]));
}

// ---------------------------------------------------------------- speaker-listener

#[test]
fn speaker_listener_layout_padding_and_reward() {
    let mut env = SpeakerListener::new(SpeakerListenerConfig::default()).unwrap();
    let spec = env.spec().clone();
    assert_eq!(spec.obs_dims, vec![3, 11]);
    assert_eq!(spec.n_actions, vec![3, 5]);
    assert_eq!((spec.obs_stride, spec.state_dim), (11, 14));
    let (mut obs, mut rew) = buffers(&env);
    let state = json!({
        "agents": [{"pos": [0.9, 0.9]}, {"pos": [0.0, 0.0], "vel": [0.2, 0.0]}],
        "landmarks": [{"pos": [0.5, 0.0]}, {"pos": [0.0, 0.5]}, {"pos": [-0.5, -0.5]}],
        "goal_landmark": 1
    });
    env.reset_to_json(&state, 0, &mut obs).unwrap();
    let out = env.step(&[2, 4], &mut obs, &mut rew);
    let mut speaker = vec![0.15f32, 0.65, 0.15];
    speaker.extend([0.0; 8]);
    assert_eq!(&obs[..11], &speaker[..]);
    // Listener moved 0.2·0.1 with its old velocity; v = 0.2·0.75 + 0 and 0 + 5·0.1.
    let listener = [
        f(0.2 * 0.75),
        0.5,
        f(0.5 - 0.2 * 0.1),
        0.0,
        f(0.0 - 0.2 * 0.1),
        0.5,
        f(-0.5 - 0.2 * 0.1),
        -0.5,
        0.0,
        0.0,
        1.0,
    ];
    assert_eq!(&obs[11..], &listener);
    let want = -(0.02f64 * 0.02 + 0.25);
    assert!((rew[0] as f64 - want).abs() < 1e-7 && rew[0] == rew[1]);
    assert_eq!(out.team_reward, rew[0]);
    let mut gs = vec![0.0; 14];
    env.global_state(&obs, &mut gs);
    assert_eq!(&gs[..3], &obs[..3]);
    assert_eq!(&gs[3..], &obs[11..]);
    // The speaker never moves.
    assert_eq!(env.world().entities[0].pos, [0.9, 0.9]);
}

// ---------------------------------------------------------------- coordinated placement

const O1: [f64; 2] = [-0.5, -0.5];
const B1: [f64; 2] = [0.0, -0.5];
const Y1: [f64; 2] = [0.5, -0.5];
const Y2: [f64; 2] = [-0.5, 0.5];
const O2: [f64; 2] = [0.0, 0.5];
const B2: [f64; 2] = [0.5, 0.5];
const NOWHERE: [f64; 2] = [0.0, 0.0];
const NOWHERE2: [f64; 2] = [0.9, 0.0];

fn placement_state(a: [f64; 2], b: [f64; 2]) -> serde_json::Value {
    let landmarks: Vec<_> = placement::BUTTONS
        .iter()
        .map(|(p, _)| json!({"pos": p}))
        .collect();
    json!({"agents": [{"pos": a}, {"pos": b}], "landmarks": landmarks})
}

fn placement_reward(a: [f64; 2], b: [f64; 2]) -> (f32, [u8; 3]) {
    let mut env = Placement::new(PlacementConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    env.reset_to_json(&placement_state(a, b), 0, &mut obs)
        .unwrap();
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert_eq!(rew[0], rew[1]);
    assert_eq!(out.team_reward, rew[0]);
    (rew[0], env.pushed())
}

#[test]
fn placement_every_reward_branch() {
    assert_eq!(placement_reward(O1, O2), (10.0, [2, 0, 0]));
    assert_eq!(placement_reward(B1, B2), (2.0, [0, 2, 0]));
    assert_eq!(placement_reward(Y1, Y2), (1.0, [0, 0, 2]));
    assert_eq!(placement_reward(B1, NOWHERE), (0.5, [0, 1, 0]));
    assert_eq!(placement_reward(NOWHERE, Y2), (0.5, [0, 0, 1]));
    // One orange alone gives nothing (the commented-out branch of the authors' code).
    assert_eq!(placement_reward(O1, NOWHERE), (0.0, [1, 0, 0]));
    // Two agents on the same orange button count once.
    assert_eq!(placement_reward(O2, O2), (0.0, [1, 0, 0]));
    assert_eq!(placement_reward(B2, B2), (0.5, [0, 1, 0]));
    // The elif chain: orange + blue → the one-blue branch.
    assert_eq!(placement_reward(O1, B2), (0.5, [1, 1, 0]));
    assert_eq!(placement_reward(Y1, O2), (0.5, [1, 0, 1]));
    assert_eq!(placement_reward(NOWHERE, NOWHERE2), (0.0, [0, 0, 0]));
}

#[test]
fn placement_button_radius_is_strict() {
    // 0.1 from the blue button at (0, −0.5): not pushed; 0.0999: pushed.
    assert_eq!(placement_reward([0.1, -0.5], NOWHERE2).1, [0, 0, 0]);
    assert_eq!(placement_reward([0.0999, -0.5], NOWHERE2).1, [0, 1, 0]);
}

#[test]
fn placement_obs_layout_visible_and_invisible() {
    let mut env = Placement::new(PlacementConfig::default()).unwrap();
    assert_eq!(env.spec().obs_dims, vec![45, 45]);
    let (mut obs, _) = buffers(&env);
    let mut st = placement_state(O1, B1);
    st["agents"][0]["vel"] = json!([0.1, 0.2]);
    st["agents"][1]["vel"] = json!([0.3, 0.4]);
    env.reset_to_json(&st, 0, &mut obs).unwrap();
    let o = &obs[..45];
    assert_eq!(&o[..4], &[-0.5, -0.5, 0.1, 0.2]);
    assert_eq!(&o[4..9], &[1.0, f(0.5 / 0.6), 0.0, 0.3, 0.4]); // agent 1 at 0.5: visible
    let orange = [0.835f32, 0.369, 0.0];
    let blue = [0.337f32, 0.706, 0.91];
    assert_eq!(&o[9..15], &[1.0, 0.0, 0.0, orange[0], orange[1], orange[2]]);
    assert_eq!(
        &o[15..21],
        &[1.0, f(0.5 / 0.6), 0.0, blue[0], blue[1], blue[2]]
    );
    for b in 2..6 {
        // yellow (0.5,−0.5) at 1.0, yellow (−0.5,0.5) at 1.0, orange (0,0.5), blue (0.5,0.5)
        assert_eq!(
            &o[9 + 6 * b..15 + 6 * b],
            &[0.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            "{b}"
        );
    }
    // Agent 1 at (0, −0.5): agent 0 at −0.5 in x.
    let o1 = &obs[45..];
    assert_eq!(&o1[4..9], &[1.0, f(-0.5 / 0.6), 0.0, 0.1, 0.2]);
    // Out of range: agents 0.61 apart.
    env.reset_to_json(&placement_state([0.0, 0.0], [0.61, 0.0]), 0, &mut obs)
        .unwrap();
    assert_eq!(&obs[4..9], &[0.0, 1.0, 1.0, 0.0, 0.0]);
    env.reset_to_json(&placement_state([0.0, 0.0], [0.59, 0.0]), 0, &mut obs)
        .unwrap();
    assert_eq!(obs[4], 1.0);
}

#[test]
fn placement_reset_distribution_and_truncation() {
    let mut env = Placement::new(PlacementConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    for seed in 0..200 {
        env.reset(seed, &mut obs);
        let w = env.world();
        let (a, b) = (&w.entities[0], &w.entities[1]);
        assert!(a.pos[0] >= -1.0 + 0.045 && a.pos[0] < -0.045 && a.pos[1] == 0.0);
        assert!(b.pos[0] >= 0.045 && b.pos[0] < 1.0 - 0.045 && b.pos[1] == 0.0);
        assert_eq!((a.vel, b.vel), ([0.0; 2], [0.0; 2]));
    }
    env.reset(3, &mut obs);
    for t in 1..=100 {
        let out = env.step(&[t % 5, (t / 5) % 5], &mut obs, &mut rew);
        assert!(!out.terminated);
        assert_eq!(out.truncated, t == 100);
    }
}

#[test]
fn placement_agents_reach_walls_and_stop() {
    let mut env = Placement::new(PlacementConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    env.reset(1, &mut obs);
    for _ in 0..40 {
        env.step(&[2, 1], &mut obs, &mut rew); // agent 0 to −x, agent 1 to +x
    }
    let w = env.world();
    assert_eq!(w.entities[0].pos[0], -1.0 + 0.045);
    assert_eq!(w.entities[1].pos[0], 1.0 - 0.045);
    // One-hot convention: 3 = +y.
    for _ in 0..40 {
        env.step(&[3, 4], &mut obs, &mut rew);
    }
    let w = env.world();
    assert_eq!(w.entities[0].pos[1], 1.0 - 0.045);
    assert_eq!(w.entities[1].pos[1], -1.0 + 0.045);
}

#[test]
fn placement_render_uses_thesis_colours() {
    let mut env = Placement::new(PlacementConfig::default()).unwrap();
    let (mut obs, _) = buffers(&env);
    env.reset_to_json(&placement_state(NOWHERE, NOWHERE2), 0, &mut obs)
        .unwrap();
    let fr = env.render();
    assert_eq!((fr.width, fr.height), (400, 400));
    let px = |p: [f64; 2]| {
        let v = chorus_env::render::WorldView {
            extent: 1.05,
            size: 400,
        };
        let (x, y) = v.to_px(p[0] as f32, p[1] as f32);
        fr.pixel(x as u32, y as u32).unwrap()
    };
    assert_eq!(px(O1), Rgb(213, 94, 0));
    assert_eq!(px(B2), Rgb::from_f32(0.337, 0.706, 0.91));
    assert_eq!(px(Y1), Rgb::from_f32(0.925, 0.878, 0.196));
    assert_eq!(px([0.0, 0.0]), Rgb::from_f32(0.55, 0.55, 0.55));
    assert_eq!(px([0.0, -0.25]), Rgb::WHITE);
}

// ---------------------------------------------------------------- box pushing

fn push_state(
    agents: &[[f64; 2]],
    object: [f64; 2],
    ovel: [f64; 2],
    corner: [f64; 2],
) -> serde_json::Value {
    let agents: Vec<_> = agents.iter().map(|p| json!({"pos": p})).collect();
    json!({
        "agents": agents,
        "objects": [{"pos": object, "vel": ovel}],
        "landmarks": [{"pos": corner}]
    })
}

#[test]
fn push_collision_penalty_per_contact() {
    let mut env = BoxPushing::new(BoxPushingConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    // Coincident agents: Δ/(dist + 1e-6) = 0, so they stay together and touch.
    let st = push_state(&[[0.0, 0.0], [0.0, 0.0]], [-0.5, 0.5], [0.0; 2], [1.0, 1.0]);
    env.reset_to_json(&st, 0, &mut obs).unwrap();
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert_eq!(rew, vec![-3.0, -3.0]);
    assert_eq!(out.team_reward, -3.0);
    assert!(!out.terminated && !out.truncated);
    // Three agents, two touching: −1 − 2 for those two, −1 for the third; team = mean.
    let cfg = BoxPushingConfig {
        n_agents: 3,
        ..BoxPushingConfig::default()
    };
    let mut env = BoxPushing::new(cfg).unwrap();
    assert_eq!(env.spec().obs_dims, vec![21; 3]);
    let (mut obs, mut rew) = buffers(&env);
    let st = push_state(
        &[[0.0, 0.0], [0.0, 0.0], [-0.8, -0.8]],
        [-0.5, 0.5],
        [0.0; 2],
        [1.0, 1.0],
    );
    env.reset_to_json(&st, 0, &mut obs).unwrap();
    let out = env.step(&[0, 0, 0], &mut obs, &mut rew);
    assert_eq!(rew, vec![-3.0, -3.0, -1.0]);
    assert!((out.team_reward - (-7.0 / 3.0)).abs() < 1e-6);
}

#[test]
fn push_contact_boundary_is_inclusive() {
    let mut env = BoxPushing::new(BoxPushingConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    // Exactly r_i + r_j = 0.08 apart counts as a contact (≤); 0.0801 does not.
    for (x, want) in [(0.08, -3.0), (0.0801, -1.0)] {
        let st = push_state(&[[0.0, 0.0], [x, 0.0]], [-0.5, 0.5], [0.0; 2], [1.0, 1.0]);
        env.reset_to_json(&st, 0, &mut obs).unwrap();
        let (team, done) = env.current_rewards(&mut rew);
        assert_eq!(
            (rew.clone(), team, done),
            (vec![want, want], want, false),
            "{x}"
        );
    }
}

#[test]
fn push_success_terminates_with_bonus() {
    let mut env = BoxPushing::new(BoxPushingConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    let far = [[-0.8, -0.8], [-0.8, 0.8]];
    // At rest 0.509 from the corner: not yet.
    env.reset_to_json(
        &push_state(&far, [0.64, 0.64], [0.0; 2], [1.0, 1.0]),
        0,
        &mut obs,
    )
    .unwrap();
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert_eq!(rew, vec![-1.0, -1.0]);
    assert!(!out.terminated);
    // Moving (1, 1): v → 0.2, p → 0.66, dist 0.481 ≤ 0.5.
    env.reset_to_json(
        &push_state(&far, [0.64, 0.64], [1.0, 1.0], [1.0, 1.0]),
        0,
        &mut obs,
    )
    .unwrap();
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert_eq!(rew, vec![99.0, 99.0]);
    assert_eq!(out.team_reward, 99.0);
    assert!(out.terminated && !out.truncated);
    assert!((env.world().entities[2].pos[0] - 0.66).abs() < 1e-12);
}

#[test]
fn push_obs_layout_and_landmark_corner_id() {
    let mut env = BoxPushing::new(BoxPushingConfig::default()).unwrap();
    assert_eq!(env.spec().obs_dims, vec![16, 16]);
    let (mut obs, _) = buffers(&env);
    let mut st = push_state(
        &[[0.5, 0.5], [0.5, 0.0]],
        [0.5, 0.9],
        [0.05, -0.05],
        [1.0, 1.0],
    );
    st["agents"][0]["vel"] = json!([0.1, 0.2]);
    st["agents"][1]["vel"] = json!([0.3, 0.4]);
    env.reset_to_json(&st, 0, &mut obs).unwrap();
    assert_eq!(env.corner(), 2);
    let o0: Vec<f32> = vec![
        0.5,
        0.5,
        0.1,
        0.2,
        1.0,
        0.0,
        f(-0.5 / 0.6),
        0.3,
        0.4,
        1.0,
        0.0,
        f((0.9 - 0.5) / 0.6),
        0.05,
        -0.05,
        1.0,
        3.0,
    ];
    assert_eq!(&obs[..16], &o0[..]);
    // Agent 1: object 0.9 away (hidden), corner √1.25 = 1.118 > 1.1 away (hidden).
    assert_eq!(&obs[16 + 9..32], &[0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(&obs[16 + 4..16 + 9], &[1.0, 0.0, f(0.5 / 0.6), 0.1, 0.2]);
}

#[test]
fn push_reset_rules_and_truncation() {
    let mut env = BoxPushing::new(BoxPushingConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    let mut corners = [0; 4];
    for seed in 0..300 {
        env.reset(seed, &mut obs);
        let w = env.world();
        for a in &w.entities[..2] {
            assert!(a
                .pos
                .iter()
                .all(|&x| (-1.0 + 0.04..1.0 - 0.04).contains(&x)));
        }
        let o = w.entities[2].pos;
        assert!(o.iter().all(|&x| (-1.0 + 0.15..1.0 - 0.15).contains(&x)));
        let c = box_pushing::CORNERS[env.corner()];
        assert_eq!(w.entities[3].pos, c);
        let d = ((o[0] - c[0]).powi(2) + (o[1] - c[1]).powi(2)).sqrt();
        assert!(d > 1.0 && d < 2.0, "{d}");
        corners[env.corner()] += 1;
    }
    assert!(corners.iter().all(|&c| c > 40), "{corners:?}");
    // Truncation at 100 when not solved.
    let st = push_state(
        &[[-0.8, -0.8], [-0.8, -0.6]],
        [0.0, 0.0],
        [0.0; 2],
        [1.0, -1.0],
    );
    let mut st = st;
    st["step"] = json!(98);
    env.reset_to_json(&st, 0, &mut obs).unwrap();
    assert!(!env.step(&[0, 0], &mut obs, &mut rew).truncated);
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert!(out.truncated && !out.terminated);
}

#[test]
fn push_agents_push_the_object() {
    // Agent 0 just left of the object, pushing +x: the object gains +x velocity.
    let mut env = BoxPushing::new(BoxPushingConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    env.reset_to_json(
        &push_state(
            &[[-0.2, 0.0], [-0.8, 0.8]],
            [0.0, 0.0],
            [0.0; 2],
            [1.0, 1.0],
        ),
        0,
        &mut obs,
    )
    .unwrap();
    for _ in 0..5 {
        env.step(&[1, 0], &mut obs, &mut rew);
    }
    let o = &env.world().entities[2];
    assert!(o.vel[0] > 0.0 && o.pos[0] > 0.0, "{o:?}");
}

#[test]
fn push_render_draws_object_and_goal() {
    let mut env = BoxPushing::new(BoxPushingConfig::default()).unwrap();
    let (mut obs, _) = buffers(&env);
    env.reset_to_json(
        &push_state(
            &[[-0.8, -0.8], [-0.8, 0.8]],
            [0.0, 0.0],
            [0.0; 2],
            [1.0, -1.0],
        ),
        0,
        &mut obs,
    )
    .unwrap();
    let fr = env.render();
    let v = chorus_env::render::WorldView {
        extent: 1.05,
        size: 400,
    };
    let at = |x: f32, y: f32| {
        let (px, py) = v.to_px(x, y);
        fr.pixel(px as u32, py as u32).unwrap()
    };
    assert_eq!(at(0.0, 0.0), Rgb::from_f32(0.3, 0.75, 0.3));
    let goal = at(0.8, -0.8);
    assert!(goal != Rgb::WHITE && goal.1 > goal.0, "{goal:?}");
    assert_eq!(at(0.5, 0.5), Rgb::WHITE);
}

// ---------------------------------------------------------------- errors

fn bad_state(env: &mut dyn Env, state: serde_json::Value, needle: &str) {
    let mut obs = vec![0.0; env.spec().obs_len()];
    match env.reset_to_json(&state, 0, &mut obs) {
        Err(EnvError::BadState { reason, .. }) => {
            assert!(reason.contains(needle), "'{reason}' lacks '{needle}'")
        }
        other => panic!("expected BadState for {state}, got {other:?}"),
    }
}

#[test]
fn bad_states_are_errors_naming_the_problem() {
    let mut spread = SimpleSpread::new(SimpleSpreadConfig::default()).unwrap();
    let lms = json!([{"pos": [0, 0]}, {"pos": [0, 0]}, {"pos": [0, 0]}]);
    bad_state(
        &mut spread,
        json!({"agents": [{"pos": [0, 0]}], "landmarks": lms}),
        "expected 3 agents",
    );
    bad_state(&mut spread, json!({"agents": []}), "landmarks");
    bad_state(
        &mut spread,
        json!({"agents": [{"pos": [0, 0]}, {"pos": [0, 0]}, {"pos": [f64::NAN, 0]}], "landmarks": lms}),
        "null",
    );
    bad_state(
        &mut spread,
        json!({"agents": [{"pos": [0, 0]}, {"pos": [0, 0]}, {"pos": [0, 0]}], "landmarks": lms, "objects": []}),
        "objects",
    );
    bad_state(
        &mut spread,
        json!({"agents": [{"pos": [0, 0]}, {"pos": [0, 0]}, {"pos": [0, 0]}], "landmarks": lms, "step": 26}),
        "step 26",
    );
    bad_state(
        &mut spread,
        json!({"agents": [{"pos": [0, 0], "spin": 1}, {"pos": [0, 0]}, {"pos": [0, 0]}], "landmarks": lms}),
        "spin",
    );

    let mut push = BoxPushing::new(BoxPushingConfig::default()).unwrap();
    bad_state(
        &mut push,
        push_state(&[[0.0, 0.0], [0.5, 0.5]], [0.0, 0.0], [0.0; 2], [1.0, 0.5]),
        "not a corner",
    );
    bad_state(
        &mut push,
        json!({"agents": [{"pos": [0, 0]}, {"pos": [0, 0]}], "landmarks": [{"pos": [1, 1]}]}),
        "objects",
    );

    let mut reference = SimpleReference::new(SimpleReferenceConfig::default()).unwrap();
    let two = json!([{"pos": [0, 0]}, {"pos": [0, 0]}]);
    bad_state(
        &mut reference,
        json!({"agents": two, "landmarks": lms}),
        "goal_landmarks",
    );
    bad_state(
        &mut reference,
        json!({"agents": two, "landmarks": lms, "goal_landmarks": [0, 3]}),
        "goal_landmarks",
    );
    let (z10, z9) = (vec![0.0; 10], vec![0.0; 9]);
    bad_state(
        &mut reference,
        json!({"agents": two, "landmarks": lms, "goal_landmarks": [0, 1], "comm": [z10, z9]}),
        "comm row 1",
    );

    let mut sl = SpeakerListener::new(SpeakerListenerConfig::default()).unwrap();
    bad_state(
        &mut sl,
        json!({"agents": two, "landmarks": lms, "goal_landmark": 5}),
        "goal_landmark 5",
    );
    bad_state(
        &mut sl,
        json!({"agents": two, "landmarks": lms, "goal_landmark": 0, "comm": [1.0, 0.0]}),
        "comm",
    );
    let mut obs = vec![0.0; 22];
    sl.reset_to_json(
        &json!({"agents": two, "landmarks": lms, "goal_landmark": 0, "comm": [0.0, 1.0, 0.0]}),
        0,
        &mut obs,
    )
    .unwrap();
    assert_eq!(&obs[19..22], &[0.0, 1.0, 0.0]);

    let mut place = Placement::new(PlacementConfig::default()).unwrap();
    bad_state(
        &mut place,
        json!({"agents": two, "landmarks": lms}),
        "expected 6 landmarks",
    );
}

#[test]
fn bad_configs_are_errors() {
    assert!(SimpleSpread::new(SimpleSpreadConfig {
        local_ratio: 1.5,
        ..Default::default()
    })
    .is_err());
    assert!(SimpleSpread::new(SimpleSpreadConfig {
        n_agents: 0,
        ..Default::default()
    })
    .is_err());
    assert!(Placement::new(PlacementConfig {
        n_agents: 4,
        ..Default::default()
    })
    .is_err());
    assert!(BoxPushing::new(BoxPushingConfig {
        obs_range: -1.0,
        ..Default::default()
    })
    .is_err());
    assert!(serde_json::from_str::<SimpleSpreadConfig>(r#"{"N": 3}"#).is_err());
    let c: SimpleSpreadConfig = serde_json::from_str(r#"{"n_agents": 4}"#).unwrap();
    assert_eq!((c.n_agents, c.local_ratio, c.max_cycles), (4, 0.5, 25));
    let env = SimpleSpread::new(c).unwrap();
    assert_eq!(env.spec().obs_dims, vec![24; 4]);
}

#[test]
fn try_step_rejects_bad_actions() {
    let mut env = SimpleReference::new(SimpleReferenceConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&env);
    env.reset(0, &mut obs);
    assert!(env.try_step(&[49, 50], &mut obs, &mut rew).is_err());
    assert!(env.try_step(&[49], &mut obs, &mut rew).is_err());
    assert!(env.try_step(&[49, 0], &mut obs, &mut rew).is_ok());
    let mut sl = SpeakerListener::new(SpeakerListenerConfig::default()).unwrap();
    let (mut obs, mut rew) = buffers(&sl);
    sl.reset(0, &mut obs);
    assert!(sl.try_step(&[3, 0], &mut obs, &mut rew).is_err());
    assert!(sl.try_step(&[2, 4], &mut obs, &mut rew).is_ok());
}

#[test]
fn state_round_trip_restores_every_scenario() {
    let mut envs: Vec<Box<dyn Env>> = vec![
        Box::new(SimpleSpread::new(Default::default()).unwrap()),
        Box::new(SimpleReference::new(Default::default()).unwrap()),
        Box::new(SpeakerListener::new(Default::default()).unwrap()),
        Box::new(Placement::new(Default::default()).unwrap()),
        Box::new(BoxPushing::new(Default::default()).unwrap()),
    ];
    for env in envs.iter_mut() {
        let (mut obs, mut rew) = buffers(env.as_ref());
        env.reset(11, &mut obs);
        let n = env.spec().n_agents;
        for t in 0..7 {
            let acts: Vec<usize> = (0..n)
                .map(|i| (t + 2 * i) % env.spec().n_actions[i])
                .collect();
            env.step(&acts, &mut obs, &mut rew);
        }
        // Through text, as a state file would be written and read.
        let text = serde_json::to_string(&env.state_json()).unwrap();
        let st: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(env.state_json(), st, "{}", env.spec().name);
        let mut obs2 = vec![0.0; obs.len()];
        env.reset(999, &mut obs2);
        env.reset_to_json(&st, 0, &mut obs2).unwrap();
        assert_eq!(env.state_json(), st, "{}", env.spec().name);
        let b: Vec<u32> = obs.iter().map(|x| x.to_bits()).collect();
        let b2: Vec<u32> = obs2.iter().map(|x| x.to_bits()).collect();
        assert_eq!(b, b2, "{}", env.spec().name);
        assert_eq!(env.render().width, FRAME_SIZE);
    }
}

#[test]
fn make_builds_every_scenario_by_name() {
    let dims = [18, 21, 11, 45, 16];
    for (name, d) in SCENARIOS.iter().zip(dims) {
        let env = make(name, &serde_json::Value::Null).unwrap();
        assert_eq!(env.spec().name, *name);
        assert_eq!(env.spec().obs_stride, d);
    }
    let env = make("box_pushing", &json!({"n_agents": 3})).unwrap();
    assert_eq!(env.spec().obs_dims, vec![21; 3]);
    assert!(matches!(
        make("simple_tag", &json!({})),
        Err(EnvError::Unknown { .. })
    ));
    assert!(matches!(
        make("simple_spread", &json!({"n": 3})),
        Err(EnvError::BadConfig { .. })
    ));
    assert!(matches!(
        make("coordinated_placement", &json!({"n_agents": 5})),
        Err(EnvError::BadConfig { .. })
    ));
}
