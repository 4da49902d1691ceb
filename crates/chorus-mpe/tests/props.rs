//! Property tests: under random action sequences every particle scenario keeps its invariants
//! (arena bounds for walled tasks, no NaN, observation sizes and padding, reward bounds), and a
//! replay from a saved state with the same actions reproduces the episode bit for bit.

use chorus_env::Env;
use chorus_mpe::*;
use proptest::prelude::*;

fn make(kind: usize) -> Box<dyn Env> {
    match kind {
        0 => Box::new(SimpleSpread::new(Default::default()).unwrap()),
        1 => Box::new(SimpleReference::new(Default::default()).unwrap()),
        2 => Box::new(SpeakerListener::new(Default::default()).unwrap()),
        3 => Box::new(Placement::new(Default::default()).unwrap()),
        _ => Box::new(BoxPushing::new(Default::default()).unwrap()),
    }
}

/// Maps raw random numbers to valid actions for `env`.
fn actions(env: &dyn Env, raw: &[u16]) -> Vec<usize> {
    env.spec()
        .n_actions
        .iter()
        .zip(raw)
        .map(|(&n, &r)| r as usize % n)
        .collect()
}

fn bits(xs: &[f32]) -> Vec<u32> {
    xs.iter().map(|x| x.to_bits()).collect()
}

/// Arena bounds the agents (and object) must stay in, per walled task.
fn check_walls(kind: usize, env: &dyn Env) {
    let st = env.state_json();
    let (size, keys): (f64, &[&str]) = match kind {
        3 => (0.045, &["agents"]),
        4 => (0.04, &["agents"]),
        _ => return,
    };
    for key in keys {
        for body in st[*key].as_array().unwrap() {
            for x in body["pos"].as_array().unwrap() {
                let x = x.as_f64().unwrap();
                assert!(x.abs() <= 1.0 - size + 1e-12, "{key} at {x}");
            }
        }
    }
    if kind == 4 {
        for x in st["objects"][0]["pos"].as_array().unwrap() {
            assert!(x.as_f64().unwrap().abs() <= 1.0 - 0.15 + 1e-12);
        }
    }
}

fn check_rewards(kind: usize, rew: &[f32], team: f32) {
    assert!(team.is_finite());
    match kind {
        0..=2 => assert!(rew.iter().all(|&r| r <= 0.0 && r.is_finite()), "{rew:?}"),
        3 => {
            assert!([0.0, 0.5, 1.0, 2.0, 10.0].contains(&rew[0]), "{rew:?}");
            assert!(rew.iter().all(|&r| r == rew[0]) && team == rew[0]);
        }
        _ => {
            for &r in rew {
                assert!([-3.0, -1.0, 97.0, 99.0].contains(&r), "{rew:?}");
            }
            let mean = rew.iter().sum::<f32>() / rew.len() as f32;
            assert!((team - mean).abs() < 1e-4);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn invariants_hold_under_random_actions(
        kind in 0usize..5,
        seed in any::<u64>(),
        raw in prop::collection::vec(prop::collection::vec(any::<u16>(), 3), 1..130),
    ) {
        let mut env = make(kind);
        let spec = env.spec().clone();
        let mut obs = vec![f32::NAN; spec.obs_len()];
        let mut rew = vec![f32::NAN; spec.n_agents];
        env.reset(seed, &mut obs);
        for r in &raw {
            let a = actions(env.as_ref(), r);
            let out = env.try_step(&a, &mut obs, &mut rew).unwrap();
            prop_assert_eq!(obs.len(), spec.n_agents * spec.obs_stride);
            prop_assert!(obs.iter().all(|x| x.is_finite()));
            for i in 0..spec.n_agents {
                let row = &obs[i * spec.obs_stride..(i + 1) * spec.obs_stride];
                prop_assert!(row[spec.obs_dims[i]..].iter().all(|&x| x == 0.0));
            }
            check_rewards(kind, &rew, out.team_reward);
            check_walls(kind, env.as_ref());
            if kind != 4 {
                prop_assert!(!out.terminated);
            }
            if out.terminated || out.truncated {
                prop_assert!(!(out.terminated && out.truncated));
                env.reset(seed.wrapping_add(1), &mut obs);
            }
        }
    }

    #[test]
    fn replay_from_saved_state_is_bit_exact(
        kind in 0usize..5,
        seed in any::<u64>(),
        warmup in 0usize..20,
        raw in prop::collection::vec(prop::collection::vec(any::<u16>(), 3), 1..40),
    ) {
        let mut env = make(kind);
        let spec = env.spec().clone();
        let mut obs = vec![0.0; spec.obs_len()];
        let mut rew = vec![0.0; spec.n_agents];
        env.reset(seed, &mut obs);
        for t in 0..warmup {
            let a: Vec<usize> = spec.n_actions.iter().map(|&n| (t * 7 + 3) % n).collect();
            if env.step(&a, &mut obs, &mut rew).done() {
                env.reset(seed ^ 1, &mut obs);
            }
        }
        let text = serde_json::to_string(&env.state_json()).unwrap();
        let mut first = Vec::new();
        for r in &raw {
            let a = actions(env.as_ref(), r);
            let out = env.step(&a, &mut obs, &mut rew);
            first.push((bits(&obs), bits(&rew), out.team_reward.to_bits(), out.done()));
            if out.done() { break; }
        }
        let mut again = make(kind);
        let mut obs2 = vec![0.0; spec.obs_len()];
        let state: serde_json::Value = serde_json::from_str(&text).unwrap();
        again.reset_to_json(&state, 0, &mut obs2).unwrap();
        for (r, want) in raw.iter().zip(&first) {
            let a = actions(again.as_ref(), r);
            let out = again.step(&a, &mut obs2, &mut rew);
            let got = (bits(&obs2), bits(&rew), out.team_reward.to_bits(), out.done());
            prop_assert_eq!(&got, want);
        }
    }
}
