//! Hand-computed cases of ma-gym's Predator-Prey rules (peer-envs §7, seed-code §1.5) and the
//! thesis' observation and oracle (thesis §5.4.1, §5.5.1).

use chorus_env::{Env, EnvError};
use chorus_gridworld::predator_prey::NOOP;
use chorus_gridworld::{ObsVariant, PredatorPrey, PredatorPreyConfig};
use serde_json::json;

const DOWN: usize = 0;
const LEFT: usize = 1;
const UP: usize = 2;
const RIGHT: usize = 3;

struct Run {
    env: PredatorPrey,
    obs: Vec<f32>,
    rew: Vec<f32>,
}

impl Run {
    fn new(preset: &str, state: serde_json::Value) -> Run {
        let mut env = PredatorPrey::from_preset(preset).unwrap();
        let mut obs = vec![0.0; env.spec().obs_len()];
        let rew = vec![0.0; env.spec().n_agents];
        env.reset_to_json(&state, 0, &mut obs).unwrap();
        Run { env, obs, rew }
    }
    /// One step with all preys held still (scripted NOOP).
    fn step(&mut self, actions: &[usize]) -> chorus_env::StepOutcome {
        let still = vec![NOOP; self.env.config().n_preys];
        self.step_with(actions, &still)
    }
    fn step_with(&mut self, actions: &[usize], prey: &[usize]) -> chorus_env::StepOutcome {
        self.env
            .step_scripted(actions, prey, &mut self.obs, &mut self.rew)
            .unwrap()
    }
    fn agents(&self) -> Vec<[usize; 2]> {
        (0..self.env.config().n_agents)
            .map(|i| self.env.agent_pos(i))
            .collect()
    }
    fn row(&self, i: usize) -> &[f32] {
        let d = self.env.spec().obs_stride;
        &self.obs[i * d..(i + 1) * d]
    }
}

fn far_preys() -> serde_json::Value {
    json!([[8, 0], [8, 8]])
}

#[test]
fn sequential_moves_block_on_cells_vacated_later() {
    // Predator 0 wants the cell predator 1 leaves later in the same step: blocked.
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[4, 4], [4, 5], [0, 0], [0, 8]], "preys": far_preys()}),
    );
    let out = r.step(&[RIGHT, RIGHT, NOOP, NOOP]);
    assert_eq!(r.agents()[..2], [[4, 4], [4, 6]]);
    assert_eq!(out.team_reward, (-0.01f64) as f32);
    // Predator 1 can enter the cell predator 0 left earlier in the step.
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[4, 5], [4, 4], [0, 0], [0, 8]], "preys": far_preys()}),
    );
    r.step(&[RIGHT, RIGHT, NOOP, NOOP]);
    assert_eq!(r.agents()[..2], [[4, 6], [4, 5]]);
    // Two predators cannot swap.
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[4, 4], [4, 5], [0, 0], [0, 8]], "preys": far_preys()}),
    );
    r.step(&[RIGHT, LEFT, NOOP, NOOP]);
    assert_eq!(r.agents()[..2], [[4, 4], [4, 5]]);
    // Off-grid moves are ignored; a prey's cell cannot be entered.
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[0, 0], [8, 8], [7, 0], [3, 3]], "preys": [[8, 0], [3, 5]]}),
    );
    r.step(&[UP, RIGHT, DOWN, NOOP]);
    assert_eq!(r.agents()[..3], [[0, 0], [8, 8], [7, 0]]);
    r.step(&[LEFT, DOWN, NOOP, RIGHT]);
    assert_eq!(r.agents(), vec![[0, 0], [8, 8], [7, 0], [3, 4]]);
}

