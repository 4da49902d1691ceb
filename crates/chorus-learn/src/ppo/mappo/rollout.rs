//! What one rollout stores for the update, the recurrent states it starts from, and where an
//! acting step writes.

use serde::{Deserialize, Serialize};

use super::MappoLayout;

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
    pub(super) fn mask(&mut self, cont: &[f32], n: usize, e: usize, h: usize) {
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
    /// `[T, E, N]` the log-probabilities of the sent sentences when sampled (Emergent-Discrete
    /// with `mappo.message_pg`; empty otherwise).
    #[serde(default)]
    pub msg_logp: Vec<f32>,
    /// `[T, E, N]` the sentences' advantages (filled by [`Mappo::update`](super::Mappo::update)
    /// under `mappo.message_pg`).
    #[serde(default)]
    pub msg_adv: Vec<f32>,
    /// Recurrent states at the rollout's start.
    pub h0: Hidden,
    /// `[T, E, N]` advantages (filled by [`Mappo::update`](super::Mappo::update)).
    pub adv: Vec<f32>,
    /// `[T, E, N]` returns, denormalised (filled by [`Mappo::update`](super::Mappo::update)).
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
            msg_logp: Vec::new(),
            msg_adv: Vec::new(),
            h0: Hidden::zeros(n, n_envs, hidden),
            adv: vec![0.0; ten],
            ret: vec![0.0; ten],
        }
    }
}

/// Where [`Mappo::act`](super::Mappo::act) writes, `[E, N]` each (`sent`: `[E, N, msg_len]`, token variants).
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

/// Messages injected into [`Mappo::act`](super::Mappo::act) (see [`ActOut::heard`]).
#[derive(Clone, Copy, Debug)]
pub enum Heard<'a> {
    /// Token messages `[E, N, msg_len]`.
    Tokens(&'a [u32]),
    /// Emergent-Continuous contexts `[E, N·C]`.
    Contexts(&'a [f32]),
}
