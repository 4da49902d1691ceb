//! MAPPO (thesis §3.4.3, PPO §2.5.2) with the recurrent actor and centralised critic of the
//! language-augmented MAPPO code (seed-code §2.4), without communication (`algo.comm =
//! "no-comm"`). Per agent `i`:
//!
//! - actor: `o_i → LnMlp → LnGru → LnMlp(ReLU) → Linear(gain 0.01) → π_i(·|τ_i)`;
//! - critic: `(o_1, …, o_N) → LnMlp → LnGru → LnMlp(ReLU) → Linear(gain 1) → V_i(τ)`, on the
//!   joint-observation history (one critic per agent, as the code).
//!
//! One update = `epochs` passes over the rollout, each split into `minibatches` groups of whole
//! environments (full `T`-step sequences, BPTT from the hidden state stored at the rollout's
//! start). Per agent and minibatch (eq. 2.23 and the MAPPO code):
//!
//! - `ρ = exp(log π(a|τ) − log π_old(a|τ))`, `L_actor = −mean(min(ρ Â, clip(ρ, 1 ± ε) Â))`;
//! - `L_value = mean(max(huber(V − R̂), huber(V_old + clip(V − V_old, ±ε) − R̂)))` on returns
//!   normalised by a running [`ValueNorm`];
//! - `L_i = L_actor − c_H · H[π]  + L_value`; the agents' losses are averaged into one scalar,
//!   each agent's gradient is clipped to norm `max_grad_norm`, then Adam.
//!
//! The actor and critic learning rate is × `warmup_factor` while fewer than `warmup_steps`
//! environment steps have been collected (Table B.1: ×0.01 for 50 000 steps).
//!
//! Where no agent's part of the update reads another's (separate networks, no messages
//! between agents: No-Comm, Observations), a minibatch runs half of the agents on a second
//! tape on the other core, with the same floats as one tape.

use chorus_nn::layers::{Linear, LnGru, LnMlp, WeightInit};
use chorus_nn::optim::{clip_grad_norm, clip_grad_norm_multi, Adam, AdamConfig, Optimizer};
use chorus_nn::{Act, ParamId, Params, Tape, Var};
use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use super::gae::{gae, GaeInput};
use super::value_norm::ValueNorm;
use crate::comm::dataset::LanguageDataset;
use crate::comm::language::{broadcast_batch, LanguageConfig, LanguageModel, MessageAccuracy};
use crate::error::{invalid, LearnError};

/// `[mappo]`: every MAPPO setting, defaults = thesis Table B.1 where it gives one, else the
/// MAPPO code (seed-code §2.4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappoConfig {
    /// Hidden size H of every block (64, Table B.1).
    pub hidden: usize,
    /// Extra hidden layers of each MLP block (1: two hidden layers, Fig. B.2).
    pub n_hidden: usize,
    /// Parallel environments per rollout (250, Table B.1).
    pub n_envs: usize,
    /// Steps per rollout (100: 250 × 100 = 25 000 steps per update).
    pub rollout_len: usize,
    /// PPO epochs per update (15, Table B.1).
    pub epochs: usize,
    /// Minibatches per epoch, each a group of whole environments (1, Table B.1).
    pub minibatches: usize,
    /// Adam learning rate of actor and critic (5e-4, Table B.1).
    pub lr: f64,
    /// Adam ε (1e-5, the code).
    pub adam_eps: f64,
    /// Environment steps at the reduced learning rate (50 000, Table B.1).
    pub warmup_steps: u64,
    /// Learning-rate factor during warm-up (0.01, Table B.1).
    pub warmup_factor: f64,
    /// Discount γ (0.99).
    pub gamma: f64,
    /// GAE λ (0.95).
    pub gae_lambda: f64,
    /// PPO clip ε, also the value clip (0.2).
    pub clip: f64,
    /// Entropy bonus coefficient c_H (0.01).
    pub entropy_coef: f64,
    /// Huber δ of the value loss (10, the code).
    pub huber_delta: f64,
    /// Gradient-norm clip per agent (10).
    pub max_grad_norm: f64,
    /// Normalise value targets with a running [`ValueNorm`] (true).
    pub value_norm: bool,
    /// Its EMA factor (0.99999).
    pub value_norm_beta: f64,
    /// Normalise advantages over the rollout (true).
    pub adv_norm: bool,
    /// One network for all agents, with a one-hot agent id appended to its inputs (false:
    /// separate networks, the code's only working mode).
    pub share_params: bool,
    /// Bootstrap an episode cut by the step limit from its final observation's value (true).
    /// The MAPPO code treats every end as terminal (false).
    pub bootstrap_truncated: bool,
    /// Context dimension C of the communication policy (16; 2 for Emergent-Continuous,
    /// Table B.1).
    pub context_dim: usize,
    /// Dynamic loss weights `w_k = 1/|L_k|` (eq. 5.7) over the actor, value, CLIP and
    /// captioning losses (false; the language experiments set it, as the authors' script).
    pub dynamic_weights: bool,
    /// Use the current minibatch's loss values for the weights (the code) instead of the
    /// previous minibatch's `L_{k−1}` (eq. 5.7, the default).
    pub dynamic_weights_current: bool,
    /// σ of the ε-oracle decay (eq. B.1; 2, Table B.1).
    pub eps_smooth: f64,
    /// Steps T over which ε decays (0: the run's frames, the code's default).
    pub eps_steps: u64,
}

impl Default for MappoConfig {
    fn default() -> Self {
        MappoConfig {
            hidden: 64,
            n_hidden: 1,
            n_envs: 250,
            rollout_len: 100,
            epochs: 15,
            minibatches: 1,
            lr: 5e-4,
            adam_eps: 1e-5,
            warmup_steps: 50_000,
            warmup_factor: 0.01,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            entropy_coef: 0.01,
            huber_delta: 10.0,
            max_grad_norm: 10.0,
            value_norm: true,
            value_norm_beta: 0.99999,
            adv_norm: true,
            share_params: false,
            bootstrap_truncated: true,
            context_dim: 16,
            dynamic_weights: false,
            dynamic_weights_current: false,
            eps_smooth: 2.0,
            eps_steps: 0,
        }
    }
}

impl MappoConfig {
    /// Rejects settings the learner cannot run with, naming the key.
    pub fn validate(&self) -> Result<(), LearnError> {
        let pos = |k: &str, v: usize| {
            if v == 0 {
                Err(invalid(&format!("mappo.{k}"), "must be at least 1"))
            } else {
                Ok(())
            }
        };
        pos("hidden", self.hidden)?;
        pos("n_envs", self.n_envs)?;
        pos("rollout_len", self.rollout_len)?;
        pos("epochs", self.epochs)?;
        pos("minibatches", self.minibatches)?;
        pos("context_dim", self.context_dim)?;
        if !(self.eps_smooth.is_finite() && self.eps_smooth > 0.0) {
            return Err(invalid("mappo.eps_smooth", "must be a positive number"));
        }
        if self.minibatches > self.n_envs {
            return Err(invalid(
                "mappo.minibatches",
                format!(
                    "{} minibatches of {} environments",
                    self.minibatches, self.n_envs
                ),
            ));
        }
        let unit = |k: &str, v: f64| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(invalid(&format!("mappo.{k}"), "must be in [0, 1]"))
            }
        };
        unit("gamma", self.gamma)?;
        unit("gae_lambda", self.gae_lambda)?;
        unit("warmup_factor", self.warmup_factor)?;
        unit("value_norm_beta", self.value_norm_beta)?;
        let nonneg = |k: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(invalid(
                    &format!("mappo.{k}"),
                    "must be a non-negative number",
                ))
            }
        };
        nonneg("lr", self.lr)?;
        nonneg("adam_eps", self.adam_eps)?;
        nonneg("clip", self.clip)?;
        nonneg("entropy_coef", self.entropy_coef)?;
        nonneg("huber_delta", self.huber_delta)?;
        nonneg("max_grad_norm", self.max_grad_norm)?;
        Ok(())
    }
}

/// Sizes the learner is built for.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MappoLayout {
    /// Agents N.
    pub n_agents: usize,
    /// Observation size of each agent.
    pub obs_dims: Vec<usize>,
    /// Row stride of observation buffers (largest `obs_dims` entry).
    pub obs_stride: usize,
    /// Actions of each agent.
    pub n_actions: Vec<usize>,
}

impl MappoLayout {
    /// Size of the joint observation (Σ obs_dims).
    pub fn joint_dim(&self) -> usize {
        self.obs_dims.iter().sum()
    }
}

/// Communication of the agents (`algo.comm`, thesis §5.4.2, Table 5.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Comm {
    /// Plain MAPPO (display name `mappo`).
    #[serde(rename = "none")]
    None,
    /// No Communication: plain MAPPO's networks, under the thesis' name.
    #[serde(rename = "no-comm")]
    NoComm,
    /// The thesis' method: generated messages (oracle ones with probability ε), language
    /// losses, RL gradients into the language encoder.
    #[serde(rename = "language")]
    Language,
    /// Oracle messages only, language losses trained.
    #[serde(rename = "oracle")]
    Oracle,
    /// Each agent's continuous context `c_comm` (dim C) concatenated and broadcast, trained
    /// end to end by the RL loss.
    #[serde(rename = "emergent-continuous")]
    EmergentContinuous,
    /// Every agent's raw observation broadcast.
    #[serde(rename = "observations")]
    Observations,
    /// Token sentences sampled by each speaker's decoder with a straight-through
    /// Gumbel-softmax, trained end to end by the RL loss through the listeners (no language
    /// losses; the authors' code never trained this variant, seed-code §5.13).
    ///
    /// The centralised critics read the heard messages too, but with the value loss's
    /// gradient stopped there: a speaker is shaped by its listeners' policy loss only. The
    /// critics see the joint observation the messages are drawn from, so a message tells them
    /// nothing new, and their regression onto noisy returns pushed the speakers around: on
    /// the 2-target referential test game 1 of 3 seeds learned with that gradient, 4 of 5
    /// without it. (Emergent-Continuous keeps the authors' end-to-end critic path.)
    #[serde(rename = "emergent-discrete")]
    EmergentDiscrete,
    /// No messages exchanged, language losses trained.
    #[serde(rename = "no-comm+language")]
    NoCommLanguage,
    /// Oracle messages, encoded by a language encoder that receives no gradient at all.
    #[serde(rename = "oracle+no-language")]
    OracleNoLanguage,
}

impl Comm {
    /// The config and display name.
    pub fn name(self) -> &'static str {
        match self {
            Comm::None => "none",
            Comm::NoComm => "no-comm",
            Comm::Language => "language",
            Comm::Oracle => "oracle",
            Comm::EmergentContinuous => "emergent-continuous",
            Comm::Observations => "observations",
            Comm::EmergentDiscrete => "emergent-discrete",
            Comm::NoCommLanguage => "no-comm+language",
            Comm::OracleNoLanguage => "oracle+no-language",
        }
    }

    /// Whether agents receive a message (and have a communication encoder).
    pub fn receives(self) -> bool {
        !matches!(self, Comm::None | Comm::NoComm | Comm::NoCommLanguage)
    }

    /// Whether agents compute a communication context `c_comm` (`comm_in`).
    pub fn speaks(self) -> bool {
        matches!(
            self,
            Comm::Language
                | Comm::Oracle
                | Comm::EmergentContinuous
                | Comm::EmergentDiscrete
                | Comm::NoCommLanguage
        )
    }

    /// Whether the language losses (CLIP, captioning) are trained.
    pub fn language_losses(self) -> bool {
        matches!(self, Comm::Language | Comm::Oracle | Comm::NoCommLanguage)
    }

    /// Whether messages are token sentences read by the language encoder.
    pub fn token_messages(self) -> bool {
        matches!(
            self,
            Comm::Language | Comm::Oracle | Comm::OracleNoLanguage | Comm::EmergentDiscrete
        )
    }

    /// Whether the variant has a language learner (and needs the task's oracle).
    pub fn has_language(self) -> bool {
        self.token_messages() || self.language_losses()
    }
}

/// One agent's (or the shared) networks, registered contiguously in the store.
#[derive(Clone, Debug)]
struct Nets {
    obs_in: LnMlp,
    obs_rnn: LnGru,
    act_head: LnMlp,
    act_out: Linear,
    joint_in: LnMlp,
    joint_rnn: LnGru,
    val_head: LnMlp,
    val_out: Linear,
    first: ParamId,
    last: ParamId,
}

