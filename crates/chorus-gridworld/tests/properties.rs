//! Property tests: under random action sequences both grid worlds keep their invariants, and a
//! replay from an explicit state reproduces the episode bit for bit.

use chorus_env::Env;
use chorus_gridworld::predator_prey::NOOP;
use chorus_gridworld::{
    ClimbingGrid, ClimbingGridConfig, PredatorPrey, PredatorPreyConfig, PREDATOR_PREY_PRESETS,
};
use proptest::prelude::*;

/// One recorded step: observations, rewards, flags, prey moves.
type Record = (Vec<f32>, Vec<f32>, f32, bool, bool, Vec<usize>);

fn check_pp_invariants(env: &PredatorPrey, obs: &[f32]) -> Result<(), TestCaseError> {
    let cfg = env.config();
    let [h, w] = cfg.grid_shape;
    let mut occupied = vec![false; h * w];
    let mut mark = |[r, c]: [usize; 2]| -> Result<(), TestCaseError> {
        prop_assert!(r < h && c < w, "[{r},{c}] outside {h}x{w}");
        prop_assert!(!occupied[r * w + c], "two entities on [{r},{c}]");
        occupied[r * w + c] = true;
        Ok(())
    };
    for i in 0..cfg.n_agents {
        mark(env.agent_pos(i))?;
    }
    for j in 0..cfg.n_preys {
        if env.prey_alive()[j] {
            mark(env.prey_pos(j))?;
        } else {
            let [r, c] = env.prey_pos(j);
            prop_assert!(r < h && c < w);
        }
    }
    let d = env.spec().obs_stride;
    prop_assert_eq!(obs.len(), cfg.n_agents * d);
    let n_alive = env.prey_alive().iter().filter(|&&a| a).count();
    for i in 0..cfg.n_agents {
        let row = &obs[i * d..(i + 1) * d];
        let [r, c] = env.agent_pos(i);
        prop_assert_eq!(row[0], (r as f64 / (h - 1) as f64) as f32);
        prop_assert_eq!(row[1], (c as f64 / (w - 1) as f64) as f32);
        let window = &row[2..27];
        prop_assert!(window.iter().all(|&v| v == 0.0 || v == 1.0 || v == 2.0));
        prop_assert_eq!(window[12], 0.0);
        let seen_preys = window.iter().filter(|&&v| v == 1.0).count();
        prop_assert!(seen_preys <= n_alive);
        if d == 28 {
            prop_assert_eq!(row[27], (env.step_count() as f64 / 100.0) as f32);
        }
    }
    Ok(())
}

