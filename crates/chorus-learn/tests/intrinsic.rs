//! Intrinsic rewards: E3B's Sherman–Morrison inverse against the explicit inverse, NovelD's
//! first-visit gate, JIM reading the joint observation (LIM the local one), RND learning.

use chorus_learn::intrinsic::e3b::E3b;
use chorus_learn::intrinsic::jim::{IntrinsicAlgo, IntrinsicMode, IntrinsicSet};
use chorus_learn::intrinsic::rnd::Rnd;
use chorus_learn::intrinsic::{Novelty, NoveltyConfig, RewardKind};
use chorus_learn::replay::EpisodeLayout;
use chorus_rng::Rng;

/// Inverse by Gauss–Jordan elimination with partial pivoting (f64).
fn inverse(m: &[f64], k: usize) -> Vec<f64> {
    let mut a = m.to_vec();
    let mut inv = vec![0.0; k * k];
    for i in 0..k {
        inv[i * k + i] = 1.0;
    }
    for c in 0..k {
        let p = (c..k)
            .max_by(|&x, &y| a[x * k + c].abs().total_cmp(&a[y * k + c].abs()))
            .unwrap();
        for j in 0..k {
            a.swap(c * k + j, p * k + j);
            inv.swap(c * k + j, p * k + j);
        }
        let d = a[c * k + c];
        for j in 0..k {
            a[c * k + j] /= d;
            inv[c * k + j] /= d;
        }
        for r in 0..k {
            if r != c {
                let f = a[r * k + c];
                for j in 0..k {
                    a[r * k + j] -= f * a[c * k + j];
                    inv[r * k + j] -= f * inv[c * k + j];
                }
            }
        }
    }
    inv
}

#[test]
fn e3b_sherman_morrison_equals_the_explicit_inverse() {
    let k = 6;
    let ridge = 0.1;
    let mut rng = Rng::new(11);
    let mut e = E3b::new(4, 3, k, 8, 1, 1e-3, ridge, &mut rng).unwrap();
    let mut c = vec![0.0f64; k * k];
    for i in 0..k {
        c[i * k + i] = ridge;
    }
    for step in 0..20 {
        let psi: Vec<f32> = (0..k).map(|_| rng.normal_f32(0.0, 1.0)).collect();
        // b = ψᵀ C⁻¹ ψ with C before this state (eq. 4.3–4.4)
        let cinv = inverse(&c, k);
        let expect: f64 = (0..k)
            .map(|i| {
                (0..k)
                    .map(|j| psi[i] as f64 * cinv[i * k + j] * psi[j] as f64)
                    .sum::<f64>()
            })
            .sum();
        let b = e.bonus_of_embedding(&psi);
        assert!(
            ((b as f64) - expect).abs() <= 1e-5 * (1.0 + expect.abs()),
            "step {step}: {b} vs {expect}"
        );
        for i in 0..k {
            for j in 0..k {
                c[i * k + j] += psi[i] as f64 * psi[j] as f64;
            }
        }
        let explicit = inverse(&c, k);
        for (x, y) in e.inverse_covariance().iter().zip(&explicit) {
            assert!(
                (x - y).abs() <= 1e-6 * (1.0 + y.abs()),
                "step {step}: {x} vs {y}"
            );
        }
    }
    // reset goes back to I/λ
    e.reset();
    for i in 0..k {
        for j in 0..k {
            let want = if i == j { 1.0 / ridge } else { 0.0 };
            assert_eq!(e.inverse_covariance()[i * k + j], want);
        }
    }
}

#[test]
fn e3b_bonus_shrinks_on_revisits() {
    let mut rng = Rng::new(2);
    let mut e = E3b::new(4, 3, 8, 16, 1, 1e-3, 0.1, &mut rng).unwrap();
    e.reset();
    let x = [0.3, -0.2, 0.9, 0.1];
    let first = e.bonus(&x);
    let second = e.bonus(&x);
    assert!(first > 0.0 && second < first / 2.0, "{first} {second}");
}

fn onehot(k: usize, d: usize) -> Vec<f32> {
    let mut v = vec![0.0; d];
    v[k] = 1.0;
    v
}