/// One agent's communication policy: `comm_in` (its context `c_comm`) and the GRU encoding
/// the received message (`c_soc`), stepped by their own optimiser (no warm-up, as the code).
#[derive(Clone, Debug)]
struct CommNets {
    comm_in: Option<LnMlp>,
    comm_enc: Option<LnGru>,
    first: ParamId,
    last: ParamId,
}

impl Nets {
    #[allow(clippy::too_many_arguments)]
    fn new(
        p: &mut Params,
        name: &str,
        obs_in: usize,
        joint_in: usize,
        n_act: usize,
        head_in: usize,
        cfg: &MappoConfig,
        rng: &mut Rng,
    ) -> Nets {
        let h = cfg.hidden;
        let k = cfg.n_hidden;
        let before = p.infos().len();
        let obs_mlp = LnMlp::new(
            p,
            &format!("{name}.obs_in"),
            obs_in,
            h,
            h,
            k,
            Act::None,
            rng,
        );
        let obs_rnn = LnGru::new(p, &format!("{name}.obs_encoder"), h, h, rng);
        let act_head = LnMlp::new(
            p,
            &format!("{name}.act_head"),
            head_in,
            h,
            h,
            k,
            Act::Relu,
            rng,
        );
        let act_out = Linear::new(
            p,
            &format!("{name}.act_out"),
            h,
            n_act,
            true,
            WeightInit::Orthogonal(0.01),
            rng,
        );
        let joint_mlp = LnMlp::new(
            p,
            &format!("{name}.joint_obs_in"),
            joint_in,
            h,
            h,
            k,
            Act::None,
            rng,
        );
        let joint_rnn = LnGru::new(p, &format!("{name}.joint_obs_encoder"), h, h, rng);
        let val_head = LnMlp::new(
            p,
            &format!("{name}.val_head"),
            head_in,
            h,
            h,
            k,
            Act::Relu,
            rng,
        );
        let val_out = Linear::new(
            p,
            &format!("{name}.val_out"),
            h,
            1,
            true,
            WeightInit::Orthogonal(1.0),
            rng,
        );
        let (first, last) = (ParamId(before), ParamId(p.infos().len() - 1));
        Nets {
            obs_in: obs_mlp,
            obs_rnn,
            act_head,
            act_out,
            joint_in: joint_mlp,
            joint_rnn,
            val_head,
            val_out,
            first,
            last,
        }
    }
}

/// Recurrent states of a batch of `E` environments, agent-major `[N, E, H]`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Hidden {
    /// Actor GRU states.
    pub actor: Vec<f32>,
    /// Critic GRU states.
    pub critic: Vec<f32>,
    /// Communication-encoder GRU states (zeros when agents receive nothing).
    pub comm: Vec<f32>,
}

impl Hidden {
    /// Zero states for `e` environments.
    pub fn zeros(n: usize, e: usize, h: usize) -> Hidden {
        Hidden {
            actor: vec![0.0; n * e * h],
            critic: vec![0.0; n * e * h],
            comm: vec![0.0; n * e * h],
        }
    }

    /// Zeroes every state of the environments whose `cont` is 0 (an episode starts there).
    fn mask(&mut self, cont: &[f32], n: usize, e: usize, h: usize) {
        for buf in [&mut self.actor, &mut self.critic, &mut self.comm] {
            for i in 0..n {
                for (r, &c) in cont.iter().enumerate().take(e) {
                    if c == 0.0 {
                        let o = (i * e + r) * h;
                        buf[o..o + h].fill(0.0);
                    }
                }
            }
        }
    }
}

/// What the learner needs from one rollout of `E` environments × `T` steps (time-major).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Rollout {
    /// Steps T.
    pub t_len: usize,
    /// Environments E.
    pub n_envs: usize,
    /// Slots of one message (the oracle's most words + EOS; 0 without a language).
    pub msg_len: usize,
    /// `[T + 1, E, N, stride]` observations (row `T`: where the next rollout starts).
    pub obs: Vec<f32>,
    /// `[T + 1, E]`: 0 where step `t` starts a new episode (the GRUs' reset mask), else 1.
    pub cont: Vec<f32>,
    /// `[T, E, N]` actions taken.
    pub actions: Vec<u32>,
    /// `[T, E, N]` their log-probabilities when taken.
    pub logp: Vec<f32>,
    /// `[T + 1, E, N]` critic outputs (normalised values).
    pub values: Vec<f32>,
    /// `[T, E, N]` rewards.
    pub rewards: Vec<f32>,
    /// `[T, E]` episode ended in a terminal state at step t.
    pub terminated: Vec<f32>,
    /// `[T, E]` episode cut by the step limit at step t.
    pub truncated: Vec<f32>,
    /// `[T, E, N]` critic outputs on the final observation of truncated episodes.
    pub final_values: Vec<f32>,
    /// `[T, E, N, msg_len]` oracle messages of every agent (language variants).
    pub oracle: Vec<u32>,
    /// `[T, E, N, msg_len]` the messages actually sent (token variants).
    pub sent: Vec<u32>,
    /// Recurrent states at the rollout's start.
    pub h0: Hidden,
    /// `[T, E, N]` advantages (filled by [`Mappo::update`]).
    pub adv: Vec<f32>,
    /// `[T, E, N]` returns, denormalised (filled by [`Mappo::update`]).
    pub ret: Vec<f32>,
}

impl Rollout {
    /// Buffers for `t_len` steps of `n_envs` environments with messages of `msg_len` slots.
    pub fn new(
        t_len: usize,
        n_envs: usize,
        layout: &MappoLayout,
        hidden: usize,
        msg_len: usize,
    ) -> Rollout {
        let n = layout.n_agents;
        let ten = t_len * n_envs * n;
        Rollout {
            t_len,
            n_envs,
            msg_len,
            obs: vec![0.0; (t_len + 1) * n_envs * n * layout.obs_stride],
            cont: vec![1.0; (t_len + 1) * n_envs],
            actions: vec![0; ten],
            logp: vec![0.0; ten],
            values: vec![0.0; ten + n_envs * n],
            rewards: vec![0.0; ten],
            terminated: vec![0.0; t_len * n_envs],
            truncated: vec![0.0; t_len * n_envs],
            final_values: vec![0.0; ten],
            oracle: vec![0; ten * msg_len],
            sent: vec![0; ten * msg_len],
            h0: Hidden::zeros(n, n_envs, hidden),
            adv: vec![0.0; ten],
            ret: vec![0.0; ten],
        }
    }
}

/// Statistics of one update (means over epochs, minibatches and agents).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MappoStats {
    /// Clipped-surrogate loss (with the entropy term).
    pub actor_loss: f64,
    /// Clipped Huber value loss (normalised returns).
    pub value_loss: f64,
    /// Policy entropy.
    pub entropy: f64,
    /// CLIP loss (eq. 5.4; 0 without language losses).
    pub clip_loss: f64,
    /// Captioning loss (eq. 5.5; 0 without language losses).
    pub capt_loss: f64,
    /// Dynamic weights `[actor, value, clip, capt]` of the last minibatch (eq. 5.7).
    pub weights: [f64; 4],
    /// Gradient norm before clipping (mean over agents).
    pub grad_norm: f64,
    /// Fraction of samples whose ratio left `1 ± ε`.
    pub clip_frac: f64,
    /// Learning-rate factor used (warm-up).
    pub lr_scale: f64,
    /// The weighted total loss of the (last) minibatch.
    pub total_loss: f64,
}

/// Serialisable state of the learner.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MappoState {
    /// Parameters.
    pub params: Vec<f32>,
    /// Adam states (agents, communication policies, language learner), as JSON.
    pub adam: Vec<String>,
    /// Value normalisers per agent.
    pub value_norm: Vec<ValueNorm>,
    /// Loss values the dynamic weights divide by.
    pub prev_losses: [f64; 4],
    /// Updates done.
    pub updates: u64,
    /// The language dataset, when there is one.
    pub dataset: Option<LanguageDataset>,
}

/// The MAPPO learner: networks, optimisers, value normalisers and the tape they run on.
pub struct Mappo {
    cfg: MappoConfig,
    comm: Comm,
    layout: MappoLayout,
    /// All parameters (agent after agent, then the communication policies, then the shared
    /// language learner).
    pub params: Params,
    nets: Vec<Nets>,
    comm_nets: Vec<CommNets>,
    /// The shared language learner (language variants).
    pub language: Option<LanguageModel>,
    adam: Vec<Adam>,
    comm_adam: Vec<Adam>,
    lang_adam: Option<Adam>,
    value_norm: Vec<ValueNorm>,
    prev_losses: [f64; 4],
    tape: Tape,
    gen_tape: Tape,
    updates: u64,
    /// Message accuracy of the generated messages since the last [`Mappo::take_accuracy`].
    accuracy: MessageAccuracy,
    /// `[E, N, msg_len]` messages generated at the latest acting step (language).
    pub generated: Vec<u32>,
    /// The language dataset (thesis §5.6.2), when `language.dataset_size > 0`: the language
    /// losses train on it instead of the latest rollout.
    pub dataset: Option<LanguageDataset>,
    /// Set once the oracle has stopped (`algo.language_stop_after`, Frozen-K): without a
    /// dataset the language losses stop and the language learner is no longer stepped.
    pub language_frozen: bool,
    // scratch, reused across calls
    ds_obs: Vec<f32>,
    x_obs: Vec<f32>,
    x_joint: Vec<f32>,
    mb_obs: Vec<f32>,
    mb_cont: Vec<f32>,
    sc: AgentScratch,
    /// The second core's share of [`Mappo::minibatch_by_agents`] (made on first use).
    side: Option<Box<Side>>,
    agent_parallel: bool,
    msgs: Vec<u32>,
    tokens: Vec<u32>,
    lengths: Vec<usize>,
    ctx: Vec<f32>,
    /// Emergent-Continuous' heard message `[T·b, N·C]` and its gradient, exchanged between the
    /// two tapes of [`Mappo::minibatch_by_agents`].
    heard: Vec<f32>,
    heard_grad: Vec<f32>,
    /// Copies of the joint-observation encodings and contexts the language losses sampled
    /// (then their gradients), in [`Mappo::minibatch_by_agents`].
    lang_je: Vec<f32>,
    lang_cx: Vec<f32>,
    gen: Vec<u32>,
    denorm: Vec<f32>,
    denorm_final: Vec<f32>,
    probs: Vec<f64>,
    items: Vec<u32>,
}

/// What every agent's part of a minibatch reads: the rollout, the minibatch's environments and
/// their joint observations `[T·b, N, stride]`.
struct Batch<'a> {
    roll: &'a Rollout,
    envs: &'a [usize],
    obs: &'a [f32],
    n: usize,
    h: usize,
}

/// Buffers an agent's part of a minibatch fills (one set per core).
#[derive(Debug, Default)]
struct AgentScratch {
    x_obs: Vec<f32>,
    joint: Vec<f32>,
    msg: Vec<f32>,
    h: Vec<f32>,
    hc: Vec<f32>,
    hm: Vec<f32>,
    act: Vec<u32>,
    f: [Vec<f32>; 4],
    /// An Emergent-Continuous context's columns of the heard message's gradient, or the
    /// gradient rows of an agent's sampled joint-observation encodings.
    ctx_grad: Vec<f32>,
    /// The steps of those rows.
    rows: Vec<u32>,
    /// The gradient rows of its sampled contexts, at the same steps.
    cx_grad: Vec<f32>,
}

/// The second core's tape, scratch and gradient store ([`Mappo::minibatch_by_agents`]).
struct Side {
    tape: Tape,
    sc: AgentScratch,
    /// A store laid out like the learner's; only its gradients are used.
    grads: Params,
}

impl Side {
    fn new(p: &Params) -> Side {
        Side {
            tape: Tape::new(),
            sc: AgentScratch::default(),
            grads: p.clone(),
        }
    }
}

/// An agent's encodings of the minibatch's sequences `[T·b, ·]`.
#[derive(Clone, Copy)]
struct Encoded {
    obs: Var,
    joint: Var,
    /// The context `c_comm` (speakers).
    ctx: Option<Var>,
}

/// An agent's terms of the minibatch loss and their statistics.
struct AgentTerms {
    /// `L_actor − c_H·H` and its value.
    actor: Var,
    actor_val: f32,
    /// `L_value` and its value.
    value: Var,
    value_val: f32,
    actor_loss: f64,
    value_loss: f64,
    entropy: f64,
    clip_frac: f64,
}

