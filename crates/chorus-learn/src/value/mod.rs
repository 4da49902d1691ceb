//! IQL, VDN and QMIX (thesis §3.4.4; Rashid et al., 2018) with recurrent agents, as in the JIM
//! code (seed-code §2.1): one network, one learner, the value factorisation as the only
//! difference.
//!
//! - Agent `i` reads `[o_i, one-hot(a_i at t−1)]` (plus a one-hot agent id when parameters are
//!   shared) through `Linear → GRU → Linear` and outputs `Q_i(τ_i, ·)`.
//! - IQL learns every `Q_i` on its own reward; VDN uses `Q_tot = Σ_i Q_i`; QMIX mixes the
//!   `Q_i` with a monotonic hypernetwork conditioned on the state (here: the joint observation).
//! - Targets: `y_t = r_t + γ (1 − terminal_t) Q_tot^target(s_{t+1}, argmax_a Q^online(τ_{t+1}, a))`
//!   (double Q), with `r_t = mean_i (r^ext_{i,t} + β r^int_{i,t})` for VDN and QMIX.
//! - Loss: `Σ_b w_b Σ_t mask_{t,b} δ²_{t,b}` (a sum, as the authors'), `w_b` the importance
//!   weights of prioritised replay.
//!
//! **Differences from the authors' code, on purpose:** their loss had no mask (zero-padded
//! steps after an early termination entered the loss) and bootstrapped past terminal steps
//! (seed-code §2.1). Here padded steps are masked out and a terminal step's target is its
//! reward alone; a truncated episode (step limit) still bootstraps from its last observation.

use chorus_nn::infer::{ActBuffers, GruAgent};
use chorus_nn::layers::QMixer;
use chorus_nn::optim::Optimizer;
use chorus_nn::optim::{
    clip_grad_norm, hard_update, soft_update, AdamConfig, AnyOptimizer, OptimizerConfig,
    RmsPropConfig,
};
use chorus_nn::{Act, Params, Tape, Var};
use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{invalid, LearnError};
use crate::replay::{Batch, EpisodeLayout};

/// The value factorisation: the only difference between the three learners.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mixing {
    /// Independent Q-learners, each on its own reward.
    Iql,
    /// Value decomposition: `Q_tot = Σ_i Q_i`.
    Vdn,
    /// Monotonic mixing by a state-conditioned hypernetwork.
    Qmix,
}

impl Mixing {
    /// The config name (`iql`, `vdn`, `qmix`).
    pub fn name(self) -> &'static str {
        match self {
            Mixing::Iql => "iql",
            Mixing::Vdn => "vdn",
            Mixing::Qmix => "qmix",
        }
    }
}

/// Which optimiser trains the agents and the mixer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// RMSprop (α 0.99, ε 1e-8), the authors' choice.
    Rmsprop,
    /// Adam (β 0.9/0.999, ε 1e-8).
    Adam,
}

/// How the target networks follow the online ones.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TargetUpdate {
    /// `θ' ← τθ + (1 − τ)θ'` after every update (the authors').
    Soft,
    /// `θ' ← θ` every `target_interval` updates (PyMARL's).
    Hard,
}

