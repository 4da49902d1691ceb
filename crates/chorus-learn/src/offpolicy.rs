//! The off-policy training loop of the JIM code (seed-code §2.1, §4): one environment, one step
//! per frame, whole episodes into replay, one update every `frames_per_update` frames on `B`
//! sampled episodes once replay holds `B`, intrinsic rewards computed at collection.
//!
//! The loop is a plain state machine over episodes, so that everything it holds (networks,
//! optimisers, replay, generators, counters) can be checkpointed between two episodes and a
//! resumed run continues exactly where it stopped.

use chorus_env::{Env, EnvSpec};
use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{invalid, LearnError};
use crate::intrinsic::jim::{IntrinsicAlgo, IntrinsicMode, IntrinsicSet};
use crate::intrinsic::{NoveltyConfig, NoveltyLoss, NoveltyState};
use crate::replay::{Batch, EpisodeBuf, EpisodeLayout, EpisodeReplay, Sample, Sampling};
use crate::schedule::LinearSchedule;
use crate::value::{Mixing, QLearner, QLearnerState, QmixConfig, UpdateStats, ValueConfig};

/// Largest episode replay a run may ask for (it is allocated at start): far above the
/// thesis' stores (a few hundred MiB at most), below what would only fail later.
pub const MAX_REPLAY_BYTES: u64 = 64 << 30;

/// Largest ratio of intrinsic to learner update flops at which the two updates run side by
/// side on a second core (climbing JIM: 1.7; placement JIM: 18, left to split its own GEMMs).
const OVERLAP_MAX_RATIO: f64 = 4.0;

/// Everything that defines a value-based run.
#[derive(Clone, Debug, PartialEq)]
pub struct OffPolicySetup {
    /// IQL, VDN or QMIX.
    pub mixing: Mixing,
    /// The `[value]` table.
    pub value: ValueConfig,
    /// The `[qmix]` table.
    pub qmix: QmixConfig,
    /// The intrinsic reward (`none` for plain QMIX).
    pub intrinsic: IntrinsicAlgo,
    /// Joint (JIM), local (LIM), or an ablation.
    pub intrinsic_mode: IntrinsicMode,
    /// The intrinsic module's table.
    pub novelty: NoveltyConfig,
    /// Weight β of the intrinsic reward: `r = r_ext + β r_int` (thesis §4.4).
    pub beta: f64,
    /// Total training frames (for the ε and PER-β schedules).
    pub frames: u64,
    /// Run seed.
    pub seed: u64,
}

/// One finished training or evaluation episode.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeStats {
    /// Frames done when it ended.
    pub step: u64,
    /// Its index (training episodes only; 0 for evaluation).
    pub episode: u64,
    /// Σ_t team reward.
    pub return_ext: f64,
    /// Σ_t mean_i r^int_i (unweighted by β).
    pub return_int: f64,
    /// Steps.
    pub length: usize,
    /// Largest team reward of a single step.
    pub max_reward: f32,
    /// Whether it ended in a terminal state (not by the step limit).
    pub terminated: bool,
    /// Fraction of the agents' generated messages equal to the oracle's in a language agent's
    /// evaluation episode; NaN in other agents' evaluation episodes, 0 in training episodes
    /// (whose message accuracy `updates.csv` reports per rollout).
    pub message_accuracy: f64,
}

/// Serialisable state of a trainer, taken between episodes.
#[derive(Serialize)]
pub struct TrainerStateRef<'a> {
    learner: QLearnerState,
    intrinsic: Vec<NoveltyState>,
    replay: &'a EpisodeReplay,
    rng: &'a Rng,
    frames: u64,
    episodes: u64,
}

/// Owned form of [`TrainerStateRef`], read back from a checkpoint.
#[derive(Deserialize)]
pub struct TrainerState {
    learner: QLearnerState,
    intrinsic: Vec<NoveltyState>,
    replay: EpisodeReplay,
    rng: Rng,
    frames: u64,
    episodes: u64,
}

/// The loop and everything it owns.
pub struct OffPolicyTrainer {
    env: Box<dyn Env>,
    spec: EnvSpec,
    layout: EpisodeLayout,
    /// The learner.
    pub learner: QLearner,
    /// The intrinsic modules, if any.
    pub intrinsic: Option<IntrinsicSet>,
    replay: EpisodeReplay,
    rng: Rng,
    frames: u64,
    episodes: u64,
    eps: LinearSchedule,
    per_beta: LinearSchedule,
    frames_per_update: usize,
    batch_size: usize,
    episode_copies: usize,
    beta: f32,
    /// Whether the learner and the intrinsic modules update side by side (see `new`).
    overlap: bool,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    rewards: Vec<f32>,
    actions: Vec<usize>,
    ep: EpisodeBuf,
    sample: Sample,
    batch: Batch,
    /// Statistics of the latest update.
    pub last_update: Option<UpdateStats>,
    /// Losses of the latest intrinsic training step.
    pub last_intrinsic_loss: Option<NoveltyLoss>,
    /// Wall-clock seconds spent in updates by this process (not checkpointed).
    pub update_seconds: f64,
    /// Updates done by this process (not checkpointed).
    pub updates_here: u64,
}

