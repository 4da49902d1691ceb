//! The on-policy training loop of the MAPPO code (seed-code §2.4): `n_envs` copies of the
//! environment stepped together for `rollout_len` steps, each copy reset automatically when its
//! episode ends, then one MAPPO update on the whole rollout.
//!
//! Checkpoints are taken between rollouts, where episodes are usually unfinished. So that a
//! resumed run continues exactly, every rollout starts by writing each copy's dynamic state out
//! and back in ([`Env::state_json`] → [`Env::reset_to_json`], re-seeding its generator from its
//! own stream): an uninterrupted run does the same round trip at the same points as a resumed
//! one, and the checkpoint holds only the states, the streams, the recurrent states and the
//! running episode counters.

use chorus_env::{Env, EnvSpec};
use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use crate::comm::dataset::{Example, LanguageDataset};
use crate::comm::eps::eps_oracle;
use crate::comm::language::{LanguageConfig, MessageAccuracy};
use crate::error::{invalid, LearnError};
use crate::intrinsic::jim::{IntrinsicAlgo, IntrinsicMode, IntrinsicSet};
use crate::intrinsic::{NoveltyConfig, NoveltyEpisode, NoveltyLoss, NoveltyState};
use crate::offpolicy::{greedy_episode, EpisodeStats};
use crate::ppo::mappo::{ActOut, Comm, Hidden, MappoState};
use crate::ppo::{Mappo, MappoConfig, MappoLayout, MappoStats, Rollout};
use crate::replay::EpisodeLayout;

/// Everything that defines an on-policy run.
#[derive(Clone, Debug, PartialEq)]
pub struct OnPolicySetup {
    /// The `[mappo]` table.
    pub mappo: MappoConfig,
    /// `algo.comm`.
    pub comm: Comm,
    /// The `[language]` table (language variants).
    pub language: LanguageConfig,
    /// Total training frames (environment steps summed over copies).
    pub frames: u64,
    /// Run seed.
    pub seed: u64,
    /// `algo.language_stop_after`: frames after which the oracle stops (Frozen-K, thesis
    /// §5.5.2; 0 = never). The ε-oracle decays within them; without a language dataset the
    /// language losses stop and the language learner is frozen, with one they train on.
    pub language_stop_after: u64,
    /// The intrinsic reward, if any (`algo.intrinsic` with MAPPO).
    pub intrinsic: IntrinsicSetup,
}

/// The intrinsic reward of an on-policy run: the modules of the exploration chapter (JIM,
/// LIM, …) plugged into MAPPO, which the thesis says suits any CTDE learner (§4.8). As with
/// the value-based learners, rewards are computed at collection with the networks of that
/// moment, `r_i = r_ext,i + β r_int,i` is what GAE sees, and the modules train once per
/// rollout on the whole rollout.
#[derive(Clone, Debug, PartialEq)]
pub struct IntrinsicSetup {
    /// `algo.intrinsic` (`none` turns everything here off).
    pub algo: IntrinsicAlgo,
    /// `algo.intrinsic_mode`.
    pub mode: IntrinsicMode,
    /// The active module's table.
    pub novelty: NoveltyConfig,
    /// `algo.beta`.
    pub beta: f64,
}

impl Default for IntrinsicSetup {
    fn default() -> Self {
        IntrinsicSetup {
            algo: IntrinsicAlgo::None,
            mode: IntrinsicMode::Joint,
            novelty: NoveltyConfig::default(),
            beta: 0.1,
        }
    }
}

/// One environment copy's unfinished episode, as checkpointed.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct CopyState {
    env: String,
    stream: Rng,
    ret: f64,
    agent_ret: Vec<f64>,
    len: usize,
    max: f32,
    ret_int: f64,
    /// The episode's state in each intrinsic module (empty without intrinsic rewards).
    intrinsic: Vec<NoveltyEpisode>,
}

/// Serialisable state of the trainer, taken between rollouts.
#[derive(Serialize, Deserialize)]
pub struct OnPolicyState {
    learner: MappoState,
    copies: Vec<CopyState>,
    hidden: Hidden,
    cont: Vec<f32>,
    started: bool,
    rng: Rng,
    frames: u64,
    episodes: u64,
    intrinsic: Vec<NoveltyState>,
}