/// Settings shared by IQL, VDN and QMIX (the `[value]` table). Defaults are the JIM code's
/// (seed-code §2.1) except where a field says otherwise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValueConfig {
    /// GRU hidden size of every agent (64).
    pub hidden: usize,
    /// Discount γ (0.99).
    pub gamma: f64,
    /// Optimiser of agents and mixer (`rmsprop`).
    pub optimizer: OptimizerKind,
    /// Learning rate (7e-4).
    pub lr: f64,
    /// Global gradient-norm clip (0.5).
    pub max_grad_norm: f64,
    /// `soft` (every update, τ) or `hard` (every `target_interval` updates).
    pub target_update: TargetUpdate,
    /// Soft-update rate τ (0.005).
    pub tau: f64,
    /// Updates between hard target copies (200; only for `target_update = "hard"`).
    pub target_interval: u64,
    /// Double Q-learning: greedy next actions from the online network (true).
    pub double_q: bool,
    /// Episodes per update B (32).
    pub batch_size: usize,
    /// Replay capacity in episodes (5000).
    pub buffer_size: usize,
    /// Prioritised replay (true, as every JIM script).
    pub prioritized: bool,
    /// PER priority exponent α (0.6).
    pub per_alpha: f64,
    /// PER importance exponent at the start; annealed linearly to 1 over the run (0.4).
    pub per_beta0: f64,
    /// PER weight of the max in `ν·max|δ| + (1−ν)·mean|δ|` (0.9).
    pub per_nu: f64,
    /// PER priority floor (1e-6).
    pub per_eps: f64,
    /// ε at the start (0.3, the scripts'; the code's default was 1.0).
    pub eps_start: f64,
    /// ε at the end of the ramp (0.001).
    pub eps_end: f64,
    /// Frames of the ε ramp; 0 means 80% of `run.frames` (the scripts' ratio: 4M of 5M,
    /// 8M of 10M).
    pub eps_frames: u64,
    /// Frames between updates; 0 means one update per episode limit (40 in the climbing
    /// game, 100 in MPE tasks, the authors' setting).
    pub frames_per_update: usize,
    /// One network for all agents, with a one-hot agent id input (false: separate networks,
    /// as every JIM script).
    pub shared_params: bool,
    /// Replay slots each finished episode is written to (1). The authors' buffer wrote every
    /// episode into as many consecutive slots as there are agents (seed-code §6: training then
    /// starts after `batch_size / N` episodes, the buffer holds `buffer_size / N` distinct
    /// episodes and each copy keeps its own priority); set it to the number of agents to
    /// reproduce that loop. Not a method anyone proposes: only for comparing with their runs.
    pub episode_copies: usize,
}

impl Default for ValueConfig {
    fn default() -> Self {
        ValueConfig {
            hidden: 64,
            gamma: 0.99,
            optimizer: OptimizerKind::Rmsprop,
            lr: 7e-4,
            max_grad_norm: 0.5,
            target_update: TargetUpdate::Soft,
            tau: 0.005,
            target_interval: 200,
            double_q: true,
            batch_size: 32,
            buffer_size: 5000,
            prioritized: true,
            per_alpha: 0.6,
            per_beta0: 0.4,
            per_nu: 0.9,
            per_eps: 1e-6,
            eps_start: 0.3,
            eps_end: 0.001,
            eps_frames: 0,
            frames_per_update: 0,
            shared_params: false,
            episode_copies: 1,
        }
    }
}

impl ValueConfig {
    /// Checks ranges; `prefix` is the table name used in error messages.
    pub fn validate(&self, prefix: &str) -> Result<(), LearnError> {
        let key = |k: &str| format!("{prefix}.{k}");
        if self.hidden == 0 || self.hidden > crate::MAX_WIDTH {
            return Err(invalid(
                &key("hidden"),
                format!("must be between 1 and {}", crate::MAX_WIDTH),
            ));
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return Err(invalid(&key("gamma"), "must be in [0, 1]"));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(invalid(&key("lr"), "must be positive"));
        }
        if self.max_grad_norm.is_nan() || self.max_grad_norm <= 0.0 {
            return Err(invalid(&key("max_grad_norm"), "must be positive"));
        }
        if !(0.0..=1.0).contains(&self.tau) {
            return Err(invalid(&key("tau"), "must be in [0, 1]"));
        }
        if self.target_interval == 0 {
            return Err(invalid(&key("target_interval"), "must be at least 1"));
        }
        if self.batch_size == 0 {
            return Err(invalid(&key("batch_size"), "must be at least 1"));
        }
        if self.buffer_size < self.batch_size {
            return Err(invalid(&key("buffer_size"), "must be at least batch_size"));
        }
        if self.episode_copies == 0 || self.episode_copies > self.buffer_size {
            return Err(invalid(
                &key("episode_copies"),
                "must be between 1 and buffer_size",
            ));
        }
        for (k, v) in [
            ("per_alpha", self.per_alpha),
            ("per_beta0", self.per_beta0),
            ("per_nu", self.per_nu),
            ("eps_start", self.eps_start),
            ("eps_end", self.eps_end),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(&key(k), "must be in [0, 1]"));
            }
        }
        if self.per_eps.is_nan() || self.per_eps <= 0.0 {
            return Err(invalid(&key("per_eps"), "must be positive"));
        }
        Ok(())
    }
}

