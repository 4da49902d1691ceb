//! Independent review cases for the thesis' two particle tasks (coordinated placement, box
//! pushing), derived by hand from seed-code §1.2–1.4 and thesis §4.7.2–4.7.3 without looking at
//! the crate's own tests. Only the public API is used. Expected numbers are worked out in the
//! comments next to each case.

use chorus_env::{Env, EnvError};
use chorus_mpe::box_pushing::CORNERS;
use chorus_mpe::{BoxPushing, BoxPushingConfig, Placement, PlacementConfig};
use serde_json::{json, Value};

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------

const ORANGE: [f64; 3] = [0.835, 0.369, 0.0];
const BLUE: [f64; 3] = [0.337, 0.706, 0.91];
const YELLOW: [f64; 3] = [0.925, 0.878, 0.196];
/// The fixed button layout of seed-code §1.3 (code colours red/green/blue/blue/red/green).
const LAYOUT: [[f64; 2]; 6] = [
    [-0.5, -0.5],
    [0.0, -0.5],
    [0.5, -0.5],
    [-0.5, 0.5],
    [0.0, 0.5],
    [0.5, 0.5],
];
const INVISIBLE_AGENT: [f64; 5] = [0.0, 1.0, 1.0, 0.0, 0.0];
const INVISIBLE_BUTTON: [f64; 6] = [0.0, 1.0, 1.0, 0.0, 0.0, 0.0];

fn body(pos: [f64; 2], vel: [f64; 2]) -> Value {
    json!({"pos": pos, "vel": vel})
}

fn placement_state(agents: &[([f64; 2], [f64; 2])]) -> Value {
    json!({
        "agents": agents.iter().map(|&(p, v)| body(p, v)).collect::<Vec<_>>(),
        "landmarks": LAYOUT.iter().map(|p| json!({"pos": p})).collect::<Vec<_>>(),
    })
}

fn placement() -> (Placement, Vec<f32>, Vec<f32>) {
    let env = Placement::new(PlacementConfig::default()).unwrap();
    let obs = vec![0.0; env.spec().obs_len()];
    let rew = vec![0.0; env.spec().n_agents];
    (env, obs, rew)
}

fn placement_at(agents: &[([f64; 2], [f64; 2])]) -> (Placement, Vec<f32>, Vec<f32>) {
    let (mut env, mut obs, rew) = placement();
    env.reset_to_json(&placement_state(agents), 0, &mut obs)
        .unwrap();
    (env, obs, rew)
}

fn push_state(
    agents: &[([f64; 2], [f64; 2])],
    object: ([f64; 2], [f64; 2]),
    corner: usize,
) -> Value {
    json!({
        "agents": agents.iter().map(|&(p, v)| body(p, v)).collect::<Vec<_>>(),
        "objects": [body(object.0, object.1)],
        "landmarks": [{"pos": CORNERS[corner]}],
    })
}

fn pushing(n_agents: usize) -> (BoxPushing, Vec<f32>, Vec<f32>) {
    let env = BoxPushing::new(BoxPushingConfig {
        n_agents,
        ..Default::default()
    })
    .unwrap();
    let obs = vec![0.0; env.spec().obs_len()];
    let rew = vec![0.0; n_agents];
    (env, obs, rew)
}

fn pushing_at(
    agents: &[([f64; 2], [f64; 2])],
    object: ([f64; 2], [f64; 2]),
    corner: usize,
) -> (BoxPushing, Vec<f32>, Vec<f32>) {
    let (mut env, mut obs, rew) = pushing(agents.len());
    env.reset_to_json(&push_state(agents, object, corner), 0, &mut obs)
        .unwrap();
    (env, obs, rew)
}

/// Compares an observation row element by element.
fn assert_row(row: &[f32], expected: &[f64], what: &str) {
    assert_eq!(row.len(), expected.len(), "{what}: length");
    for (k, (&got, &want)) in row.iter().zip(expected).enumerate() {
        assert!(
            (got as f64 - want).abs() < 1e-6,
            "{what}: element {k} is {got}, expected {want}\nrow      {row:?}\nexpected {expected:?}"
        );
    }
}

fn cat(parts: &[&[f64]]) -> Vec<f64> {
    parts.iter().flat_map(|p| p.iter().copied()).collect()
}

fn close(got: f64, want: f64, what: &str) {
    assert!(
        (got - want).abs() < 1e-9,
        "{what}: got {got}, expected {want}"
    );
}

// ---------------------------------------------------------------------------------------------
// Coordinated placement (seed-code §1.3)
// ---------------------------------------------------------------------------------------------

#[test]
fn placement_spec_is_45_dims_5_actions_100_steps() {
    let (env, _, _) = placement();
    let s = env.spec();
    assert_eq!(s.n_agents, 2);
    assert_eq!(s.obs_dims, vec![45, 45]);
    assert_eq!(s.obs_stride, 45);
    assert_eq!(s.n_actions, vec![5, 5]);
    assert_eq!(s.max_steps, 100);
    assert_eq!(s.state_dim, 90);
    assert!(!s.per_agent_rewards);
}

#[test]
fn placement_obs_layout_with_visible_agent_and_buttons() {
    // Agent 0 on the orange button (-0.5,-0.5) moving (0.1,-0.2); agent 1 at (-0.2,-0.3) moving
    // (0.3,0.4). Their distance is sqrt(0.09 + 0.04) = 0.36 <= 0.6: visible to each other.
    let (_, obs, _) = placement_at(&[([-0.5, -0.5], [0.1, -0.2]), ([-0.2, -0.3], [0.3, 0.4])]);
    let o6 = 1.0 / 0.6;
    // Agent 0: b0 at distance 0 and b1 at 0.5 are visible; b2 (1.0), b3 (1.0), b4 (1.118),
    // b5 (1.414) are not.
    let row0 = cat(&[
        &[-0.5, -0.5, 0.1, -0.2],
        &[1.0, 0.3 * o6, 0.2 * o6, 0.3, 0.4],
        &cat(&[&[1.0, 0.0, 0.0], &ORANGE]),
        &cat(&[&[1.0, 0.5 * o6, 0.0], &BLUE]),
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
    ]);
    assert_row(&obs[..45], &row0, "agent 0");
    // Agent 1 at (-0.2,-0.3): b0 at 0.36 and b1 at 0.28 visible; b2 0.73, b3 0.85, b4 0.82,
    // b5 1.06 invisible.
    let row1 = cat(&[
        &[-0.2, -0.3, 0.3, 0.4],
        &[1.0, -0.3 * o6, -0.2 * o6, 0.1, -0.2],
        &cat(&[&[1.0, -0.3 * o6, -0.2 * o6], &ORANGE]),
        &cat(&[&[1.0, 0.2 * o6, -0.2 * o6], &BLUE]),
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
    ]);
    assert_row(&obs[45..], &row1, "agent 1");
}