/// The loop and everything it owns.
pub struct OnPolicyTrainer {
    envs: Vec<Box<dyn Env>>,
    streams: Vec<Rng>,
    spec: EnvSpec,
    /// The learner.
    pub learner: Mappo,
    roll: Rollout,
    hidden: Hidden,
    rng: Rng,
    frames: u64,
    episodes: u64,
    started: bool,
    obs: Vec<f32>,
    cont: Vec<f32>,
    ep_ret: Vec<f64>,
    ep_agent_ret: Vec<f64>,
    ep_len: Vec<usize>,
    ep_max: Vec<f32>,
    actions: Vec<u32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    acts: Vec<usize>,
    /// Every copy's observations after the current step, before any reset, `[E, N, stride]`.
    next_obs: Vec<f32>,
    final_obs: Vec<f32>,
    final_values: Vec<f32>,
    eval_hidden: Hidden,
    eval_cont: f32,
    msg_len: usize,
    oracle: Vec<u32>,
    sent: Vec<u32>,
    eps_steps: u64,
    stop_after: u64,
    dataset_p: f64,
    ds_actor: Vec<f32>,
    ds_critic: Vec<f32>,
    /// The intrinsic modules, if any.
    pub intrinsic: Option<IntrinsicSet>,
    /// Each copy's episode in each intrinsic module, `[module][copy]`.
    int_eps: Vec<Vec<NoveltyEpisode>>,
    beta: f32,
    /// One step's extrinsic and intrinsic rewards, `[E, N]`, and each copy's outcome.
    step_ext: Vec<f32>,
    step_int: Vec<f32>,
    outcomes: Vec<chorus_env::StepOutcome>,
    ep_int: Vec<f64>,
    /// The latest rollout laid out for the intrinsic modules' training step.
    int_batch: IntrinsicBatch,
    /// Losses of the latest intrinsic training step.
    pub last_intrinsic_loss: Option<NoveltyLoss>,
    /// ε of the ε-oracle at the latest rollout.
    pub eps: f64,
    /// Each agent's return (its own rewards summed over the episode), averaged over the
    /// episodes that finished in the latest rollout (NaN when none did).
    pub agent_returns: Vec<f64>,
    /// Targets caught per episode ([`Env::captures`] at its end), averaged over the episodes
    /// that finished in the latest rollout (NaN when none did or the task counts none).
    pub captures: f64,
    /// Message accuracy of the latest rollout's generated messages (language).
    pub last_accuracy: MessageAccuracy,
    /// Statistics of the latest update.
    pub last_update: Option<MappoStats>,
    /// Wall-clock seconds spent in updates by this process (not checkpointed).
    pub update_seconds: f64,
    /// Updates done by this process (not checkpointed).
    pub updates_here: u64,
    /// Wall-clock seconds of the latest rollout's collection and of its update (shown per
    /// update by `chorus train`; not checkpointed).
    pub last_times: (f64, f64),
}