/// QMIX's own settings (the `[qmix]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QmixConfig {
    /// Mixing embedding size E (32).
    pub embed: usize,
}

impl Default for QmixConfig {
    fn default() -> Self {
        QmixConfig { embed: 32 }
    }
}

impl QmixConfig {
    /// Checks the embedding size (run configs at load time, the learner when it is built).
    pub fn validate(&self) -> Result<(), LearnError> {
        if self.embed == 0 || self.embed > crate::MAX_WIDTH {
            return Err(invalid(
                "qmix.embed",
                format!("must be between 1 and {}", crate::MAX_WIDTH),
            ));
        }
        Ok(())
    }
}

/// What one update measured.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    /// The weighted, summed squared TD error.
    pub loss: f32,
    /// Gradient norm before clipping.
    pub grad_norm: f32,
    /// Mean |δ| over valid steps.
    pub td_abs_mean: f32,
}

/// Serialisable training state of a [`QLearner`] (for checkpoints).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QLearnerState {
    /// Online parameters.
    pub params: Vec<f32>,
    /// Target parameters.
    pub target: Vec<f32>,
    /// Optimiser moments and step count, as JSON (the optimiser enum is internally tagged,
    /// which non-self-describing binary formats cannot read back).
    pub optimizer: String,
    /// Updates done.
    pub updates: u64,
}

/// A recurrent value-based multi-agent learner.
pub struct QLearner {
    cfg: ValueConfig,
    mixing: Mixing,
    layout: EpisodeLayout,
    /// Online parameters (agents, then the mixer), PyTorch-named.
    pub params: Params,
    /// Target copies.
    pub target: Params,
    nets: Vec<GruAgent>,
    mixer: Option<QMixer>,
    opt: AnyOptimizer,
    tape: Tape,
    updates: u64,
    // acting
    act_bufs: Vec<ActBuffers>,
    hidden: Vec<Vec<f32>>,
    last_action: Vec<Option<usize>>,
    input: Vec<f32>,
    q: Vec<f32>,
    // training scratch
    inputs: Vec<Vec<f32>>,
    rows: Vec<f32>,
    y: Vec<f32>,
    r: Vec<f32>,
    /// `|δ|` of the last update, `[T, B]` (mean over agents for IQL).
    pub abs_td: Vec<f32>,
}