#[test]
fn one_adjacent_predator_costs_half_every_step() {
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[3, 4], [0, 0], [0, 8], [8, 8]], "preys": [[4, 4], [7, 0]]}),
    );
    let want = (-0.01f64 + -0.5) as f32;
    for _ in 0..3 {
        let out = r.step(&[NOOP; 4]);
        assert_eq!(out.team_reward, want);
        assert!(r.rew.iter().all(|&x| x == want));
        assert!(!out.terminated && !out.truncated);
    }
    assert_eq!(r.env.prey_alive(), &[true, true]);
    // A prey with one adjacent predator still moves (here scripted LEFT), and the penalty
    // counts per prey: two preys each with one adjacent predator give -1.0.
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[3, 4], [6, 0], [0, 8], [8, 8]], "preys": [[4, 4], [7, 0]]}),
    );
    let out = r.step_with(&[NOOP; 4], &[LEFT, NOOP]);
    assert_eq!(out.team_reward, (-0.01f64 + -0.5 + -0.5) as f32);
    assert_eq!(r.env.prey_pos(0), [4, 3]);
}

#[test]
fn capture_needs_two_adjacent_predators() {
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[3, 4], [5, 3], [0, 0], [0, 8]], "preys": [[4, 4], [8, 8]]}),
    );
    // Predator 1 moves RIGHT to (5,4): the prey at (4,4) now has 2 adjacent predators.
    let out = r.step(&[NOOP, RIGHT, NOOP, NOOP]);
    assert_eq!(out.team_reward, (-0.01f64 + 5.0) as f32);
    assert!(!out.terminated && !out.truncated);
    assert_eq!(r.env.prey_alive(), &[false, true]);
    assert_eq!(Env::captures(&r.env), Some(1), "the capture is counted");
    // The cell is cleared at once: nobody sees the dead prey, and a predator can enter it.
    for i in 0..4 {
        assert!(
            r.row(i)[2..].iter().all(|&v| v != 1.0),
            "agent {i} sees a dead prey"
        );
    }
    r.step(&[DOWN, NOOP, NOOP, NOOP]);
    assert_eq!(r.env.agent_pos(0), [4, 4]);
    // The dead prey gives no further reward, and state_json keeps it dead.
    let s = r.env.state_json();
    assert_eq!(s["prey_alive"], json!([false, true]));
    assert_eq!(s["step"], json!(2));
}

#[test]
fn two_captures_in_one_step_terminate() {
    // Predator 2 at (4,5) is adjacent to both preys.
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[3, 4], [5, 4], [4, 5], [3, 6]], "preys": [[4, 4], [4, 6]]}),
    );
    let out = r.step(&[NOOP; 4]);
    assert_eq!(out.team_reward, (-0.01f64 + 5.0 + 5.0) as f32);
    assert!(out.terminated && !out.truncated);
    assert_eq!(r.env.prey_alive(), &[false, false]);
    assert_eq!(Env::captures(&r.env), Some(2));
    // A capture and a missed capture in the same step.
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[3, 4], [5, 4], [8, 8], [3, 6]], "preys": [[4, 4], [4, 6]]}),
    );
    let out = r.step(&[NOOP; 4]);
    assert_eq!(out.team_reward, (-0.01f64 + 5.0 + -0.5) as f32);
    assert!(!out.terminated);
}

#[test]
fn truncation_at_max_steps_unless_terminated() {
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[0, 0], [0, 2], [0, 4], [0, 6]], "preys": far_preys(), "step": 98}),
    );
    let out = r.step(&[NOOP; 4]);
    assert!(!out.terminated && !out.truncated);
    let out = r.step(&[NOOP; 4]);
    assert!(!out.terminated && out.truncated);
    assert_eq!(r.env.step_count(), 100);
    // Last prey caught on step 100: terminated, not truncated.
    let mut r = Run::new(
        "thesis-9x9",
        json!({"agents": [[3, 4], [5, 3], [0, 0], [0, 8]], "preys": [[4, 4], [8, 8]],
               "prey_alive": [true, false], "step": 99}),
    );
    let out = r.step(&[NOOP, RIGHT, NOOP, NOOP]);
    assert!(out.terminated && !out.truncated);
}

