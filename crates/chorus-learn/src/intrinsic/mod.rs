//! Intrinsic rewards (thesis §4.4–4.5): RND (eq. 4.1), NovelD (eq. 4.2), E3B (eq. 4.3–4.4)
//! and the double-timescale reward of JIM (eq. 4.5–4.7), behind one interface that every
//! learner uses: [`Novelty::reset`] at an episode start, [`Novelty::reward`] for each
//! transition, [`Novelty::train`] on the sampled replay batch. [`jim`] wires them over the
//! joint observation (JIM, eq. 4.8) or one per agent (LIM).
//!
//! As in the authors' code (seed-code §2.2), rewards are computed once, at collection, and
//! stored in replay; the modules train once per learner update on the same batch. There is no
//! normalisation of inputs or rewards.

pub mod e3b;
pub mod jim;
pub mod mlp;
pub mod rnd;

use std::collections::HashSet;

use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{invalid, LearnError};
use e3b::{E3b, E3bState};
use rnd::{Rnd, RndState};

/// Which reward a module computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RewardKind {
    /// `RND(s_{t+1})` (eq. 4.1).
    Rnd,
    /// NovelD (eq. 4.2): `max[RND(s_{t+1}) − α RND(s_t), 0]`, times the first-visit gate when
    /// `gate` is set (the authors' gate never fired: seed-code §2.2; ours does).
    NovelD {
        /// Whether the episodic first-visit indicator is applied.
        gate: bool,
    },
    /// The raw E3B bonus `b(s_{t+1})` (eq. 4.3).
    E3b,
    /// The double-timescale reward `N_LLEC × N_EEC` (eq. 4.5) with `N_LLEC` of eq. 4.6 and
    /// `N_EEC = sqrt(2 b)` (eq. 4.7); the ablations drop one factor (it becomes 1).
    DoubleTimescale {
        /// Keep the life-long criterion `N_LLEC` (false: JIM-EEC).
        llec: bool,
        /// Keep the episodic criterion `N_EEC` (false: JIM-LLEC).
        eec: bool,
    },
}

/// Network and reward settings of one intrinsic module (the `[rnd]`, `[noveld]`, `[e3b]` and
/// `[e2s_noveld]` tables; each field says which modules read it). Defaults are the JIM code's
/// defaults that no script overrides (embedding 16, hidden 128) with the scripts' learning rate
/// 1e-4; the per-task run configs set the per-task values of seed-code §2.3.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoveltyConfig {
    /// Output size of the RND networks and of the E3B embedding ψ (16).
    pub embed: usize,
    /// Hidden width of every network (128).
    pub hidden: usize,
    /// Adam learning rate of the predictor, encoder and inverse model (1e-4).
    pub lr: f64,
    /// NovelD scaling α in `max[RND(s') − α RND(s), 0]` (0.5; RND-based rewards).
    pub alpha: f64,
    /// E3B ridge λ: `C⁻¹` starts each episode at `I/λ` (0.1; E3B-based rewards).
    pub ridge: f64,
    /// Hidden layers of the RND networks beyond the first (3: 5 linears).
    pub rnd_hidden_layers: usize,
    /// Hidden layers of the E3B encoder and inverse model beyond the first (1: 3 linears).
    pub e3b_hidden_layers: usize,
    /// NovelD's episodic first-visit gate (true; `noveld` only). Exact-match on the
    /// observation, so it only matters for discrete observations.
    pub first_visit_gate: bool,
}

impl Default for NoveltyConfig {
    fn default() -> Self {
        NoveltyConfig {
            embed: 16,
            hidden: 128,
            lr: 1e-4,
            alpha: 0.5,
            ridge: 0.1,
            rnd_hidden_layers: 3,
            e3b_hidden_layers: 1,
            first_visit_gate: true,
        }
    }
}