#[test]
fn noveld_first_visit_gate() {
    let cfg = NoveltyConfig::default();
    let mut rng = Rng::new(4);
    let mut gated = Novelty::new(RewardKind::NovelD { gate: true }, &cfg, 5, 3, &mut rng).unwrap();
    let mut rng = Rng::new(4);
    let mut open = Novelty::new(RewardKind::NovelD { gate: false }, &cfg, 5, 3, &mut rng).unwrap();
    // same networks: identical rewards on first visits, zero on revisits only when gated
    let path = [0, 1, 2, 1, 0, 3, 3];
    gated.reset(&onehot(path[0], 5));
    open.reset(&onehot(path[0], 5));
    let mut seen = vec![path[0]];
    let mut any_positive = false;
    for &s in &path[1..] {
        let x = onehot(s, 5);
        let g = gated.reward(&x);
        let o = open.reward(&x);
        if seen.contains(&s) {
            assert_eq!(g, 0.0, "revisit of {s} was rewarded");
        } else {
            assert_eq!(g, o, "first visit of {s}");
            any_positive |= g > 0.0;
            seen.push(s);
        }
        assert!(o >= 0.0);
    }
    assert!(any_positive, "no first visit was rewarded");
    // a new episode forgets the visits
    gated.reset(&onehot(0, 5));
    let _ = gated.reward(&onehot(4, 5));
    let again = gated.reward(&onehot(1, 5));
    let mut rng = Rng::new(4);
    let mut fresh = Novelty::new(RewardKind::NovelD { gate: true }, &cfg, 5, 3, &mut rng).unwrap();
    fresh.reset(&onehot(0, 5));
    let _ = fresh.reward(&onehot(4, 5));
    assert_eq!(again, fresh.reward(&onehot(1, 5)));
}

#[test]
fn double_timescale_reward_is_llec_times_eec() {
    let cfg = NoveltyConfig {
        hidden: 16,
        embed: 8,
        ..NoveltyConfig::default()
    };
    let xs: Vec<Vec<f32>> = (0..8).map(|k| onehot((k * 3) % 4, 4)).collect();
    let module = |kind| {
        let mut rng = Rng::new(9);
        let mut m = Novelty::new(kind, &cfg, 4, 3, &mut rng).unwrap();
        m.reset(&xs[0]);
        xs[1..].iter().map(|x| m.reward(x)).collect::<Vec<f32>>()
    };
    let full = module(RewardKind::DoubleTimescale {
        llec: true,
        eec: true,
    });
    let llec = module(RewardKind::DoubleTimescale {
        llec: true,
        eec: false,
    });
    // The same networks by hand: a module builds its RND, then its E3B, from one generator.
    let mut rng = Rng::new(9);
    let mut rnd = Rnd::new(4, 8, 16, cfg.rnd_hidden_layers, cfg.lr, &mut rng).unwrap();
    let mut e3b = E3b::new(
        4,
        3,
        8,
        16,
        cfg.e3b_hidden_layers,
        cfg.lr,
        cfg.ridge,
        &mut rng,
    )
    .unwrap();
    let mut last = rnd.novelty(&xs[0]);
    e3b.reset();
    e3b.bonus(&xs[0]);
    let mut nonzero = 0;
    for (t, x) in xs[1..].iter().enumerate() {
        let nov = rnd.novelty(x);
        let n_llec = (nov - 0.5 * last).max(0.0); // eq. 4.6
        last = nov;
        let n_eec = (2.0 * e3b.bonus(x)).sqrt(); // eq. 4.7
        assert!(
            (full[t] - n_llec * n_eec).abs() <= 1e-6 * (1.0 + full[t].abs()),
            "step {t}"
        ); // eq. 4.5
        assert_eq!(llec[t], n_llec, "step {t}: JIM-LLEC is N_LLEC alone");
        nonzero += (full[t] > 0.0) as usize;
    }
    assert!(nonzero > 0, "every reward was zero");
    // JIM-EEC builds only the E3B part, from the start of the generator
    let eec = module(RewardKind::DoubleTimescale {
        llec: false,
        eec: true,
    });
    let mut rng = Rng::new(9);
    let mut e = E3b::new(
        4,
        3,
        8,
        16,
        cfg.e3b_hidden_layers,
        cfg.lr,
        cfg.ridge,
        &mut rng,
    )
    .unwrap();
    e.reset();
    e.bonus(&xs[0]);
    for (t, x) in xs[1..].iter().enumerate() {
        assert_eq!(
            eec[t],
            (2.0 * e.bonus(x)).sqrt(),
            "step {t}: JIM-EEC is sqrt(2b)"
        );
    }
}