#[test]
fn reset_avoids_last_row_and_column_and_predator_neighbours() {
    for preset in ["thesis-9x9", "magym-5x5", "magym-7x7", "thesis-15x15-2a"] {
        let mut env = PredatorPrey::from_preset(preset).unwrap();
        let [h, w] = env.config().grid_shape;
        let mut obs = vec![0.0; env.spec().obs_len()];
        let mut seen_row = vec![false; h];
        let mut seen_col = vec![false; w];
        for seed in 0..3000 {
            env.reset(seed, &mut obs);
            let agents: Vec<_> = (0..env.config().n_agents)
                .map(|i| env.agent_pos(i))
                .collect();
            let preys: Vec<_> = (0..env.config().n_preys).map(|j| env.prey_pos(j)).collect();
            let mut all = agents.clone();
            all.extend(&preys);
            for &[r, c] in &all {
                assert!(r < h - 1 && c < w - 1, "{preset} seed {seed}: [{r},{c}]");
                seen_row[r] = true;
                seen_col[c] = true;
            }
            let mut sorted = all.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), all.len(), "{preset} seed {seed}: overlap");
            for p in &preys {
                for a in &agents {
                    let d = p[0].abs_diff(a[0]) + p[1].abs_diff(a[1]);
                    assert!(d > 1, "{preset} seed {seed}: prey {p:?} next to {a:?}");
                }
            }
            assert_eq!(env.prey_alive().iter().filter(|&&a| a).count(), preys.len());
        }
        // Every start row and column except the last is used.
        assert!(seen_row[..h - 1].iter().all(|&s| s), "{preset}");
        assert!(seen_col[..w - 1].iter().all(|&s| s), "{preset}");
    }
}

#[test]
fn magym_observation_layout_element_by_element() {
    // 5x5, agent 0 in the top-left corner: window rows -2..2, cols -2..2 mostly off-grid.
    let mut r = Run::new(
        "magym-5x5",
        json!({"agents": [[0, 0], [1, 1]], "preys": [[1, 2]], "step": 7}),
    );
    let mut want0 = [0.0f32; 28];
    // Prey at (1,2): window row 1+2 = 3, col 2+2 = 4 -> index 19. The other predator is not
    // shown in ma-gym's observation.
    want0[2 + 19] = 1.0;
    want0[27] = (7.0f64 / 100.0) as f32;
    assert_eq!(r.row(0), &want0[..]);
    // Agent 1 at (1,1): [0.25, 0.25]; prey at (1,2) -> window (2, 3) -> index 13.
    let mut want1 = [0.0f32; 28];
    want1[0] = 0.25;
    want1[1] = 0.25;
    want1[2 + 13] = 1.0;
    want1[27] = (7.0f64 / 100.0) as f32;
    assert_eq!(r.row(1), &want1[..]);
    // The time feature counts steps taken.
    r.step(&[NOOP, NOOP]);
    assert_eq!(r.row(0)[27], (8.0f64 / 100.0) as f32);
    // Bottom-right corner of a 7x7 grid: the window's lower-right 2 rows/cols are off-grid (0).
    let r = Run::new(
        "magym-7x7",
        json!({"agents": [[6, 6], [0, 0], [0, 3], [3, 0]], "preys": [[4, 4], [6, 4]]}),
    );
    let mut want = [0.0f32; 28];
    want[0] = 1.0;
    want[1] = 1.0;
    want[2] = 1.0; // (4,4): window (0,0)
    want[2 + 10] = 1.0; // (6,4): window (2,0)
    assert_eq!(r.row(0), &want[..]);
    // Agent at (0,3) in 7x7: col 3/6 = 0.5.
    assert_eq!(r.row(2)[..2], [0.0, 0.5]);
}