impl NoveltyConfig {
    /// Checks ranges; `prefix` is the table name.
    pub fn validate(&self, prefix: &str) -> Result<(), LearnError> {
        let key = |k: &str| format!("{prefix}.{k}");
        for (k, v) in [("embed", self.embed), ("hidden", self.hidden)] {
            if v == 0 || v > crate::MAX_WIDTH {
                return Err(invalid(
                    &key(k),
                    format!("must be between 1 and {}", crate::MAX_WIDTH),
                ));
            }
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(invalid(&key("lr"), "must be positive"));
        }
        if !(self.ridge > 0.0 && self.ridge.is_finite()) {
            return Err(invalid(&key("ridge"), "must be positive"));
        }
        if !self.alpha.is_finite() {
            return Err(invalid(&key("alpha"), "must be finite"));
        }
        Ok(())
    }
}

/// One intrinsic-reward module over one input (an agent's observation, or the joint one).
pub struct Novelty {
    kind: RewardKind,
    alpha: f32,
    rnd: Option<Rnd>,
    e3b: Option<E3b>,
    last_nov: f32,
    visited: HashSet<u64>,
    inp: usize,
    act_dim: usize,
    /// Per-row novelties and bonuses of one [`Novelty::rewards_rows`] call.
    nov: Vec<f32>,
    bon: Vec<f32>,
}

/// Serialisable state of a [`Novelty`] module.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoveltyState {
    rnd: Option<RndState>,
    e3b: Option<E3bState>,
}

/// The episodic part of a [`Novelty`] module — NovelD's previous novelty, the first-visit set
/// and E3B's `C⁻¹` — held apart from the networks so that one module can serve several
/// episodes running side by side ([`Novelty::swap_episode`]; the on-policy loop keeps one per
/// environment copy and checkpoints them, since its checkpoints fall inside episodes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoveltyEpisode {
    last_nov: f32,
    /// Sorted when serialised, so that a checkpoint does not depend on hash order.
    #[serde(with = "sorted_set")]
    visited: HashSet<u64>,
    cinv: Vec<f64>,
}

mod sorted_set {
    use std::collections::HashSet;

    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(set: &HashSet<u64>, s: S) -> Result<S::Ok, S::Error> {
        let mut v: Vec<u64> = set.iter().copied().collect();
        v.sort_unstable();
        v.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<HashSet<u64>, D::Error> {
        Ok(Vec::<u64>::deserialize(d)?.into_iter().collect())
    }
}

/// Losses of one training step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NoveltyLoss {
    /// RND distillation loss (0 without RND).
    pub rnd: f32,
    /// E3B inverse-dynamics loss (0 without E3B).
    pub e3b: f32,
}