#[test]
fn jim_reads_the_joint_observation_and_lim_the_local_one() {
    let layout = EpisodeLayout {
        n_agents: 2,
        obs_dims: vec![3, 3],
        n_actions: vec![3, 3],
        max_len: 5,
    };
    let cfg = NoveltyConfig {
        hidden: 16,
        embed: 8,
        ..NoveltyConfig::default()
    };
    let mut rng = Rng::new(1);
    let mut jim = IntrinsicSet::new(
        IntrinsicAlgo::E2sNoveld,
        IntrinsicMode::Joint,
        &cfg,
        &layout,
        &mut rng,
    )
    .unwrap()
    .unwrap();
    assert!(jim.is_joint());
    assert_eq!(jim.modules().len(), 1);
    assert_eq!(jim.modules()[0].input_dim(), 6);
    assert_eq!(jim.modules()[0].action_dim(), 6);
    let mut rng = Rng::new(1);
    let mut lim = IntrinsicSet::new(
        IntrinsicAlgo::E2sNoveld,
        IntrinsicMode::Local,
        &cfg,
        &layout,
        &mut rng,
    )
    .unwrap()
    .unwrap();
    assert_eq!(lim.modules().len(), 2);
    assert_eq!(lim.modules()[1].input_dim(), 3);
    let obs0 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    // two next observations that differ only in agent 1's part
    let next_a = [0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let next_b = [0.0, 1.0, 0.0, 1.0, 0.0, 0.0];
    let mut ra = [0.0; 2];
    let mut rb = [0.0; 2];
    jim.reset(&obs0, 3);
    jim.rewards(&next_a, 3, &mut ra);
    jim.reset(&obs0, 3);
    jim.rewards(&next_b, 3, &mut rb);
    assert_eq!(ra[0], ra[1], "JIM gives every agent the same reward");
    assert_ne!(
        ra[0], rb[0],
        "JIM's reward must depend on agent 1's observation"
    );
    lim.reset(&obs0, 3);
    lim.rewards(&next_a, 3, &mut ra);
    lim.reset(&obs0, 3);
    lim.rewards(&next_b, 3, &mut rb);
    assert_eq!(ra[0], rb[0], "LIM agent 0 must not see agent 1");
    assert_ne!(ra[1], rb[1]);
}

#[test]
fn rnd_prediction_error_falls_on_trained_states() {
    let mut rng = Rng::new(5);
    let mut rnd = Rnd::new(4, 8, 32, 3, 1e-3, &mut rng).unwrap();
    let xs: Vec<f32> = (0..16 * 4).map(|_| rng.normal_f32(0.0, 1.0)).collect();
    let mask = vec![1.0; 16];
    let before = rnd.novelty(&xs[..4]);
    let first = rnd.train(&xs, &mask).unwrap();
    let mut last = first;
    for _ in 0..300 {
        last = rnd.train(&xs, &mask).unwrap();
    }
    let after = rnd.novelty(&xs[..4]);
    assert!(last < 0.2 * first, "loss {first} -> {last}");
    assert!(after < before, "novelty {before} -> {after}");
    // masked rows do not count: garbage in a masked row leaves the loss unchanged
    let mut junk = xs.clone();
    for v in &mut junk[15 * 4..] {
        *v = 1e3;
    }
    let mut m2 = mask.clone();
    m2[15] = 0.0;
    let mut rng = Rng::new(5);
    let mut a = Rnd::new(4, 8, 32, 3, 1e-3, &mut rng).unwrap();
    let mut rng = Rng::new(5);
    let mut b = Rnd::new(4, 8, 32, 3, 1e-3, &mut rng).unwrap();
    assert_eq!(a.train(&xs, &m2).unwrap(), b.train(&junk, &m2).unwrap());
}

#[test]
fn episode_batched_rewards_equal_step_by_step_rewards() {
    // the trainer computes an episode's rewards in batches (`rewards_steps`); they must be the
    // rewards of calling `rewards` after every step, for every kind and for JIM and LIM
    let layout = EpisodeLayout {
        n_agents: 2,
        obs_dims: vec![5, 5],
        n_actions: vec![3, 3],
        max_len: 12,
    };
    let cfg = NoveltyConfig {
        embed: 8,
        hidden: 32,
        ..NoveltyConfig::default()
    };
    let mut rng = Rng::new(9);
    // a 12-step episode of one-hot cells that revisits some, so NovelD's gate fires
    let cells = [0usize, 1, 2, 1, 0, 3, 4, 4, 3, 2, 1, 0, 4];
    let mut ep_obs = Vec::new();
    let mut env_obs = Vec::new(); // [N, stride = 5] per step
    for (t, &c) in cells.iter().enumerate() {
        let row: Vec<f32> = (0..10)
            .map(|j| {
                if j == c || j == 5 + (c + t) % 5 {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        ep_obs.extend_from_slice(&row);
        env_obs.push(row);
    }
    for algo in [
        IntrinsicAlgo::Rnd,
        IntrinsicAlgo::Noveld,
        IntrinsicAlgo::E3b,
        IntrinsicAlgo::E2sNoveld,
    ] {
        for mode in [IntrinsicMode::Joint, IntrinsicMode::Local] {
            let seed = rng.next_u64();
            let mut a = IntrinsicSet::new(algo, mode, &cfg, &layout, &mut Rng::new(seed))
                .unwrap()
                .unwrap();
            let mut b = IntrinsicSet::new(algo, mode, &cfg, &layout, &mut Rng::new(seed))
                .unwrap()
                .unwrap();
            let len = cells.len() - 1;
            let mut step = vec![0.0f32; len * 2];
            a.reset(&env_obs[0], 5);
            for t in 0..len {
                a.rewards(&env_obs[t + 1], 5, &mut step[t * 2..t * 2 + 2]);
            }
            // the batched path in two pieces, as when an update falls inside an episode
            let mut batched = vec![0.0f32; len * 2];
            b.reset(&env_obs[0], 5);
            b.rewards_steps(&ep_obs, 0, 5, &mut batched);
            b.rewards_steps(&ep_obs, 5, len, &mut batched);
            let zeros = step.iter().filter(|&&r| r == 0.0).count();
            for (x, y) in step.iter().zip(&batched) {
                assert!(
                    (x - y).abs() <= 1e-5 * (1.0 + x.abs()),
                    "{algo:?} {mode:?}: {step:?} vs {batched:?}"
                );
            }
            assert!(zeros < step.len(), "{algo:?} {mode:?}: all rewards zero");
            if algo == IntrinsicAlgo::Noveld {
                assert!(zeros > 0, "the gate should zero revisits");
            }
        }
    }
}

#[test]
fn copies_side_by_side_keep_their_own_episodes() {
    // the on-policy loop steps E environment copies together through one module set
    // (`rewards_copies`), each copy's episodic state kept apart: every copy's rewards must be
    // those of its episode run alone, also when one copy's episode ends and restarts
    let layout = EpisodeLayout {
        n_agents: 2,
        obs_dims: vec![4, 4],
        n_actions: vec![3, 3],
        max_len: 10,
    };
    let cfg = NoveltyConfig {
        embed: 8,
        hidden: 32,
        ..NoveltyConfig::default()
    };
    let stride = 5; // obs_stride > obs_dim: padding must be skipped
                    // joint observation of copy c at step t: one-hot cells that revisit, distinct per copy
    let obs = |c: usize, t: usize| -> Vec<f32> {
        let mut v = vec![0.0; 2 * stride];
        v[(t * (c + 1)) % 3] = 1.0;
        v[stride + (t + c) % 4] = 1.0;
        v[4] = 7.0; // padding slot, ignored
        v
    };
    let (copies, steps, restart) = (3usize, 8usize, 4usize); // copy 1 restarts after step 4
    for algo in [
        IntrinsicAlgo::Noveld,
        IntrinsicAlgo::E3b,
        IntrinsicAlgo::E2sNoveld,
    ] {
        for mode in [IntrinsicMode::Joint, IntrinsicMode::Local] {
            let make = || {
                IntrinsicSet::new(algo, mode, &cfg, &layout, &mut Rng::new(3))
                    .unwrap()
                    .unwrap()
            };
            // side by side
            let mut set = make();
            let mut eps = set.new_episodes(copies);
            let mut shared = make(); // one episodic state for all copies: must differ
            let mut ep_t = vec![0usize; copies];
            for c in 0..copies {
                set.reset_copy(&obs(c, 0), stride, &mut eps, c);
            }
            shared.reset(&obs(0, 0), stride);
            let mut together = vec![vec![]; copies];
            let mut naive = vec![vec![]; copies];
            let mut out = vec![0.0; copies * 2];
            for t in 0..steps {
                let next: Vec<f32> = (0..copies).flat_map(|c| obs(c, ep_t[c] + 1)).collect();
                set.rewards_copies(&next, stride, &mut eps, &mut out);
                for c in 0..copies {
                    together[c].extend_from_slice(&out[c * 2..c * 2 + 2]);
                    let mut r = [0.0; 2];
                    shared.rewards(&next[c * 2 * stride..], stride, &mut r);
                    naive[c].extend_from_slice(&r);
                    ep_t[c] += 1;
                }
                if t == restart {
                    ep_t[1] = 0;
                    set.reset_copy(&obs(1, 0), stride, &mut eps, 1);
                }
            }
            // each copy alone
            for (c, together_c) in together.iter().enumerate() {
                let mut alone = make();
                let mut rewards = Vec::new();
                let mut tt = 0;
                alone.reset(&obs(c, 0), stride);
                for t in 0..steps {
                    let mut r = [0.0; 2];
                    alone.rewards(&obs(c, tt + 1), stride, &mut r);
                    rewards.extend_from_slice(&r);
                    tt += 1;
                    if c == 1 && t == restart {
                        tt = 0;
                        alone.reset(&obs(1, 0), stride);
                    }
                }
                for (x, y) in rewards.iter().zip(together_c) {
                    assert!(
                        (x - y).abs() <= 1e-5 * (1.0 + x.abs()),
                        "{algo:?} {mode:?} copy {c}: {rewards:?} vs {together_c:?}"
                    );
                }
            }
            assert_ne!(
                together, naive,
                "{algo:?} {mode:?}: one shared episodic state should give other rewards"
            );
        }
    }
}

/// The premise of JIM (thesis §4.7.1): a joint position neither agent's own novelty can point
/// at — every agent has been to its cell, never both at once — is novel to the joint module.
/// RND (eq. 4.1) trained on every joint cell of a 6 × 6 game except the 2 × 2 corner: JIM's
/// novelty there stands out, LIM's (each agent's own cell) does not.
#[test]
fn jim_sees_a_joint_hole_that_lim_cannot() {
    const D: usize = 6;
    let layout = EpisodeLayout {
        n_agents: 2,
        obs_dims: vec![D, D],
        n_actions: vec![3, 3],
        max_len: 40,
    };
    let cfg = NoveltyConfig {
        hidden: 32,
        embed: 16,
        lr: 1e-3,
        ..NoveltyConfig::default()
    };
    let hole = |x: usize, y: usize| x < 2 && y < 2;
    let cells: Vec<(usize, usize)> = (0..D)
        .flat_map(|x| (0..D).map(move |y| (x, y)))
        .filter(|&(x, y)| !hole(x, y))
        .collect();
    let rows = cells.len();
    let mut joint = vec![0.0f32; rows * 2 * D];
    let mut obs = vec![vec![0.0f32; rows * D]; 2];
    for (r, &(x, y)) in cells.iter().enumerate() {
        joint[r * 2 * D + x] = 1.0;
        joint[r * 2 * D + D + y] = 1.0;
        obs[0][r * D + x] = 1.0;
        obs[1][r * D + y] = 1.0;
    }
    let (t, b) = (rows - 1, 1);
    let obs_mask = vec![1.0f32; rows];
    let mask = vec![1.0f32; t];
    let actions = vec![vec![0u32; t]; 2];
    let mut sets = [IntrinsicMode::Joint, IntrinsicMode::Local].map(|mode| {
        let mut rng = Rng::new(3);
        IntrinsicSet::new(IntrinsicAlgo::Rnd, mode, &cfg, &layout, &mut rng)
            .unwrap()
            .unwrap()
    });
    // RND's reward is the novelty of the next observation; mean novelty over the hole's
    // cells and over the visited ones (LIM: both agents' entries).
    let novelties = |s: &mut IntrinsicSet| {
        let (mut vis, mut inside) = ((0.0f32, 0), (0.0f32, 0));
        for x in 0..D {
            for y in 0..D {
                let mut o = vec![0.0f32; 2 * D];
                o[x] = 1.0;
                o[D + y] = 1.0;
                let mut out = [0.0f32; 2];
                s.reset(&o, D);
                s.rewards(&o, D, &mut out);
                let acc = if hole(x, y) { &mut inside } else { &mut vis };
                acc.0 += out[0] + out[1];
                acc.1 += 2;
            }
        }
        (inside.0 / inside.1 as f32, vis.0 / vis.1 as f32)
    };
    let before = sets.each_mut().map(&novelties);
    for _ in 0..600 {
        for s in sets.iter_mut() {
            s.train_on(&obs, &joint, &actions, &obs_mask, &mask, t, b)
                .unwrap();
        }
    }
    let after = sets.each_mut().map(novelties);
    // What is left of each novelty after training, in the hole and at the visited cells.
    let left = |k: usize| (after[k].0 / before[k].0, after[k].1 / before[k].1);
    let ((j_hole, j_vis), (l_hole, l_vis)) = (left(0), left(1));
    eprintln!("novelty left: JIM hole {j_hole} visited {j_vis}; LIM hole {l_hole} visited {l_vis}");
    assert!(
        j_hole > 3.0 * j_vis,
        "JIM must keep the hole novel: {j_hole} of its novelty left there, {j_vis} elsewhere"
    );
    assert!(
        l_hole < 0.25 * j_hole,
        "LIM's agents have been to the hole's cells: {l_hole} of its novelty left there against JIM's {j_hole}"
    );
}
