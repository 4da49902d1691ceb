//! Learning and bookkeeping checks of IQL, VDN and QMIX: each solves a one-step cooperative
//! game with a unique, easy optimum within a fixed seed budget; TD targets and masks against a
//! hand-computed episode; padding never reaches the loss; every thesis task trains.

use chorus_env::matrix::{MatrixGame, MatrixGameConfig};
use chorus_env::Env;
use chorus_learn::intrinsic::jim::{IntrinsicAlgo, IntrinsicMode};
use chorus_learn::intrinsic::NoveltyConfig;
use chorus_learn::replay::{Batch, EpisodeBuf, EpisodeLayout, EpisodeReplay, Sample, Sampling};
use chorus_learn::value::{
    loss_weights, td_targets, team_rewards, Mixing, QLearner, QmixConfig, ValueConfig,
};
use chorus_learn::{OffPolicySetup, OffPolicyTrainer};
use chorus_rng::Rng;

/// Action A is dominant for both agents: the joint optimum (A, A) = 10 is unique and easy.
const EASY: [[f32; 3]; 3] = [[10.0, 5.0, 5.0], [5.0, 0.0, 0.0], [5.0, 0.0, 0.0]];

fn setup(mixing: Mixing, frames: u64, seed: u64) -> OffPolicySetup {
    OffPolicySetup {
        mixing,
        value: ValueConfig {
            buffer_size: 500,
            eps_start: 1.0,
            eps_end: 0.05,
            eps_frames: frames / 2,
            lr: 5e-3,
            ..ValueConfig::default()
        },
        qmix: QmixConfig::default(),
        intrinsic: IntrinsicAlgo::None,
        intrinsic_mode: IntrinsicMode::Joint,
        novelty: NoveltyConfig::default(),
        beta: 0.0,
        frames,
        seed,
    }
}

#[test]
fn every_learner_solves_an_easy_matrix_game() {
    for mixing in [Mixing::Iql, Mixing::Vdn, Mixing::Qmix] {
        for seed in 1..=3 {
            let env = Box::new(MatrixGame::new("easy", MatrixGameConfig { payoff: EASY }));
            let s = setup(mixing, 1500, seed);
            let mut tr = OffPolicyTrainer::new(env, &s).unwrap();
            while tr.frames() < 1500 {
                tr.train_episode().unwrap();
            }
            let mut eval = MatrixGame::new("easy", MatrixGameConfig { payoff: EASY });
            let st = tr.evaluate(&mut eval, 7);
            assert_eq!(
                st.return_ext, 10.0,
                "{mixing:?} seed {seed}: greedy return {} after 1500 frames",
                st.return_ext
            );
        }
    }
}

#[test]
fn td_targets_by_hand() {
    // rows: a terminal step, a truncated last step, an ordinary step
    let r = [1.0, 2.0, -1.0];
    let terminal = [1.0, 0.0, 0.0];
    let q_next = [100.0, 3.0, 4.0];
    let mut y = Vec::new();
    td_targets(&r, &terminal, &q_next, 0.5, &mut y);
    assert_eq!(y, vec![1.0, 3.5, 1.0]);
    let mut w = Vec::new();
    // T = 2, B = 2: episode 0 has 1 step (then padding), episode 1 has 2
    loss_weights(&[0.5, 1.0], &[1.0, 1.0, 0.0, 1.0], &mut w);
    assert_eq!(w, vec![0.5, 1.0, 0.0, 1.0]);
}

fn layout() -> EpisodeLayout {
    EpisodeLayout {
        n_agents: 2,
        obs_dims: vec![2, 2],
        n_actions: vec![3, 3],
        max_len: 3,
    }
}

/// Episode 0: terminal after 2 steps (then padding); episode 1: truncated at the limit T = 3.
fn two_episodes() -> (EpisodeBuf, EpisodeBuf) {
    let l = layout();
    let mut a = EpisodeBuf::new(&l);
    a.obs
        .extend([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2]);
    a.actions.extend([0, 1, 2, 0]);
    a.r_ext.extend([1.0, 3.0, 5.0, 7.0]);
    a.r_int.extend([0.5, 0.5, 1.0, 2.0]);
    a.terminal.extend([0.0, 1.0]);
    let mut b = EpisodeBuf::new(&l);
    b.obs.extend((0..16).map(|k| k as f32 * 0.05));
    b.actions.extend([1, 1, 2, 2, 0, 0]);
    b.r_ext.extend([-1.0, -1.0, 0.0, 0.0, 2.0, 4.0]);
    b.r_int.extend([0.0; 6]);
    b.terminal.extend([0.0, 0.0, 0.0]);
    (a, b)
}

