//! Invariants of every registered environment and preset under random play (proptest):
//! - observations: finite, stride padding zero, buffers of the spec's length;
//! - rewards: finite and inside the registry's documented [`chorus_zoo::RewardBounds`]; the team
//!   reward equals the shared reward, or the mean of per-agent rewards where the task has them;
//! - positions stay in the grid (grid worlds) or the walled arena (placement, box pushing);
//! - replay: `state_json` → `reset_to_json` reproduces the observations of that moment, and the
//!   same actions from the same state and seed reproduce the rest of the episode bit for bit;
//! - `try_step` rejects a wrong action count, an out-of-range action and wrong buffers;
//! - a batch steps identically on any thread count.

use chorus_env::batch::VecEnv;
use chorus_env::{Env, Rng};
use chorus_zoo::{list, make, EnvInfo};
use proptest::prelude::*;
use serde_json::Value;

fn all() -> Vec<EnvInfo> {
    list()
}

fn actions_for(env: &dyn Env, raw: &[u64], t: usize) -> Vec<usize> {
    let s = env.spec();
    (0..s.n_agents)
        .map(|i| (raw[(t * s.n_agents + i) % raw.len()] % s.n_actions[i] as u64) as usize)
        .collect()
}

/// One step's record, as bits, for exact comparison.
#[derive(Debug, PartialEq)]
struct Rec {
    obs: Vec<u32>,
    rewards: Vec<u32>,
    team: u32,
    terminated: bool,
    truncated: bool,
}

fn bits(x: &[f32]) -> Vec<u32> {
    x.iter().map(|v| v.to_bits()).collect()
}

fn check_positions(info: &EnvInfo, state: &Value) -> Result<(), TestCaseError> {
    let agents = state["agents"].as_array();
    match info.name {
        "predator_prey" => {
            let shape: Vec<usize> = match info.preset {
                "thesis-9x9" => vec![9, 9],
                "magym-5x5" => vec![5, 5],
                "magym-7x7" => vec![7, 7],
                _ => vec![15, 15],
            };
            for key in ["agents", "preys"] {
                for p in state[key].as_array().expect("positions") {
                    let r = p[0].as_u64().unwrap() as usize;
                    let c = p[1].as_u64().unwrap() as usize;
                    prop_assert!(
                        r < shape[0] && c < shape[1],
                        "{key} at {p} outside {shape:?}"
                    );
                }
            }
        }
        "climbing_grid" => {
            for p in agents.expect("agents") {
                prop_assert!(p.as_u64().unwrap() < 40, "cell {p} outside 0..40");
            }
        }
        "coordinated_placement" | "box_pushing" => {
            for a in agents.expect("agents") {
                for k in 0..2 {
                    let x = a["pos"][k].as_f64().unwrap();
                    prop_assert!(x.abs() <= 1.0 + 1e-9, "agent at {a} outside the walls");
                }
            }
        }
        _ => {}
    }
    Ok(())
}