impl OnPolicyTrainer {
    /// Builds the learner and `n_envs` copies from `make` (each copy its own environment).
    pub fn new(
        mut make: impl FnMut() -> Result<Box<dyn Env>, LearnError>,
        setup: &OnPolicySetup,
    ) -> Result<OnPolicyTrainer, LearnError> {
        let cfg = &setup.mappo;
        cfg.validate()?;
        if setup.frames == 0 {
            return Err(invalid("run.frames", "must be at least 1"));
        }
        let envs = (0..cfg.n_envs)
            .map(|_| make())
            .collect::<Result<Vec<_>, _>>()?;
        let spec = envs[0].spec().clone();
        let layout = MappoLayout {
            n_agents: spec.n_agents,
            obs_dims: spec.obs_dims.clone(),
            obs_stride: spec.obs_stride,
            n_actions: spec.n_actions.clone(),
        };
        let mut rng = Rng::new(setup.seed);
        let mut init_rng = rng.split();
        let (vocab, msg_len) = match envs[0].oracle() {
            Some(o) if setup.comm.has_language() => (Some(o.vocab().len()), o.max_len() + 1),
            _ => (None, 0),
        };
        let learner = Mappo::new(
            cfg,
            setup.comm,
            &setup.language,
            &layout,
            vocab,
            &mut init_rng,
        )?;
        let mut learner = learner;
        if setup.language.dataset_size > 0 && setup.comm.language_losses() && msg_len > 0 {
            learner.dataset = Some(LanguageDataset::new(
                setup.language.dataset_size,
                spec.n_agents,
                spec.obs_stride,
                cfg.hidden,
                msg_len,
            ));
        }
        let mut env_rng = rng.split();
        let streams = (0..cfg.n_envs).map(|_| env_rng.split()).collect();
        let (e, n, s, h) = (cfg.n_envs, spec.n_agents, spec.obs_stride, cfg.hidden);
        let int = &setup.intrinsic;
        int.novelty.validate("intrinsic")?;
        if !(int.beta >= 0.0 && int.beta.is_finite()) {
            return Err(invalid("algo.beta", "must be a non-negative number"));
        }
        // split only when used, so that runs without intrinsic rewards draw what they did
        let mut int_rng = if int.algo == IntrinsicAlgo::None {
            Rng::new(0)
        } else {
            rng.split()
        };
        let intrinsic = IntrinsicSet::new(
            int.algo,
            int.mode,
            &int.novelty,
            &EpisodeLayout {
                n_agents: n,
                obs_dims: spec.obs_dims.clone(),
                n_actions: spec.n_actions.clone(),
                max_len: spec.max_steps,
            },
            &mut int_rng,
        )?;
        let int_eps = intrinsic
            .as_ref()
            .map_or_else(Vec::new, |m| m.new_episodes(e));
        Ok(OnPolicyTrainer {
            intrinsic,
            int_eps,
            beta: int.beta as f32,
            step_ext: vec![0.0; e * n],
            step_int: vec![0.0; e * n],
            outcomes: vec![chorus_env::StepOutcome::default(); e],
            ep_int: vec![0.0; e],
            int_batch: IntrinsicBatch::default(),
            last_intrinsic_loss: None,
            roll: Rollout::new(cfg.rollout_len, e, &layout, h, msg_len),
            msg_len,
            oracle: vec![0; e * n * msg_len],
            sent: vec![0; e * n * msg_len],
            eps_steps: match (cfg.eps_steps, setup.language_stop_after) {
                (0, 0) => setup.frames,
                (0, k) => k,
                (s, 0) => s,
                (s, k) => s.min(k),
            },
            stop_after: setup.language_stop_after,
            dataset_p: if cfg.rollout_len * cfg.n_envs == 0 {
                0.0
            } else {
                setup.language.dataset_per_rollout as f64 / (cfg.rollout_len * cfg.n_envs) as f64
            },
            ds_actor: vec![0.0; n * h],
            ds_critic: vec![0.0; n * h],
            eps: 1.0,
            last_accuracy: MessageAccuracy::default(),
            hidden: Hidden::zeros(n, e, h),
            eval_hidden: Hidden::zeros(n, 1, h),
            eval_cont: 0.0,
            obs: vec![0.0; e * n * s],
            cont: vec![0.0; e],
            ep_ret: vec![0.0; e],
            ep_agent_ret: vec![0.0; e * n],
            agent_returns: vec![f64::NAN; n],
            captures: f64::NAN,
            ep_len: vec![0; e],
            ep_max: vec![f32::NEG_INFINITY; e],
            actions: vec![0; e * n],
            logp: vec![0.0; e * n],
            values: vec![0.0; e * n],
            acts: vec![0; n],
            next_obs: vec![0.0; e * n * s],
            final_obs: vec![0.0; e * n * s],
            final_values: vec![0.0; e * n],
            envs,
            streams,
            spec,
            learner,
            rng,
            frames: 0,
            episodes: 0,
            started: false,
            last_update: None,
            update_seconds: 0.0,
            updates_here: 0,
            last_times: (0.0, 0.0),
        })
    }

    /// Frames (environment steps over all copies) done.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Training episodes finished.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// The environment's spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Frames per rollout (one update each).
    pub fn frames_per_update(&self) -> u64 {
        (self.roll.t_len * self.roll.n_envs) as u64
    }