#[test]
fn thesis_observation_layout_with_see_agents() {
    let r = Run::new(
        "thesis-9x9",
        json!({"agents": [[0, 8], [1, 7], [2, 8], [8, 0]], "preys": [[0, 6], [5, 5]]}),
    );
    assert_eq!(r.env.spec().obs_dims, vec![27; 4]);
    // Agent 0 at (0,8): rows -2..2 (only 0..2 in grid), cols 6..10 (only 6..8 in grid).
    let mut want = [0.0f32; 27];
    want[0] = 0.0;
    want[1] = 1.0;
    want[2 + 10] = 1.0; // prey (0,6): window (2,0)
    want[2 + 12] = 0.0; // itself
    want[2 + 16] = 2.0; // agent 1 (1,7): window (3,1)
    want[2 + 22] = 2.0; // agent 2 (2,8): window (4,2)
    assert_eq!(r.row(0), &want[..]);
    // Agent 3 at (8,0) sees nothing: only its position.
    let mut want3 = [0.0f32; 27];
    want3[0] = 1.0;
    assert_eq!(r.row(3), &want3[..]);
    // Without see_agents the thesis variant shows preys only.
    let cfg = PredatorPreyConfig {
        see_agents: false,
        ..PredatorPreyConfig::preset("thesis-9x9").unwrap()
    };
    let mut env = PredatorPrey::new(cfg).unwrap();
    let mut obs = vec![0.0; 4 * 27];
    env.reset_to_json(
        &json!({"agents": [[0, 8], [1, 7], [2, 8], [8, 0]], "preys": [[0, 6], [5, 5]]}),
        0,
        &mut obs,
    )
    .unwrap();
    want[2 + 16] = 0.0;
    want[2 + 22] = 0.0;
    assert_eq!(&obs[..27], &want[..]);
}

#[test]
fn oracle_describes_env_observations() {
    let r = Run::new(
        "thesis-9x9",
        json!({"agents": [[2, 2], [4, 4], [6, 6], [0, 8]], "preys": [[1, 1], [7, 7]]}),
    );
    let oracle = r.env.oracle().unwrap();
    let text = |i: usize| {
        let mut buf = vec![0u32; oracle.max_len() + 1];
        oracle.describe(r.row(i), &mut buf);
        oracle.decode(&buf)
    };
    assert_eq!(text(0), "Prey North West");
    assert_eq!(text(1), "");
    assert_eq!(text(2), "Prey South East");
    assert_eq!(text(3), "");
    // Both preys seen by one agent at (4,4) at distance 2: (2,2) and (6,6), row-major.
    let r = Run::new(
        "thesis-9x9",
        json!({"agents": [[4, 4], [0, 4], [8, 4], [4, 0]], "preys": [[2, 2], [6, 6]]}),
    );
    let oracle = r.env.oracle().unwrap();
    let mut buf = [0u32; 7];
    assert_eq!(oracle.describe(r.row(0), &mut buf), 6);
    assert_eq!(buf, [2, 4, 7, 2, 5, 6, 1]);
    assert_eq!(oracle.decode(&buf), "Prey North West Prey South East");
    // Same from the ma-gym observation (with its time feature).
    let r = Run::new(
        "magym-5x5",
        json!({"agents": [[2, 2], [0, 0]], "preys": [[3, 3]]}),
    );
    let o = r.env.prey_oracle();
    // 5x5: row 3 -> 0.75 South, col 3 -> East.
    assert_eq!(o.describe_text(r.row(0)), "Prey South East");
}