impl QLearner {
    /// Builds agents (and the mixer) for `layout`, initialised from `rng`.
    pub fn new(
        mixing: Mixing,
        cfg: &ValueConfig,
        qmix: &QmixConfig,
        layout: &EpisodeLayout,
        rng: &mut Rng,
    ) -> Result<QLearner, LearnError> {
        cfg.validate("value")?;
        let n = layout.n_agents;
        if cfg.shared_params
            && (layout.obs_dims.iter().any(|&d| d != layout.obs_dims[0])
                || layout.n_actions.iter().any(|&a| a != layout.n_actions[0]))
        {
            return Err(invalid(
                "value.shared_params",
                "agents with different observation or action sizes cannot share a network",
            ));
        }
        if mixing == Mixing::Qmix {
            qmix.validate()?;
        }
        let mut params = Params::new();
        let n_nets = if cfg.shared_params { 1 } else { n };
        let nets: Vec<GruAgent> = (0..n_nets)
            .map(|i| {
                let inp = Self::input_dim_of(cfg, layout, i);
                GruAgent::new(
                    &mut params,
                    &format!("agent{i}"),
                    inp,
                    cfg.hidden,
                    layout.n_actions[i],
                    Act::None,
                    rng,
                )
            })
            .collect();
        let mixer = (mixing == Mixing::Qmix)
            .then(|| QMixer::new(&mut params, "mixer", n, layout.joint_obs(), qmix.embed, rng));
        let target = params.clone();
        let opt = match cfg.optimizer {
            OptimizerKind::Rmsprop => OptimizerConfig::RmsProp(RmsPropConfig {
                lr: cfg.lr,
                ..RmsPropConfig::default()
            }),
            OptimizerKind::Adam => OptimizerConfig::Adam(AdamConfig {
                lr: cfg.lr,
                ..AdamConfig::default()
            }),
        }
        .build(params.len())?;
        let act_bufs = nets.iter().map(|a| ActBuffers::new(a, 1)).collect();
        let max_in = (0..n)
            .map(|i| Self::input_dim_of(cfg, layout, i))
            .max()
            .unwrap_or(0);
        let max_a = layout.n_actions.iter().copied().max().unwrap_or(0);
        Ok(QLearner {
            cfg: cfg.clone(),
            mixing,
            layout: layout.clone(),
            params,
            target,
            nets,
            mixer,
            opt,
            tape: Tape::new(),
            updates: 0,
            act_bufs,
            hidden: vec![vec![0.0; cfg.hidden]; n],
            last_action: vec![None; n],
            input: vec![0.0; max_in],
            q: vec![0.0; max_a],
            inputs: vec![Vec::new(); n],
            rows: Vec::new(),
            y: Vec::new(),
            r: Vec::new(),
            abs_td: Vec::new(),
        })
    }

    fn input_dim_of(cfg: &ValueConfig, layout: &EpisodeLayout, i: usize) -> usize {
        layout.obs_dims[i]
            + layout.n_actions[i]
            + if cfg.shared_params {
                layout.n_agents
            } else {
                0
            }
    }