impl AgentTerms {
    fn add_to(&self, st: &mut MappoStats) {
        st.clip_frac += self.clip_frac;
        st.actor_loss += self.actor_loss;
        st.value_loss += self.value_loss;
        st.entropy += self.entropy;
    }
}

/// The messages `src: [T, E, N, ml]` of the minibatch's environments `envs`, `[T·b, N, ml]`
/// in the minibatch's row order.
fn gather_msgs(
    src: &[u32],
    t_len: usize,
    envs: &[usize],
    e_all: usize,
    n: usize,
    ml: usize,
    out: &mut Vec<u32>,
) {
    out.clear();
    for t in 0..t_len {
        for &env in envs {
            let o = (t * e_all + env) * n * ml;
            out.extend_from_slice(&src[o..o + n * ml]);
        }
    }
}

/// Agent `i`'s recurrent states at the rollout's start, one row per minibatch environment.
fn h0_rows(src: &[f32], mb: &Batch, i: usize, out: &mut Vec<f32>) {
    out.clear();
    for &env in mb.envs {
        let o = (i * mb.roll.n_envs + env) * mb.h;
        out.extend_from_slice(&src[o..o + mb.h]);
    }
}

/// Records agent `i`'s encoders over the minibatch's whole sequences: the actor's
/// observation encoder, the critic's joint-observation encoder and a speaker's context.
#[allow(clippy::too_many_arguments)]
fn encode_agent(
    tp: &mut Tape,
    p: &Params,
    nt: &Nets,
    cn: Option<&CommNets>,
    layout: &MappoLayout,
    share: bool,
    mb: &Batch,
    cont: Var,
    i: usize,
    sc: &mut AgentScratch,
) -> Encoded {
    let (t_len, b, h) = (mb.roll.t_len, mb.envs.len(), mb.h);
    let rows = t_len * b;
    h0_rows(&mb.roll.h0.actor, mb, i, &mut sc.h);
    h0_rows(&mb.roll.h0.critic, mb, i, &mut sc.hc);
    Mappo::actor_input(layout, share, mb.obs, rows, i, &mut sc.x_obs);
    let sid = share.then_some(i);
    Mappo::critic_input(layout, sid, mb.obs, rows, &mut sc.joint);
    // input rows → LnMlp → LnGru over the T steps from the stored states, back to rows
    let encode = |tp: &mut Tape, x: &[f32], mlp: &LnMlp, rnn: &LnGru, h0: &[f32]| {
        let x = tp.input(x, &[rows, x.len() / rows]);
        let x = mlp.forward(tp, p, x);
        let x = tp.reshape(x, &[t_len, b, h]);
        let h0 = tp.input(h0, &[b, h]);
        let (_, y) = rnn.forward(tp, p, x, h0, Some(cont));
        tp.reshape(y, &[rows, h])
    };
    let obs = encode(tp, &sc.x_obs, &nt.obs_in, &nt.obs_rnn, &sc.h);
    let joint = encode(tp, &sc.joint, &nt.joint_in, &nt.joint_rnn, &sc.hc);
    let ctx = cn
        .and_then(|c| c.comm_in.as_ref())
        .map(|ci| ci.forward(tp, p, obs));
    Encoded { obs, joint, ctx }
}

/// Records agent `i`'s policy and value heads on its encodings (and on the received message
/// `msg`, when it has a communication encoder) and its PPO terms (eq. 2.23); normalises its
/// returns with `vn` first when `value_norm`.
#[allow(clippy::too_many_arguments)]
fn agent_terms(
    tp: &mut Tape,
    p: &Params,
    nt: &Nets,
    cn: Option<&CommNets>,
    cfg: &MappoConfig,
    comm: Comm,
    mb: &Batch,
    cont: Var,
    i: usize,
    msg: Option<Var>,
    enc: Encoded,
    vn: &mut ValueNorm,
    sc: &mut AgentScratch,
) -> AgentTerms {
    let (n, t_len, e_all, b, h) = (mb.n, mb.roll.t_len, mb.roll.n_envs, mb.envs.len(), mb.h);
    let rows = t_len * b;
    let clip = cfg.clip as f32;
    let roll = mb.roll;
    // per-sample targets [T, b]
    let gather = |src: &[f32], out: &mut Vec<f32>| {
        out.clear();
        for t in 0..t_len {
            for &env in mb.envs {
                out.push(src[(t * e_all + env) * n + i]);
            }
        }
    };
    let [old_logp, adv, ret, old_v] = &mut sc.f;
    gather(&roll.logp, old_logp);
    gather(&roll.adv, adv);
    gather(&roll.ret, ret);
    gather(&roll.values[..t_len * e_all * n], old_v);
    sc.act.clear();
    for t in 0..t_len {
        for &env in mb.envs {
            sc.act.push(roll.actions[(t * e_all + env) * n + i]);
        }
    }
    if cfg.value_norm {
        vn.update(ret);
        vn.normalize(ret);
    }
    let (ya, yc) = match (msg, cn.and_then(|c| c.comm_enc.as_ref())) {
        (Some(m), Some(ce)) => {
            h0_rows(&roll.h0.comm, mb, i, &mut sc.hm);
            let d = tp.shape(m).last();
            let m = tp.reshape(m, &[t_len, b, d]);
            let hm = tp.input(&sc.hm, &[b, h]);
            let (_, cs) = ce.forward(tp, p, m, hm, Some(cont));
            let cs = tp.reshape(cs, &[rows, h]);
            // Emergent-Discrete: the critic reads the heard message but its value loss
            // does not shape it (see `Comm::EmergentDiscrete`)
            let cv = if comm == Comm::EmergentDiscrete {
                tp.detach(cs)
            } else {
                cs
            };
            (tp.concat(&[cs, enc.obs]), tp.concat(&[cv, enc.joint]))
        }
        _ => (enc.obs, enc.joint),
    };
    let y = nt.act_head.forward(tp, p, ya);
    let logits = nt.act_out.forward(tp, p, y, Act::None);
    let lp = tp.log_softmax(logits);
    let acts = tp.ids(&sc.act);
    let logp = tp.gather(lp, acts);
    let (surr, ratio) = clipped_surrogate(tp, logp, old_logp, adv, clip);
    let actor = tp.scale(surr, -1.0);
    let ent = tp.entropy(logits);
    let ent = tp.mean(ent);
    let clip_frac = tp
        .value(ratio)
        .iter()
        .filter(|&&r| (r - 1.0).abs() > clip)
        .count() as f64
        / rows as f64;
    let yc = nt.val_head.forward(tp, p, yc);
    let v = nt.val_out.forward(tp, p, yc, Act::None);
    let v = tp.reshape(v, &[rows]);
    let value = value_loss(tp, v, old_v, ret, clip, cfg.huber_delta as f32);
    let (actor_loss, value_loss, entropy) = (
        tp.value(actor)[0] as f64,
        tp.value(value)[0] as f64,
        tp.value(ent)[0] as f64,
    );
    let e_term = tp.scale(ent, -(cfg.entropy_coef as f32));
    let actor = tp.add(actor, e_term);
    AgentTerms {
        actor,
        actor_val: tp.value(actor)[0],
        value,
        value_val: tp.value(value)[0],
        actor_loss,
        value_loss,
        entropy,
        clip_frac,
    }
}

/// The total loss `Σ_k w_k L_k` (eq. 5.6) on `tp` from the agents' mean actor and value
/// losses and, for language variants, the CLIP and captioning losses with their values;
/// records the weights (eq. 5.7) and the total in `st`. A non-finite total is an error
/// naming update `updates`.
#[allow(clippy::too_many_arguments)]
fn weighted_total(
    tp: &mut Tape,
    cfg: &MappoConfig,
    language: Option<&LanguageModel>,
    prev: &mut [f64; 4],
    updates: u64,
    l_actor: Var,
    l_value: Var,
    lang: Option<((Var, f64), (Var, f64))>,
    st: &mut MappoStats,
) -> Result<Var, LearnError> {
    let (lc, lk) = lang.map_or((0.0, 0.0), |((_, c), (_, k))| (c, k));
    let cur = [
        tp.value(l_actor)[0] as f64,
        tp.value(l_value)[0] as f64,
        lc,
        lk,
    ];
    let w = loss_weights(cfg, language, prev, cur);
    st.weights = w;
    let total = total_of(tp, l_actor, l_value, lang.map(|((c, _), (k, _))| (c, k)), w);
    let lv = tp.value(total)[0];
    st.total_loss = lv as f64;
    if !lv.is_finite() {
        return Err(LearnError::NonFinite {
            what: "MAPPO loss",
            value: lv,
            update: updates,
        });
    }
    Ok(total)
}

/// `w_actor·L_actor + w_value·L_value` (+ `w_clip·L_clip + w_capt·L_capt` with the language
/// losses `lang`) on the tape: eq. 5.6 with the weights `w` of [`loss_weights`].
fn total_of(
    tp: &mut Tape,
    l_actor: Var,
    l_value: Var,
    lang: Option<(Var, Var)>,
    w: [f64; 4],
) -> Var {
    let a = tp.scale(l_actor, w[0] as f32);
    let v = tp.scale(l_value, w[1] as f32);
    let mut total = tp.add(a, v);
    if let Some((lc, lk)) = lang {
        let lc = tp.scale(lc, w[2] as f32);
        let lk = tp.scale(lk, w[3] as f32);
        total = tp.add(total, lc);
        total = tp.add(total, lk);
    }
    total
}

/// `s · Σ xs` on the tape, summed in order.
fn scaled_sum(tp: &mut Tape, xs: &[Var], s: f32) -> Var {
    let mut acc = xs[0];
    for &x in &xs[1..] {
        acc = tp.add(acc, x);
    }
    tp.scale(acc, s)
}

/// `Σ xs / |xs|` on the tape, summed in order (the agents' mean loss).
fn mean_of(tp: &mut Tape, xs: &[Var]) -> Var {
    scaled_sum(tp, xs, 1.0 / xs.len() as f32)
}

/// The weights `w_k` of the total loss `Σ_k w_k L_k` (eq. 5.6) for the losses `cur`
/// `[actor, value, clip, capt]`: `1/|L_{k−1}|` (eq. 5.7; `1/|L_k|` with
/// `dynamic_weights_current`) when dynamic, else 1, 1 and the language table's weights;
/// records `cur` as the next minibatch's previous losses.
fn loss_weights(
    cfg: &MappoConfig,
    language: Option<&LanguageModel>,
    prev: &mut [f64; 4],
    cur: [f64; 4],
) -> [f64; 4] {
    let (clip_w, capt_w) = language.map_or((1.0, 1.0), |l| (l.cfg.clip_weight, l.cfg.capt_weight));
    let w: [f64; 4] = if cfg.dynamic_weights {
        let base = if cfg.dynamic_weights_current {
            cur
        } else {
            *prev
        };
        base.map(|b| {
            if b.abs() > 1e-12 && b.is_finite() {
                1.0 / b.abs()
            } else {
                1.0
            }
        })
    } else {
        [1.0, 1.0, clip_w, capt_w]
    };
    for (pv, &c) in prev.iter_mut().zip(&cur) {
        if c != 0.0 && c.is_finite() {
            *pv = c;
        }
    }
    w
}

/// The language losses of one minibatch on `items` (`r·N + i`: agent `i` at environment step
/// `r` of `msgs: [R, N, ml]`, the oracle's messages): CLIP (eq. 5.1–5.4) between each item's
/// joint-observation encoding (`enc.0`, one row per item) and the encoded oracle broadcast of
/// its step, and captioning (eq. 5.5) of each item's own oracle message from its context
/// `c_comm` (`enc.1`, one row per item; 0 when the variant has none). `scratch` holds the
/// padded broadcasts.
fn language_losses(
    lm: &LanguageModel,
    tp: &mut Tape,
    p: &Params,
    enc: (Var, Option<Var>),
    batch: (&[u32], &[u32], usize, usize),
    scratch: (&mut Vec<u32>, &mut Vec<usize>),
) -> (Var, Var) {
    let (msgs, items, n, ml) = batch;
    let (tokens, lengths) = scratch;
    let mut item_msgs = Vec::with_capacity(items.len() * n * ml);
    let mut targets = Vec::with_capacity(items.len() * ml);
    for &it in items {
        let (r, i) = (it as usize / n, it as usize % n);
        item_msgs.extend_from_slice(&msgs[r * n * ml..(r + 1) * n * ml]);
        targets.extend_from_slice(&msgs[(r * n + i) * ml..(r * n + i + 1) * ml]);
    }
    let width = broadcast_batch(&item_msgs, n, ml, tokens, lengths);
    let be = lm.encode_ids(tp, p, tokens, lengths, width);
    let l_clip = lm.clip_loss(tp, p, enc.0, be);
    let l_capt = match enc.1 {
        Some(cx) => lm.caption_loss(tp, p, cx, &targets, ml),
        None => tp.full(&[1], 0.0),
    };
    (l_clip, l_capt)
}