    /// Starts (first call) or re-seeds (later calls) every copy; see the module doc.
    fn begin_rollout(&mut self) -> Result<(), LearnError> {
        let stride = self.spec.n_agents * self.spec.obs_stride;
        for (b, env) in self.envs.iter_mut().enumerate() {
            let obs = &mut self.obs[b * stride..(b + 1) * stride];
            let seed = self.streams[b].next_u64();
            if self.started {
                let st = env.state_json();
                env.reset_to_json(&st, seed, obs)
                    .map_err(|e| LearnError::Checkpoint(format!("environment state: {e}")))?;
            } else {
                env.reset(seed, obs);
                self.cont[b] = 0.0;
                if let Some(m) = &mut self.intrinsic {
                    m.reset_copy(obs, self.spec.obs_stride, &mut self.int_eps, b);
                }
            }
        }
        self.started = true;
        Ok(())
    }

    /// Writes every agent's oracle description of `obs` (`[E, N, stride]`) into `out`
    /// (`[E, N, msg_len]`); `envs` must have an oracle when `l > 0`.
    pub fn describe(envs: &[Box<dyn Env>], spec: &EnvSpec, obs: &[f32], l: usize, out: &mut [u32]) {
        if l == 0 {
            return;
        }
        let (n, s) = (spec.n_agents, spec.obs_stride);
        out.fill(0);
        for (b, env) in envs.iter().enumerate() {
            let o = env
                .oracle()
                .expect("language variants are built only with an oracle");
            for i in 0..n {
                let row = &obs[(b * n + i) * s..(b * n + i) * s + spec.obs_dims[i]];
                o.describe(row, &mut out[(b * n + i) * l..(b * n + i + 1) * l]);
            }
        }
    }

    /// Collects one rollout, appending every episode that finished to `done`, then updates.
    pub fn train_rollout(
        &mut self,
        done: &mut Vec<EpisodeStats>,
    ) -> Result<MappoStats, LearnError> {
        let collecting = std::time::Instant::now();
        self.collect(done)?;
        let rollout_s = collecting.elapsed().as_secs_f64();
        self.last_accuracy = self.learner.take_accuracy();
        let started = std::time::Instant::now();
        let stats = self
            .learner
            .update(&mut self.roll, self.frames, &mut self.rng)?;
        if self.intrinsic.is_some() {
            self.train_intrinsic()?;
        }
        let update_s = started.elapsed().as_secs_f64();
        self.update_seconds += update_s;
        self.updates_here += 1;
        self.last_times = (rollout_s, update_s);
        self.last_update = Some(stats);
        Ok(stats)
    }

    /// The loss of one minibatch over every environment of the latest rollout (collected by
    /// [`Self::collect`]), back-propagated into `learner.params.grad` without an optimiser
    /// step; the same rollout, parameters and `seed` give the same value (with
    /// `value_norm = false` and `dynamic_weights = false`, whose statistics a minibatch
    /// advances). For gradient checks.
    pub fn probe_loss(&mut self, seed: u64) -> Result<MappoStats, LearnError> {
        self.learner.prepare(&mut self.roll);
        let envs: Vec<usize> = (0..self.roll.n_envs).collect();
        let mut rng = Rng::new(seed);
        self.learner.minibatch(&self.roll, &envs, &mut rng, false)
    }