fn hash_row(x: &[f32]) -> u64 {
    // FNV-1a over the bit patterns, then a final avalanche (splitmix64's).
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in x {
        h ^= v.to_bits() as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    let mut s = h;
    chorus_rng::splitmix64(&mut s)
}

impl Novelty {
    /// A module of `kind` reading `inp` values, whose inverse model (E3B) predicts `act_dim`
    /// one-hot action values.
    pub fn new(
        kind: RewardKind,
        cfg: &NoveltyConfig,
        inp: usize,
        act_dim: usize,
        rng: &mut Rng,
    ) -> Result<Novelty, LearnError> {
        let uses_rnd = matches!(
            kind,
            RewardKind::Rnd
                | RewardKind::NovelD { .. }
                | RewardKind::DoubleTimescale { llec: true, .. }
        );
        let uses_e3b = matches!(
            kind,
            RewardKind::E3b | RewardKind::DoubleTimescale { eec: true, .. }
        );
        if let RewardKind::DoubleTimescale {
            llec: false,
            eec: false,
        } = kind
        {
            return Err(invalid(
                "algo.intrinsic_mode",
                "the double-timescale reward needs at least one criterion",
            ));
        }
        let rnd = if uses_rnd {
            Some(Rnd::new(
                inp,
                cfg.embed,
                cfg.hidden,
                cfg.rnd_hidden_layers,
                cfg.lr,
                rng,
            )?)
        } else {
            None
        };
        let e3b = if uses_e3b {
            Some(E3b::new(
                inp,
                act_dim,
                cfg.embed,
                cfg.hidden,
                cfg.e3b_hidden_layers,
                cfg.lr,
                cfg.ridge,
                rng,
            )?)
        } else {
            None
        };
        Ok(Novelty {
            kind,
            alpha: cfg.alpha as f32,
            rnd,
            e3b,
            last_nov: 0.0,
            visited: HashSet::with_capacity(1024),
            inp,
            act_dim,
            nov: Vec::new(),
            bon: Vec::new(),
        })
    }

    /// Input size.
    pub fn input_dim(&self) -> usize {
        self.inp
    }

    /// One-hot action size the inverse model predicts.
    pub fn action_dim(&self) -> usize {
        self.act_dim
    }

    /// The reward kind.
    pub fn kind(&self) -> RewardKind {
        self.kind
    }

    /// The episodic state of an episode that has not started (call [`Novelty::reset`] on it,
    /// swapped in, at its first observation).
    pub fn new_episode(&self) -> NoveltyEpisode {
        NoveltyEpisode {
            last_nov: 0.0,
            visited: HashSet::new(),
            cinv: self
                .e3b
                .as_ref()
                .map_or_else(Vec::new, |e| e.fresh_inverse_covariance()),
        }
    }

    /// Exchanges the module's episodic state with `ep` (O(1), nothing copied): swap an
    /// episode in, compute its rewards or reset it, swap it back out.
    pub fn swap_episode(&mut self, ep: &mut NoveltyEpisode) {
        std::mem::swap(&mut self.last_nov, &mut ep.last_nov);
        std::mem::swap(&mut self.visited, &mut ep.visited);
        if let Some(e) = &mut self.e3b {
            e.swap_inverse_covariance(&mut ep.cinv);
        }
    }

    /// Episode start with first observation `x0`: resets the episodic parts (`C⁻¹ = I/λ`,
    /// visited set) and primes them with `x0` (`last_nov = RND(x0)`, `ψ(x0)` into `C`), as
    /// the authors' `reset_int_reward` does.
    pub fn reset(&mut self, x0: &[f32]) {
        self.visited.clear();
        self.visited.insert(hash_row(&x0[..self.inp]));
        if let Some(r) = &mut self.rnd {
            self.last_nov = r.novelty(&x0[..self.inp]);
        }
        if let Some(e) = &mut self.e3b {
            e.reset();
            e.bonus(&x0[..self.inp]);
        }
    }

    /// The reward of the transition into `x_next`.
    pub fn reward(&mut self, x_next: &[f32]) -> f32 {
        let mut out = [0.0];
        self.rewards_rows(&x_next[..self.inp], 1, &mut out);
        out[0]
    }

    /// [`Novelty::reward`] of `rows` consecutive transitions, into the rows of
    /// `xs: [rows, inp]`, written to `out[..rows]`: the same rewards as `rows` calls of
    /// [`Novelty::reward`] (up to float rounding of the batched products), with one batched
    /// forward per network instead of one matrix-vector product per row and layer.
    pub fn rewards_rows(&mut self, xs: &[f32], rows: usize, out: &mut [f32]) {
        let inp = self.inp;
        let mut nov = std::mem::take(&mut self.nov);
        let mut bon = std::mem::take(&mut self.bon);
        nov.resize(rows, 0.0);
        bon.resize(rows, 0.0);
        if let Some(r) = &mut self.rnd {
            r.novelty_rows(xs, rows, &mut nov);
        }
        if let Some(e) = &mut self.e3b {
            e.bonus_rows(xs, rows, &mut bon);
        }
        for (j, o) in out[..rows].iter_mut().enumerate() {
            *o = self.combine(&xs[j * inp..(j + 1) * inp], nov[j], bon[j]);
        }
        self.nov = nov;
        self.bon = bon;
    }

    /// The rewards of `rows` transitions of *different* episodes, row `j` of `xs: [rows, inp]`
    /// belonging to the episode whose state is `eps[j]`, into `out[..rows]`: each row's
    /// reward is the one [`Novelty::reward`] gives with `eps[j]` swapped in, and `eps[j]`
    /// advances as it would. The networks run once on all rows.
    pub fn rewards_episodes(&mut self, xs: &[f32], eps: &mut [NoveltyEpisode], out: &mut [f32]) {
        let (inp, rows) = (self.inp, eps.len());
        let mut nov = std::mem::take(&mut self.nov);
        let mut psi = std::mem::take(&mut self.bon);
        nov.resize(rows, 0.0);
        if let Some(r) = &mut self.rnd {
            r.novelty_rows(xs, rows, &mut nov);
        }
        let k = match &mut self.e3b {
            Some(e) => {
                e.embed_rows(xs, rows, &mut psi);
                psi.len() / rows.max(1)
            }
            None => 0,
        };
        for (j, (o, ep)) in out[..rows].iter_mut().zip(eps.iter_mut()).enumerate() {
            self.swap_episode(ep);
            let b = match &mut self.e3b {
                Some(e) => e.bonus_of_embedding(&psi[j * k..(j + 1) * k]),
                None => 0.0,
            };
            *o = self.combine(&xs[j * inp..(j + 1) * inp], nov[j], b);
            self.swap_episode(ep);
        }
        self.nov = nov;
        self.bon = psi;
    }

    /// One row's reward from its novelty `nov` and bonus `b`, advancing the episodic state.
    fn combine(&mut self, x: &[f32], nov: f32, b: f32) -> f32 {
        let first_visit = self.visited.insert(hash_row(x));
        let mut llec = || {
            let r = (nov - self.alpha * self.last_nov).max(0.0);
            self.last_nov = nov;
            r
        };
        match self.kind {
            RewardKind::Rnd => nov,
            RewardKind::NovelD { gate } => {
                let r = llec();
                if gate && !first_visit {
                    0.0
                } else {
                    r
                }
            }
            RewardKind::E3b => b,
            RewardKind::DoubleTimescale { llec: l, eec } => {
                let f1 = if l { llec() } else { 1.0 };
                let f2 = if eec { (2.0 * b).max(0.0).sqrt() } else { 1.0 };
                f1 * f2
            }
        }
    }

    /// Trains the networks on a replay batch: `obs: [T+1, B, inp]` with `obs_mask: [T+1, B]`,
    /// one-hot `actions: [T, B, act_dim]` with `mask: [T, B]`.
    pub fn train(
        &mut self,
        obs: &[f32],
        obs_mask: &[f32],
        actions: &[f32],
        mask: &[f32],
        t: usize,
        b: usize,
    ) -> Result<NoveltyLoss, LearnError> {
        let mut out = NoveltyLoss::default();
        if let Some(r) = &mut self.rnd {
            out.rnd = r.train(obs, obs_mask)?;
        }
        if let Some(e) = &mut self.e3b {
            out.e3b = e.train(obs, actions, mask, t, b)?;
        }
        Ok(out)
    }

    /// The RND part, if any.
    pub fn rnd(&mut self) -> Option<&mut Rnd> {
        self.rnd.as_mut()
    }

    /// The E3B part, if any.
    pub fn e3b(&mut self) -> Option<&mut E3b> {
        self.e3b.as_mut()
    }

    /// The state, for a checkpoint.
    pub fn state(&self) -> NoveltyState {
        NoveltyState {
            rnd: self.rnd.as_ref().map(|r| r.state()),
            e3b: self.e3b.as_ref().map(|e| e.state()),
        }
    }

    /// Restores a state of a module built the same way.
    pub fn restore(&mut self, s: NoveltyState) -> Result<(), LearnError> {
        match (&mut self.rnd, s.rnd) {
            (Some(r), Some(st)) => r.restore(st)?,
            (None, None) => {}
            _ => {
                return Err(LearnError::Checkpoint(
                    "intrinsic module kind differs".into(),
                ))
            }
        }
        match (&mut self.e3b, s.e3b) {
            (Some(e), Some(st)) => e.restore(st)?,
            (None, None) => {}
            _ => {
                return Err(LearnError::Checkpoint(
                    "intrinsic module kind differs".into(),
                ))
            }
        }
        Ok(())
    }
}