    /// The factorisation.
    pub fn mixing(&self) -> Mixing {
        self.mixing
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    fn net(&self, i: usize) -> usize {
        if self.cfg.shared_params {
            0
        } else {
            i
        }
    }

    /// Writes agent `i`'s network input for one step into `out`.
    fn write_input(&self, i: usize, obs: &[f32], last: Option<usize>, out: &mut [f32]) {
        let d = self.layout.obs_dims[i];
        let a = self.layout.n_actions[i];
        out[..d].copy_from_slice(&obs[..d]);
        out[d..d + a].fill(0.0);
        if let Some(l) = last {
            out[d + l] = 1.0;
        }
        if self.cfg.shared_params {
            let n = self.layout.n_agents;
            out[d + a..d + a + n].fill(0.0);
            out[d + a + i] = 1.0;
        }
    }

    /// Starts an episode: zero hidden states, no last action.
    pub fn begin_episode(&mut self) {
        for h in &mut self.hidden {
            h.fill(0.0);
        }
        self.last_action.fill(None);
    }

    /// One ε-greedy decision per agent from the observations (`[N, stride]` layout); advances
    /// the hidden states. Random actions are uniform; greedy ties go to the lowest index.
    /// Allocates nothing.
    pub fn act(
        &mut self,
        obs: &[f32],
        stride: usize,
        eps: f64,
        rng: &mut Rng,
        actions: &mut [usize],
    ) {
        for i in 0..self.layout.n_agents {
            let k = self.net(i);
            let inp_dim = Self::input_dim_of(&self.cfg, &self.layout, i);
            let mut input = std::mem::take(&mut self.input);
            self.write_input(
                i,
                &obs[i * stride..],
                self.last_action[i],
                &mut input[..inp_dim],
            );
            let a_n = self.layout.n_actions[i];
            self.nets[k].step(
                &self.params,
                &input[..inp_dim],
                &mut self.hidden[i],
                &mut self.q[..a_n],
                &mut self.act_bufs[k],
            );
            self.input = input;
            let a = if eps > 0.0 && rng.f64() < eps {
                rng.index(a_n)
            } else {
                argmax(&self.q[..a_n])
            };
            actions[i] = a;
            self.last_action[i] = Some(a);
        }
    }

    /// One gradient step on `batch` (replay sample with importance weights); `beta_int` is the
    /// intrinsic-reward weight β. Leaves `|δ|` in [`QLearner::abs_td`] for new priorities.
    pub fn train(&mut self, batch: &Batch, beta_int: f32) -> Result<UpdateStats, LearnError> {
        let (t, b, n) = (batch.max_len, batch.size, self.layout.n_agents);
        let rows = t * b;
        let gamma = self.cfg.gamma as f32;
        // Agent inputs, time-major [T+1, B, in_i]: o_{i,t} and the action taken at t−1.
        for i in 0..n {
            let d_in = Self::input_dim_of(&self.cfg, &self.layout, i);
            let d = self.layout.obs_dims[i];
            let mut buf = std::mem::take(&mut self.inputs[i]);
            buf.resize((t + 1) * b * d_in, 0.0);
            for s in 0..=t {
                for k in 0..b {
                    let r = s * b + k;
                    let last = (s > 0).then(|| batch.actions[i][(s - 1) * b + k] as usize);
                    self.write_input(
                        i,
                        &batch.obs[i][r * d..(r + 1) * d],
                        last,
                        &mut buf[r * d_in..(r + 1) * d_in],
                    );
                }
            }
            self.inputs[i] = buf;
        }
        let tp = &mut self.tape;
        tp.reset();
        let mut q_taken: Vec<Var> = Vec::with_capacity(n);
        let mut q_next: Vec<Var> = Vec::with_capacity(n);
        let h = self.cfg.hidden;
        for i in 0..n {
            let k = if self.cfg.shared_params { 0 } else { i };
            let d_in = Self::input_dim_of(&self.cfg, &self.layout, i);
            let a_n = self.layout.n_actions[i];
            let x = tp.input(&self.inputs[i], &[t + 1, b, d_in]);
            let h0 = tp.full(&[b, h], 0.0);
            let q = self.nets[k].forward_seq(tp, &self.params, x, h0); // [T+1, B, A]
            let q_now = tp.rows(q, 0, t);
            let q_now = tp.reshape(q_now, &[rows, a_n]);
            let acts = tp.ids(&batch.actions[i]);
            let qa = tp.gather(q_now, acts);
            q_taken.push(tp.reshape(qa, &[rows, 1]));
            let q_after = tp.rows(q, 1, t + 1);
            let q_after = tp.reshape(q_after, &[rows, a_n]);
            let greedy_online = tp.argmax(q_after);
            tp.set_frozen(true);
            let qt = self.nets[k].forward_seq(tp, &self.target, x, h0);
            let qt = tp.rows(qt, 1, t + 1);
            let qt = tp.reshape(qt, &[rows, a_n]);
            // double Q: online argmax evaluated by the target; plain Q: the target's own max
            let pick = if self.cfg.double_q {
                greedy_online
            } else {
                tp.argmax(qt)
            };
            let qg = tp.gather(qt, pick);
            q_next.push(tp.reshape(qg, &[rows, 1]));
            tp.set_frozen(false);
        }
        // per-row loss weight w_b · mask_{t,b}
        let mut wm = std::mem::take(&mut self.rows);
        loss_weights(&batch.weights, &batch.mask, &mut wm);
        let mut y = std::mem::take(&mut self.y);
        let mut r = std::mem::take(&mut self.r);
        let (loss, deltas): (Var, Vec<Var>) = match self.mixing {
            Mixing::Iql => {
                let wv = tp.input(&wm, &[rows, 1]);
                let mut total: Option<Var> = None;
                let mut ds = Vec::with_capacity(n);
                for i in 0..n {
                    r.clear();
                    r.extend((0..rows).map(|j| batch.r_ext[i][j] + beta_int * batch.r_int[i][j]));
                    td_targets(&r, &batch.terminal, tp.value(q_next[i]), gamma, &mut y);
                    let yv = tp.input(&y, &[rows, 1]);
                    let d = tp.sub(q_taken[i], yv);
                    let d2 = tp.square(d);
                    let wd = tp.mul(d2, wv);
                    let l = tp.sum(wd);
                    total = Some(match total {
                        None => l,
                        Some(s) => tp.add(s, l),
                    });
                    ds.push(d);
                }
                (total.expect("at least one agent"), ds)
            }
            Mixing::Vdn | Mixing::Qmix => {
                let qc = tp.concat(&q_taken); // [rows, N]
                let qn = tp.concat(&q_next);
                let (qtot, qtot_next) = if let Some(mixer) = &self.mixer {
                    let d = self.layout.joint_obs();
                    let state = tp.input(&batch.joint, &[t + 1, b, d]);
                    let s_now = tp.rows(state, 0, t);
                    let s_now = tp.reshape(s_now, &[rows, d]);
                    let s_next = tp.rows(state, 1, t + 1);
                    let s_next = tp.reshape(s_next, &[rows, d]);
                    tp.set_frozen(true);
                    let next = mixer.forward(tp, &self.target, qn, s_next);
                    tp.set_frozen(false);
                    (mixer.forward(tp, &self.params, qc, s_now), next)
                } else {
                    let a = tp.sum_last(qc);
                    let a = tp.reshape(a, &[rows, 1]);
                    let bn = tp.sum_last(qn);
                    (a, tp.reshape(bn, &[rows, 1]))
                };
                team_rewards(batch, beta_int, &mut r);
                td_targets(&r, &batch.terminal, tp.value(qtot_next), gamma, &mut y);
                let yv = tp.input(&y, &[rows, 1]);
                let d = tp.sub(qtot, yv);
                let d2 = tp.square(d);
                let wv = tp.input(&wm, &[rows, 1]);
                let wd = tp.mul(d2, wv);
                (tp.sum(wd), vec![d])
            }
        };
        self.rows = wm;
        self.y = y;
        self.r = r;
        let loss_v = tp.value(loss)[0];
        self.abs_td.clear();
        self.abs_td.resize(rows, 0.0);
        for &d in &deltas {
            for (o, v) in self.abs_td.iter_mut().zip(tp.value(d)) {
                *o += v.abs() / deltas.len() as f32;
            }
        }
        let (mut s, mut c) = (0.0f64, 0.0f64);
        for (a, m) in self.abs_td.iter().zip(&batch.mask) {
            if *m > 0.0 {
                s += *a as f64;
                c += 1.0;
            }
        }
        if !loss_v.is_finite() {
            return Err(LearnError::NonFinite {
                what: "TD loss",
                value: loss_v,
                update: self.updates,
            });
        }
        self.params.zero_grad();
        tp.backward(loss, &mut self.params);
        let gn = clip_grad_norm(&mut self.params.grad, self.cfg.max_grad_norm as f32);
        if !gn.is_finite() {
            return Err(LearnError::NonFinite {
                what: "gradient norm",
                value: gn,
                update: self.updates,
            });
        }
        self.opt.step(&mut self.params.data, &self.params.grad);
        self.updates += 1;
        match self.cfg.target_update {
            TargetUpdate::Soft => soft_update(
                &mut self.target.data,
                &self.params.data,
                self.cfg.tau as f32,
            ),
            TargetUpdate::Hard => {
                if self.updates.is_multiple_of(self.cfg.target_interval) {
                    hard_update(&mut self.target.data, &self.params.data);
                }
            }
        }
        Ok(UpdateStats {
            loss: loss_v,
            grad_norm: gn,
            td_abs_mean: if c > 0.0 { (s / c) as f32 } else { 0.0 },
        })
    }

    /// `Q_tot` for given per-agent values `q: [R, N]` and states `s: [R, Σ obs]` with the
    /// online mixer (VDN: the sum; IQL has no joint value and returns the sum too). For tests
    /// and diagnostics.
    pub fn q_tot(&mut self, q: &[f32], s: &[f32]) -> Vec<f32> {
        let n = self.layout.n_agents;
        let r = q.len() / n;
        let tp = &mut self.tape;
        tp.reset();
        let qv = tp.input(q, &[r, n]);
        match &self.mixer {
            Some(m) => {
                let sv = tp.input(s, &[r, self.layout.joint_obs()]);
                let out = m.forward(tp, &self.params, qv, sv);
                tp.value(out).to_vec()
            }
            None => q.chunks(n).map(|row| row.iter().sum()).collect(),
        }
    }

    /// The training state, for a checkpoint.
    pub fn state(&self) -> QLearnerState {
        QLearnerState {
            params: self.params.data.clone(),
            target: self.target.data.clone(),
            optimizer: serde_json::to_string(&self.opt).expect("optimiser state serialises"),
            updates: self.updates,
        }
    }

    /// Restores a state taken from a learner built with the same config.
    pub fn restore(&mut self, s: QLearnerState) -> Result<(), LearnError> {
        let n = self.params.data.len();
        if s.params.len() != n || s.target.len() != n {
            return Err(LearnError::Checkpoint(format!(
                "{} parameters in the checkpoint, {n} in the model",
                s.params.len()
            )));
        }
        let opt: AnyOptimizer = serde_json::from_str(&s.optimizer)
            .map_err(|e| LearnError::Checkpoint(format!("optimiser state: {e}")))?;
        opt.validate(n)?;
        self.params.data = s.params;
        self.target.data = s.target;
        self.opt = opt;
        self.updates = s.updates;
        Ok(())
    }

    /// GEMM floating-point operations of one update on `batch`-sized inputs (online and
    /// target forward, backward), for GFLOP/s reports.
    pub fn update_flops(&self, t: usize, b: usize) -> f64 {
        let h = self.cfg.hidden;
        let rows_all = ((t + 1) * b) as f64;
        let mut total = 0.0;
        for i in 0..self.layout.n_agents {
            let inp = Self::input_dim_of(&self.cfg, &self.layout, i);
            let a = self.layout.n_actions[i];
            let macs = (inp * h + 6 * h * h + h * a) as f64;
            // forward online + target, backward (weight and input grads ≈ 2× forward)
            total += 2.0 * rows_all * macs * 4.0;
        }
        if let Some(m) = &self.mixer {
            let s = m.state;
            let n = m.agents;
            let e = m.embed;
            total += 2.0 * (t * b) as f64 * (s * (n * e + 2 * e + 64) + 64) as f64 * 4.0;
        }
        total
    }
}

/// Per-row weight of the squared TD error, `w_b · mask_{t,b}` for rows `j = t·B + b`
/// (`weights: [B]` importance weights, `mask: [T, B]` 1 for real steps, 0 for padding).
pub fn loss_weights(weights: &[f32], mask: &[f32], out: &mut Vec<f32>) {
    let b = weights.len();
    out.clear();
    out.extend(mask.iter().enumerate().map(|(j, &m)| weights[j % b] * m));
}

/// `y_j = r_j + γ (1 − terminal_j) q_next_j`: a terminal step's target is its reward alone;
/// every other step (a truncated episode's last one included) bootstraps.
pub fn td_targets(r: &[f32], terminal: &[f32], q_next: &[f32], gamma: f32, out: &mut Vec<f32>) {
    out.clear();
    out.extend(
        r.iter()
            .zip(terminal)
            .zip(q_next)
            .map(|((&r, &d), &q)| r + gamma * (1.0 - d) * q),
    );
}

/// The team reward of every row, `mean_i (r^ext_i + β r^int_i)` (what VDN and QMIX learn).
pub fn team_rewards(batch: &Batch, beta_int: f32, out: &mut Vec<f32>) {
    let n = batch.r_ext.len();
    let rows = batch.mask.len();
    out.clear();
    out.extend((0..rows).map(|j| {
        (0..n)
            .map(|i| batch.r_ext[i][j] + beta_int * batch.r_int[i][j])
            .sum::<f32>()
            / n as f32
    }));
}

/// Index of the largest value (the first on ties).
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (j, &v) in q.iter().enumerate() {
        if v > q[best] {
            best = j;
        }
    }
    best
}