#[test]
fn scripted_prey_moves() {
    let state = json!({"agents": [[3, 4], [0, 0], [0, 8], [8, 8]], "preys": [[5, 5], [7, 0]]});
    let mut r = Run::new("thesis-9x9", state.clone());
    // A supplied move bypasses the 5-try rule: prey 0 goes UP to (4,5), then LEFT to (4,4),
    // a cell next to predator 0 at (3,4) that a sampled move would never accept.
    r.step_with(&[NOOP; 4], &[UP, RIGHT]);
    assert_eq!(r.env.prey_pos(0), [4, 5]);
    assert_eq!(r.env.prey_pos(1), [7, 1]);
    let out = r.step_with(&[NOOP; 4], &[LEFT, NOOP]);
    assert_eq!(r.env.prey_pos(0), [4, 4]);
    assert_eq!(out.team_reward, (-0.01f64) as f32);
    // Only into a valid empty cell: UP into predator 0's cell is not executed.
    let out = r.step_with(&[NOOP; 4], &[UP, LEFT]);
    assert_eq!(out.team_reward, (-0.01f64 + -0.5) as f32);
    assert_eq!(r.env.prey_pos(0), [4, 4]);
    assert_eq!(r.env.prey_pos(1), [7, 0]);
    // Off-grid: prey 1 at (7,0) LEFT stays.
    r.step_with(&[NOOP; 4], &[NOOP, LEFT]);
    assert_eq!(r.env.prey_pos(1), [7, 0]);
    assert_eq!(r.env.last_prey_moves(), &[NOOP, LEFT]);
    // A dead prey's entry is ignored (even an out-of-range one).
    let mut r2 = Run::new(
        "thesis-9x9",
        json!({"agents": [[3, 4], [5, 4], [0, 8], [8, 8]], "preys": [[4, 4], [7, 0]],
               "prey_alive": [false, true]}),
    );
    r2.step_with(&[NOOP; 4], &[99, UP]);
    assert_eq!(r2.env.prey_pos(1), [6, 0]);
    assert_eq!(r2.env.last_prey_moves(), &[NOOP, UP]);
    // Wrong length and out-of-range moves are errors, and nothing changes.
    let before = r.env.state_json();
    let (mut o, mut w) = (r.obs.clone(), r.rew.clone());
    assert!(matches!(
        r.env.step_scripted(&[NOOP; 4], &[NOOP], &mut o, &mut w),
        Err(EnvError::BadScriptedMoves { reason, .. })
            if reason == "expected 2 prey moves (one per prey), got 1"
    ));
    assert!(matches!(
        r.env.step_scripted(&[NOOP; 4], &[NOOP, 5], &mut o, &mut w),
        Err(EnvError::BadScriptedMoves { reason, .. })
            if reason == "move 5 of prey 1 is out of range (moves are 0..=4)"
    ));
    assert!(matches!(
        r.env
            .step_scripted(&[NOOP; 3], &[NOOP, NOOP], &mut o, &mut w),
        Err(EnvError::WrongActionCount {
            expected: 4,
            got: 3,
            ..
        })
    ));
    assert!(matches!(
        r.env
            .step_scripted(&[NOOP, NOOP, NOOP, 5], &[NOOP, NOOP], &mut o, &mut w),
        Err(EnvError::ActionOutOfRange { .. })
    ));
    assert_eq!(r.env.state_json(), before);
}

