//! MAPPO (thesis §3.4.3, PPO §2.5.2) with the recurrent actor and centralised critic of the
//! language-augmented MAPPO code (seed-code §2.4). Per agent `i`:
//!
//! - actor: `o_i → LnMlp → LnGru → LnMlp(ReLU) → Linear(gain 0.01) → π_i(·|τ_i)`;
//! - critic: `(o_1, …, o_N) → LnMlp → LnGru → LnMlp(ReLU) → Linear(gain 1) → V_i(τ)`, on the
//!   joint-observation history (one critic per agent, as the code).
//!
//! One update = `epochs` passes over the rollout, each split into `minibatches` groups of whole
//! environments (full `T`-step sequences, BPTT from the hidden state stored at the rollout's
//! start). Per agent and minibatch (eq. 2.51–2.52 and the MAPPO code):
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
//! With two cores and separate networks, a minibatch records half of the agents on a second
//! tape on the other core, with the same floats as one tape (`split`; Emergent-Discrete and
//! language losses on the language dataset keep the one-tape path).
//!
//! The communication variants (`algo.comm`, thesis Table 5.1) add each agent's communication
//! policy and message encoder and the shared language learner ([`crate::comm::language`]).
//!
//! Where to read what: `config` (the `[mappo]` table, the sizes, the variants), `nets` (one
//! agent's networks), `rollout` (what a rollout stores, where acting writes), `act` (one
//! acting step), `update` (GAE, epochs × minibatches, one agent's PPO terms), `losses` (the
//! clipped losses and the dynamic weights of eq. 5.6–5.7), `split` (the two-tape minibatch).

mod act;
mod config;
mod losses;
mod nets;
mod rollout;
mod split;
mod update;

pub use config::{Comm, MappoConfig, MappoLayout};
pub use losses::{clipped_surrogate, value_loss};
pub use rollout::{ActOut, Heard, Hidden, Rollout};

use chorus_nn::layers::{LnGru, LnMlp};
use chorus_nn::optim::Adam;
use chorus_nn::{Act, ParamId, Params, Tape};
use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use super::value_norm::ValueNorm;
use crate::comm::dataset::LanguageDataset;
use crate::comm::language::{LanguageConfig, LanguageModel, MessageAccuracy};
use crate::error::{invalid, LearnError};
use nets::{adam_for, mlp_ids, CommNets, Nets};
use split::Side;
use update::AgentScratch;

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
    /// Each speaker's sampled sentence's log-probability, `[E]` (`mappo.message_pg`).
    gen_logp: Vec<f32>,
    /// Those of every speaker at the latest acting step, `[E, N]` (empty unless sampled
    /// under `mappo.message_pg`).
    msg_logp: Vec<f32>,
    denorm: Vec<f32>,
    denorm_final: Vec<f32>,
    probs: Vec<f64>,
    items: Vec<u32>,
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
        if cfg.message_pg && comm != Comm::EmergentDiscrete {
            return Err(invalid(
                "mappo.message_pg",
                format!(
                    "a policy gradient on sampled words needs `emergent-discrete`, not `{}`",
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
            gen_logp: Vec::new(),
            msg_logp: Vec::new(),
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

    /// The log-probability of each speaker's sentence sampled at the latest acting step,
    /// `[E, N]`: the rollout's old log-probabilities of `mappo.message_pg` (empty otherwise).
    pub fn message_logp(&self) -> &[f32] {
        &self.msg_logp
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