    /// Collects one rollout without updating (see [`Self::train_rollout`]).
    pub fn collect(&mut self, done: &mut Vec<EpisodeStats>) -> Result<(), LearnError> {
        self.begin_rollout()?;
        let (e, n) = (self.roll.n_envs, self.spec.n_agents);
        let stride = n * self.spec.obs_stride;
        let t_len = self.roll.t_len;
        self.roll.h0.clone_from(&self.hidden);
        let comm = self.learner.comm();
        let l = self.msg_len;
        let frozen = self.stop_after > 0 && self.frames >= self.stop_after;
        self.learner.language_frozen = frozen;
        self.eps = if comm == Comm::Language && !frozen {
            let c = self.learner.config();
            eps_oracle(self.frames, self.eps_steps, c.eps_smooth)
        } else {
            0.0
        };
        self.learner.take_accuracy();
        self.agent_returns.fill(0.0);
        let mut finished = 0usize;
        let (mut caught, mut counted) = (0usize, 0usize);
        for t in 0..t_len {
            let o = t * e * stride;
            self.roll.obs[o..o + e * stride].copy_from_slice(&self.obs);
            self.roll.cont[t * e..(t + 1) * e].copy_from_slice(&self.cont);
            Self::describe(&self.envs, &self.spec, &self.obs, l, &mut self.oracle);
            if !frozen && self.learner.dataset.is_some() {
                self.store_examples(e);
            }
            self.learner.act(
                &self.obs,
                &self.cont,
                e,
                &mut self.hidden,
                false,
                &mut self.rng,
                &self.oracle,
                self.eps,
                ActOut {
                    sent: comm.token_messages().then_some(&mut self.sent[..]),
                    ..ActOut::new(&mut self.actions, &mut self.logp, &mut self.values)
                },
            );
            let k = t * e * n;
            if l > 0 {
                self.roll.oracle[k * l..(k + e * n) * l].copy_from_slice(&self.oracle);
                self.roll.sent[k * l..(k + e * n) * l].copy_from_slice(&self.sent);
            }
            self.roll.actions[k..k + e * n].copy_from_slice(&self.actions);
            self.roll.logp[k..k + e * n].copy_from_slice(&self.logp);
            let mlp = self.learner.message_logp();
            if !mlp.is_empty() {
                // `mappo.message_pg`: the sampled sentences' log-probabilities
                self.roll.msg_logp.resize(self.roll.logp.len(), 0.0);
                self.roll.msg_logp[k..k + e * n].copy_from_slice(mlp);
            }
            self.roll.values[k..k + e * n].copy_from_slice(&self.values);
            let mut any_trunc = false;
            let (ns, n_stride) = (self.spec.obs_stride, stride);
            for b in 0..e {
                for i in 0..n {
                    self.acts[i] = self.actions[b * n + i] as usize;
                }
                self.outcomes[b] = self.envs[b].step(
                    &self.acts,
                    &mut self.next_obs[b * n_stride..(b + 1) * n_stride],
                    &mut self.step_ext[b * n..(b + 1) * n],
                );
            }
            let rewards = &mut self.roll.rewards[k..k + e * n];
            rewards.copy_from_slice(&self.step_ext);
            if let Some(m) = &mut self.intrinsic {
                m.rewards_copies(&self.next_obs, ns, &mut self.int_eps, &mut self.step_int);
                for (c, r) in self.step_int.chunks_exact(n).enumerate() {
                    self.ep_int[c] += r.iter().map(|&r| r as f64).sum::<f64>() / n as f64;
                }
                for (x, &r) in rewards.iter_mut().zip(&self.step_int) {
                    *x += self.beta * r;
                }
            }
            for b in 0..e {
                let out = self.outcomes[b];
                let next = &self.next_obs[b * n_stride..(b + 1) * n_stride];
                self.frames += 1;
                self.ep_ret[b] += out.team_reward as f64;
                for (a, &r) in self.ep_agent_ret[b * n..(b + 1) * n]
                    .iter_mut()
                    .zip(&self.step_ext[b * n..(b + 1) * n])
                {
                    *a += r as f64;
                }
                self.ep_max[b] = self.ep_max[b].max(out.team_reward);
                self.ep_len[b] += 1;
                let ended =
                    out.terminated || out.truncated || self.ep_len[b] >= self.spec.max_steps.max(1);
                let trunc = ended && !out.terminated;
                self.roll.terminated[t * e + b] = out.terminated as u8 as f32;
                self.roll.truncated[t * e + b] = trunc as u8 as f32;
                let obs = &mut self.obs[b * stride..(b + 1) * stride];
                if ended {
                    if trunc {
                        any_trunc = true;
                        self.final_obs[b * stride..(b + 1) * stride].copy_from_slice(next);
                    }
                    self.episodes += 1;
                    done.push(EpisodeStats {
                        step: self.frames,
                        episode: self.episodes,
                        return_ext: self.ep_ret[b],
                        return_int: self.ep_int[b],
                        length: self.ep_len[b],
                        max_reward: self.ep_max[b],
                        terminated: out.terminated,
                        message_accuracy: 0.0,
                    });
                    for (m, a) in self
                        .agent_returns
                        .iter_mut()
                        .zip(&mut self.ep_agent_ret[b * n..(b + 1) * n])
                    {
                        *m += *a;
                        *a = 0.0;
                    }
                    finished += 1;
                    if let Some(c) = self.envs[b].captures() {
                        caught += c;
                        counted += 1;
                    }
                    self.ep_ret[b] = 0.0;
                    self.ep_int[b] = 0.0;
                    self.ep_len[b] = 0;
                    self.ep_max[b] = f32::NEG_INFINITY;
                    let seed = self.streams[b].next_u64();
                    self.envs[b].reset(seed, obs);
                    self.cont[b] = 0.0;
                    if let Some(m) = &mut self.intrinsic {
                        m.reset_copy(obs, ns, &mut self.int_eps, b);
                    }
                } else {
                    obs.copy_from_slice(next);
                    self.cont[b] = 1.0;
                }
            }
            if any_trunc && self.learner.config().bootstrap_truncated {
                // the critic state after step t is the one V(s_{t+1}) would use
                self.learner
                    .values_only(&self.final_obs, e, &self.hidden, &mut self.final_values);
                self.roll.final_values[k..k + e * n].copy_from_slice(&self.final_values);
            }
        }
        self.captures = if counted == 0 {
            f64::NAN
        } else {
            caught as f64 / counted as f64
        };
        for m in &mut self.agent_returns {
            *m = if finished == 0 {
                f64::NAN
            } else {
                *m / finished as f64
            };
        }
        let o = t_len * e * stride;
        self.roll.obs[o..o + e * stride].copy_from_slice(&self.obs);
        self.roll.cont[t_len * e..].copy_from_slice(&self.cont);
        let k = t_len * e * n;
        self.learner
            .values_only(&self.obs, e, &self.hidden, &mut self.values);
        self.roll.values[k..k + e * n].copy_from_slice(&self.values);
        Ok(())
    }