fn adam_for(n: usize, lr: f64, eps: f64) -> Result<Adam, LearnError> {
    Ok(Adam::new(
        n,
        AdamConfig {
            lr,
            eps,
            ..AdamConfig::default()
        },
    )?)
}

impl Mappo {
    /// Builds the networks for `layout`; `vocab` is the task's vocabulary size (variants with
    /// a language need one).
    pub fn new(
        cfg: &MappoConfig,
        comm: Comm,
        lang: &LanguageConfig,
        layout: &MappoLayout,
        vocab: Option<usize>,
        rng: &mut Rng,
    ) -> Result<Mappo, LearnError> {
        cfg.validate()?;
        let n = layout.n_agents;
        let h = cfg.hidden;
        let c = cfg.context_dim;
        let mut params = Params::new();
        let id = if cfg.share_params { n } else { 0 };
        let joint = layout.joint_dim() + id;
        let n_nets = if cfg.share_params { 1 } else { n };
        if cfg.share_params && layout.n_actions.iter().any(|&a| a != layout.n_actions[0]) {
            return Err(invalid(
                "mappo.share_params",
                "agents with different action counts cannot share one network",
            ));
        }
        if comm.has_language() && vocab.is_none() {
            return Err(invalid(
                "algo.comm",
                format!(
                    "`{}` needs a task with a language oracle (e.g. predator_prey)",
                    comm.name()
                ),
            ));
        }
        if comm.receives() && cfg.share_params {
            return Err(invalid(
                "mappo.share_params",
                "communication variants have separate networks per agent (as the authors')",
            ));
        }
        let head_in = if comm.receives() { 2 * h } else { h };
        let name = |i: usize| {
            if cfg.share_params {
                "shared".to_string()
            } else {
                format!("agent{i}")
            }
        };
        let nets: Vec<Nets> = (0..n_nets)
            .map(|i| {
                let obs = if cfg.share_params {
                    layout.obs_stride + id
                } else {
                    layout.obs_dims[i]
                };
                let a = layout.n_actions[i];
                Nets::new(&mut params, &name(i), obs, joint, a, head_in, cfg, rng)
            })
            .collect();
        let msg_in = match comm {
            Comm::EmergentContinuous => n * c,
            Comm::Observations => layout.joint_dim(),
            _ => c,
        };
        let comm_nets: Vec<CommNets> = if comm.speaks() || comm.receives() {
            (0..n)
                .map(|i| {
                    let before = params.infos().len();
                    let comm_in = comm.speaks().then(|| {
                        LnMlp::new(
                            &mut params,
                            &format!("{}.comm_in", name(i)),
                            h,
                            h,
                            c,
                            cfg.n_hidden,
                            Act::Tanh,
                            rng,
                        )
                    });
                    let comm_enc = comm.receives().then(|| {
                        LnGru::new(
                            &mut params,
                            &format!("{}.comm_encoder", name(i)),
                            msg_in,
                            h,
                            rng,
                        )
                    });
                    CommNets {
                        comm_in,
                        comm_enc,
                        first: ParamId(before),
                        last: ParamId(params.infos().len() - 1),
                    }
                })
                .collect()
        } else {
            Vec::new()
        };
        let language = match (comm.has_language(), vocab) {
            (true, Some(v)) => Some(
                LanguageModel::new(&mut params, "language", v, c, h, lang, rng)
                    .map_err(|why| invalid("language", why))?,
            ),
            _ => None,
        };
        let adam = nets
            .iter()
            .map(|nt| adam_for(params.range(nt.first, nt.last).len(), cfg.lr, cfg.adam_eps))
            .collect::<Result<Vec<_>, _>>()?;
        let comm_adam = comm_nets
            .iter()
            .map(|cn| adam_for(params.range(cn.first, cn.last).len(), cfg.lr, cfg.adam_eps))
            .collect::<Result<Vec<_>, _>>()?;
        let lang_adam = match &language {
            Some(l) => Some(adam_for(l.param_range(&params).len(), lang.lr, 1e-8)?),
            None => None,
        };
        Ok(Mappo {
            value_norm: vec![ValueNorm::new(cfg.value_norm_beta); n],
            prev_losses: [1.0, 1.0, 1.0, 1.0 / lang.capt_weight.max(1e-12)],
            cfg: cfg.clone(),
            comm,
            layout: layout.clone(),
            params,
            nets,
            comm_nets,
            language,
            adam,
            comm_adam,
            lang_adam,
            tape: Tape::new(),
            gen_tape: Tape::new(),
            updates: 0,
            accuracy: MessageAccuracy::default(),
            generated: Vec::new(),
            dataset: None,
            language_frozen: false,
            ds_obs: Vec::new(),
            x_obs: Vec::new(),
            x_joint: Vec::new(),
            mb_obs: Vec::new(),
            mb_cont: Vec::new(),
            sc: AgentScratch::default(),
            side: None,
            agent_parallel: true,
            msgs: Vec::new(),
            tokens: Vec::new(),
            lengths: Vec::new(),
            ctx: Vec::new(),
            heard: Vec::new(),
            heard_grad: Vec::new(),
            lang_je: Vec::new(),
            lang_cx: Vec::new(),
            gen: Vec::new(),
            denorm: Vec::new(),
            denorm_final: Vec::new(),
            probs: Vec::new(),
            items: Vec::new(),
        })
    }

    /// The settings.
    pub fn config(&self) -> &MappoConfig {
        &self.cfg
    }

    /// The communication variant.
    pub fn comm(&self) -> Comm {
        self.comm
    }

    /// The sizes.
    pub fn layout(&self) -> &MappoLayout {
        &self.layout
    }

    /// Each agent's value normaliser (its running return statistics).
    pub fn value_norms(&self) -> &[ValueNorm] {
        &self.value_norm
    }

    /// Replaces the value normalisers (fine-tuning from a trained run; same agent count).
    pub fn set_value_norms(&mut self, v: &[ValueNorm]) {
        self.value_norm.clone_from_slice(v);
    }

    /// Updates done.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The message accuracy accumulated since the last call (and resets it).
    pub fn take_accuracy(&mut self) -> MessageAccuracy {
        std::mem::take(&mut self.accuracy)
    }

    /// Puts an accumulator back (after an evaluation episode took its own).
    pub fn restore_accuracy(&mut self, a: MessageAccuracy) {
        self.accuracy = a;
    }

    /// Parameter ranges `(speaker comm_in, comm encoders, language encoder + embedding,
    /// decoder, CLIP obs encoder)` for gradient-wiring checks: the squared gradient norm of
    /// each group in the store's current gradients.
    pub fn grad_groups(&self) -> [f64; 5] {
        let sq = |r: std::ops::Range<usize>| -> f64 {
            self.params.grad[r]
                .iter()
                .map(|&g| (g as f64) * (g as f64))
                .sum()
        };
        let mut out = [0.0; 5];
        let p = &self.params;
        let range_of = |first: ParamId, last: ParamId| p.range(first, last);
        for cn in &self.comm_nets {
            if let Some(ci) = &cn.comm_in {
                let (a, b) = mlp_ids(ci);
                out[0] += sq(range_of(a, b));
            }
            if let Some(ce) = &cn.comm_enc {
                out[1] += sq(range_of(ce.gru.weight_ih, ce.norm.bias));
            }
        }
        if let Some(l) = &self.language {
            out[2] += sq(range_of(l.embedding.weight, l.enc_norm.bias));
            out[3] += sq(range_of(
                l.dec_gru.weight_ih,
                l.dec_tau.bias.unwrap_or(l.dec_tau.weight),
            ));
            let (a, b) = mlp_ids(&l.clip_obs);
            out[4] += sq(range_of(a, b));
        }
        out
    }

    /// Agent `i`'s actor input rows for `rows` joint observations `[rows, N, stride]`.
    fn actor_input(
        layout: &MappoLayout,
        share: bool,
        obs: &[f32],
        rows: usize,
        i: usize,
        out: &mut Vec<f32>,
    ) {
        let (n, s) = (layout.n_agents, layout.obs_stride);
        let d = if share { s + n } else { layout.obs_dims[i] };
        out.clear();
        out.reserve(rows * d);
        for r in 0..rows {
            let o = &obs[(r * n + i) * s..];
            if share {
                out.extend_from_slice(&o[..s]);
                out.extend((0..n).map(|j| if j == i { 1.0 } else { 0.0 }));
            } else {
                out.extend_from_slice(&o[..d]);
            }
        }
    }

    /// The critic input rows (joint observation, plus the agent id when shared).
    fn critic_input(
        layout: &MappoLayout,
        share: Option<usize>,
        obs: &[f32],
        rows: usize,
        out: &mut Vec<f32>,
    ) {
        let (n, s) = (layout.n_agents, layout.obs_stride);
        out.clear();
        for r in 0..rows {
            for j in 0..n {
                let o = &obs[(r * n + j) * s..];
                out.extend_from_slice(&o[..layout.obs_dims[j]]);
            }
            if let Some(i) = share {
                out.extend((0..n).map(|j| if j == i { 1.0 } else { 0.0 }));
            }
        }
    }

