//! Where the intrinsic reward looks (thesis §4.5.2, Fig. 4.2–4.3, seed-code §2.3):
//!
//! - **JIM** (eq. 4.8): one module over the *joint* observation `o_t = [o_t^1, …, o_t^N]`,
//!   its inverse model predicting the joint action; every agent receives the same reward.
//! - **LIM**: one module per agent on its own observation and action; each agent receives its
//!   own reward.
//! - **JIM-LLEC / JIM-EEC** (§4.7.3): JIM with only the life-long or only the episodic factor.

use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use super::{Novelty, NoveltyConfig, NoveltyEpisode, NoveltyLoss, NoveltyState, RewardKind};
use crate::error::{invalid, LearnError};
use crate::replay::{Batch, EpisodeLayout};

/// The intrinsic reward algorithm (`algo.intrinsic`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntrinsicAlgo {
    /// No intrinsic reward.
    None,
    /// RND novelty (eq. 4.1), table `[rnd]`.
    Rnd,
    /// NovelD with the first-visit gate (eq. 4.2), table `[noveld]`.
    Noveld,
    /// The E3B bonus (eq. 4.3), table `[e3b]`.
    E3b,
    /// The double-timescale reward of JIM (eq. 4.5), table `[e2s_noveld]`.
    E2sNoveld,
}

impl IntrinsicAlgo {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            IntrinsicAlgo::None => "none",
            IntrinsicAlgo::Rnd => "rnd",
            IntrinsicAlgo::Noveld => "noveld",
            IntrinsicAlgo::E3b => "e3b",
            IntrinsicAlgo::E2sNoveld => "e2s-noveld",
        }
    }
}

/// Where it looks (`algo.intrinsic_mode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IntrinsicMode {
    /// One module on the joint observation (JIM).
    Joint,
    /// One module per agent (LIM).
    Local,
    /// Joint, life-long factor only (JIM-LLEC; `e2s-noveld` only).
    Llec,
    /// Joint, episodic factor only (JIM-EEC; `e2s-noveld` only).
    Eec,
}

impl IntrinsicMode {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            IntrinsicMode::Joint => "joint",
            IntrinsicMode::Local => "local",
            IntrinsicMode::Llec => "llec",
            IntrinsicMode::Eec => "eec",
        }
    }
}

/// The modules of a run and the buffers that feed them.
pub struct IntrinsicSet {
    joint: bool,
    modules: Vec<Novelty>,
    layout: EpisodeLayout,
    row: Vec<f32>,
    onehot: Vec<f32>,
    /// One agent's observations gathered from joint rows (LIM), and per-step rewards.
    gather: Vec<f32>,
    step_r: Vec<f32>,
}

impl IntrinsicSet {
    /// Builds the modules for `algo` in `mode`, or `None` for `algo = none`.
    pub fn new(
        algo: IntrinsicAlgo,
        mode: IntrinsicMode,
        cfg: &NoveltyConfig,
        layout: &EpisodeLayout,
        rng: &mut Rng,
    ) -> Result<Option<IntrinsicSet>, LearnError> {
        let kind = match (algo, mode) {
            (IntrinsicAlgo::None, _) => return Ok(None),
            (IntrinsicAlgo::E2sNoveld, IntrinsicMode::Llec) => RewardKind::DoubleTimescale {
                llec: true,
                eec: false,
            },
            (IntrinsicAlgo::E2sNoveld, IntrinsicMode::Eec) => RewardKind::DoubleTimescale {
                llec: false,
                eec: true,
            },
            (_, IntrinsicMode::Llec | IntrinsicMode::Eec) => {
                return Err(invalid(
                    "algo.intrinsic_mode",
                    format!(
                        "`{}` is an ablation of `e2s-noveld`, not of `{}`",
                        mode.name(),
                        algo.name()
                    ),
                ))
            }
            (IntrinsicAlgo::E2sNoveld, _) => RewardKind::DoubleTimescale {
                llec: true,
                eec: true,
            },
            (IntrinsicAlgo::Rnd, _) => RewardKind::Rnd,
            (IntrinsicAlgo::Noveld, _) => RewardKind::NovelD {
                gate: cfg.first_visit_gate,
            },
            (IntrinsicAlgo::E3b, _) => RewardKind::E3b,
        };
        let joint = mode != IntrinsicMode::Local;
        let modules = if joint {
            vec![Novelty::new(
                kind,
                cfg,
                layout.joint_obs(),
                layout.n_actions.iter().sum(),
                rng,
            )?]
        } else {
            (0..layout.n_agents)
                .map(|i| Novelty::new(kind, cfg, layout.obs_dims[i], layout.n_actions[i], rng))
                .collect::<Result<_, _>>()?
        };
        Ok(Some(IntrinsicSet {
            joint,
            modules,
            layout: layout.clone(),
            row: vec![0.0; layout.joint_obs()],
            onehot: Vec::new(),
            gather: Vec::new(),
            step_r: Vec::new(),
        }))
    }