    /// Adds the current step of some environment copies (each with probability
    /// `dataset_per_rollout / (rollout_len · n_envs)`) to the language dataset, with the
    /// recurrent states the step starts from.
    fn store_examples(&mut self, e: usize) {
        let (n, h) = (self.spec.n_agents, self.learner.config().hidden);
        let stride = n * self.spec.obs_stride;
        let l = self.msg_len;
        let Some(ds) = self.learner.dataset.as_mut() else {
            return;
        };
        for b in 0..e {
            if self.rng.f64() >= self.dataset_p {
                continue;
            }
            let live = self.cont[b] != 0.0;
            for i in 0..n {
                let o = (i * e + b) * h;
                let dst = i * h..(i + 1) * h;
                if live {
                    self.ds_actor[dst.clone()].copy_from_slice(&self.hidden.actor[o..o + h]);
                    self.ds_critic[dst].copy_from_slice(&self.hidden.critic[o..o + h]);
                } else {
                    self.ds_actor[dst.clone()].fill(0.0);
                    self.ds_critic[dst].fill(0.0);
                }
            }
            ds.push(Example {
                obs: &self.obs[b * stride..(b + 1) * stride],
                actor: &self.ds_actor,
                critic: &self.ds_critic,
                messages: &self.oracle[b * n * l..(b + 1) * n * l],
            });
        }
    }

    /// Starts a greedy episode of [`Self::act_greedy`] (zero recurrent states).
    pub fn begin_episode(&mut self) {
        self.eval_hidden.actor.fill(0.0);
        self.eval_hidden.critic.fill(0.0);
        self.eval_cont = 0.0;
    }

    /// The most likely action of every agent for one environment's observations; language
    /// agents send their own generated messages (ε = 0), written to `sent` (`[N, msg_len]`)
    /// when given.
    pub fn act_greedy(&mut self, obs: &[f32], actions: &mut [usize], sent: Option<&mut [u32]>) {
        let (n, l) = (self.spec.n_agents, self.msg_len);
        // one copy's slices of the rollout buffers (overwritten by the next collection anyway)
        let a = &mut self.actions[..n];
        let lp = &mut self.logp[..n];
        let v = &mut self.values[..n];
        let oracle = &mut self.oracle[..n * l];
        let own = &mut self.sent[..n * l];
        let mut unused = Rng::new(0);
        let cont = [self.eval_cont];
        Self::describe(&self.envs[..1], &self.spec, obs, l, oracle);
        let comm = self.learner.comm();
        self.learner.act(
            obs,
            &cont,
            1,
            &mut self.eval_hidden,
            true,
            &mut unused,
            oracle,
            0.0,
            ActOut {
                sent: comm.token_messages().then_some(&mut own[..]),
                ..ActOut::new(a, lp, v)
            },
        );
        if let Some(s) = sent {
            let k = s.len().min(own.len());
            s[..k].copy_from_slice(&own[..k]);
        }
        self.eval_cont = 1.0;
        for (x, &y) in actions.iter_mut().zip(a.iter()) {
            *x = y as usize;
        }
    }