    /// One acting step for `e` environments: `obs [E, N, stride]`, `cont [E]` (0 = the episode
    /// starts here: the recurrent states are zeroed first), `oracle [E, N, msg_len]` (the
    /// oracle's messages, language variants; else empty) and the ε of the ε-oracle. Advances
    /// `hidden`, samples actions (or takes the most likely when `greedy`) and writes them with
    /// their log-probabilities and the critic's (normalised) values into `[E, N]` buffers, and
    /// the messages sent into `sent` (`[E, N, msg_len]`, token variants).
    #[allow(clippy::too_many_arguments)]
    pub fn act(
        &mut self,
        obs: &[f32],
        cont: &[f32],
        e: usize,
        hidden: &mut Hidden,
        greedy: bool,
        rng: &mut Rng,
        oracle: &[u32],
        eps: f64,
        mut out: ActOut<'_>,
    ) {
        let (n, h) = (self.layout.n_agents, self.cfg.hidden);
        let share = self.cfg.share_params;
        let comm = self.comm;
        hidden.mask(cont, n, e, h);
        let t = &mut self.tape;
        t.reset();
        t.set_frozen(true);
        let p = &self.params;
        let mut enc_obs = Vec::with_capacity(n);
        let mut enc_joint = Vec::with_capacity(n);
        let mut ctx = Vec::with_capacity(n);
        for i in 0..n {
            let nt = if share { &self.nets[0] } else { &self.nets[i] };
            Self::actor_input(&self.layout, share, obs, e, i, &mut self.x_obs);
            let x = t.input(&self.x_obs, &[e, self.x_obs.len() / e]);
            let x = nt.obs_in.forward(t, p, x);
            let ha = &mut hidden.actor[i * e * h..(i + 1) * e * h];
            let hv = t.input(ha, &[e, h]);
            let hn = nt.obs_rnn.gru.cell(t, p, x, hv);
            ha.copy_from_slice(t.value(hn));
            enc_obs.push(nt.obs_rnn.norm.forward(t, p, hn));
            let sid = share.then_some(i);
            Self::critic_input(&self.layout, sid, obs, e, &mut self.x_joint);
            let xj = t.input(&self.x_joint, &[e, self.x_joint.len() / e]);
            let xj = nt.joint_in.forward(t, p, xj);
            let hc = &mut hidden.critic[i * e * h..(i + 1) * e * h];
            let hcv = t.input(hc, &[e, h]);
            let hcn = nt.joint_rnn.gru.cell(t, p, xj, hcv);
            hc.copy_from_slice(t.value(hcn));
            enc_joint.push(nt.joint_rnn.norm.forward(t, p, hcn));
            if let Some(ci) = self.comm_nets.get(i).and_then(|c| c.comm_in.as_ref()) {
                ctx.push(ci.forward(t, p, enc_obs[i]));
            }
        }
        // the message every agent receives, [E, ·]
        let msg = match comm {
            Comm::EmergentContinuous => {
                let own = t.concat(&ctx);
                if let Some(c) = out.contexts {
                    c.copy_from_slice(t.value(own));
                }
                match out.heard {
                    Some(Heard::Contexts(x)) => Some(t.input(x, t.shape(own).dims())),
                    _ => Some(own),
                }
            }
            Comm::Observations => {
                Self::critic_input(&self.layout, None, obs, e, &mut self.x_joint);
                Some(t.input(&self.x_joint, &[e, self.x_joint.len() / e]))
            }
            c if c.token_messages() => {
                let lm = self
                    .language
                    .as_ref()
                    .expect("token variants have a language");
                let l = oracle.len() / (e * n);
                self.msgs.clear();
                self.msgs.extend_from_slice(oracle);
                if comm == Comm::Language {
                    // every agent's own description, then the ε-oracle choice per agent
                    self.generated.resize(e * n * l, 0);
                    let cc = self.cfg.context_dim;
                    let gen = &mut self.gen;
                    gen.resize(e * l, 0);
                    for (i, &cv) in ctx.iter().enumerate() {
                        self.ctx.clear();
                        self.ctx.extend_from_slice(t.value(cv));
                        debug_assert_eq!(self.ctx.len(), e * cc);
                        lm.generate(p, &mut self.gen_tape, &self.ctx, l, gen);
                        for r in 0..e {
                            let g = &gen[r * l..(r + 1) * l];
                            let k = (r * n + i) * l;
                            self.generated[k..k + l].copy_from_slice(g);
                            self.accuracy.add(g, &oracle[k..k + l], l);
                            if greedy || rng.f64() >= eps {
                                self.msgs[k..k + l].copy_from_slice(g);
                            }
                        }
                    }
                }
                if comm == Comm::EmergentDiscrete {
                    // each speaker's sentence: Gumbel samples while training, greedy when not
                    let gen = &mut self.gen;
                    gen.resize(e * l, 0);
                    for (i, &cv) in ctx.iter().enumerate() {
                        self.ctx.clear();
                        self.ctx.extend_from_slice(t.value(cv));
                        if greedy {
                            lm.generate_words(p, &mut self.gen_tape, &self.ctx, l, gen);
                        } else {
                            lm.sample_words(p, &mut self.gen_tape, &self.ctx, l, rng, gen);
                        }
                        for r in 0..e {
                            let k = (r * n + i) * l;
                            self.msgs[k..k + l].copy_from_slice(&gen[r * l..(r + 1) * l]);
                        }
                    }
                }
                if let Some(s) = out.sent {
                    s.copy_from_slice(&self.msgs);
                }
                if let Some(Heard::Tokens(x)) = out.heard {
                    self.msgs.copy_from_slice(x);
                }
                let width = broadcast_batch(&self.msgs, n, l, &mut self.tokens, &mut self.lengths);
                Some(lm.encode_ids(t, p, &self.tokens, &self.lengths, width))
            }
            _ => None,
        };
        for i in 0..n {
            let nt = if share { &self.nets[0] } else { &self.nets[i] };
            let (ya, yc) = match (msg, self.comm_nets.get(i).and_then(|c| c.comm_enc.as_ref())) {
                (Some(m), Some(ce)) => {
                    let hm = &mut hidden.comm[i * e * h..(i + 1) * e * h];
                    let hmv = t.input(hm, &[e, h]);
                    let hmn = ce.gru.cell(t, p, m, hmv);
                    hm.copy_from_slice(t.value(hmn));
                    let cs = ce.norm.forward(t, p, hmn);
                    (t.concat(&[cs, enc_obs[i]]), t.concat(&[cs, enc_joint[i]]))
                }
                _ => (enc_obs[i], enc_joint[i]),
            };
            let y = nt.act_head.forward(t, p, ya);
            let logits = nt.act_out.forward(t, p, y, Act::None);
            let lp = t.log_softmax(logits);
            let yc = nt.val_head.forward(t, p, yc);
            let v = nt.val_out.forward(t, p, yc, Act::None);
            let a_n = self.layout.n_actions[i];
            let lpv = t.value(lp);
            let vv = t.value(v);
            for r in 0..e {
                let row = &lpv[r * a_n..(r + 1) * a_n];
                let a = if greedy {
                    argmax(row)
                } else {
                    self.probs.clear();
                    self.probs.extend(row.iter().map(|&l| l.exp() as f64));
                    sample(&self.probs, rng)
                };
                out.actions[r * n + i] = a as u32;
                out.logp[r * n + i] = row[a];
                if let Some(pol) = out.policy.as_deref_mut() {
                    let k = (r * n + i) * a_n;
                    for (q, &lp) in pol[k..k + a_n].iter_mut().zip(row) {
                        *q = lp.exp();
                    }
                }
                out.values[r * n + i] = vv[r];
            }
        }
    }

    /// Critic values `[E, N]` of observations `obs` (the bootstrap of episodes cut by the step
    /// limit). With communication the critic also reads the message, which is not available
    /// for a final observation: its communication input is then the one of the step before
    /// (the last message received), a documented approximation.
    pub fn values_only(&mut self, obs: &[f32], e: usize, hidden: &Hidden, values: &mut [f32]) {
        let (n, h) = (self.layout.n_agents, self.cfg.hidden);
        let share = self.cfg.share_params;
        for i in 0..n {
            let nt = if share { &self.nets[0] } else { &self.nets[i] };
            let sid = share.then_some(i);
            let t = &mut self.tape;
            t.reset();
            t.set_frozen(true);
            let p = &self.params;
            Self::critic_input(&self.layout, sid, obs, e, &mut self.x_joint);
            let xj = t.input(&self.x_joint, &[e, self.x_joint.len() / e]);
            let xj = nt.joint_in.forward(t, p, xj);
            let hcv = t.input(&hidden.critic[i * e * h..(i + 1) * e * h], &[e, h]);
            let hcn = nt.joint_rnn.gru.cell(t, p, xj, hcv);
            let yc = nt.joint_rnn.norm.forward(t, p, hcn);
            let yc = match self.comm_nets.get(i).and_then(|c| c.comm_enc.as_ref()) {
                Some(ce) if !share => {
                    let hm = t.input(&hidden.comm[i * e * h..(i + 1) * e * h], &[e, h]);
                    let cs = ce.norm.forward(t, p, hm);
                    t.concat(&[cs, yc])
                }
                _ => yc,
            };
            let yc = nt.val_head.forward(t, p, yc);
            let v = nt.val_out.forward(t, p, yc, Act::None);
            for (r, &x) in t.value(v).iter().enumerate() {
                values[r * n + i] = x;
            }
        }
    }

    /// Fills the rollout's advantages and returns (what [`Mappo::update`] does first; for
    /// callers of [`Mappo::minibatch`]).
    pub fn prepare(&mut self, roll: &mut Rollout) {
        self.advantages(roll);
    }

    /// GAE on the rollout (values denormalised per agent), then advantage normalisation.
    fn advantages(&mut self, roll: &mut Rollout) {
        let (n, e, t_len) = (self.layout.n_agents, roll.n_envs, roll.t_len);
        let k = e * n;
        self.denorm.clear();
        self.denorm.extend_from_slice(&roll.values);
        self.denorm_final.clear();
        self.denorm_final.extend_from_slice(&roll.final_values);
        if self.cfg.value_norm {
            for buf in [&mut self.denorm, &mut self.denorm_final] {
                for (c, x) in buf.iter_mut().enumerate() {
                    let mut v = [*x];
                    self.value_norm[c % n].denormalize(&mut v);
                    *x = v[0];
                }
            }
        }
        // per-agent columns share their environment's done flags
        let expand = |src: &[f32]| -> Vec<f32> {
            src.iter()
                .flat_map(|&x| std::iter::repeat_n(x, n))
                .collect()
        };
        let term = expand(&roll.terminated);
        let trunc = expand(&roll.truncated);
        let inp = GaeInput {
            rewards: &roll.rewards,
            values: &self.denorm,
            terminated: &term,
            truncated: &trunc,
            final_values: &self.denorm_final,
        };
        gae(
            &inp,
            k,
            self.cfg.gamma as f32,
            self.cfg.gae_lambda as f32,
            self.cfg.bootstrap_truncated,
            &mut roll.adv,
            &mut roll.ret,
        );
        debug_assert_eq!(roll.adv.len(), t_len * k);
        if self.cfg.adv_norm {
            let m = roll.adv.iter().map(|&a| a as f64).sum::<f64>() / roll.adv.len() as f64;
            let var = roll
                .adv
                .iter()
                .map(|&a| (a as f64 - m).powi(2))
                .sum::<f64>()
                / roll.adv.len() as f64;
            let s = var.sqrt() + 1e-5;
            for a in &mut roll.adv {
                *a = ((*a as f64 - m) / s) as f32;
            }
        }
    }

    /// One MAPPO update on a full rollout; `env_steps` (collected so far) drives the warm-up.
    pub fn update(
        &mut self,
        roll: &mut Rollout,
        env_steps: u64,
        rng: &mut Rng,
    ) -> Result<MappoStats, LearnError> {
        self.advantages(roll);
        let lr_scale = if env_steps < self.cfg.warmup_steps {
            self.cfg.warmup_factor
        } else {
            1.0
        };
        for a in &mut self.adam {
            a.set_lr_scale(lr_scale);
        }
        let e = roll.n_envs;
        let mbs = self.cfg.minibatches;
        let mut envs: Vec<usize> = (0..e).collect();
        let mut st = MappoStats {
            lr_scale,
            ..MappoStats::default()
        };
        let mut count = 0.0;
        for _ in 0..self.cfg.epochs {
            rng.shuffle(&mut envs);
            for m in 0..mbs {
                let lo = m * e / mbs;
                let hi = (m + 1) * e / mbs;
                let s = self.minibatch(roll, &envs[lo..hi], rng, true)?;
                st.actor_loss += s.actor_loss;
                st.value_loss += s.value_loss;
                st.entropy += s.entropy;
                st.clip_loss += s.clip_loss;
                st.capt_loss += s.capt_loss;
                st.grad_norm += s.grad_norm;
                st.clip_frac += s.clip_frac;
                st.weights = s.weights;
                count += 1.0;
            }
        }
        for x in [
            &mut st.actor_loss,
            &mut st.value_loss,
            &mut st.entropy,
            &mut st.clip_loss,
            &mut st.capt_loss,
            &mut st.grad_norm,
            &mut st.clip_frac,
        ] {
            *x /= count;
        }
        self.updates += 1;
        Ok(st)
    }