    /// Whether one module reads the joint observation (JIM and its ablations).
    pub fn is_joint(&self) -> bool {
        self.joint
    }

    /// The modules (one for JIM, N for LIM).
    pub fn modules(&mut self) -> &mut [Novelty] {
        &mut self.modules
    }

    fn joint_row(&mut self, obs: &[f32], stride: usize) {
        let mut k = 0;
        for i in 0..self.layout.n_agents {
            let d = self.layout.obs_dims[i];
            self.row[k..k + d].copy_from_slice(&obs[i * stride..i * stride + d]);
            k += d;
        }
    }

    /// Episode start with the first observations (`[N, stride]`).
    pub fn reset(&mut self, obs: &[f32], stride: usize) {
        if self.joint {
            self.joint_row(obs, stride);
            self.modules[0].reset(&self.row);
        } else {
            for (i, m) in self.modules.iter_mut().enumerate() {
                m.reset(&obs[i * stride..]);
            }
        }
    }

    /// The intrinsic reward of each agent for the transition into `next_obs`: JIM gives every
    /// agent the joint reward, LIM each agent its own.
    pub fn rewards(&mut self, next_obs: &[f32], stride: usize, out: &mut [f32]) {
        if self.joint {
            self.joint_row(next_obs, stride);
            let r = self.modules[0].reward(&self.row);
            out.fill(r);
        } else {
            for (i, m) in self.modules.iter_mut().enumerate() {
                out[i] = m.reward(&next_obs[i * stride..]);
            }
        }
    }

    /// The rewards of steps `from..to` of an episode whose joint observations (agent after
    /// agent, `[len + 1, Σ obs]` as [`crate::replay::EpisodeBuf::obs`] holds them) are
    /// `ep_obs`: step `s` is the transition into row `s + 1`, and its rewards go to
    /// `out[s·N..(s+1)·N]`. The same rewards as [`IntrinsicSet::rewards`] called step by step
    /// (up to float rounding), with the networks run once on all the rows: rewards are
    /// still those of the networks at collection time as long as no training step falls
    /// inside `from..to` (the trainer computes them before every update).
    pub fn rewards_steps(&mut self, ep_obs: &[f32], from: usize, to: usize, out: &mut [f32]) {
        if to <= from {
            return;
        }
        let (n, j) = (self.layout.n_agents, self.layout.joint_obs());
        let rows = to - from;
        self.step_r.resize(rows, 0.0);
        if self.joint {
            let xs = &ep_obs[(from + 1) * j..(to + 1) * j];
            self.modules[0].rewards_rows(xs, rows, &mut self.step_r);
            for (s, &r) in self.step_r.iter().enumerate() {
                out[(from + s) * n..(from + s + 1) * n].fill(r);
            }
        } else {
            let mut off = 0;
            for i in 0..n {
                let d = self.layout.obs_dims[i];
                self.gather.clear();
                for s in from + 1..=to {
                    self.gather
                        .extend_from_slice(&ep_obs[s * j + off..s * j + off + d]);
                }
                self.modules[i].rewards_rows(&self.gather, rows, &mut self.step_r);
                for (s, &r) in self.step_r.iter().enumerate() {
                    out[(from + s) * n + i] = r;
                }
                off += d;
            }
        }
    }

    /// Episodic states for `copies` episodes running side by side, `[module][copy]`, each to
    /// be started by [`IntrinsicSet::reset_copy`].
    pub fn new_episodes(&self, copies: usize) -> Vec<Vec<NoveltyEpisode>> {
        self.modules
            .iter()
            .map(|m| (0..copies).map(|_| m.new_episode()).collect())
            .collect()
    }

    /// [`IntrinsicSet::reset`] of copy `c`'s episode, whose state is `eps[·][c]`.
    pub fn reset_copy(
        &mut self,
        obs: &[f32],
        stride: usize,
        eps: &mut [Vec<NoveltyEpisode>],
        c: usize,
    ) {
        for (m, e) in self.modules.iter_mut().zip(eps.iter_mut()) {
            m.swap_episode(&mut e[c]);
        }
        self.reset(obs, stride);
        for (m, e) in self.modules.iter_mut().zip(eps.iter_mut()) {
            m.swap_episode(&mut e[c]);
        }
    }