impl OffPolicyTrainer {
    /// Builds learner, modules and replay for `env` (any environment with discrete actions).
    pub fn new(env: Box<dyn Env>, setup: &OffPolicySetup) -> Result<OffPolicyTrainer, LearnError> {
        let spec = env.spec().clone();
        if spec.max_steps == 0 {
            return Err(invalid(
                "env",
                format!(
                    "`{}` has no step limit; the episode replay needs one",
                    spec.name
                ),
            ));
        }
        if !(setup.beta.is_finite() && setup.beta >= 0.0) {
            return Err(invalid("algo.beta", "must be a non-negative number"));
        }
        if setup.frames == 0 {
            return Err(invalid("run.frames", "must be at least 1"));
        }
        setup.novelty.validate("intrinsic")?;
        let layout = EpisodeLayout {
            n_agents: spec.n_agents,
            obs_dims: spec.obs_dims.clone(),
            n_actions: spec.n_actions.clone(),
            max_len: spec.max_steps,
        };
        let mut rng = Rng::new(setup.seed);
        let mut init_rng = rng.split();
        let learner = QLearner::new(
            setup.mixing,
            &setup.value,
            &setup.qmix,
            &layout,
            &mut init_rng,
        )?;
        let intrinsic = IntrinsicSet::new(
            setup.intrinsic,
            setup.intrinsic_mode,
            &setup.novelty,
            &layout,
            &mut init_rng,
        )?;
        let v = &setup.value;
        let sampling = if v.prioritized {
            Sampling::Prioritised {
                alpha: v.per_alpha,
                nu: v.per_nu,
                eps: v.per_eps,
            }
        } else {
            Sampling::Uniform
        };
        // the store is allocated whole: a buffer too large for any machine is a config error,
        // not an allocation failure later
        match EpisodeReplay::bytes_for(&layout, v.buffer_size) {
            Some(b) if b <= MAX_REPLAY_BYTES => {}
            b => {
                return Err(invalid(
                    "value.buffer_size",
                    format!(
                        "{} episodes of this task need {} of replay memory (at most {} GiB)",
                        v.buffer_size,
                        b.map_or("more than 2^64 bytes".to_string(), |b| format!(
                            "{:.1} GiB",
                            b as f64 / (1u64 << 30) as f64
                        )),
                        MAX_REPLAY_BYTES >> 30
                    ),
                ))
            }
        }
        let replay = EpisodeReplay::new(layout.clone(), v.buffer_size, sampling);
        let eps_frames = if v.eps_frames == 0 {
            (setup.frames as f64 * 0.8).round() as u64
        } else {
            v.eps_frames
        };
        let frames_per_update = if v.frames_per_update == 0 {
            spec.max_steps
        } else {
            v.frames_per_update
        };
        let n = spec.n_agents;
        // Side by side only when the learner's step is a real share of the work: when the
        // intrinsic step dominates (placement JIM: 35 of 37 GFLOP per update), its own large
        // products split over both cores instead, which a fork around it would forbid.
        let (t, b) = (layout.max_len, v.batch_size);
        let overlap = intrinsic.as_ref().is_some_and(|m| {
            m.train_flops(t, b, &setup.novelty) <= OVERLAP_MAX_RATIO * learner.update_flops(t, b)
        });
        Ok(OffPolicyTrainer {
            overlap,
            obs: vec![0.0; spec.obs_len()],
            next_obs: vec![0.0; spec.obs_len()],
            rewards: vec![0.0; n],
            actions: vec![0; n],
            ep: EpisodeBuf::new(&layout),
            sample: Sample::default(),
            batch: Batch::default(),
            env,
            spec,
            layout,
            learner,
            intrinsic,
            replay,
            rng,
            frames: 0,
            episodes: 0,
            eps: LinearSchedule {
                start: v.eps_start,
                end: v.eps_end,
                steps: eps_frames,
            },
            per_beta: LinearSchedule {
                start: v.per_beta0,
                end: 1.0,
                steps: setup.frames,
            },
            frames_per_update,
            batch_size: v.batch_size,
            episode_copies: v.episode_copies,
            beta: setup.beta as f32,
            last_update: None,
            last_intrinsic_loss: None,
            update_seconds: 0.0,
            updates_here: 0,
        })
    }