    /// Records the whole loss of one minibatch (environments `envs` of the rollout) and
    /// back-propagates it into `params.grad` (zeroed first); steps the optimisers when `step`.
    pub fn minibatch(
        &mut self,
        roll: &Rollout,
        envs: &[usize],
        rng: &mut Rng,
        step: bool,
    ) -> Result<MappoStats, LearnError> {
        let (n, h, s) = (
            self.layout.n_agents,
            self.cfg.hidden,
            self.layout.obs_stride,
        );
        let (t_len, e_all, b) = (roll.t_len, roll.n_envs, envs.len());
        let rows = t_len * b;
        let share = self.cfg.share_params;
        let comm = self.comm;
        let ml = roll.msg_len;
        // the minibatch's joint observations [T, b, N, stride] and reset masks [T, b]
        self.mb_obs.clear();
        self.mb_cont.clear();
        for t in 0..t_len {
            for &env in envs {
                let o = ((t * e_all + env) * n) * s;
                self.mb_obs.extend_from_slice(&roll.obs[o..o + n * s]);
                self.mb_cont.push(roll.cont[t * e_all + env]);
            }
        }
        let gather_msgs =
            |src: &[u32], out: &mut Vec<u32>| gather_msgs(src, t_len, envs, e_all, n, ml, out);
        let from_dataset = self.dataset.as_ref().is_some_and(|d| !d.is_empty());
        if self.agent_parallel
            && Self::agents_split(comm, share, from_dataset)
            && n >= 2
            && chorus_nn::pool::can_fork()
        {
            return self.minibatch_by_agents(roll, envs, rng, step);
        }
        let mb = Batch {
            roll,
            envs,
            obs: &self.mb_obs,
            n,
            h,
        };
        let tp = &mut self.tape;
        tp.reset();
        let p = &self.params;
        let cont = tp.input(&self.mb_cont, &[t_len, b]);
        // encoders of every agent over whole sequences
        let mut enc = Vec::with_capacity(n);
        for i in 0..n {
            let nt = if share { &self.nets[0] } else { &self.nets[i] };
            let cn = self.comm_nets.get(i);
            let e = encode_agent(
                tp,
                p,
                nt,
                cn,
                &self.layout,
                share,
                &mb,
                cont,
                i,
                &mut self.sc,
            );
            enc.push(e);
        }
        let enc_joint: Vec<Var> = enc.iter().map(|e| e.joint).collect();
        let ctx: Vec<Var> = enc.iter().filter_map(|e| e.ctx).collect();
        // the received message sequence [T·b, ·]
        let msg = match comm {
            Comm::EmergentContinuous => Some(tp.concat(&ctx)),
            Comm::Observations => {
                let sc = &mut self.sc;
                Self::critic_input(&self.layout, None, &self.mb_obs, rows, &mut sc.msg);
                Some(tp.input(&sc.msg, &[rows, sc.msg.len() / rows]))
            }
            Comm::EmergentDiscrete => {
                let lm = self
                    .language
                    .as_ref()
                    .expect("token variants have a language");
                gather_msgs(&roll.sent, &mut self.msgs);
                // each agent's sent ids [rows, ml] and straight-through rows [ml, rows, V]
                let mut toks = Vec::with_capacity(n);
                let mut own = vec![0u32; rows * ml];
                for (i, &cv) in ctx.iter().enumerate() {
                    for r in 0..rows {
                        let k = (r * n + i) * ml;
                        own[r * ml..(r + 1) * ml].copy_from_slice(&self.msgs[k..k + ml]);
                    }
                    toks.push(lm.straight_through(tp, p, cv, &own, ml, rng));
                }
                let (x, lengths) = lm.broadcast_rows(tp, &toks, &self.msgs, ml);
                Some(lm.encode_onehot(tp, p, x, &lengths))
            }
            c if c.token_messages() => {
                let lm = self
                    .language
                    .as_ref()
                    .expect("token variants have a language");
                gather_msgs(&roll.sent, &mut self.msgs);
                let width = broadcast_batch(&self.msgs, n, ml, &mut self.tokens, &mut self.lengths);
                // Oracle+No-Language: the encoder is a fixed random function of the message
                tp.set_frozen(c == Comm::OracleNoLanguage);
                let m = lm.encode_ids(tp, p, &self.tokens, &self.lengths, width);
                tp.set_frozen(false);
                Some(m)
            }
            _ => None,
        };
        let mut actor_terms = Vec::with_capacity(n);
        let mut value_terms = Vec::with_capacity(n);
        let mut st = MappoStats::default();
        for (i, &e) in enc.iter().enumerate() {
            let nt = if share { &self.nets[0] } else { &self.nets[i] };
            let cn = self.comm_nets.get(i);
            let vn = &mut self.value_norm[i];
            let terms = agent_terms(
                tp,
                p,
                nt,
                cn,
                &self.cfg,
                comm,
                &mb,
                cont,
                i,
                msg,
                e,
                vn,
                &mut self.sc,
            );
            terms.add_to(&mut st);
            actor_terms.push(terms.actor);
            value_terms.push(terms.value);
        }
        let l_actor = mean_of(tp, &actor_terms);
        let l_value = mean_of(tp, &value_terms);
        // language losses on a sample of (step, env, agent) items (seed-code §2.4)
        // the encodings they compare: from the dataset's stored examples or from the rollout
        let lang_in = if comm.language_losses() && from_dataset {
            let lm = self.language.as_ref().expect("language variants have one");
            let ds = self.dataset.as_ref().expect("checked above");
            // whole examples, every agent of each: the items of eq. 5.1–5.5
            let m = lm.cfg.batch_size.div_ceil(n).min(ds.len());
            sample_items(&mut self.items, ds.len(), m, rng);
            self.ds_obs.clear();
            self.msgs.clear();
            for &k in &self.items {
                let ex = ds.get(k as usize);
                self.ds_obs.extend_from_slice(ex.obs);
                self.msgs.extend_from_slice(ex.messages);
            }
            let mut joint = Vec::with_capacity(n);
            let mut ctxs = Vec::with_capacity(n);
            for i in 0..n {
                let nt = if share { &self.nets[0] } else { &self.nets[i] };
                // agent i's stored recurrent states, one row per example
                let states = |critic: bool, out: &mut Vec<f32>| {
                    out.clear();
                    for &k in &self.items {
                        let ex = ds.get(k as usize);
                        let src = if critic { ex.critic } else { ex.actor };
                        out.extend_from_slice(&src[i * h..(i + 1) * h]);
                    }
                };
                let sc = &mut self.sc;
                Self::actor_input(&self.layout, share, &self.ds_obs, m, i, &mut sc.x_obs);
                let x = tp.input(&sc.x_obs, &[m, sc.x_obs.len() / m]);
                let x = nt.obs_in.forward(tp, p, x);
                states(false, &mut sc.h);
                let hv = tp.input(&sc.h, &[m, h]);
                let hn = nt.obs_rnn.gru.cell(tp, p, x, hv);
                let eo = nt.obs_rnn.norm.forward(tp, p, hn);
                if let Some(ci) = self.comm_nets.get(i).and_then(|c| c.comm_in.as_ref()) {
                    ctxs.push(ci.forward(tp, p, eo));
                }
                let sid = share.then_some(i);
                Self::critic_input(&self.layout, sid, &self.ds_obs, m, &mut sc.joint);
                let xj = tp.input(&sc.joint, &[m, sc.joint.len() / m]);
                let xj = nt.joint_in.forward(tp, p, xj);
                states(true, &mut sc.hc);
                let hcv = tp.input(&sc.hc, &[m, h]);
                let hcn = nt.joint_rnn.gru.cell(tp, p, xj, hcv);
                joint.push(nt.joint_rnn.norm.forward(tp, p, hcn));
            }
            // item (r, i) at row r·N + i, as on the rollout: every item of the m examples
            let je = tp.concat(&joint);
            let je = tp.reshape(je, &[m * n, h]);
            let cx = (!ctxs.is_empty()).then(|| {
                let c = tp.concat(&ctxs);
                tp.reshape(c, &[m * n, self.cfg.context_dim])
            });
            self.items.clear();
            self.items.extend(0..(m * n) as u32);
            Some((je, cx))
        } else if comm.language_losses() && !self.language_frozen {
            let lm = self.language.as_ref().expect("language variants have one");
            let total = rows * n;
            let k = lm.cfg.batch_size.min(total);
            sample_items(&mut self.items, total, k, rng);
            // the critic's joint-observation encoding and the context c_comm of each sampled
            // item (r, i)
            let stacked_joint = tp.concat(&enc_joint);
            let stacked_joint = tp.reshape(stacked_joint, &[total, h]);
            let ids = tp.ids(&self.items);
            let je = tp.gather_rows(stacked_joint, ids);
            let cx = (!ctx.is_empty()).then(|| {
                let stacked_ctx = tp.concat(&ctx);
                let stacked_ctx = tp.reshape(stacked_ctx, &[total, self.cfg.context_dim]);
                let ids = tp.ids(&self.items);
                tp.gather_rows(stacked_ctx, ids)
            });
            gather_msgs(&roll.oracle, &mut self.msgs);
            Some((je, cx))
        } else {
            None
        };
        let mut lang_terms: Option<(Var, Var)> = None;
        if let Some(enc) = lang_in {
            let lm = self.language.as_ref().expect("language variants have one");
            let losses = language_losses(
                lm,
                tp,
                p,
                enc,
                (&self.msgs, &self.items, n, ml),
                (&mut self.tokens, &mut self.lengths),
            );
            (st.clip_loss, st.capt_loss) =
                (tp.value(losses.0)[0] as f64, tp.value(losses.1)[0] as f64);
            lang_terms = Some(losses);
        }
        let lang = lang_terms.map(|(lc, lk)| ((lc, st.clip_loss), (lk, st.capt_loss)));
        let total = weighted_total(
            tp,
            &self.cfg,
            self.language.as_ref(),
            &mut self.prev_losses,
            self.updates,
            l_actor,
            l_value,
            lang,
            &mut st,
        )?;
        self.params.zero_grad();
        tp.backward(total, &mut self.params);
        self.finish(st, step, from_dataset)
    }

    /// The end of every minibatch: the statistics' means over agents, then (when `step`) each
    /// agent's gradient clipped and its optimisers stepped.
    fn finish(
        &mut self,
        mut st: MappoStats,
        step: bool,
        from_dataset: bool,
    ) -> Result<MappoStats, LearnError> {
        let n = self.layout.n_agents;
        let comm = self.comm;
        for x in [
            &mut st.actor_loss,
            &mut st.value_loss,
            &mut st.entropy,
            &mut st.clip_frac,
        ] {
            *x /= n as f64;
        }
        if !step {
            return Ok(st);
        }
        // per agent: clip the norm over its networks and its communication policy together
        for k in 0..self.nets.len() {
            let r = self.params.range(self.nets[k].first, self.nets[k].last);
            let rc = self
                .comm_nets
                .get(k)
                .map(|c| self.params.range(c.first, c.last));
            let g = {
                let (lo, hi) = match &rc {
                    Some(rc) if rc.start >= r.end => {
                        let (a, b) = self.params.grad.split_at_mut(rc.start);
                        (&mut a[r.clone()], Some(&mut b[..rc.len()]))
                    }
                    _ => (&mut self.params.grad[r.clone()], None),
                };
                let max = self.cfg.max_grad_norm as f32;
                match hi {
                    Some(hi) => clip_grad_norm_multi(&mut [lo, hi], max),
                    None => clip_grad_norm(lo, max),
                }
            };
            if !g.is_finite() {
                return Err(LearnError::NonFinite {
                    what: "MAPPO gradient norm",
                    value: g,
                    update: self.updates,
                });
            }
            st.grad_norm += g as f64 / self.nets.len() as f64;
            self.adam[k].step(&mut self.params.data[r.clone()], &self.params.grad[r]);
            if let Some(rc) = rc {
                self.comm_adam[k].step(&mut self.params.data[rc.clone()], &self.params.grad[rc]);
            }
        }
        // the language learner: its own Adam, no clipping; never stepped without language
        // losses (Oracle+No-Language) — its gradient is zero there anyway
        if let (Some(lm), Some(opt)) = (&self.language, &mut self.lang_adam) {
            let trains = if comm.language_losses() {
                !self.language_frozen || from_dataset
            } else {
                comm == Comm::EmergentDiscrete
            };
            if trains {
                let r = lm.param_range(&self.params);
                opt.step(&mut self.params.data[r.clone()], &self.params.grad[r]);
            }
        }
        Ok(st)
    }

    /// Whether [`Mappo::minibatch_by_agents`] can record each half of the agents on its own
    /// tape: separate networks, and agents that meet only in values a few copies carry between
    /// the tapes — Emergent-Continuous' heard contexts, the language encoder's encoding of the
    /// token broadcasts (Language, Oracle, Oracle+No-Language), and the few encodings the
    /// language losses sample from the rollout (Language, Oracle, No-Comm+Language).
    /// Not Emergent-Discrete (its speakers' straight-through decoders share the language
    /// model's parameters, so two tapes would sum their gradients in another float order) nor
    /// language losses on the dataset's examples (they re-encode every agent's examples on one
    /// tape).
    fn agents_split(comm: Comm, share: bool, from_dataset: bool) -> bool {
        !share && comm != Comm::EmergentDiscrete && !(comm.language_losses() && from_dataset)
    }

    /// Whether [`Mappo::minibatch`] may split the agents over the two cores where the variant
    /// allows it (separate networks; not Emergent-Discrete, nor language losses on the
    /// dataset's examples; default on). Both ways give the same floats
    /// (`tests/mappo.rs` compares them); off, the ops themselves split their work.
    pub fn set_agent_parallel(&mut self, on: bool) {
        self.agent_parallel = on;
    }