#[test]
fn sampled_prey_moves_avoid_predator_neighbourhoods() {
    // Predator at (2,4) makes only the UP candidate (3,4) unacceptable for the prey at (4,4).
    // P(first accepted draw is DOWN) = 0.175 * (1 - 0.175^5) / (1 - 0.175) = 0.21208...
    let state = json!({"agents": [[2, 4], [0, 0], [0, 8], [8, 8]], "preys": [[4, 4], [8, 0]]});
    let mut env = PredatorPrey::from_preset("thesis-9x9").unwrap();
    let mut obs = vec![0.0; env.spec().obs_len()];
    let mut rew = vec![0.0; 4];
    let mut counts = [0usize; 5];
    let n = 20_000;
    for seed in 0..n {
        env.reset_to_json(&state, seed, &mut obs).unwrap();
        env.step(&[NOOP; 4], &mut obs, &mut rew);
        let m = env.last_prey_moves()[0];
        counts[m] += 1;
        let expect = match m {
            0 => [5, 4],
            1 => [4, 3],
            3 => [4, 5],
            4 => [4, 4],
            _ => panic!("prey accepted UP into a predator's neighbourhood"),
        };
        assert_eq!(env.prey_pos(0), expect);
    }
    let p = 0.175 * (1.0 - 0.175f64.powi(5)) / (1.0 - 0.175);
    for k in [0, 1, 3] {
        let f = counts[k] as f64 / n as f64;
        assert!((f - p).abs() < 0.012, "move {k}: {f} vs {p}");
    }
    let p_noop = 0.3 * (1.0 - 0.175f64.powi(5)) / (1.0 - 0.175) + 0.175f64.powi(5);
    let f = counts[4] as f64 / n as f64;
    assert!((f - p_noop).abs() < 0.012, "noop: {f} vs {p_noop}");
    // Surrounded on every candidate: a prey at (4,4) with predators at (3,3) and (5,5) has
    // predators next to (3,4), (4,3), (5,4), (4,5) but not next to (4,4) itself -> NOOP accepted
    // only; it never moves.
    let state = json!({"agents": [[3, 3], [5, 5], [0, 8], [8, 8]], "preys": [[4, 4], [8, 0]]});
    for seed in 0..500 {
        env.reset_to_json(&state, seed, &mut obs).unwrap();
        env.step(&[NOOP; 4], &mut obs, &mut rew);
        assert_eq!(env.prey_pos(0), [4, 4]);
        assert_eq!(env.last_prey_moves()[0], NOOP);
    }
}

#[test]
fn bad_states_and_configs_are_errors() {
    let mut env = PredatorPrey::from_preset("thesis-9x9").unwrap();
    let mut obs = vec![0.0; env.spec().obs_len()];
    let cases = [
        (
            json!({"agents": [[0, 0]], "preys": [[5, 5], [6, 6]]}),
            "expected 4 agents",
        ),
        (
            json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5]]}),
            "expected 2 preys",
        ),
        (
            json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 9]], "preys": [[5, 5], [6, 6]]}),
            "outside the 9x9 grid",
        ),
        (
            json!({"agents": [[0, 0], [0, 1], [0, 2], [5, 5]], "preys": [[5, 5], [6, 6]]}),
            "both on cell [5, 5]",
        ),
        (
            json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[6, 6], [6, 6]]}),
            "both on cell [6, 6]",
        ),
        (
            json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]],
                   "prey_alive": [true]}),
            "prey_alive has 1 entries",
        ),
        (
            json!({"agents": [[0, 0], [0, 1], [0, 2], [0, 3]], "preys": [[5, 5], [6, 6]],
                   "step": 101}),
            "past max_steps",
        ),
        (
            json!({"agents": [[0, 0], [0, 1], [0, 2], [-1, 3]], "preys": [[5, 5], [6, 6]]}),
            "invalid value",
        ),
        (json!({"agents": [], "prey": []}), "unknown field"),
    ];
    for (state, msg) in cases {
        let e = env.reset_to_json(&state, 0, &mut obs).unwrap_err();
        assert!(matches!(e, EnvError::BadState { .. }), "{e}");
        assert!(e.to_string().contains(msg), "{e} lacks {msg}");
    }
    // A dead prey may share a cell with a predator (its cell is not occupied).
    env.reset_to_json(
        &json!({"agents": [[0, 0], [0, 1], [0, 2], [5, 5]], "preys": [[5, 5], [6, 6]],
                "prey_alive": [false, true]}),
        0,
        &mut obs,
    )
    .unwrap();
    let base = PredatorPreyConfig::preset("thesis-9x9").unwrap();
    let bad = [
        PredatorPreyConfig {
            grid_shape: [1, 9],
            ..base.clone()
        },
        PredatorPreyConfig {
            grid_shape: [4, 4],
            ..base.clone()
        },
        PredatorPreyConfig {
            n_preys: 0,
            ..base.clone()
        },
        PredatorPreyConfig {
            prey_move_probs: [0.2, 0.2, 0.2, 0.2, 0.3],
            ..base.clone()
        },
        PredatorPreyConfig {
            prey_move_probs: [-0.1, 0.3, 0.2, 0.3, 0.3],
            ..base.clone()
        },
        PredatorPreyConfig {
            observation: ObsVariant::Magym,
            ..base.clone()
        },
        PredatorPreyConfig {
            max_steps: 0,
            ..base.clone()
        },
        PredatorPreyConfig {
            agent_view_mask: [7, 7],
            ..base.clone()
        },
        PredatorPreyConfig {
            penalty: f64::INFINITY,
            ..base.clone()
        },
    ];
    for cfg in bad {
        assert!(
            matches!(
                PredatorPrey::new(cfg.clone()),
                Err(EnvError::BadConfig { .. })
            ),
            "{cfg:?}"
        );
    }
    assert!(matches!(
        PredatorPreyConfig::preset("thesis-9x8"),
        Err(EnvError::Unknown { .. })
    ));
}