fn run_case(info: &EnvInfo, seed: u64, raw: &[u64], cut: usize) -> Result<(), TestCaseError> {
    let mut env = make(info.name, Some(info.preset)).unwrap();
    let spec = env.spec().clone();
    let stride = spec.obs_stride;
    let mut obs = vec![0.0f32; spec.obs_len()];
    let mut rew = vec![0.0f32; spec.n_agents];
    env.reset(seed, &mut obs);
    let steps = raw.len() / spec.n_agents.max(1) + 1;
    let mut snapshots = Vec::new();
    let mut recs = Vec::new();
    for t in 0..steps {
        snapshots.push((env.state_json(), bits(&obs)));
        let a = actions_for(&*env, raw, t);
        let out = env.step(&a, &mut obs, &mut rew);
        // Observations: finite, padding zero.
        for i in 0..spec.n_agents {
            let row = &obs[i * stride..(i + 1) * stride];
            prop_assert!(
                row.iter().all(|x| x.is_finite()),
                "{} obs {row:?}",
                info.name
            );
            prop_assert!(row[spec.obs_dims[i]..].iter().all(|&x| x == 0.0));
        }
        // Rewards.
        let b = info.reward_bounds;
        for &r in &rew {
            prop_assert!(
                b.contains(r),
                "{}/{} reward {r} outside {b:?}",
                info.name,
                info.preset
            );
        }
        prop_assert!(
            b.contains(out.team_reward),
            "team {} outside {b:?}",
            out.team_reward
        );
        if spec.per_agent_rewards {
            let mean = rew.iter().map(|&r| r as f64).sum::<f64>() / rew.len() as f64;
            prop_assert!((mean - out.team_reward as f64).abs() <= 1e-4 * (1.0 + mean.abs()));
        } else {
            prop_assert!(rew.iter().all(|&r| r == out.team_reward));
        }
        prop_assert!(
            !(out.terminated && out.truncated),
            "{} both flags",
            info.name
        );
        check_positions(info, &env.state_json())?;
        recs.push(Rec {
            obs: bits(&obs),
            rewards: bits(&rew),
            team: out.team_reward.to_bits(),
            terminated: out.terminated,
            truncated: out.truncated,
        });
        if out.done() {
            break;
        }
    }
    // Replay from the snapshot: the state restores the observations of that moment, and from
    // the same state and seed the same actions give the same steps. The original env is
    // restored from its own snapshot too, so that both runs use the same generator seed.
    let cut = cut % recs.len();
    let tail = &recs[cut..];
    let (state, obs_at_cut) = snapshots.swap_remove(cut);
    let replay = |env: &mut Box<dyn Env>| -> Result<Vec<Rec>, TestCaseError> {
        let mut obs = vec![0.0f32; spec.obs_len()];
        let mut rew = vec![0.0f32; spec.n_agents];
        env.reset_to_json(&state, seed ^ 77, &mut obs)
            .map_err(|e| TestCaseError::fail(format!("{}: own state rejected: {e}", info.name)))?;
        prop_assert_eq!(
            &bits(&obs),
            &obs_at_cut,
            "{} obs after reset_to_json",
            info.name
        );
        prop_assert_eq!(&env.state_json(), &state, "{} state round trip", info.name);
        let mut out = Vec::new();
        for t in cut..cut + tail.len() {
            let a = actions_for(&**env, raw, t);
            let o = env.step(&a, &mut obs, &mut rew);
            out.push(Rec {
                obs: bits(&obs),
                rewards: bits(&rew),
                team: o.team_reward.to_bits(),
                terminated: o.terminated,
                truncated: o.truncated,
            });
        }
        Ok(out)
    };
    let first = replay(&mut env)?;
    let mut fresh = make(info.name, Some(info.preset)).unwrap();
    let second = replay(&mut fresh)?;
    prop_assert_eq!(&first, &second, "{} replay differs", info.name);
    // The original episode itself is reproduced where the task has no randomness after reset.
    if info.name != "predator_prey" {
        prop_assert_eq!(
            &first[..],
            tail,
            "{} replay differs from the original",
            info.name
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, ..ProptestConfig::default() })]

    #[test]
    fn invariants_and_replay(
        k in 0usize..1000,
        seed in any::<u64>(),
        raw in prop::collection::vec(any::<u64>(), 1..400),
        cut in 0usize..1000,
    ) {
        let envs = all();
        let info = &envs[k % envs.len()];
        run_case(info, seed, &raw, cut)?;
    }
}

#[test]
fn every_preset_is_covered_by_a_full_episode() {
    // The proptest samples presets; this runs each one once to the end of an episode.
    for info in all() {
        let raw: Vec<u64> = {
            let mut r = Rng::new(1);
            (0..info.max_steps * info.n_agents + 1)
                .map(|_| r.next_u64())
                .collect()
        };
        run_case(&info, 3, &raw, info.max_steps / 2)
            .unwrap_or_else(|e| panic!("{}/{}: {e}", info.name, info.preset));
    }
}