    /// The intrinsic rewards of one step of `copies` episodes side by side: `next_obs` is
    /// `[copies, N, stride]`, copy `c`'s state is `eps[·][c]`, rewards go to `out: [copies, N]`
    /// (JIM: the joint reward for every agent; LIM: each agent its own). The same rewards as
    /// [`IntrinsicSet::rewards`] with each copy's state swapped in, the networks run once per
    /// step on all copies.
    pub fn rewards_copies(
        &mut self,
        next_obs: &[f32],
        stride: usize,
        eps: &mut [Vec<NoveltyEpisode>],
        out: &mut [f32],
    ) {
        let n = self.layout.n_agents;
        let copies = eps.first().map_or(0, |e| e.len());
        self.step_r.resize(copies, 0.0);
        self.gather.clear();
        if self.joint {
            for c in 0..copies {
                for i in 0..n {
                    let o = (c * n + i) * stride;
                    self.gather
                        .extend_from_slice(&next_obs[o..o + self.layout.obs_dims[i]]);
                }
            }
            self.modules[0].rewards_episodes(&self.gather, &mut eps[0], &mut self.step_r);
            for (c, &r) in self.step_r.iter().enumerate() {
                out[c * n..(c + 1) * n].fill(r);
            }
        } else {
            for i in 0..n {
                let d = self.layout.obs_dims[i];
                self.gather.clear();
                for c in 0..copies {
                    let o = (c * n + i) * stride;
                    self.gather.extend_from_slice(&next_obs[o..o + d]);
                }
                self.modules[i].rewards_episodes(&self.gather, &mut eps[i], &mut self.step_r);
                for (c, &r) in self.step_r.iter().enumerate() {
                    out[c * n + i] = r;
                }
            }
        }
    }

    /// Trains every module on the replay batch the learner just used; LIM reports the mean
    /// over agents.
    pub fn train(&mut self, batch: &Batch) -> Result<NoveltyLoss, LearnError> {
        self.train_on(
            &batch.obs,
            &batch.joint,
            &batch.actions,
            &batch.obs_mask,
            &batch.mask,
            batch.max_len,
            batch.size,
        )
    }

    /// Trains every module on `[T, B]` transitions: per agent observations `obs[i]:
    /// [T+1, B, obs_i]` and actions `actions[i]: [T, B]`, the joint observation `joint:
    /// [T+1, B, Σ obs]`, `obs_mask: [T+1, B]` (rows RND trains on) and `mask: [T, B]`
    /// (transitions the inverse model trains on). JIM reads only `joint`, LIM only `obs`
    /// (the other may be empty). LIM reports the mean over agents.
    #[allow(clippy::too_many_arguments)]
    pub fn train_on(
        &mut self,
        obs: &[Vec<f32>],
        joint: &[f32],
        actions: &[Vec<u32>],
        obs_mask: &[f32],
        mask: &[f32],
        t: usize,
        b: usize,
    ) -> Result<NoveltyLoss, LearnError> {
        let n = self.layout.n_agents;
        if self.joint {
            let a: usize = self.layout.n_actions.iter().sum();
            self.onehot.clear();
            self.onehot.resize(t * b * a, 0.0);
            let mut off = 0;
            for (acts, &k) in actions[..n].iter().zip(&self.layout.n_actions) {
                for (j, &x) in acts[..t * b].iter().enumerate() {
                    self.onehot[j * a + off + x as usize] = 1.0;
                }
                off += k;
            }
            self.modules[0].train(joint, obs_mask, &self.onehot, mask, t, b)
        } else {
            let mut total = NoveltyLoss::default();
            for i in 0..n {
                let a = self.layout.n_actions[i];
                self.onehot.clear();
                self.onehot.resize(t * b * a, 0.0);
                for (j, &x) in actions[i][..t * b].iter().enumerate() {
                    self.onehot[j * a + x as usize] = 1.0;
                }
                let l = self.modules[i].train(&obs[i], obs_mask, &self.onehot, mask, t, b)?;
                total.rnd += l.rnd / n as f32;
                total.e3b += l.e3b / n as f32;
            }
            Ok(total)
        }
    }

    /// States of every module.
    pub fn state(&self) -> Vec<NoveltyState> {
        self.modules.iter().map(|m| m.state()).collect()
    }

    /// Restores states taken from a set built the same way.
    pub fn restore(&mut self, states: Vec<NoveltyState>) -> Result<(), LearnError> {
        if states.len() != self.modules.len() {
            return Err(LearnError::Checkpoint(format!(
                "{} intrinsic modules in the checkpoint, {} configured",
                states.len(),
                self.modules.len()
            )));
        }
        for (m, s) in self.modules.iter_mut().zip(states) {
            m.restore(s)?;
        }
        Ok(())
    }

    /// GEMM flops of one training step on a `[T, B]` batch (forward + backward), for reports.
    pub fn train_flops(&self, t: usize, b: usize, cfg: &NoveltyConfig) -> f64 {
        let mut total = 0.0;
        for m in &self.modules {
            let (inp, a, h, e) = (m.input_dim(), m.action_dim(), cfg.hidden, cfg.embed);
            let rows = ((t + 1) * b) as f64;
            if m.rnd.is_some() {
                let macs = (inp * h + cfg.rnd_hidden_layers * h * h + h * e) as f64;
                total += 2.0 * rows * macs * 4.0; // target + predictor fwd, predictor bwd
            }
            if m.e3b.is_some() {
                let enc = (inp * h + cfg.e3b_hidden_layers * h * h + h * e) as f64;
                let inv = (2 * e * h + cfg.e3b_hidden_layers * h * h + h * a) as f64;
                total += 2.0 * (rows * enc + (t * b) as f64 * inv) * 3.0;
            }
        }
        total
    }
}