#[test]
fn placement_obs_top_row_buttons_and_their_colours() {
    // Agent 0 at (0.2, 0.5): b4 orange (0,0.5) at 0.2, b5 blue (0.5,0.5) at 0.3 visible,
    // b3 yellow (-0.5,0.5) at 0.7 not; bottom row at >= 1.0 not.
    // Agent 1 at (-0.3, 0.3): b3 yellow at 0.283, b4 orange at 0.36 visible, b0 at 0.82 not.
    let (_, obs, _) = placement_at(&[([0.2, 0.5], [0.0, 0.0]), ([-0.3, 0.3], [-0.1, 0.0])]);
    let o6 = 1.0 / 0.6;
    // Agents are 0.539 apart: visible.
    let row0 = cat(&[
        &[0.2, 0.5, 0.0, 0.0],
        &[1.0, -0.5 * o6, -0.2 * o6, -0.1, 0.0],
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &cat(&[&[1.0, -0.2 * o6, 0.0], &ORANGE]),
        &cat(&[&[1.0, 0.3 * o6, 0.0], &BLUE]),
    ]);
    assert_row(&obs[..45], &row0, "agent 0");
    let row1 = cat(&[
        &[-0.3, 0.3, -0.1, 0.0],
        &[1.0, 0.5 * o6, 0.2 * o6, 0.0, 0.0],
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &cat(&[&[1.0, -0.2 * o6, 0.2 * o6], &YELLOW]),
        &cat(&[&[1.0, 0.3 * o6, 0.2 * o6], &ORANGE]),
        &INVISIBLE_BUTTON,
    ]);
    assert_row(&obs[45..], &row1, "agent 1");
}

#[test]
fn placement_obs_everything_invisible() {
    // Agents at (-0.9,0) and (0.9,0), 1.8 apart; the nearest buttons are 0.64 away.
    let (_, obs, _) = placement_at(&[([-0.9, 0.0], [0.5, -0.25]), ([0.9, 0.0], [-1.0, 0.75])]);
    let mut row0 = vec![-0.9, 0.0, 0.5, -0.25];
    row0.extend(INVISIBLE_AGENT);
    let mut row1 = vec![0.9, 0.0, -1.0, 0.75];
    row1.extend(INVISIBLE_AGENT);
    for _ in 0..6 {
        row0.extend(INVISIBLE_BUTTON);
        row1.extend(INVISIBLE_BUTTON);
    }
    assert_row(&obs[..45], &row0, "agent 0");
    assert_row(&obs[45..], &row1, "agent 1");
}

#[test]
fn placement_obs_range_is_inclusive_and_normalises_by_the_range() {
    // obs_range 0.5: agent 0 at the origin sees b1 (0,-0.5) and b4 (0,0.5) at exactly 0.5
    // ("dist <= obs_range"), and agent 1 at (0.5,0) at exactly 0.5; Δ/0.5 gives ±1.
    let mut env = Placement::new(PlacementConfig {
        obs_range: 0.5,
        ..Default::default()
    })
    .unwrap();
    let mut obs = vec![0.0; 90];
    env.reset_to_json(
        &placement_state(&[([0.0, 0.0], [0.0, 0.0]), ([0.5, 0.0], [0.25, 0.0])]),
        0,
        &mut obs,
    )
    .unwrap();
    let row0 = cat(&[
        &[0.0, 0.0, 0.0, 0.0],
        &[1.0, 1.0, 0.0, 0.25, 0.0],
        &INVISIBLE_BUTTON,
        &cat(&[&[1.0, 0.0, -1.0], &BLUE]),
        &INVISIBLE_BUTTON,
        &INVISIBLE_BUTTON,
        &cat(&[&[1.0, 0.0, 1.0], &ORANGE]),
        &INVISIBLE_BUTTON,
    ]);
    assert_row(&obs[..45], &row0, "agent 0");
    // Agent 1 at (0.5, 0): b2 (0.5,-0.5) and b5 (0.5,0.5) at exactly 0.5.
    assert_row(
        &obs[45 + 4..45 + 9],
        &[1.0, -1.0, 0.0, 0.0, 0.0],
        "agent 1 sees 0",
    );
    assert_row(
        &obs[45 + 9 + 12..45 + 9 + 18],
        &cat(&[&[1.0, 0.0, -1.0], &YELLOW]),
        "b2",
    );
    assert_row(
        &obs[45 + 9 + 30..45 + 9 + 36],
        &cat(&[&[1.0, 0.0, 1.0], &BLUE]),
        "b5",
    );
    // Just past the range: invisible.
    env.reset_to_json(
        &placement_state(&[([0.0, 0.0], [0.0, 0.0]), ([0.5001, 0.0], [0.25, 0.0])]),
        0,
        &mut obs,
    )
    .unwrap();
    assert_row(&obs[4..9], &INVISIBLE_AGENT, "agent 1 beyond range");
}