    /// Frames (environment steps) done.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Training episodes done.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Episodes in replay.
    pub fn replay_len(&self) -> usize {
        self.replay.len()
    }

    /// The environment's spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// The episode layout of replay.
    pub fn layout(&self) -> &EpisodeLayout {
        &self.layout
    }

    /// Current exploration rate.
    pub fn epsilon(&self) -> f64 {
        self.eps.value(self.frames)
    }

    /// Frames between updates.
    pub fn frames_per_update(&self) -> usize {
        self.frames_per_update
    }

    fn push_joint(ep: &mut EpisodeBuf, spec: &EnvSpec, obs: &[f32]) {
        for i in 0..spec.n_agents {
            let s = i * spec.obs_stride;
            ep.obs.extend_from_slice(&obs[s..s + spec.obs_dims[i]]);
        }
    }

    /// Plays one ε-greedy training episode, storing it and updating on schedule.
    pub fn train_episode(&mut self) -> Result<EpisodeStats, LearnError> {
        let seed = self.rng.next_u64();
        self.env.reset(seed, &mut self.obs);
        self.learner.begin_episode();
        let stride = self.spec.obs_stride;
        if let Some(m) = &mut self.intrinsic {
            m.reset(&self.obs, stride);
        }
        self.ep.clear();
        Self::push_joint(&mut self.ep, &self.spec, &self.obs);
        let n = self.spec.n_agents;
        let mut st = EpisodeStats {
            max_reward: f32::NEG_INFINITY,
            ..EpisodeStats::default()
        };
        let mut pending = 0;
        loop {
            let eps = self.eps.value(self.frames);
            self.learner
                .act(&self.obs, stride, eps, &mut self.rng, &mut self.actions);
            let out = self
                .env
                .step(&self.actions, &mut self.next_obs, &mut self.rewards);
            self.ep
                .actions
                .extend(self.actions.iter().map(|&a| a as u32));
            self.ep.r_ext.extend_from_slice(&self.rewards);
            // filled in by `flush_intrinsic` before the episode is stored or any update
            self.ep.r_int.extend(std::iter::repeat_n(0.0, n));
            self.ep
                .terminal
                .push(if out.terminated { 1.0 } else { 0.0 });
            Self::push_joint(&mut self.ep, &self.spec, &self.next_obs);
            self.frames += 1;
            st.return_ext += out.team_reward as f64;
            st.max_reward = st.max_reward.max(out.team_reward);
            st.length += 1;
            std::mem::swap(&mut self.obs, &mut self.next_obs);
            let done = out.terminated || out.truncated || self.ep.len() >= self.layout.max_len;
            if done {
                st.terminated = out.terminated;
                self.flush_intrinsic(&mut pending);
                for _ in 0..self.episode_copies {
                    self.replay.push(&self.ep);
                }
                self.episodes += 1;
            }
            if self.frames.is_multiple_of(self.frames_per_update as u64)
                && self.replay.len() >= self.batch_size
            {
                self.flush_intrinsic(&mut pending); // nothing left to do if `done`
                self.update()?;
            }
            if done {
                break;
            }
        }
        st.step = self.frames;
        st.episode = self.episodes;
        st.return_int = self
            .ep
            .r_int
            .chunks_exact(n)
            .map(|r| r.iter().map(|&r| r as f64).sum::<f64>() / n as f64)
            .sum();
        Ok(st)
    }

    /// Computes the intrinsic rewards of the episode's steps from `*pending` on, with the
    /// modules as they are now, in one batch: called before the episode is stored and before
    /// every update, so each reward is that of the networks at the step's collection.
    fn flush_intrinsic(&mut self, pending: &mut usize) {
        let len = self.ep.len();
        if let Some(m) = &mut self.intrinsic {
            m.rewards_steps(&self.ep.obs, *pending, len, &mut self.ep.r_int);
        }
        *pending = len;
    }