#[test]
fn presets_and_config_json() {
    let dims = [
        ("thesis-9x9", [9, 9], 4, 2, 27),
        ("thesis-15x15", [15, 15], 4, 2, 27),
        ("thesis-15x15-2a", [15, 15], 2, 2, 27),
        ("magym-5x5", [5, 5], 2, 1, 28),
        ("magym-7x7", [7, 7], 4, 2, 28),
    ];
    for (name, shape, n, m, dim) in dims {
        let cfg = PredatorPreyConfig::preset(name).unwrap();
        assert_eq!(cfg.grid_shape, shape);
        assert_eq!((cfg.n_agents, cfg.n_preys), (n, m));
        assert_eq!(cfg.see_agents, name.starts_with("thesis"));
        let env = PredatorPrey::new(cfg).unwrap();
        assert_eq!(env.spec().obs_dims, vec![dim; n]);
        assert_eq!(env.spec().n_actions, vec![5; n]);
        assert_eq!(env.spec().max_steps, 100);
        assert_eq!(env.spec().state_dim, n * dim);
    }
    assert_eq!(PredatorPreyConfig::preset_names().len(), 5);
    let cfg: PredatorPreyConfig =
        serde_json::from_value(json!({"grid_shape": [7, 7], "n_agents": 4, "n_preys": 2})).unwrap();
    assert_eq!(cfg, PredatorPreyConfig::preset("magym-7x7").unwrap());
    assert_eq!(
        PredatorPreyConfig::default(),
        PredatorPreyConfig::preset("magym-5x5").unwrap()
    );
    assert!(serde_json::from_value::<PredatorPreyConfig>(json!({"grid": [5, 5]})).is_err());
}

#[test]
fn render_draws_predators_preys_and_views() {
    let r = Run::new(
        "thesis-9x9",
        json!({"agents": [[0, 0], [4, 4], [8, 8], [0, 8]], "preys": [[6, 1], [2, 6]],
               "prey_alive": [true, false]}),
    );
    let f = r.env.render();
    let cell = 48; // 560 / 9 = 62, clamped to 48 px
    assert_eq!(f.width, 9 * cell + 1);
    let mid = |r: u32, c: u32| (c * cell + cell / 2, r * cell + cell / 2);
    let (x, y) = mid(4, 4);
    assert_eq!(f.pixel(x, y), Some(chorus_env::Rgb(30, 90, 220)));
    let (x, y) = mid(6, 1);
    assert_eq!(f.pixel(x, y), Some(chorus_env::Rgb(220, 40, 40)));
    // The dead prey's cell (2,6) lies in agent 1's view (rows 2..6, cols 2..6): shaded, not red.
    let (x, y) = mid(2, 6);
    let p = f.pixel(x + 2, y + 2).unwrap();
    assert_ne!(p, chorus_env::Rgb(220, 40, 40));
    assert_ne!(p, chorus_env::Rgb::WHITE);
    // Cell (7,3) is outside every view window: white.
    let (x, y) = mid(7, 3);
    assert_eq!(f.pixel(x + 3, y + 3), Some(chorus_env::Rgb::WHITE));
}