/// Agent 0's cell, agent 1's cell, pushed counts, reward, label.
type RewardCase = ([f64; 2], [f64; 2], [u8; 3], f32, &'static str);

/// One no-op step from rest; agents far apart, so nothing moves (contact forces are ~1e-80).
fn placement_reward_at(a0: [f64; 2], a1: [f64; 2]) -> ([u8; 3], f32, [f32; 2]) {
    let (mut env, mut obs, mut rew) = placement_at(&[(a0, [0.0; 2]), (a1, [0.0; 2])]);
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert!(!out.terminated && !out.truncated);
    for (i, p) in [a0, a1].into_iter().enumerate() {
        let q = env.world().entities[i].pos;
        close(q[0], p[0], &format!("agent {i} must not move (x)"));
        close(q[1], p[1], &format!("agent {i} must not move (y)"));
    }
    (env.pushed(), out.team_reward, [rew[0], rew[1]])
}

#[test]
fn placement_reward_chain_every_branch() {
    let o1 = [-0.5, -0.5];
    let o2 = [0.0, 0.5];
    let b1 = [0.0, -0.5];
    let b2 = [0.5, 0.5];
    let y1 = [0.5, -0.5];
    let y2 = [-0.5, 0.5];
    let none = [0.9, 0.0];
    let none2 = [-0.9, 0.05];
    let cases: [RewardCase; 11] = [
        (o1, o2, [2, 0, 0], 10.0, "both orange"),
        (b1, b2, [0, 2, 0], 2.0, "both blue"),
        (y1, y2, [0, 0, 2], 1.0, "both yellow"),
        (b2, none, [0, 1, 0], 0.5, "one blue"),
        (none, y2, [0, 0, 1], 0.5, "one yellow"),
        (o1, b1, [1, 1, 0], 0.5, "orange + blue"),
        (o2, y1, [1, 0, 1], 0.5, "orange + yellow"),
        (b1, y1, [0, 1, 1], 0.5, "blue + yellow"),
        (o1, none, [1, 0, 0], 0.0, "one orange alone"),
        (none, none2, [0, 0, 0], 0.0, "nothing"),
        // Off-centre but strictly within 0.1: (-0.45,-0.45) is 0.0707 from b0, (0.09,0.5) is
        // 0.09 from b4.
        (
            [-0.45, -0.45],
            [0.09, 0.5],
            [2, 0, 0],
            10.0,
            "off-centre oranges",
        ),
    ];
    for (a0, a1, pushed, reward, what) in cases {
        let (p, team, rew) = placement_reward_at(a0, a1);
        assert_eq!(p, pushed, "{what}: pushed counts");
        assert_eq!(team, reward, "{what}: team reward");
        assert_eq!(rew, [reward, reward], "{what}: per-agent rewards");
        assert_eq!(Placement::reward_of(pushed), reward, "{what}: reward_of");
    }
}

#[test]
fn placement_push_needs_strictly_less_than_button_radius() {
    // (0.1, -0.5) is exactly 0.1 from b1 (0,-0.5): not pushed ("dist < radius"). The other agent
    // on the second blue button then gives "one blue" (0.5), not "both blue" (2).
    let (p, team, _) = placement_reward_at([0.1, -0.5], [0.5, 0.5]);
    assert_eq!(p, [0, 1, 0]);
    assert_eq!(team, 0.5);
    let (p, team, _) = placement_reward_at([0.0999, -0.5], [0.5, 0.5]);
    assert_eq!(p, [0, 2, 0]);
    assert_eq!(team, 2.0);
}

#[test]
fn placement_two_agents_on_one_button_count_once() {
    // Both agents within 0.1 of the same orange button b0: one pushed button, not two.
    let (env, _, _) = placement_at(&[([-0.5, -0.5], [0.0; 2]), ([-0.45, -0.5], [0.0; 2])]);
    assert_eq!(env.pushed(), [1, 0, 0]);
    assert_eq!(Placement::reward_of(env.pushed()), 0.0);
    // Same on a blue button: 0.5 ("one blue"), not 2.
    let (env, _, _) = placement_at(&[([0.5, 0.5], [0.0; 2]), ([0.5, 0.44], [0.0; 2])]);
    assert_eq!(env.pushed(), [0, 1, 0]);
    assert_eq!(Placement::reward_of(env.pushed()), 0.5);
    // Three agents (the code's other count): two on b1 and one on b5 is "both blue".
    let mut env3 = Placement::new(PlacementConfig {
        n_agents: 3,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(env3.spec().obs_dims, vec![50; 3]);
    let mut obs = vec![0.0; 150];
    env3.reset_to_json(
        &placement_state(&[
            ([0.0, -0.5], [0.0; 2]),
            ([0.05, -0.5], [0.0; 2]),
            ([0.5, 0.5], [0.0; 2]),
        ]),
        0,
        &mut obs,
    )
    .unwrap();
    assert_eq!(env3.pushed(), [0, 2, 0]);
}

#[test]
fn placement_reward_of_chain_order() {
    // The elif order: orange pair beats everything, then blue pair, then yellow pair, then a
    // single blue or a single yellow; a single orange alone is worth nothing.
    assert_eq!(Placement::reward_of([2, 2, 2]), 10.0);
    assert_eq!(Placement::reward_of([2, 0, 1]), 10.0);
    assert_eq!(Placement::reward_of([1, 2, 2]), 2.0);
    assert_eq!(Placement::reward_of([1, 1, 2]), 1.0);
    assert_eq!(Placement::reward_of([1, 1, 1]), 0.5);
    assert_eq!(Placement::reward_of([0, 0, 1]), 0.5);
    assert_eq!(Placement::reward_of([1, 0, 0]), 0.0);
    assert_eq!(Placement::reward_of([0, 0, 0]), 0.0);
}

#[test]
fn placement_kinematics_accel_4_mass_04_damping_08() {
    // Held +x push from rest: v <- 0.2 v + 4/0.4*0.1 = 0.2 v + 1, then x += 0.1 v.
    // v: 1, 1.2, 1.24, 1.248, 1.2496; x from -0.9: -0.8, -0.68, -0.556, -0.4312, -0.30624.
    let (mut env, mut obs, mut rew) =
        placement_at(&[([-0.9, 0.0], [0.0; 2]), ([0.7, 0.8], [0.0; 2])]);
    let expect = [
        (1.0, -0.8),
        (1.2, -0.68),
        (1.24, -0.556),
        (1.248, -0.4312),
        (1.2496, -0.30624),
    ];
    for (t, (v, x)) in expect.into_iter().enumerate() {
        env.step(&[1, 0], &mut obs, &mut rew);
        let a = &env.world().entities[0];
        close(a.vel[0], v, &format!("v after step {}", t + 1));
        close(a.pos[0], x, &format!("x after step {}", t + 1));
        // y only feels the other agent's ~1e-149 contact force.
        close(a.vel[1], 0.0, "vy");
        close(a.pos[1], 0.0, "y");
        assert_row(&obs[..4], &[x, 0.0, v, 0.0], "own pos/vel in obs");
        // The other agent stays at rest (no force, far away).
        close(env.world().entities[1].pos[0], 0.7, "other agent x");
        close(env.world().entities[1].pos[1], 0.8, "other agent y");
    }
    // Terminal speed: 1.25 (1 - 0.2^n) -> 1.25.
    let mut v = 0.0;
    for _ in 0..30 {
        v = 0.2 * v + 1.0;
    }
    assert!((v - 1.25f64).abs() < 1e-12);
}

#[test]
fn placement_action_directions_and_free_damping() {
    // One-hot convention: 1 = +x, 2 = -x, 3 = +y, 4 = -y, each giving |Δv| = 1 from rest.
    for (action, dv) in [
        (1usize, [1.0, 0.0]),
        (2, [-1.0, 0.0]),
        (3, [0.0, 1.0]),
        (4, [0.0, -1.0]),
        (0, [0.0, 0.0]),
    ] {
        let (mut env, mut obs, mut rew) =
            placement_at(&[([-0.5, 0.0], [0.0; 2]), ([0.5, 0.0], [0.0; 2])]);
        env.step(&[action, 0], &mut obs, &mut rew);
        let a = &env.world().entities[0];
        close(a.vel[0], dv[0], &format!("action {action} vx"));
        close(a.vel[1], dv[1], &format!("action {action} vy"));
        close(a.pos[0], -0.5 + 0.1 * dv[0], &format!("action {action} x"));
        close(a.pos[1], 0.1 * dv[1], &format!("action {action} y"));
    }
    // No action: v (0.5,-1.0) -> (0.1,-0.2), p += (0.01,-0.02).
    let (mut env, mut obs, mut rew) =
        placement_at(&[([-0.5, 0.0], [0.5, -1.0]), ([0.5, 0.0], [0.0; 2])]);
    env.step(&[0, 0], &mut obs, &mut rew);
    let a = &env.world().entities[0];
    close(a.vel[0], 0.1, "damped vx");
    close(a.vel[1], -0.2, "damped vy");
    close(a.pos[0], -0.49, "x");
    close(a.pos[1], -0.02, "y");
}

#[test]
fn placement_walls_block_at_wall_minus_radius() {
    let step1 = |pos: [f64; 2], vel: [f64; 2], action: usize| {
        let other = if pos[0] > 0.0 {
            [-0.5, 0.0]
        } else {
            [0.5, 0.0]
        };
        let (mut env, mut obs, mut rew) = placement_at(&[(pos, vel), (other, [0.0; 2])]);
        env.step(&[action, 0], &mut obs, &mut rew);
        let a = env.world().entities[0].clone();
        (a.pos, a.vel, env)
    };
    // East: from (0.9,0) with v=1 pushing +x: v = 1.2, temp x = 1.02, 1.02 + 0.045 > 1:
    // v_x = 0, x = 1 - 0.045 = 0.955 (and then x += 0).
    let (p, v, mut env) = step1([0.9, 0.0], [1.0, 0.0], 1);
    close(p[0], 0.955, "east wall x");
    assert_eq!(v[0], 0.0);
    // Keep pushing: v = 1, temp 1.055 -> blocked again, stays at 0.955 with zero speed.
    let mut obs = vec![0.0; 90];
    let mut rew = vec![0.0; 2];
    for _ in 0..3 {
        env.step(&[1, 0], &mut obs, &mut rew);
        close(
            env.world().entities[0].pos[0],
            0.955,
            "pinned at the east wall",
        );
        assert_eq!(env.world().entities[0].vel[0], 0.0);
        assert_eq!(obs[2], 0.0);
    }
    // West: from (-0.9,0) at rest pushing -x: v = -1, temp = -1.0, -1.045 < -1 -> x = -0.955.
    let (p, v, _) = step1([-0.9, 0.0], [0.0; 2], 2);
    close(p[0], -0.955, "west wall x");
    assert_eq!(v[0], 0.0);
    // North (+y) and south (-y).
    let (p, v, _) = step1([0.2, 0.94], [0.0; 2], 3);
    close(p[1], 0.955, "+y wall");
    assert_eq!(v[1], 0.0);
    let (p, v, _) = step1([0.2, -0.94], [0.0; 2], 4);
    close(p[1], -0.955, "-y wall");
    assert_eq!(v[1], 0.0);
    // Not crossing: from (0.8,0) at rest, temp 0.9, 0.945 < 1: free move to 0.9 with v = 1.
    let (p, v, _) = step1([0.8, 0.0], [0.0; 2], 1);
    close(p[0], 0.9, "free move");
    close(v[0], 1.0, "free speed");
    // Both axes at once: v (5,5) -> (1,1), temp (1.03,1.03): corner (0.955, 0.955), v = 0.
    let (p, v, _) = step1([0.93, 0.93], [5.0, 5.0], 0);
    close(p[0], 0.955, "corner x");
    close(p[1], 0.955, "corner y");
    assert_eq!(v, [0.0, 0.0]);
}

#[test]
fn placement_walls_act_from_both_sides() {
    // Walled_World's wall at x = 1 also blocks an entity outside the arena moving in:
    // from x = 1.2 pushing -x: v = -1, temp 1.1, 1.1 - 0.045 > 1: free, x = 1.1;
    // then v = -1.2, temp 0.98, 0.935 < 1: blocked at 1 + 0.045 = 1.045 with v = 0.
    let (mut env, mut obs, mut rew) =
        placement_at(&[([1.2, 0.0], [0.0; 2]), ([-0.5, 0.0], [0.0; 2])]);
    env.step(&[2, 0], &mut obs, &mut rew);
    close(env.world().entities[0].pos[0], 1.1, "first step outside");
    env.step(&[2, 0], &mut obs, &mut rew);
    close(
        env.world().entities[0].pos[0],
        1.045,
        "blocked from outside",
    );
    assert_eq!(env.world().entities[0].vel[0], 0.0);
}

#[test]
fn placement_reset_distribution_and_fixed_buttons() {
    let (mut env, mut obs, _) = placement();
    let n = 3000;
    let (mut sum0, mut sum1) = (0.0, 0.0);
    let (mut min0, mut max0, mut min1, mut max1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for seed in 0..n {
        env.reset(seed, &mut obs);
        let es = &env.world().entities;
        let (a0, a1) = (es[0].pos, es[1].pos);
        assert!(
            a0[0] >= -0.955 && a0[0] < -0.045,
            "seed {seed}: agent 0 x {}",
            a0[0]
        );
        assert!(
            a1[0] >= 0.045 && a1[0] < 0.955,
            "seed {seed}: agent 1 x {}",
            a1[0]
        );
        assert_eq!(a0[1], 0.0);
        assert_eq!(a1[1], 0.0);
        assert_eq!(es[0].vel, [0.0, 0.0]);
        assert_eq!(es[1].vel, [0.0, 0.0]);
        for (k, p) in LAYOUT.iter().enumerate() {
            assert_eq!(&es[2 + k].pos, p, "button {k}");
        }
        // Observation rows start with the own state.
        assert_eq!(obs[0], a0[0] as f32);
        assert_eq!(obs[45], a1[0] as f32);
        assert_eq!(&obs[1..4], &[0.0, 0.0, 0.0]);
        sum0 += a0[0];
        sum1 += a1[0];
        min0 = min0.min(a0[0]);
        max0 = max0.max(a0[0]);
        min1 = min1.min(a1[0]);
        max1 = max1.max(a1[0]);
        assert_eq!(env.state_json()["step"], 0);
    }
    // Uniform on (-0.955,-0.045) and (0.045,0.955): means -0.5 and 0.5 (sd of the mean ~0.005).
    assert!(
        (sum0 / n as f64 + 0.5).abs() < 0.03,
        "mean {}",
        sum0 / n as f64
    );
    assert!(
        (sum1 / n as f64 - 0.5).abs() < 0.03,
        "mean {}",
        sum1 / n as f64
    );
    assert!(min0 < -0.94 && max0 > -0.06, "{min0} {max0}");
    assert!(min1 < 0.06 && max1 > 0.94, "{min1} {max1}");
    // Seeded: the same seed gives the same start, a different one differs.
    env.reset(7, &mut obs);
    let a = obs.clone();
    env.reset(7, &mut obs);
    assert_eq!(a, obs);
    env.reset(8, &mut obs);
    assert_ne!(a, obs);
}

#[test]
fn placement_truncates_at_100_never_terminates() {
    let (mut env, mut obs, mut rew) = placement();
    env.reset(3, &mut obs);
    for t in 1..=100 {
        let out = env.step(
            &[(t % 5) as usize, ((t + 2) % 5) as usize],
            &mut obs,
            &mut rew,
        );
        assert!(!out.terminated, "step {t}");
        assert_eq!(out.truncated, t == 100, "step {t}");
    }
    // Resuming from step 99 of a state truncates on the next step.
    let mut s = placement_state(&[([-0.5, -0.5], [0.0; 2]), ([0.0, 0.5], [0.0; 2])]);
    s["step"] = json!(99);
    env.reset_to_json(&s, 0, &mut obs).unwrap();
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert!(out.truncated && !out.terminated);
    assert_eq!(out.team_reward, 10.0);
}

#[test]
fn placement_bad_states_are_errors() {
    let (mut env, mut obs, _) = placement();
    let good = placement_state(&[([-0.5, 0.0], [0.0; 2]), ([0.5, 0.0], [0.0; 2])]);
    assert!(env.reset_to_json(&good, 0, &mut obs).is_ok());
    let mut bads = vec![
        placement_state(&[([-0.5, 0.0], [0.0; 2])]),
        placement_state(&[
            ([-0.5, 0.0], [0.0; 2]),
            ([0.5, 0.0], [0.0; 2]),
            ([0.2, 0.0], [0.0; 2]),
        ]),
        json!({"agents": good["agents"].clone()}),
        json!({"landmarks": good["landmarks"].clone()}),
        json!("not a state"),
        json!([1, 2, 3]),
        json!({"agents": [{"pos": [0.0]}, {"pos": [0.5, 0.0]}], "landmarks": good["landmarks"].clone()}),
        json!({"agents": [{"pos": ["a", 0.0]}, {"pos": [0.5, 0.0]}], "landmarks": good["landmarks"].clone()}),
        json!({"agents": [{"pos": [0.0, 0.0], "spin": 1}, {"pos": [0.5, 0.0]}], "landmarks": good["landmarks"].clone()}),
    ];
    let mut five = good.clone();
    five["landmarks"].as_array_mut().unwrap().pop();
    bads.push(five);
    let mut extra = good.clone();
    extra["objects"] = json!([{"pos": [0.0, 0.0]}]);
    bads.push(extra);
    let mut late = good.clone();
    late["step"] = json!(101);
    bads.push(late);
    let mut neg = good.clone();
    neg["step"] = json!(-1);
    bads.push(neg);
    let mut nan = good.clone();
    nan["agents"][0]["pos"][0] = json!(f64::NAN); // serialises as null
    bads.push(nan);
    for (k, bad) in bads.iter().enumerate() {
        match env.reset_to_json(bad, 0, &mut obs) {
            Err(EnvError::BadState { .. }) => {}
            other => panic!("case {k}: expected BadState, got {other:?} for {bad}"),
        }
    }
    // Bad configs too.
    for cfg in [
        json!({"n_agents": 1}),
        json!({"n_agents": 4}),
        json!({"obs_range": -0.6}),
        json!({"max_steps": 0}),
        json!({"nb_agents": 2}),
    ] {
        assert!(
            matches!(
                chorus_mpe::make("coordinated_placement", &cfg),
                Err(EnvError::BadConfig { .. })
            ),
            "{cfg}"
        );
    }
}

#[test]
fn placement_state_round_trip_replays_bit_for_bit() {
    let (mut env, mut obs, mut rew) = placement();
    env.reset(11, &mut obs);
    for t in 0..17 {
        env.step(&[t % 5, (t * 3) % 5], &mut obs, &mut rew);
    }
    let s = env.state_json();
    let (mut env2, mut obs2, mut rew2) = placement();
    env2.reset_to_json(&s, 99, &mut obs2).unwrap();
    assert_eq!(obs, obs2);
    for t in 0..20 {
        let a = [(t * 2) % 5, (t + 1) % 5];
        let o1 = env.step(&a, &mut obs, &mut rew);
        let o2 = env2.step(&a, &mut obs2, &mut rew2);
        assert_eq!(o1, o2);
        assert_eq!(obs, obs2);
    }
}

// ---------------------------------------------------------------------------------------------
// Cooperative box pushing (seed-code §1.4)
// ---------------------------------------------------------------------------------------------

#[test]
fn pushing_spec_is_16_dims_per_agent_rewards() {
    let (env, _, _) = pushing(2);
    let s = env.spec();
    assert_eq!(s.obs_dims, vec![16, 16]);
    assert_eq!(s.n_actions, vec![5, 5]);
    assert_eq!(s.max_steps, 100);
    assert!(s.per_agent_rewards);
    assert_eq!(s.state_dim, 32);
    // 3 agents: 4 + 5·2 + 5 + 2 = 21.
    let (env3, _, _) = pushing(3);
    assert_eq!(env3.spec().obs_dims, vec![21; 3]);
}

#[test]
fn pushing_obs_layout_visible() {
    // Agent 0 (0.2,0.3) v (0.1,0.2); agent 1 (0.5,0.3) v (-0.3,0): 0.3 apart.
    // Object (0.2,-0.1) v (0.05,0): 0.4 from agent 0, 0.5 from agent 1.
    // Landmark at corner 2 (1,1): 1.063 from agent 0, 0.86 from agent 1 (<= 1.1).
    let (_, obs, _) = pushing_at(
        &[([0.2, 0.3], [0.1, 0.2]), ([0.5, 0.3], [-0.3, 0.0])],
        ([0.2, -0.1], [0.05, 0.0]),
        2,
    );
    let o6 = 1.0 / 0.6;
    assert_row(
        &obs[..16],
        &[
            0.2,
            0.3,
            0.1,
            0.2,
            1.0,
            0.3 * o6,
            0.0,
            -0.3,
            0.0,
            1.0,
            0.0,
            -0.4 * o6,
            0.05,
            0.0,
            1.0,
            3.0,
        ],
        "agent 0",
    );
    assert_row(
        &obs[16..],
        &[
            0.5,
            0.3,
            -0.3,
            0.0,
            1.0,
            -0.3 * o6,
            0.0,
            0.1,
            0.2,
            1.0,
            -0.3 * o6,
            -0.4 * o6,
            0.05,
            0.0,
            1.0,
            3.0,
        ],
        "agent 1",
    );
}

#[test]
fn pushing_obs_layout_invisible() {
    // Agents in opposite corners, object in the middle-top, landmark at corner 1 (1,-1).
    // Agent 0 (-0.8,-0.8): object 1.53 away, corner 1.8 away. Agent 1 (0.8,0.8): object 0.85,
    // corner 1.8.
    let (_, obs, _) = pushing_at(
        &[([-0.8, -0.8], [0.5, 0.0]), ([0.8, 0.8], [0.0, -0.5])],
        ([0.0, 0.5], [0.3, 0.3]),
        1,
    );
    let mut row0 = vec![-0.8, -0.8, 0.5, 0.0];
    row0.extend(INVISIBLE_AGENT);
    row0.extend(INVISIBLE_AGENT);
    row0.extend([0.0, 0.0]);
    assert_row(&obs[..16], &row0, "agent 0");
    let mut row1 = vec![0.8, 0.8, 0.0, -0.5];
    row1.extend(INVISIBLE_AGENT);
    row1.extend(INVISIBLE_AGENT);
    row1.extend([0.0, 0.0]);
    assert_row(&obs[16..], &row1, "agent 1");
}

#[test]
fn pushing_landmark_seen_within_obs_range_plus_radius_with_corner_id() {
    // Corner 0 (-1,-1): an agent at (0.1,-1) is exactly 1.1 = 0.6 + 0.5 away: visible [1, 1];
    // at (0.11,-1) it is 1.11 away: [0, 0].
    for (x, seen) in [(0.1, true), (0.11, false)] {
        let (_, obs, _) = pushing_at(
            &[([x, -1.0], [0.0; 2]), ([-0.5, 0.9], [0.0; 2])],
            ([0.5, 0.5], [0.0; 2]),
            0,
        );
        let want = if seen { [1.0, 1.0] } else { [0.0, 0.0] };
        assert_row(&obs[14..16], &want, &format!("agent at x = {x}"));
    }
    // Each corner reports its index + 1 to an agent next to it.
    for (c, corner) in CORNERS.iter().enumerate() {
        let near = [corner[0] * 0.5, corner[1] * 0.5];
        let far = [-corner[0] * 0.9, -corner[1] * 0.9];
        let (env, obs, _) = pushing_at(
            &[(near, [0.0; 2]), (far, [0.0; 2])],
            ([0.0, 0.0], [0.0; 2]),
            c,
        );
        assert_eq!(env.corner(), c);
        assert_row(
            &obs[14..16],
            &[1.0, (c + 1) as f64],
            &format!("corner {c} near"),
        );
        assert_row(&obs[30..32], &[0.0, 0.0], &format!("corner {c} far"));
    }
}

#[test]
fn pushing_object_visibility_boundary() {
    // Object exactly 0.6 away along x is visible ("dist <= obs_range"), 0.61 is not.
    // Agent at (-0.25,0), object at (0.35,0): Δx = 0.6 -> [1, 1, 0, v].
    let (_, obs, _) = pushing_at(
        &[([-0.25, 0.0], [0.0; 2]), ([-0.25, 0.9], [0.0; 2])],
        ([0.35, 0.0], [0.1, -0.1]),
        2,
    );
    assert_row(&obs[9..14], &[1.0, 1.0, 0.0, 0.1, -0.1], "object at 0.6");
    let (_, obs, _) = pushing_at(
        &[([-0.26, 0.0], [0.0; 2]), ([-0.25, 0.9], [0.0; 2])],
        ([0.35, 0.0], [0.1, -0.1]),
        2,
    );
    assert_row(&obs[9..14], &INVISIBLE_AGENT, "object at 0.61");
}

#[test]
fn pushing_rewards_step_penalty_and_collisions() {
    let mut rew = vec![0.0; 3];
    // Two agents apart, object far from its corner: -1 each.
    let (env, _, _) = pushing_at(
        &[([-0.5, 0.0], [0.0; 2]), ([0.5, 0.0], [0.0; 2])],
        ([0.0, 0.5], [0.0; 2]),
        0,
    );
    let (team, done) = env.current_rewards(&mut rew[..2]);
    assert_eq!((team, done), (-1.0, false));
    assert_eq!(&rew[..2], &[-1.0, -1.0]);
    // Exactly touching (0.08 = 0.04 + 0.04, "<="): -1 - 2 = -3 each.
    let (env, _, _) = pushing_at(
        &[([0.0, 0.0], [0.0; 2]), ([0.08, 0.0], [0.0; 2])],
        ([0.0, 0.5], [0.0; 2]),
        0,
    );
    let (team, _) = env.current_rewards(&mut rew[..2]);
    assert_eq!(&rew[..2], &[-3.0, -3.0]);
    assert_eq!(team, -3.0);
    // Three agents in a row 0.06 apart: 0-1 and 1-2 touch, 0-2 (0.12) does not:
    // [-3, -5, -3], team -11/3.
    let (env, _, _) = pushing_at(
        &[
            ([-0.06, 0.0], [0.0; 2]),
            ([0.0, 0.0], [0.0; 2]),
            ([0.06, 0.0], [0.0; 2]),
        ],
        ([0.0, 0.5], [0.0; 2]),
        3,
    );
    let (team, done) = env.current_rewards(&mut rew);
    assert_eq!(rew, vec![-3.0, -5.0, -3.0]);
    assert!((team - (-11.0 / 3.0)).abs() < 1e-6);
    assert!(!done);
}

#[test]
fn pushing_success_within_half_a_metre_pays_100_and_terminates() {
    let mut rew = vec![0.0; 2];
    // Object exactly 0.5 from corner 0 ((-0.5,-1) vs (-1,-1)): success ("<= 0.5").
    let (env, _, _) = pushing_at(
        &[([0.5, 0.5], [0.0; 2]), ([0.5, -0.5], [0.0; 2])],
        ([-0.5, -1.0], [0.0; 2]),
        0,
    );
    let (team, done) = env.current_rewards(&mut rew);
    assert!(done);
    assert_eq!(rew, vec![99.0, 99.0]);
    assert_eq!(team, 99.0);
    // 0.51 away: not yet.
    let (env, _, _) = pushing_at(
        &[([0.5, 0.5], [0.0; 2]), ([0.5, -0.5], [0.0; 2])],
        ([-0.49, -1.0], [0.0; 2]),
        0,
    );
    assert!(!env.current_rewards(&mut rew).1);
    // Success with the agents touching: 100 - 1 - 2 = 97 each.
    let (env, _, _) = pushing_at(
        &[([0.5, 0.5], [0.0; 2]), ([0.5, 0.55], [0.0; 2])],
        ([0.7, 0.7], [0.0; 2]),
        2,
    );
    let (team, done) = env.current_rewards(&mut rew);
    assert!(done);
    assert_eq!(rew, vec![97.0, 97.0]);
    assert_eq!(team, 97.0);

    // Through step(): object resting at (0.7,-0.7), 0.42 from corner 1; agents far and still.
    let (mut env, mut obs, mut rew) = pushing_at(
        &[([-0.5, 0.5], [0.0; 2]), ([-0.5, -0.5], [0.0; 2])],
        ([0.7, -0.7], [0.0; 2]),
        1,
    );
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert!(out.terminated);
    assert!(!out.truncated);
    assert_eq!(out.team_reward, 99.0);
    assert_eq!(rew, vec![99.0, 99.0]);
    // A success on the step-limit step is a termination, not a truncation.
    let mut s = push_state(
        &[([-0.5, 0.5], [0.0; 2]), ([-0.5, -0.5], [0.0; 2])],
        ([0.7, -0.7], [0.0; 2]),
        1,
    );
    s["step"] = json!(99);
    env.reset_to_json(&s, 0, &mut obs).unwrap();
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert!(out.terminated && !out.truncated);
    // Without success the 100th step truncates with -1.
    let mut s = push_state(
        &[([-0.5, 0.5], [0.0; 2]), ([-0.5, -0.5], [0.0; 2])],
        ([0.0, 0.0], [0.0; 2]),
        1,
    );
    s["step"] = json!(99);
    env.reset_to_json(&s, 0, &mut obs).unwrap();
    let out = env.step(&[0, 0], &mut obs, &mut rew);
    assert!(out.truncated && !out.terminated);
    assert_eq!(out.team_reward, -1.0);
}

#[test]
fn pushing_kinematics_sensitivity_5() {
    // v <- 0.2 v + 5/0.4*0.1 = 0.2 v + 1.25: v 1.25, 1.5, 1.55; x from -0.5: -0.375, -0.225,
    // -0.07.
    let (mut env, mut obs, mut rew) = pushing_at(
        &[([-0.5, 0.0], [0.0; 2]), ([0.5, 0.9], [0.0; 2])],
        ([0.5, -0.5], [0.0; 2]),
        3,
    );
    for (v, x) in [(1.25, -0.375), (1.5, -0.225), (1.55, -0.07)] {
        env.step(&[1, 0], &mut obs, &mut rew);
        close(env.world().entities[0].vel[0], v, "v");
        close(env.world().entities[0].pos[0], x, "x");
        assert_row(&obs[..4], &[x, 0.0, v, 0.0], "own state");
    }
    // The object never moves without contact.
    let obj = &env.world().entities[2];
    close(obj.pos[0], 0.5, "object x");
    close(obj.pos[1], -0.5, "object y");
    close(obj.vel[0], 0.0, "object vx");
    close(obj.vel[1], 0.0, "object vy");
}

#[test]
fn pushing_clamp_walls() {
    // Agent at (0.9,0) pushing +x: v = 1.25, temp 1.025, 1.025 + 0.04 > 1: x = 0.96, v = 0.
    let (mut env, mut obs, mut rew) = pushing_at(
        &[([0.9, 0.0], [0.0; 2]), ([-0.9, 0.0], [0.0; 2])],
        ([0.0, 0.5], [0.0; 2]),
        0,
    );
    env.step(&[1, 2], &mut obs, &mut rew);
    let es = &env.world().entities;
    close(es[0].pos[0], 0.96, "east clamp");
    assert_eq!(es[0].vel[0], 0.0);
    // Agent 1 at (-0.9,0) pushing -x: temp -1.025 - 0.04 < -1: x = -0.96.
    close(es[1].pos[0], -0.96, "west clamp");
    assert_eq!(es[1].vel[0], 0.0);
    // y walls.
    let (mut env, mut obs, mut rew) = pushing_at(
        &[([0.0, 0.9], [0.0; 2]), ([0.3, -0.9], [0.0; 2])],
        ([-0.5, 0.0], [0.0; 2]),
        0,
    );
    env.step(&[3, 4], &mut obs, &mut rew);
    close(env.world().entities[0].pos[1], 0.96, "+y clamp");
    close(env.world().entities[1].pos[1], -0.96, "-y clamp");
    // The object (radius 0.15) coasting into the wall: v 5 -> 1, temp 0.9 + 0.15 > 1: 0.85.
    // With v 2 -> 0.4: temp 0.84 + 0.15 = 0.99: free, x = 0.84.
    for (v0, x) in [(5.0, 0.85), (2.0, 0.84)] {
        let (mut env, mut obs, mut rew) = pushing_at(
            &[([-0.5, 0.5], [0.0; 2]), ([-0.5, -0.5], [0.0; 2])],
            ([0.8, 0.0], [v0, 0.0]),
            3,
        );
        env.step(&[0, 0], &mut obs, &mut rew);
        close(
            env.world().entities[2].pos[0],
            x,
            &format!("object from v {v0}"),
        );
    }
    // The clamp also pulls an entity that starts outside back to 1 - size.
    let (mut env, mut obs, mut rew) = pushing_at(
        &[([1.5, 0.0], [0.0; 2]), ([-0.5, -0.5], [0.0; 2])],
        ([0.0, 0.5], [0.0; 2]),
        3,
    );
    env.step(&[0, 0], &mut obs, &mut rew);
    close(env.world().entities[0].pos[0], 0.96, "pulled back inside");
}

#[test]
fn pushing_agent_moves_the_object_by_contact() {
    // Agent on the object's left on the same line pushes +x: the object gains +x speed and
    // never leaves y = 0.
    let (mut env, mut obs, mut rew) = pushing_at(
        &[([-0.3, 0.0], [0.0; 2]), ([-0.5, 0.8], [0.0; 2])],
        ([0.0, 0.0], [0.0; 2]),
        2,
    );
    for _ in 0..8 {
        env.step(&[1, 0], &mut obs, &mut rew);
    }
    let obj = &env.world().entities[2];
    assert!(obj.pos[0] > 0.01, "object x {}", obj.pos[0]);
    assert!(obj.vel[0] > 0.0);
    close(obj.pos[1], 0.0, "object y");
    // The agent never passes through the object (radii 0.04 + 0.15).
    assert!(obj.pos[0] - env.world().entities[0].pos[0] > 0.05);
}

#[test]
fn pushing_reset_distribution() {
    let (mut env, mut obs, _) = pushing(2);
    let mut corners = [0usize; 4];
    let n = 4000;
    for seed in 0..n {
        env.reset(seed, &mut obs);
        let es = &env.world().entities;
        for a in &es[..2] {
            for v in a.pos {
                assert!(
                    (-0.96..=0.96).contains(&v),
                    "seed {seed}: agent at {:?}",
                    a.pos
                );
            }
            assert_eq!(a.vel, [0.0, 0.0]);
        }
        let obj = es[2].pos;
        for v in obj {
            assert!(
                (-0.85..=0.85).contains(&v),
                "seed {seed}: object at {obj:?}"
            );
        }
        let c = env.corner();
        assert_eq!(es[3].pos, CORNERS[c]);
        let d = ((obj[0] - CORNERS[c][0]).powi(2) + (obj[1] - CORNERS[c][1]).powi(2)).sqrt();
        assert!(
            d > 1.0 && d < 2.0,
            "seed {seed}: object-corner distance {d}"
        );
        corners[c] += 1;
        // The landmark entry of each observation agrees with the corner.
        for i in 0..2 {
            let a = es[i].pos;
            let dl = ((a[0] - CORNERS[c][0]).powi(2) + (a[1] - CORNERS[c][1]).powi(2)).sqrt();
            let want = if dl <= 1.1 {
                [1.0, (c + 1) as f64]
            } else {
                [0.0, 0.0]
            };
            assert_row(&obs[i * 16 + 14..i * 16 + 16], &want, "landmark entry");
        }
    }
    // Corners uniform: 1000 ± 100.
    assert!(
        corners.iter().all(|&k| (900..=1100).contains(&k)),
        "{corners:?}"
    );
}

#[test]
fn pushing_bad_states_are_errors() {
    let (mut env, mut obs, _) = pushing(2);
    let good = push_state(
        &[([-0.5, 0.5], [0.0; 2]), ([-0.5, -0.5], [0.0; 2])],
        ([0.0, 0.0], [0.0; 2]),
        1,
    );
    assert!(env.reset_to_json(&good, 0, &mut obs).is_ok());
    let mut bads = Vec::new();
    let mut off_corner = good.clone();
    off_corner["landmarks"] = json!([{"pos": [0.9, -1.0]}]);
    bads.push(off_corner);
    let mut no_obj = good.clone();
    no_obj.as_object_mut().unwrap().remove("objects");
    bads.push(no_obj);
    let mut two_obj = good.clone();
    two_obj["objects"] = json!([{"pos": [0.0, 0.0]}, {"pos": [0.1, 0.0]}]);
    bads.push(two_obj);
    let mut one_agent = good.clone();
    one_agent["agents"].as_array_mut().unwrap().pop();
    bads.push(one_agent);
    let mut two_lm = good.clone();
    two_lm["landmarks"] = json!([{"pos": [1.0, -1.0]}, {"pos": [1.0, 1.0]}]);
    bads.push(two_lm);
    let mut foreign = good.clone();
    foreign["goal_landmark"] = json!(0);
    bads.push(foreign);
    let mut late = good.clone();
    late["step"] = json!(1000);
    bads.push(late);
    bads.push(json!(null));
    bads.push(json!({"agents": 3}));
    for (k, bad) in bads.iter().enumerate() {
        match env.reset_to_json(bad, 0, &mut obs) {
            Err(EnvError::BadState { .. }) => {}
            other => panic!("case {k}: expected BadState, got {other:?} for {bad}"),
        }
    }
    // A rejected state leaves a usable environment.
    let mut rew = vec![0.0; 2];
    env.reset(1, &mut obs);
    env.step(&[1, 2], &mut obs, &mut rew);
    assert!(obs.iter().all(|v| v.is_finite()));
}

#[test]
fn thesis_contact_force_margin_5e3_and_epsilon_denominator() {
    // Placement agents (radius 0.045) 0.05 apart, no action. pen = 0.005·softplus(8) =
    // 0.0400016770; F on agent 0 = 100·(−0.05)/(0.05 + 1e-6)·pen = −4.0000877;
    // v = F/0.4·0.1 = −1.0000219, x = −0.10000219; agent 1 mirrors it from 0.05.
    let (mut env, mut obs, mut rew) =
        placement_at(&[([0.0, 0.3], [0.0; 2]), ([0.05, 0.3], [0.0; 2])]);
    env.step(&[0, 0], &mut obs, &mut rew);
    let es = &env.world().entities;
    assert!(
        (es[0].vel[0] - (-1.000_021_925_358_104_6)).abs() < 1e-12,
        "{}",
        es[0].vel[0]
    );
    assert!((es[0].pos[0] - (-0.100_002_192_535_810_47)).abs() < 1e-12);
    assert!((es[1].pos[0] - 0.150_002_192_535_810_5).abs() < 1e-12);
    // Box pushing: agent (r 0.04) touching the object (r 0.15) at 0.15: pen = 0.005·softplus(8);
    // the agent (mass 0.4) gets −1.0000353 and the object (mass 1) +0.4000141.
    let (mut env, mut obs, mut rew) = pushing_at(
        &[([0.0, 0.0], [0.0; 2]), ([-0.5, 0.8], [0.0; 2])],
        ([0.15, 0.0], [0.0; 2]),
        2,
    );
    env.step(&[0, 0], &mut obs, &mut rew);
    let es = &env.world().entities;
    assert!(
        (es[0].vel[0] - (-1.000_035_258_894_886_4)).abs() < 1e-9,
        "{}",
        es[0].vel[0]
    );
    assert!(
        (es[2].vel[0] - 0.400_014_103_557_954_6).abs() < 1e-9,
        "{}",
        es[2].vel[0]
    );
}

#[test]
fn placement_render_paints_buttons_in_the_thesis_colours() {
    // Agents parked away from the buttons; each button's centre pixel is its RGB colour
    // (orange (213,94,0), blue (86,180,232), yellow (236,224,50) after ×255 rounding).
    let (env, _, _) = placement_at(&[([-0.9, 0.0], [0.0; 2]), ([0.9, 0.0], [0.0; 2])]);
    let f = env.render();
    let colours = [ORANGE, BLUE, YELLOW, YELLOW, ORANGE, BLUE];
    let to8 = |c: f64| (c * 255.0).round() as u8;
    // The frame is square and shows at least [-1, 1]²: map by its own size.
    let side = f.width as f64;
    assert_eq!(f.width, f.height);
    for (p, c) in LAYOUT.iter().zip(colours) {
        // Arena view: half-width 1.05 around the origin, y up.
        let s = side / 2.1;
        let (x, y) = ((p[0] + 1.05) * s, (1.05 - p[1]) * s);
        let px = f.pixel(x as u32, y as u32).unwrap();
        assert_eq!(
            (px.0, px.1, px.2),
            (to8(c[0]), to8(c[1]), to8(c[2])),
            "button at {p:?}"
        );
    }
}