    /// One greedy episode on `env` from `seed` (neither the training copies nor their
    /// generators are touched).
    pub fn evaluate(&mut self, env: &mut dyn Env, seed: u64) -> EpisodeStats {
        self.begin_episode();
        let saved = self.learner.take_accuracy();
        let frames = self.frames;
        let mut st = greedy_episode(env, seed, frames, |obs, actions| {
            self.act_greedy(obs, actions, None)
        });
        let acc = self.learner.take_accuracy();
        st.message_accuracy = if acc.messages > 0 {
            acc.exact_ratio()
        } else {
            f64::NAN
        };
        self.learner.restore_accuracy(saved);
        st
    }

    /// The first environment's messages at the latest step as text, `generated / oracle`
    /// per agent (language variants; the sent words for Emergent-Discrete; empty otherwise).
    pub fn sample_messages(&self) -> String {
        let (n, l) = (self.spec.n_agents, self.msg_len);
        if l == 0 {
            return String::new();
        }
        if self.learner.comm() == Comm::EmergentDiscrete {
            // emergent words have no oracle to compare with: what each agent sent
            return (0..n)
                .map(|i| format!("{i}: {}", self.decode(&self.sent[i * l..(i + 1) * l])))
                .collect::<Vec<_>>()
                .join(" | ");
        }
        let gen = &self.learner.generated;
        (0..n)
            .map(|i| {
                let o = self.decode(&self.oracle[i * l..(i + 1) * l]);
                if gen.len() >= (i + 1) * l {
                    format!("{i}: {} / {o}", self.decode(&gen[i * l..(i + 1) * l]))
                } else {
                    format!("{i}: {o}")
                }
            })
            .collect::<Vec<_>>()
            .join(" | ")
    }

    /// Slots of one message (0 without a language).
    pub fn msg_len(&self) -> usize {
        self.msg_len
    }

    /// Decodes token ids with the task's oracle vocabulary (language variants).
    pub fn decode(&self, tokens: &[u32]) -> String {
        self.envs[0]
            .oracle()
            .map(|o| o.decode(tokens))
            .unwrap_or_default()
    }

    /// The state to checkpoint (call between rollouts).
    pub fn state(&self) -> OnPolicyState {
        let n = self.spec.n_agents;
        OnPolicyState {
            learner: self.learner.state(),
            copies: (0..self.envs.len())
                .map(|b| CopyState {
                    env: self.envs[b].state_json().to_string(),
                    stream: self.streams[b].clone(),
                    ret: self.ep_ret[b],
                    agent_ret: self.ep_agent_ret[b * n..(b + 1) * n].to_vec(),
                    len: self.ep_len[b],
                    max: self.ep_max[b],
                    ret_int: self.ep_int[b],
                    intrinsic: self.int_eps.iter().map(|m| m[b].clone()).collect(),
                })
                .collect(),
            hidden: self.hidden.clone(),
            cont: self.cont.clone(),
            started: self.started,
            rng: self.rng.clone(),
            frames: self.frames,
            episodes: self.episodes,
            intrinsic: self.intrinsic.as_ref().map_or_else(Vec::new, |m| m.state()),
        }
    }