#[test]
fn replay_batch_masks_terminals_and_team_rewards_by_hand() {
    let (a, b) = two_episodes();
    let mut rep = EpisodeReplay::new(layout(), 4, Sampling::Uniform);
    rep.push(&a);
    rep.push(&b);
    let sample = Sample {
        slots: vec![0, 1],
        weights: vec![1.0, 0.5],
    };
    let mut batch = Batch::default();
    rep.fill(&sample, &mut batch);
    // time-major [T, B]: t0 (e0, e1), t1 (e0, e1), t2 (e0 padded, e1)
    assert_eq!(batch.mask, vec![1.0, 1.0, 1.0, 1.0, 0.0, 1.0]);
    assert_eq!(batch.terminal, vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
    assert_eq!(batch.obs_mask, vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0]);
    assert_eq!(batch.actions[0], vec![0, 1, 2, 2, 0, 0]);
    assert_eq!(batch.actions[1], vec![1, 1, 0, 2, 0, 0]);
    // agent 1's observation of episode 0 at t = 2 is its own pair, at t = 3 padding
    assert_eq!(&batch.obs[1][(2 * 2) * 2..(2 * 2) * 2 + 2], &[1.1, 1.2]);
    assert_eq!(&batch.obs[1][(3 * 2) * 2..(3 * 2) * 2 + 2], &[0.0, 0.0]);
    // joint observation row = [agent 0 obs, agent 1 obs]
    assert_eq!(&batch.joint[4..8], &[0.0, 0.05, 0.1, 0.15]);
    let mut r = Vec::new();
    team_rewards(&batch, 2.0, &mut r);
    // e0 t0: mean(1 + 2·0.5, 3 + 2·0.5) = 3; e1 t0: -1; e0 t1: mean(5+2, 7+4) = 9; e1 t1: 0
    assert_eq!(&r[..4], &[3.0, -1.0, 9.0, 0.0]);
    let mut w = Vec::new();
    loss_weights(&batch.weights, &batch.mask, &mut w);
    assert_eq!(w, vec![1.0, 0.5, 1.0, 0.5, 0.0, 0.5]);
    let mut y = Vec::new();
    td_targets(&r, &batch.terminal, &[10.0; 6], 0.9, &mut y);
    // the terminal step of e0 does not bootstrap; e1's truncated last step does
    assert_eq!(y[2], 9.0);
    assert!((y[5] - (r[5] + 9.0)).abs() < 1e-6);
}

fn learner(mixing: Mixing) -> QLearner {
    let mut rng = Rng::new(3);
    QLearner::new(
        mixing,
        &ValueConfig::default(),
        &QmixConfig::default(),
        &layout(),
        &mut rng,
    )
    .unwrap()
}

#[test]
fn padding_never_reaches_the_loss_and_terminals_do() {
    let (a, b) = two_episodes();
    let mut rep = EpisodeReplay::new(layout(), 4, Sampling::Uniform);
    rep.push(&a);
    rep.push(&b);
    let sample = Sample {
        slots: vec![0, 1],
        weights: vec![1.0, 1.0],
    };
    let mut batch = Batch::default();
    rep.fill(&sample, &mut batch);
    for mixing in [Mixing::Iql, Mixing::Vdn, Mixing::Qmix] {
        let base = learner(mixing).train(&batch, 1.0).unwrap().loss;
        // garbage in the padded step of episode 0 (t = 2, b = 0) and its padded observation
        let mut junk = batch.clone();
        for i in 0..2 {
            junk.r_ext[i][4] = 1e3;
            junk.r_int[i][4] = -1e3;
            junk.actions[i][4] = 2;
            for v in &mut junk.obs[i][3 * 2 * 2..3 * 2 * 2 + 2] {
                *v = 50.0;
            }
        }
        for v in &mut junk.joint[3 * 2 * 4..3 * 2 * 4 + 4] {
            *v = 50.0;
        }
        junk.terminal[4] = 1.0;
        let padded = learner(mixing).train(&junk, 1.0).unwrap().loss;
        assert_eq!(base, padded, "{mixing:?}: padding changed the loss");
        // flipping episode 1's truncated last step to terminal must change the target
        let mut term = batch.clone();
        term.terminal[5] = 1.0;
        let t = learner(mixing).train(&term, 1.0).unwrap().loss;
        assert_ne!(base, t, "{mixing:?}: terminal flag had no effect");
    }
}