#[test]
fn try_step_rejects_bad_input() {
    for info in all() {
        let mut env = make(info.name, Some(info.preset)).unwrap();
        let spec = env.spec().clone();
        let mut obs = vec![0.0f32; spec.obs_len()];
        let mut rew = vec![0.0f32; spec.n_agents];
        env.reset(0, &mut obs);
        let ok = vec![0usize; spec.n_agents];
        let mut long = ok.clone();
        long.push(0);
        assert!(
            env.try_step(&long, &mut obs, &mut rew).is_err(),
            "{}",
            info.name
        );
        assert!(
            env.try_step(&ok[1..], &mut obs, &mut rew).is_err(),
            "{}",
            info.name
        );
        for i in 0..spec.n_agents {
            let mut bad = ok.clone();
            bad[i] = spec.n_actions[i];
            let e = env.try_step(&bad, &mut obs, &mut rew).unwrap_err();
            assert!(e.to_string().contains("out of range"), "{}: {e}", info.name);
        }
        let mut short = vec![0.0f32; spec.obs_len() - 1];
        assert!(env.try_step(&ok, &mut short, &mut rew).is_err());
        assert!(env.try_step(&ok, &mut obs, &mut rew[..0]).is_err());
        // Malformed states are errors, not panics.
        for bad in [
            serde_json::json!(null),
            serde_json::json!({"agents": "x"}),
            serde_json::json!([1, 2, 3]),
            serde_json::json!({"agents": [], "step": 0}),
        ] {
            assert!(
                env.reset_to_json(&bad, 0, &mut obs).is_err(),
                "{}/{} accepted {bad}",
                info.name,
                info.preset
            );
        }
        // Valid input still works afterwards.
        env.reset(0, &mut obs);
        assert!(env.try_step(&ok, &mut obs, &mut rew).is_ok());
    }
}

#[test]
fn batches_are_identical_for_any_thread_count() {
    for info in all() {
        let run = |threads: usize| {
            let mut v: VecEnv<Box<dyn Env>> =
                chorus_zoo::make_batch(info.name, Some(info.preset), None, 5, threads).unwrap();
            // Fixed parallel stepping, so that the pool really steps every copy here.
            v.set_adaptive(false);
            v.reset(11);
            let n = v.n_agents();
            let na = v.spec().n_actions.clone();
            let mut rng = Rng::new(4);
            let mut trace = Vec::new();
            for _ in 0..(2 * info.max_steps).min(120) {
                let a: Vec<usize> = (0..5 * n).map(|k| rng.index(na[k % n])).collect();
                v.step(&a);
                trace.push((
                    bits(v.obs()),
                    bits(v.final_obs()),
                    bits(v.rewards()),
                    v.terminated().to_vec(),
                    v.truncated().to_vec(),
                ));
            }
            trace
        };
        let one = run(1);
        assert_eq!(run(2), one, "{}/{}", info.name, info.preset);
        assert_eq!(run(3), one, "{}/{}", info.name, info.preset);
    }
}

#[test]
fn batches_equal_single_envs_with_the_documented_seeds() {
    // VecEnv::reset(seed): copy b's episodes start from Rng::new(seed).split() (b-th split).
    let b = 3;
    for info in all() {
        let mut v = chorus_zoo::make_batch(info.name, Some(info.preset), None, b, 2).unwrap();
        v.reset(21);
        let n = v.n_agents();
        let ol = v.spec().obs_len();
        let na = v.spec().n_actions.clone();
        let mut master = Rng::new(21);
        let mut streams: Vec<Rng> = (0..b).map(|_| master.split()).collect();
        let mut singles: Vec<Box<dyn Env>> = (0..b)
            .map(|_| make(info.name, Some(info.preset)).unwrap())
            .collect();
        let mut obs = vec![vec![0.0f32; ol]; b];
        let mut rew = vec![0.0f32; n];
        for k in 0..b {
            singles[k].reset(streams[k].next_u64(), &mut obs[k]);
        }
        let mut rng = Rng::new(6);
        for _ in 0..(2 * info.max_steps + 3).min(150) {
            let a: Vec<usize> = (0..b * n).map(|k| rng.index(na[k % n])).collect();
            v.step(&a);
            for k in 0..b {
                let out = singles[k].step(&a[k * n..(k + 1) * n], &mut obs[k], &mut rew);
                let label = format!("{}/{} copy {k}", info.name, info.preset);
                assert_eq!(&v.rewards()[k * n..(k + 1) * n], &rew[..], "{label}");
                assert_eq!(v.team_reward()[k], out.team_reward, "{label}");
                assert_eq!(v.terminated()[k], out.terminated, "{label}");
                assert_eq!(v.truncated()[k], out.truncated, "{label}");
                if out.done() {
                    assert_eq!(&v.final_obs()[k * ol..(k + 1) * ol], &obs[k][..], "{label}");
                    singles[k].reset(streams[k].next_u64(), &mut obs[k]);
                }
                assert_eq!(v.obs_of(k), &obs[k][..], "{label}");
            }
        }
    }
}