/// Runs `actions` from the env's current state, checking invariants; returns the records.
fn run_pp(
    env: &mut PredatorPrey,
    actions: &[Vec<usize>],
    scripted: Option<&[Vec<usize>]>,
) -> Result<Vec<Record>, TestCaseError> {
    let n = env.config().n_agents;
    let mut obs = vec![0.0; env.spec().obs_len()];
    let mut rew = vec![0.0; n];
    let (lo, hi) = env.config().reward_bounds();
    let mut out = Vec::new();
    for (t, a) in actions.iter().enumerate() {
        let a = &a[..n];
        let o = match scripted {
            Some(s) => env.step_scripted(a, &s[t], &mut obs, &mut rew).unwrap(),
            None => env.step(a, &mut obs, &mut rew),
        };
        prop_assert!(o.team_reward as f64 >= lo - 1e-6 && o.team_reward as f64 <= hi + 1e-6);
        prop_assert!(rew.iter().all(|&x| x == o.team_reward));
        prop_assert!(!(o.terminated && o.truncated));
        prop_assert_eq!(o.terminated, env.prey_alive().iter().all(|&a| !a));
        check_pp_invariants(env, &obs)?;
        out.push((
            obs.clone(),
            rew.clone(),
            o.team_reward,
            o.terminated,
            o.truncated,
            env.last_prey_moves().to_vec(),
        ));
        if o.done() {
            break;
        }
    }
    Ok(out)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    #[test]
    fn predator_prey_invariants_and_replay(
        preset in 0usize..PREDATOR_PREY_PRESETS.len(),
        seed in any::<u64>(),
        replay_seed in any::<u64>(),
        actions in prop::collection::vec(prop::collection::vec(0usize..5, 4), 1..120),
    ) {
        let cfg = PredatorPreyConfig::preset(PREDATOR_PREY_PRESETS[preset]).unwrap();
        let mut env = PredatorPrey::new(cfg.clone()).unwrap();
        let mut obs = vec![0.0; env.spec().obs_len()];
        env.reset(seed, &mut obs);
        check_pp_invariants(&env, &obs)?;
        let [h, w] = cfg.grid_shape;
        for [r, c] in (0..cfg.n_agents).map(|i| env.agent_pos(i))
            .chain((0..cfg.n_preys).map(|j| env.prey_pos(j)))
        {
            prop_assert!(r < h - 1 && c < w - 1, "reset used the last row/column");
        }
        let start = env.state_json();
        // From an explicit state with a given seed: sampled episode.
        env.reset_to_json(&start, replay_seed, &mut obs).unwrap();
        let first = run_pp(&mut env, &actions, None)?;
        // Same state, same seed: bit-for-bit identical.
        let mut again = PredatorPrey::new(cfg.clone()).unwrap();
        let mut obs2 = vec![0.0; again.spec().obs_len()];
        again.reset_to_json(&start, replay_seed, &mut obs2).unwrap();
        prop_assert_eq!(&obs, &obs2);
        let second = run_pp(&mut again, &actions, None)?;
        prop_assert_eq!(&first, &second);
        // Replaying the recorded prey moves with a different seed reproduces it too.
        let moves: Vec<Vec<usize>> = first.iter().map(|r| r.5.clone()).collect();
        let mut scripted = PredatorPrey::new(cfg).unwrap();
        scripted.reset_to_json(&start, replay_seed ^ 0x5555, &mut obs2).unwrap();
        let third = run_pp(&mut scripted, &actions[..moves.len()], Some(&moves))?;
        prop_assert_eq!(&first, &third);
        // A mid-episode state restores exactly.
        let mid = scripted.state_json();
        let mut restored = PredatorPrey::from_preset(PREDATOR_PREY_PRESETS[preset]).unwrap();
        restored.reset_to_json(&mid, 0, &mut obs2).unwrap();
        prop_assert_eq!(restored.state_json(), mid);
        prop_assert_eq!(&obs2, &first.last().unwrap().0);
    }

    #[test]
    fn climbing_grid_invariants_and_replay(
        n_agents in 2usize..7,
        d in 2usize..60,
        c_plus in 0.0f64..60.0,
        seed in any::<u64>(),
        actions in prop::collection::vec(prop::collection::vec(0usize..3, 6), 1..80),
    ) {
        let cfg = ClimbingGridConfig { n_agents, d, c_plus, ..Default::default() };
        let mut env = ClimbingGrid::new(cfg.clone()).unwrap();
        let mut obs = vec![0.0; env.spec().obs_len()];
        let mut rew = vec![0.0; n_agents];
        env.reset(seed, &mut obs);
        let start = env.state_json();
        let hi = cfg.r_plus.max(cfg.r_minus);
        let lo = cfg.r_minus - cfg.c_minus * 100.0 * n_agents as f64;
        let mut first = Vec::new();
        for (t, a) in actions.iter().enumerate() {
            let before = env.positions().to_vec();
            let o = env.step(&a[..n_agents], &mut obs, &mut rew);
            for (i, (&p, &q)) in before.iter().zip(env.positions()).enumerate() {
                prop_assert!(q < d);
                let want = match a[i] { 0 => (p + 1).min(d - 1), 1 => p.saturating_sub(1), _ => p };
                prop_assert_eq!(q, want);
            }
            prop_assert!(obs.iter().sum::<f32>() == n_agents as f32);
            prop_assert!(o.team_reward.is_finite());
            prop_assert!(o.team_reward as f64 <= hi + 1e-4 && o.team_reward as f64 >= lo - 1e-4);
            prop_assert!(!o.terminated);
            prop_assert_eq!(o.truncated, t + 1 >= d);
            first.push((obs.clone(), o));
            if o.truncated { break; }
        }
        let mut again = ClimbingGrid::new(cfg).unwrap();
        again.reset_to_json(&start, 1, &mut obs).unwrap();
        for (t, a) in actions.iter().take(first.len()).enumerate() {
            let o = again.step(&a[..n_agents], &mut obs, &mut rew);
            prop_assert_eq!(&(obs.clone(), o), &first[t]);
        }
    }
}

#[test]
fn predator_prey_episodes_eventually_end_and_noop_rows_keep_agents_still() {
    let mut env = PredatorPrey::from_preset("magym-5x5").unwrap();
    let mut obs = vec![0.0; env.spec().obs_len()];
    let mut rew = vec![0.0; 2];
    env.reset(1, &mut obs);
    let pos: Vec<_> = (0..2).map(|i| env.agent_pos(i)).collect();
    let mut steps = 0;
    loop {
        steps += 1;
        let o = env.step(&[NOOP, NOOP], &mut obs, &mut rew);
        assert_eq!(pos, (0..2).map(|i| env.agent_pos(i)).collect::<Vec<_>>());
        if o.done() {
            break;
        }
    }
    assert!(steps <= 100);
}