    /// One learner update (and one intrinsic-module step) on a fresh replay sample.
    pub fn update(&mut self) -> Result<UpdateStats, LearnError> {
        let started = std::time::Instant::now();
        let beta = self.per_beta.value(self.frames);
        self.replay
            .sample(self.batch_size, beta, &mut self.rng, &mut self.sample);
        self.replay.fill(&self.sample, &mut self.batch);
        // The learner's step and the intrinsic modules' step read the same batch and touch
        // disjoint state (the rewards they learn from were stored at collection), so with a
        // second core they run side by side; each side is sequential and the numbers are the
        // same as one after the other (`CHORUS_NN_THREADS=1`).
        let (learner, intrinsic, batch, beta) = (
            &mut self.learner,
            &mut self.intrinsic,
            &self.batch,
            self.beta,
        );
        let (stats, int_loss) = match intrinsic {
            Some(m) if self.overlap => {
                let (s, l) =
                    chorus_nn::pool::join(|| learner.train(batch, beta), || m.train(batch));
                (s?, Some(l?))
            }
            Some(m) => {
                let s = learner.train(batch, beta)?;
                (s, Some(m.train(batch)?))
            }
            None => (learner.train(batch, beta)?, None),
        };
        self.replay
            .update_priorities(&self.sample.slots, &self.learner.abs_td, &self.batch.mask);
        if int_loss.is_some() {
            self.last_intrinsic_loss = int_loss;
        }
        self.last_update = Some(stats);
        self.update_seconds += started.elapsed().as_secs_f64();
        self.updates_here += 1;
        Ok(stats)
    }

    /// One greedy episode (ε = 0, no learning, no intrinsic reward) on `env` from `seed`.
    /// Uses neither the training environment nor the training generator.
    pub fn evaluate(&mut self, env: &mut dyn Env, seed: u64) -> EpisodeStats {
        let stride = env.spec().obs_stride;
        let mut unused = Rng::new(0);
        self.learner.begin_episode();
        let learner = &mut self.learner;
        greedy_episode(env, seed, self.frames, |obs, actions| {
            learner.act(obs, stride, 0.0, &mut unused, actions)
        })
    }

    /// The state to checkpoint (call between episodes).
    pub fn state(&self) -> TrainerStateRef<'_> {
        TrainerStateRef {
            learner: self.learner.state(),
            intrinsic: self
                .intrinsic
                .as_ref()
                .map(|m| m.state())
                .unwrap_or_default(),
            replay: &self.replay,
            rng: &self.rng,
            frames: self.frames,
            episodes: self.episodes,
        }
    }

    /// Restores a checkpointed state of a trainer built from the same setup.
    pub fn restore(&mut self, s: TrainerState) -> Result<(), LearnError> {
        if s.replay.layout() != &self.layout || s.replay.capacity() != self.replay.capacity() {
            return Err(LearnError::Checkpoint(
                "replay layout or capacity differs".into(),
            ));
        }
        self.learner.restore(s.learner)?;
        match &mut self.intrinsic {
            Some(m) => m.restore(s.intrinsic)?,
            None if s.intrinsic.is_empty() => {}
            None => {
                return Err(LearnError::Checkpoint(
                    "unexpected intrinsic modules".into(),
                ))
            }
        }
        self.replay = s.replay;
        self.rng = s.rng;
        self.frames = s.frames;
        self.episodes = s.episodes;
        Ok(())
    }

    /// GEMM flops of one update (learner and intrinsic modules), for GFLOP/s reports.
    pub fn update_flops(&self, novelty: &NoveltyConfig) -> f64 {
        let (t, b) = (self.layout.max_len, self.batch_size);
        self.learner.update_flops(t, b)
            + self
                .intrinsic
                .as_ref()
                .map_or(0.0, |m| m.train_flops(t, b, novelty))
    }
}

/// Plays one episode of `env` from `seed` with `act(observations, actions)` choosing every
/// step's actions, and returns its statistics (`step` = `frames`). The greedy evaluation of
/// both training loops.
pub(crate) fn greedy_episode(
    env: &mut dyn Env,
    seed: u64,
    frames: u64,
    mut act: impl FnMut(&[f32], &mut [usize]),
) -> EpisodeStats {
    let spec = env.spec().clone();
    let mut obs = vec![0.0; spec.obs_len()];
    let mut rewards = vec![0.0; spec.n_agents];
    let mut actions = vec![0; spec.n_agents];
    env.reset(seed, &mut obs);
    let mut st = EpisodeStats {
        max_reward: f32::NEG_INFINITY,
        step: frames,
        ..EpisodeStats::default()
    };
    loop {
        act(&obs, &mut actions);
        let out = env.step(&actions, &mut obs, &mut rewards);
        st.return_ext += out.team_reward as f64;
        st.max_reward = st.max_reward.max(out.team_reward);
        st.length += 1;
        if out.terminated || out.truncated || st.length >= spec.max_steps {
            st.terminated = out.terminated;
            break;
        }
    }
    st
}