    /// [`Mappo::minibatch`] with agents `0..N/2` recorded and back-propagated on this thread's
    /// tape and the others on a second tape on the other core, every op inside running on one
    /// thread: a few forks per minibatch instead of one per large op (each product, layer norm
    /// and GRU unroll above its size threshold), and the small ops between them run in
    /// parallel too.
    ///
    /// Where agents meet, the halves meet twice. After the encoders (this tape also records
    /// the language encoder over the token broadcasts), each agent gets its own copy of what
    /// it hears (Emergent-Continuous: every agent's context `[T·b, N·C]`; token variants: the
    /// broadcast's encoding), an input that keeps its gradient, and this tape gets copies of
    /// the encodings the language losses sample. After the backward pass through everything
    /// recorded since ([`Tape::backward_until`]), the copies' gradients go back to what they
    /// copy — the agents' parts of a heard message summed first — and the backward pass
    /// through the encoders finishes ([`Tape::backward_rest`]).
    ///
    /// The floats are the one-tape path's: each agent's subgraph is the same, the gradient
    /// reaching each agent's terms is the same product `(1·w)·(1/N)`, the loss values are
    /// combined by the same tape ops in agent order, a heard message's gradient is summed in
    /// the order the one-tape path's backward adds it (last agent first; each product adds its
    /// result to the buffer at the end), and the encodings the language losses sampled take
    /// two additions either way (the order of two additions to zero does not change a float).
    fn minibatch_by_agents(
        &mut self,
        roll: &Rollout,
        envs: &[usize],
        rng: &mut Rng,
        step: bool,
    ) -> Result<MappoStats, LearnError> {
        let n = self.layout.n_agents;
        let half = n / 2;
        let (t_len, b, h) = (roll.t_len, envs.len(), self.cfg.hidden);
        let rows = t_len * b;
        let (e_all, ml) = (roll.n_envs, roll.msg_len);
        let comm = self.comm;
        let exchange = comm == Comm::EmergentContinuous;
        let token = comm.token_messages();
        let lang = comm.language_losses() && !self.language_frozen;
        let speaks = comm.speaks();
        let side = self
            .side
            .get_or_insert_with(|| Box::new(Side::new(&self.params)));
        let mb = Batch {
            roll,
            envs,
            obs: &self.mb_obs,
            n,
            h,
        };
        let (cfg, layout, p, cns, mb_cont) = (
            &self.cfg,
            &self.layout,
            &self.params,
            &self.comm_nets,
            &self.mb_cont,
        );
        let lm = self.language.as_ref();
        // the token broadcasts every agent hears, padded for the language encoder
        let mut width = 0;
        if token {
            gather_msgs(&roll.sent, t_len, envs, e_all, n, ml, &mut self.msgs);
            width = broadcast_batch(&self.msgs, n, ml, &mut self.tokens, &mut self.lengths);
        }
        let (nets_a, nets_b) = self.nets.split_at(half);
        // the encoders of each half (and this tape's encoding of the broadcasts)
        let encode = |tp: &mut Tape, sc: &mut AgentScratch, lo: usize, nets: &[Nets]| {
            tp.reset();
            let cont = tp.input(mb_cont, &[t_len, b]);
            let enc: Vec<Encoded> = nets
                .iter()
                .enumerate()
                .map(|(k, nt)| {
                    let i = lo + k;
                    encode_agent(tp, p, nt, cns.get(i), layout, false, &mb, cont, i, sc)
                })
                .collect();
            (cont, enc)
        };
        let (tokens, lengths) = (&self.tokens, &self.lengths);
        let ((cont_a, enc_a, m, mark_a), (cont_b, enc_b, mark_b)) = chorus_nn::pool::join(
            || {
                let tp = &mut self.tape;
                let (cont, enc) = encode(tp, &mut self.sc, 0, nets_a);
                let m = token.then(|| {
                    let lm = lm.expect("token variants have a language");
                    // Oracle+No-Language: the encoder is a fixed random function of the message
                    tp.set_frozen(comm == Comm::OracleNoLanguage);
                    let m = lm.encode_ids(tp, p, tokens, lengths, width);
                    tp.set_frozen(false);
                    m
                });
                (cont, enc, m, tp.mark())
            },
            || {
                let (cont, enc) = encode(&mut side.tape, &mut side.sc, half, nets_b);
                (cont, enc, side.tape.mark())
            },
        );
        let enc_of = |i: usize| if i < half { enc_a[i] } else { enc_b[i - half] };
        // what every agent hears: Emergent-Continuous' contexts in agent order, or the
        // broadcasts' encoding
        let heard = &mut self.heard;
        heard.clear();
        let mut heard_dims = [0, 0];
        let mut heard_trains = false;
        if exchange {
            let c = cfg.context_dim;
            heard_dims = [rows, n * c];
            heard_trains = true;
            heard.resize(rows * n * c, 0.0);
            for i in 0..n {
                let tp = if i < half { &self.tape } else { &side.tape };
                let cx = tp.value(enc_of(i).ctx.expect("speakers have a context"));
                for (r, row) in cx.chunks_exact(c).enumerate() {
                    let o = (r * n + i) * c;
                    heard[o..o + c].copy_from_slice(row);
                }
            }
        } else if let Some(m) = m {
            heard.extend_from_slice(self.tape.value(m));
            heard_dims = [rows, heard.len() / rows];
            heard_trains = self.tape.requires_grad(m);
        }
        // the language losses' sample of (step, env, agent) items (seed-code §2.4) and copies
        // of their joint-observation encodings and contexts, item (r, i) at row r·N + i
        if lang {
            let lm = lm.expect("language variants have one");
            let total = rows * n;
            let k = lm.cfg.batch_size.min(total);
            sample_items(&mut self.items, total, k, rng);
            let c = cfg.context_dim;
            self.lang_je.clear();
            self.lang_cx.clear();
            for &it in &self.items {
                let (r, i) = (it as usize / n, it as usize % n);
                let tp = if i < half { &self.tape } else { &side.tape };
                let e = enc_of(i);
                self.lang_je
                    .extend_from_slice(&tp.value(e.joint)[r * h..(r + 1) * h]);
                if let Some(cx) = e.ctx {
                    self.lang_cx
                        .extend_from_slice(&tp.value(cx)[r * c..(r + 1) * c]);
                }
            }
            gather_msgs(&roll.oracle, t_len, envs, e_all, n, ml, &mut self.msgs);
        }
        let heard = &self.heard;
        // each half's heads and PPO terms, each agent on its copy of what it hears
        let record = |tp: &mut Tape,
                      sc: &mut AgentScratch,
                      lo: usize,
                      nets: &[Nets],
                      vns: &mut [ValueNorm],
                      cont: Var,
                      enc: &[Encoded]|
         -> (Vec<AgentTerms>, Vec<Var>) {
            // Observations: every agent hears the joint observation (a constant input)
            let obs_msg = (comm == Comm::Observations).then(|| {
                Self::critic_input(layout, None, mb.obs, rows, &mut sc.msg);
                tp.input(&sc.msg, &[rows, sc.msg.len() / rows])
            });
            let mut out = Vec::with_capacity(nets.len());
            let mut copies = Vec::with_capacity(nets.len());
            for (k, ((nt, vn), &e)) in nets.iter().zip(vns).zip(enc).enumerate() {
                let i = lo + k;
                let msg = if !heard.is_empty() {
                    let m = if heard_trains {
                        tp.input_with_grad(heard, &heard_dims)
                    } else {
                        tp.input(heard, &heard_dims)
                    };
                    copies.push(m);
                    Some(m)
                } else {
                    obs_msg
                };
                let cn = cns.get(i);
                out.push(agent_terms(
                    tp, p, nt, cn, cfg, comm, &mb, cont, i, msg, e, vn, sc,
                ));
            }
            (out, copies)
        };
        let (vn_a, vn_b) = self.value_norm.split_at_mut(half);
        let (je_vals, cx_vals, items, msgs) =
            (&self.lang_je, &self.lang_cx, &self.items, &self.msgs);
        let (tok_s, len_s) = (&mut self.tokens, &mut self.lengths);
        let ((ta, copies_a, lang_vars), (tb, copies_b)) = chorus_nn::pool::join(
            || {
                let tp = &mut self.tape;
                let (terms, copies) = record(tp, &mut self.sc, 0, nets_a, vn_a, cont_a, &enc_a);
                // the language losses on this tape, from the copies of the sampled encodings
                let lang_vars = lang.then(|| {
                    let lm = lm.expect("language variants have one");
                    let k = items.len();
                    let je = tp.input_with_grad(je_vals, &[k, h]);
                    let cx = speaks.then(|| tp.input_with_grad(cx_vals, &[k, cfg.context_dim]));
                    let losses = language_losses(
                        lm,
                        tp,
                        p,
                        (je, cx),
                        (msgs, items, n, ml),
                        (&mut *tok_s, &mut *len_s),
                    );
                    (losses, je, cx)
                });
                (terms, copies, lang_vars)
            },
            || {
                record(
                    &mut side.tape,
                    &mut side.sc,
                    half,
                    nets_b,
                    vn_b,
                    cont_b,
                    &enc_b,
                )
            },
        );
        let mut st = MappoStats::default();
        for t in ta.iter().chain(&tb) {
            t.add_to(&mut st);
        }
        if let Some(((lc, lk), _, _)) = lang_vars {
            st.clip_loss = self.tape.value(lc)[0] as f64;
            st.capt_loss = self.tape.value(lk)[0] as f64;
        }
        // the loss values with the one-tape path's ops, agents in order
        let ct = &mut self.gen_tape;
        ct.reset();
        let mut leaves = |f: fn(&AgentTerms) -> f32| -> Vec<Var> {
            let vals: Vec<f32> = ta.iter().chain(&tb).map(f).collect();
            vals.iter().map(|&v| ct.input(&[v], &[1])).collect()
        };
        let (av, vv) = (leaves(|t| t.actor_val), leaves(|t| t.value_val));
        let l_actor = mean_of(ct, &av);
        let l_value = mean_of(ct, &vv);
        let lang_leaves = lang_vars.map(|_| {
            let lc = ct.input(&[st.clip_loss as f32], &[1]);
            let lk = ct.input(&[st.capt_loss as f32], &[1]);
            ((lc, st.clip_loss), (lk, st.capt_loss))
        });
        weighted_total(
            ct,
            &self.cfg,
            self.language.as_ref(),
            &mut self.prev_losses,
            self.updates,
            l_actor,
            l_value,
            lang_leaves,
            &mut st,
        )?;
        let w = st.weights;
        // each side's share of that total: the same ops above its agents' terms (the sum
        // divided by all N agents, then eq. 5.6), so each term receives the same gradient;
        // the language losses are this side's
        let inv_n = 1.0 / n as f32;
        let two_part = heard_trains || lang;
        let backprop = |tp: &mut Tape,
                        terms: &[AgentTerms],
                        lang: Option<(Var, Var)>,
                        grads: &mut Params,
                        mark| {
            let actor: Vec<Var> = terms.iter().map(|t| t.actor).collect();
            let value: Vec<Var> = terms.iter().map(|t| t.value).collect();
            let la = scaled_sum(tp, &actor, inv_n);
            let lv = scaled_sum(tp, &value, inv_n);
            let total = total_of(tp, la, lv, lang, w);
            grads.zero_grad();
            if two_part {
                tp.backward_until(total, mark, grads);
            } else {
                tp.backward(total, grads);
            }
        };
        let side = self.side.as_mut().expect("made above");
        chorus_nn::pool::join(
            || {
                let l = lang_vars.map(|(losses, _, _)| losses);
                backprop(&mut self.tape, &ta, l, &mut self.params, mark_a)
            },
            || backprop(&mut side.tape, &tb, None, &mut side.grads, mark_b),
        );
        if two_part {
            // a heard message's gradient: the agents' parts, last agent first
            let g = &mut self.heard_grad;
            g.clear();
            if heard_trains {
                let parts = copies_a
                    .iter()
                    .map(|&m| self.tape.grad(m))
                    .chain(copies_b.iter().map(|&m| side.tape.grad(m)));
                for part in parts.rev() {
                    if g.is_empty() {
                        g.extend_from_slice(part);
                    } else {
                        chorus_nn::blas::axpy1(g, part);
                    }
                }
            }
            // the sampled encodings' gradients, item by item
            let (gje, gcx) = (&mut self.lang_je, &mut self.lang_cx);
            gje.clear();
            gcx.clear();
            if let Some((_, je, cx)) = lang_vars {
                gje.extend_from_slice(self.tape.grad(je));
                if let Some(cx) = cx {
                    gcx.extend_from_slice(self.tape.grad(cx));
                }
            }
            let (g, gje, gcx, items) =
                (&self.heard_grad, &self.lang_je, &self.lang_cx, &self.items);
            // each copied value takes its gradient back, then the encoders' backward finishes
            let finish = |tp: &mut Tape,
                          sc: &mut AgentScratch,
                          lo: usize,
                          enc: &[Encoded],
                          m: Option<Var>,
                          grads: &mut Params| {
                let c = cfg.context_dim;
                for (k, e) in enc.iter().enumerate() {
                    let i = lo + k;
                    if exchange {
                        sc.ctx_grad.clear();
                        for r in 0..rows {
                            let o = (r * n + i) * c;
                            sc.ctx_grad.extend_from_slice(&g[o..o + c]);
                        }
                        tp.add_grad(e.ctx.expect("speakers have a context"), &sc.ctx_grad);
                    }
                    if !gje.is_empty() {
                        // agent i's sampled steps, in the sample's order
                        sc.rows.clear();
                        sc.ctx_grad.clear();
                        sc.cx_grad.clear();
                        for (j, &it) in items.iter().enumerate() {
                            if it as usize % n == i {
                                sc.rows.push(it / n as u32);
                                sc.ctx_grad.extend_from_slice(&gje[j * h..(j + 1) * h]);
                                if !gcx.is_empty() {
                                    sc.cx_grad.extend_from_slice(&gcx[j * c..(j + 1) * c]);
                                }
                            }
                        }
                        tp.add_grad_rows(e.joint, &sc.rows, &sc.ctx_grad);
                        if let Some(cx) = e.ctx.filter(|_| !gcx.is_empty()) {
                            tp.add_grad_rows(cx, &sc.rows, &sc.cx_grad);
                        }
                    }
                }
                if let Some(m) = m.filter(|_| !g.is_empty()) {
                    tp.add_grad(m, g);
                }
                tp.backward_rest(grads);
            };
            chorus_nn::pool::join(
                || finish(&mut self.tape, &mut self.sc, 0, &enc_a, m, &mut self.params),
                || {
                    finish(
                        &mut side.tape,
                        &mut side.sc,
                        half,
                        &enc_b,
                        None,
                        &mut side.grads,
                    )
                },
            );
        }
        for k in half..n {
            let mut ranges = vec![self.params.range(self.nets[k].first, self.nets[k].last)];
            if let Some(cn) = self.comm_nets.get(k) {
                ranges.push(self.params.range(cn.first, cn.last));
            }
            for r in ranges {
                self.params.grad[r.clone()].copy_from_slice(&side.grads.grad[r]);
            }
        }
        self.finish(st, step, false)
    }

