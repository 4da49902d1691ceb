//! The `[mappo]` settings table, the sizes a learner is built for and the communication
//! variants of thesis Table 5.1.

use serde::{Deserialize, Serialize};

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
    /// Normalise value targets with a running [`ValueNorm`](crate::ppo::value_norm::ValueNorm) (true).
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
    /// Dynamic loss weights `w_k = 1/|L_{k−1}|` (eq. 5.7; see `dynamic_weights_current`) over
    /// the actor, value, CLIP and captioning losses (false; the language experiments set it,
    /// as the authors' script).
    pub dynamic_weights: bool,
    /// Use the current minibatch's loss values for the weights (the code) instead of the
    /// previous minibatch's `L_{k−1}` (eq. 5.7, the default).
    pub dynamic_weights_current: bool,
    /// σ of the ε-oracle decay (eq. B.1; 2, Table B.1).
    pub eps_smooth: f64,
    /// Steps T over which ε decays (0: the run's frames, the code's default).
    pub eps_steps: u64,
    /// Emergent-Discrete only: each speaker's sampled sentence is a second action with its
    /// own clipped surrogate (a policy gradient on the words, as RIAL of Foerster et al.,
    /// 2016), on the speaker's λ-returns less their rollout mean (not the GAE advantages: the
    /// critics hear the sentence, so their value already credits it), and its words' entropy
    /// joins the entropy bonus; the straight-through gradient through the listeners stays.
    /// False (the default): the variant of the issue, whose speakers learn only through their
    /// listeners. An error with any other `algo.comm`.
    pub message_pg: bool,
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
            message_pg: false,
        }
    }
}

/// Most environment copies of a rollout (the thesis runs 250).
pub const MAX_ENVS: usize = 1 << 16;

/// Most environment steps one rollout stores, over all copies (the thesis: 250 × 100 = 25 000);
/// the rollout buffers and the update's activations grow with it.
pub const MAX_ROLLOUT_STEPS: usize = 1 << 22;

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
        for (k, v, most) in [
            ("hidden", self.hidden, crate::MAX_WIDTH),
            ("context_dim", self.context_dim, crate::MAX_WIDTH),
            ("n_envs", self.n_envs, MAX_ENVS),
            ("rollout_len", self.rollout_len, MAX_ROLLOUT_STEPS),
        ] {
            if v > most {
                return Err(invalid(
                    &format!("mappo.{k}"),
                    format!("{v}: at most {most}"),
                ));
            }
        }
        if self.n_envs * self.rollout_len > MAX_ROLLOUT_STEPS {
            return Err(invalid(
                "mappo.n_envs",
                format!(
                    "{} environments × {} steps (`mappo.rollout_len`) per rollout: at most {MAX_ROLLOUT_STEPS} environment steps",
                    self.n_envs, self.rollout_len
                ),
            ));
        }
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
        if !(self.adam_eps.is_finite() && self.adam_eps > 0.0) {
            // Adam divides by √v + ε: at ε = 0 a parameter with no gradient yet gives 0/0
            return Err(invalid("mappo.adam_eps", "must be a positive number"));
        }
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