#[test]
fn every_thesis_task_trains() {
    for (name, preset) in [
        ("simple_spread", None),
        ("coordinated_placement", None),
        ("box_pushing", None),
        ("predator_prey", Some("thesis-9x9")),
        ("climbing_grid", Some("4a-c0.9")),
    ] {
        for (intrinsic, mode) in [
            (IntrinsicAlgo::None, IntrinsicMode::Joint),
            (IntrinsicAlgo::E2sNoveld, IntrinsicMode::Joint),
            (IntrinsicAlgo::E2sNoveld, IntrinsicMode::Local),
        ] {
            let env = chorus_zoo::make(name, preset).unwrap();
            let t = env.spec().max_steps as u64;
            let mut s = setup(Mixing::Qmix, 6 * t, 1);
            s.value.batch_size = 2;
            s.value.buffer_size = 8;
            s.intrinsic = intrinsic;
            s.intrinsic_mode = mode;
            s.novelty.hidden = 16;
            s.beta = 1.0;
            let mut tr = OffPolicyTrainer::new(env, &s).unwrap();
            let mut int_return = 0.0;
            while tr.frames() < 6 * t {
                int_return += tr.train_episode().unwrap().return_int;
            }
            let u = tr.last_update.expect("updates ran");
            assert!(u.loss.is_finite() && u.grad_norm.is_finite(), "{name}");
            if intrinsic != IntrinsicAlgo::None {
                assert!(int_return > 0.0, "{name} {mode:?}: no intrinsic reward");
                let l = tr.last_intrinsic_loss.expect("intrinsic training ran");
                assert!(l.rnd.is_finite() && l.e3b.is_finite());
            }
        }
    }
}

#[test]
fn same_seed_same_numbers() {
    let run = || {
        let env = chorus_zoo::make("climbing_grid", Some("2a-c30")).unwrap();
        let mut s = setup(Mixing::Qmix, 400, 5);
        s.value.batch_size = 4;
        s.intrinsic = IntrinsicAlgo::E2sNoveld;
        s.novelty.hidden = 32;
        s.beta = 1.0;
        let mut tr = OffPolicyTrainer::new(env, &s).unwrap();
        let mut out = Vec::new();
        while tr.frames() < 400 {
            let st = tr.train_episode().unwrap();
            out.push((st.return_ext, st.return_int));
        }
        (out, tr.learner.params.data.clone())
    };
    assert_eq!(run(), run());
}

#[test]
fn env_without_step_limit_and_bad_settings_are_errors() {
    let env = chorus_zoo::make("climbing_grid", None).unwrap();
    let mut s = setup(Mixing::Qmix, 100, 1);
    s.value.batch_size = 0;
    let e = OffPolicyTrainer::new(env, &s).err().unwrap().to_string();
    assert!(e.contains("value.batch_size"), "{e}");
    let env = chorus_zoo::make("climbing_grid", None).unwrap();
    let mut s = setup(Mixing::Qmix, 100, 1);
    s.intrinsic = IntrinsicAlgo::Rnd;
    s.intrinsic_mode = IntrinsicMode::Llec;
    let e = OffPolicyTrainer::new(env, &s).err().unwrap().to_string();
    assert!(e.contains("algo.intrinsic_mode"), "{e}");
    // the replay is allocated whole: a store past MAX_REPLAY_BYTES is refused before allocating
    for (buffer_size, says) in [
        (1usize << 40, " GiB of replay memory"),
        (usize::MAX, "2^64"),
    ] {
        let env = chorus_zoo::make("climbing_grid", Some("2a-c30")).unwrap();
        let mut s = setup(Mixing::Qmix, 100, 1);
        s.value.buffer_size = buffer_size;
        let e = OffPolicyTrainer::new(env, &s).err().unwrap().to_string();
        assert!(e.contains("value.buffer_size") && e.contains(says), "{e}");
    }
}

/// `episode_copies = N` is the authors' buffer (seed-code §6): each episode fills N slots, so
/// replay reaches a batch, and training starts, after `batch_size / N` episodes.
#[test]
fn episode_copies_fill_replay_and_start_training_as_the_authors_buffer() {
    for (copies, first_update_episode) in [(1usize, 4u64), (2, 2)] {
        let env = chorus_zoo::make("climbing_grid", Some("2a-c30")).unwrap();
        let mut s = setup(Mixing::Qmix, 1000, 3);
        s.value.batch_size = 4;
        s.value.buffer_size = 10;
        s.value.episode_copies = copies;
        let mut tr = OffPolicyTrainer::new(env, &s).unwrap();
        for ep in 1..=6u64 {
            tr.train_episode().unwrap();
            assert_eq!(
                tr.replay_len(),
                (ep as usize * copies).min(10),
                "copies {copies}"
            );
            assert_eq!(
                tr.last_update.is_some(),
                ep >= first_update_episode,
                "copies {copies}, episode {ep}"
            );
        }
    }
    let env = chorus_zoo::make("climbing_grid", Some("2a-c30")).unwrap();
    let mut s = setup(Mixing::Qmix, 100, 1);
    s.value.episode_copies = 0;
    let e = OffPolicyTrainer::new(env, &s).err().unwrap().to_string();
    assert!(e.contains("value.episode_copies"), "{e}");
}