    /// The state to checkpoint.
    pub fn state(&self) -> MappoState {
        MappoState {
            params: self.params.data.clone(),
            adam: self
                .adam
                .iter()
                .chain(&self.comm_adam)
                .chain(&self.lang_adam)
                .map(|a| serde_json::to_string(a).expect("optimiser state serialises"))
                .collect(),
            value_norm: self.value_norm.clone(),
            prev_losses: self.prev_losses,
            updates: self.updates,
            dataset: self.dataset.clone(),
        }
    }

    /// Restores a state of a learner built with the same settings.
    pub fn restore(&mut self, s: MappoState) -> Result<(), LearnError> {
        let n_opt = self.adam.len() + self.comm_adam.len() + self.lang_adam.iter().count();
        if s.params.len() != self.params.data.len() || s.adam.len() != n_opt {
            return Err(LearnError::Checkpoint(format!(
                "{} parameters in the checkpoint, {} in the model",
                s.params.len(),
                self.params.data.len()
            )));
        }
        let mut adam = s
            .adam
            .iter()
            .map(|j| serde_json::from_str::<Adam>(j))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| LearnError::Checkpoint(format!("optimiser state: {e}")))?;
        if self.lang_adam.is_some() {
            self.lang_adam = adam.pop();
        }
        let comm_adam = adam.split_off(self.adam.len());
        self.params.data = s.params;
        self.adam = adam;
        self.comm_adam = comm_adam;
        self.value_norm = s.value_norm;
        self.prev_losses = s.prev_losses;
        self.updates = s.updates;
        if self.dataset.is_some() != s.dataset.is_some() {
            return Err(LearnError::Checkpoint(
                "the checkpoint and the config disagree on language.dataset_size".into(),
            ));
        }
        self.dataset = s.dataset;
        Ok(())
    }

    /// GEMM flops of one update (forward and backward of every agent's actor and critic over
    /// the rollout, every epoch), for GFLOP/s reports.
    pub fn update_flops(&self, t_len: usize, n_envs: usize) -> f64 {
        let h = self.cfg.hidden as f64;
        let k = self.cfg.n_hidden as f64;
        let rows = (t_len * n_envs) as f64;
        let per_agent: f64 = (0..self.layout.n_agents)
            .map(|i| {
                let o = self.layout.obs_dims[i] as f64;
                let j = self.layout.joint_dim() as f64;
                let a = self.layout.n_actions[i] as f64;
                let mlp = |inp: f64| inp * h + (k + 1.0) * h * h;
                let gru = 6.0 * h * h;
                mlp(o) + gru + mlp(h) + h * a + mlp(j) + gru + mlp(h) + h
            })
            .sum();
        // 2 flops per MAC, backward ≈ 2× forward
        6.0 * per_agent * rows * self.cfg.epochs as f64
    }
}

/// Clipped Huber value loss (MAPPO): `mean(max(huber(v − R), huber(v_old + clip(v − v_old,
/// ±ε) − R)))` with `v` the critic's output and `R` the normalised return.
pub fn value_loss(tp: &mut Tape, v: Var, old_v: &[f32], ret: &[f32], clip: f32, delta: f32) -> Var {
    let rows = old_v.len();
    let old = tp.input(old_v, &[rows]);
    let r = tp.input(ret, &[rows]);
    let dv = tp.sub(v, old);
    let dv = tp.clamp(dv, -clip, clip);
    let vc = tp.add(old, dv);
    let l1 = tp.huber(v, r, delta);
    let l2 = tp.huber(vc, r, delta);
    let l = tp.maximum(l1, l2);
    tp.mean(l)
}

/// PPO's clipped surrogate `mean(min(ρ A, clip(ρ, 1 ± ε) A))` with `ρ = exp(logp − old)`
/// (eq. 2.23); returns it and `ρ`.
pub fn clipped_surrogate(
    tp: &mut Tape,
    logp: Var,
    old_logp: &[f32],
    adv: &[f32],
    clip: f32,
) -> (Var, Var) {
    let rows = adv.len();
    let old = tp.input(old_logp, &[rows]);
    let diff = tp.sub(logp, old);
    let ratio = tp.exp(diff);
    let a = tp.input(adv, &[rows]);
    let s1 = tp.mul(ratio, a);
    let rc = tp.clamp(ratio, 1.0 - clip, 1.0 + clip);
    let s2 = tp.mul(rc, a);
    let s = tp.minimum(s1, s2);
    (tp.mean(s), ratio)
}

/// Where [`Mappo::act`] writes, `[E, N]` each (`sent`: `[E, N, msg_len]`, token variants).
pub struct ActOut<'a> {
    /// Actions.
    pub actions: &'a mut [u32],
    /// Their log-probabilities.
    pub logp: &'a mut [f32],
    /// Critic outputs.
    pub values: &'a mut [f32],
    /// Messages sent.
    pub sent: Option<&'a mut [u32]>,
    /// The broadcast contexts of Emergent-Continuous (`[E, N·C]`), written when given.
    pub contexts: Option<&'a mut [f32]>,
    /// Every action's probability, `[E, N, A]` (all agents with `A` actions), written when
    /// given.
    pub policy: Option<&'a mut [f32]>,
    /// What the agents hear instead of their own team's messages (zero-shot teaming, where
    /// each agent's messages come from another run's model): token variants' messages
    /// `[E, N, msg_len]` (every agent's slot), or Emergent-Continuous' contexts `[E, N·C]`.
    /// `None` in training and ordinary evaluation.
    pub heard: Option<Heard<'a>>,
}

impl<'a> ActOut<'a> {
    /// Actions, log-probabilities and values only (no messages out or in).
    pub fn new(actions: &'a mut [u32], logp: &'a mut [f32], values: &'a mut [f32]) -> Self {
        ActOut {
            actions,
            logp,
            values,
            sent: None,
            contexts: None,
            policy: None,
            heard: None,
        }
    }
}

/// Messages injected into [`Mappo::act`] (see [`ActOut::heard`]).
#[derive(Clone, Copy, Debug)]
pub enum Heard<'a> {
    /// Token messages `[E, N, msg_len]`.
    Tokens(&'a [u32]),
    /// Emergent-Continuous contexts `[E, N·C]`.
    Contexts(&'a [f32]),
}

/// The first and last tensor of an LN-MLP block (registered consecutively).
fn mlp_ids(m: &LnMlp) -> (ParamId, ParamId) {
    (m.in_norm.weight, m.out_norm.bias)
}

/// Sets `items` to a uniform sample of `k` of `0..total` drawn without replacement, in draw
/// order (the language losses' items).
fn sample_items(items: &mut Vec<u32>, total: usize, k: usize, rng: &mut Rng) {
    items.clear();
    items.extend(0..total as u32);
    partial_shuffle(items, k, rng);
    items.truncate(k);
}

/// Moves a uniform sample of `k` of `xs` to its front (partial Fisher–Yates): the language
/// items drawn without replacement.
fn partial_shuffle(xs: &mut [u32], k: usize, rng: &mut Rng) {
    let n = xs.len();
    for i in 0..k.min(n) {
        let j = i + rng.index(n - i);
        xs.swap(i, j);
    }
}

fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (k, &x) in row.iter().enumerate() {
        if x > row[best] {
            best = k;
        }
    }
    best
}

fn sample(probs: &[f64], rng: &mut Rng) -> usize {
    let total: f64 = probs.iter().sum();
    let mut u = rng.f64() * total;
    for (k, &p) in probs.iter().enumerate() {
        if u < p {
            return k;
        }
        u -= p;
    }
    probs.len() - 1
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-computed: ρ = e^{ln 1.5} = 1.5 with A = 2 is clipped to 1.2·2 = 2.4 (min of 3 and
    /// 2.4); ρ = 0.5 with A = −1 gives min(−0.5, −0.8) = −0.8; ρ = 1 with A = 4 gives 4.
    /// Mean = (2.4 − 0.8 + 4)/3; gradient flows only through the unclipped terms.
    #[test]
    fn clipped_surrogate_matches_hand_values() {
        let mut p = Params::new();
        let id = p.add("logp", &[3]);
        p.get_mut(id)
            .copy_from_slice(&[1.5f32.ln(), 0.5f32.ln(), 0.0]);
        let mut tp = Tape::new();
        let lp = tp.param(&p, id);
        let (s, _) = clipped_surrogate(&mut tp, lp, &[0.0, 0.0, 0.0], &[2.0, -1.0, 4.0], 0.2);
        let v = tp.value(s)[0];
        assert!((v - (2.4 - 0.8 + 4.0) / 3.0).abs() < 1e-6, "{v}");
        tp.backward(s, &mut p);
        // d/dlogp of ρA/3 = ρA/3 for the unclipped row 3; rows 1 and 2 are clipped: 0
        let g = p.grad(id);
        assert!(g[0].abs() < 1e-7 && g[1].abs() < 1e-7, "{g:?}");
        assert!((g[2] - 4.0 / 3.0).abs() < 1e-6, "{g:?}");
    }

    /// Hand-computed with δ = 1: v = 1.0, v_old = 0.5, R = 2: unclipped huber(−1) = 0.5,
    /// clipped v' = 0.7, huber(−1.3) = 1.3 − 0.5 = 0.8 → 0.8 (the max). v = 3, v_old = 2.9,
    /// R = 0: huber(3) = 2.5 both (not clipped) → 2.5. Mean 1.65.
    #[test]
    fn clipped_value_loss_matches_hand_values() {
        let mut p = Params::new();
        let id = p.add("v", &[2]);
        p.get_mut(id).copy_from_slice(&[1.0, 3.0]);
        let mut tp = Tape::new();
        let v = tp.param(&p, id);
        let l = value_loss(&mut tp, v, &[0.5, 2.9], &[2.0, 0.0], 0.2, 1.0);
        let x = tp.value(l)[0];
        assert!((x - 1.65).abs() < 1e-5, "{x}");
        tp.backward(l, &mut p);
        // row 1: the clipped branch wins and is flat in v: 0; row 2: d huber(3)/dv = δ = 1, /2
        let g = p.grad(id);
        assert!(g[0].abs() < 1e-6 && (g[1] - 0.5).abs() < 1e-6, "{g:?}");
    }
}