    /// Restores a checkpointed state of a trainer built from the same setup.
    pub fn restore(&mut self, s: OnPolicyState) -> Result<(), LearnError> {
        if s.copies.len() != self.envs.len()
            || s.hidden.actor.len() != self.hidden.actor.len()
            || s.cont.len() != self.cont.len()
        {
            return Err(LearnError::Checkpoint(
                "number of environments or hidden size differs".into(),
            ));
        }
        self.learner.restore(s.learner)?;
        match &mut self.intrinsic {
            Some(m) => m.restore(s.intrinsic)?,
            None if s.intrinsic.is_empty() => {}
            None => {
                return Err(LearnError::Checkpoint(
                    "the checkpoint has intrinsic modules, the config none".into(),
                ))
            }
        }
        let n = self.spec.n_agents;
        let stride = n * self.spec.obs_stride;
        for (b, c) in s.copies.into_iter().enumerate() {
            if s.started {
                let v: serde_json::Value = serde_json::from_str(&c.env)
                    .map_err(|e| LearnError::Checkpoint(format!("environment state: {e}")))?;
                // re-seeded again by the next rollout's start, like the uninterrupted run
                self.envs[b]
                    .reset_to_json(&v, 0, &mut self.obs[b * stride..(b + 1) * stride])
                    .map_err(|e| LearnError::Checkpoint(format!("environment state: {e}")))?;
            }
            self.streams[b] = c.stream;
            self.ep_ret[b] = c.ret;
            if c.agent_ret.len() == n {
                self.ep_agent_ret[b * n..(b + 1) * n].copy_from_slice(&c.agent_ret);
            }
            self.ep_len[b] = c.len;
            self.ep_max[b] = c.max;
            self.ep_int[b] = c.ret_int;
            if c.intrinsic.len() != self.int_eps.len() {
                return Err(LearnError::Checkpoint(
                    "intrinsic modules of the checkpoint and the config differ".into(),
                ));
            }
            for (m, ep) in self.int_eps.iter_mut().zip(c.intrinsic) {
                m[b] = ep;
            }
        }
        self.hidden = s.hidden;
        self.cont = s.cont;
        self.started = s.started;
        self.rng = s.rng;
        self.frames = s.frames;
        self.episodes = s.episodes;
        Ok(())
    }

    /// GEMM flops of one update, for GFLOP/s reports.
    pub fn update_flops(&self) -> f64 {
        self.learner.update_flops(self.roll.t_len, self.roll.n_envs)
    }

    /// One training step of the intrinsic modules on the latest rollout: every observation
    /// of it for RND, every transition that stays inside an episode for E3B's inverse model
    /// (a step that ends an episode is followed by the next episode's first observation).
    fn train_intrinsic(&mut self) -> Result<(), LearnError> {
        let Some(m) = &mut self.intrinsic else {
            return Ok(());
        };
        let (t_len, e, n) = (self.roll.t_len, self.roll.n_envs, self.spec.n_agents);
        let s = self.spec.obs_stride;
        let dims = &self.spec.obs_dims;
        let bt = &mut self.int_batch;
        bt.obs.resize_with(n, Vec::new);
        bt.actions.resize_with(n, Vec::new);
        bt.joint.clear();
        // JIM reads the joint observation, LIM each agent's own: lay out only what is read
        let joint = m.is_joint();
        for (i, (o, a)) in bt.obs.iter_mut().zip(&mut bt.actions).enumerate() {
            o.clear();
            a.clear();
            if !joint {
                for r in 0..(t_len + 1) * e {
                    let x = (r * n + i) * s;
                    o.extend_from_slice(&self.roll.obs[x..x + dims[i]]);
                }
            }
            a.extend((0..t_len * e).map(|r| self.roll.actions[r * n + i]));
        }
        if joint {
            for r in 0..(t_len + 1) * e {
                for (i, &d) in dims.iter().enumerate() {
                    let x = (r * n + i) * s;
                    bt.joint.extend_from_slice(&self.roll.obs[x..x + d]);
                }
            }
        }
        bt.obs_mask.clear();
        bt.obs_mask.resize((t_len + 1) * e, 1.0);
        bt.mask.clear();
        bt.mask.extend(
            self.roll.terminated[..t_len * e]
                .iter()
                .zip(&self.roll.truncated)
                .map(|(&a, &b)| if a + b > 0.0 { 0.0 } else { 1.0 }),
        );
        let loss = m.train_on(
            &bt.obs,
            &bt.joint,
            &bt.actions,
            &bt.obs_mask,
            &bt.mask,
            t_len,
            e,
        )?;
        self.last_intrinsic_loss = Some(loss);
        Ok(())
    }
}

/// The latest rollout in the layout [`IntrinsicSet::train_on`] reads (buffers reused).
#[derive(Default)]
struct IntrinsicBatch {
    obs: Vec<Vec<f32>>,
    joint: Vec<f32>,
    actions: Vec<Vec<u32>>,
    obs_mask: Vec<f32>,
    mask: Vec<f32>,
}
