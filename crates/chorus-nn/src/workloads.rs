//! The four benchmark workloads of issue 3, exactly as its table states them, for the criterion
//! benches (`benches/nn.rs`) and `chorus bench nn [qmix|ppo|act4|act1000]`.
//!
//! - `qmix`: one QMIX update. Two agents, each `Linear(45→64)+ReLU → GRUCell(64) →
//!   Linear(64→5)` (state 90 = 2 × 45), 64 sequences of T = 100 steps (T + 1 observations),
//!   online and target networks over the whole sequence, double-Q targets, hypernetwork mixer
//!   (state 90, embed 32, abs weights, ELU), summed squared TD error, backward,
//!   `clip_grad_norm(10)`, Adam, then the soft target update (τ = 0.005).
//! - `ppo`: one PPO update on a minibatch of 25 000: policy `27→64→64→5` and value
//!   `108→64→64→1` (tanh), clipped surrogate (ε 0.2) + clipped Huber value loss (δ 10, the
//!   MAPPO code's) − 0.01 · entropy, backward, `clip_grad_norm(10)`, Adam.
//! - `act4`, `act1000`: one acting step of the (a) agent for a batch of 4 or 1000 (no tape).
//!
//! Inputs are fixed pseudo-random data from a fixed seed; only the arithmetic is timed.

use std::time::Instant;

use chorus_rng::Rng;

use crate::infer::{ActBuffers, GruAgent};
use crate::layers::{Mlp, QMixer, WeightInit};
use crate::math::Act;
use crate::optim::{clip_grad_norm, soft_update, Adam, AdamConfig, Optimizer};
use crate::params::Params;
use crate::tape::Tape;
use crate::NnError;

fn randn(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.normal_f32(0.0, 1.0)).collect()
}

/// Workload (a): one QMIX training step.
pub struct QmixUpdate {
    /// Online parameters (both agents and the mixer).
    pub params: Params,
    /// Target copies.
    pub target: Params,
    agents: Vec<GruAgent>,
    mixer: QMixer,
    adam: Adam,
    tape: Tape,
    obs: Vec<Vec<f32>>,
    actions: Vec<Vec<u32>>,
    rewards: Vec<f32>,
    state: Vec<f32>,
    t: usize,
    b: usize,
}

impl QmixUpdate {
    /// Agents, episode length, batch, per-agent observation size, actions, hidden size.
    pub const SIZES: (usize, usize, usize, usize, usize, usize) = (2, 100, 64, 45, 5, 64);

    /// Builds networks and a fixed batch.
    pub fn new(seed: u64) -> Result<QmixUpdate, NnError> {
        let (n, t, b, o, a, h) = Self::SIZES;
        let mut rng = Rng::new(seed);
        let mut params = Params::new();
        let agents: Vec<GruAgent> = (0..n)
            .map(|i| {
                GruAgent::new(
                    &mut params,
                    &format!("agent{i}"),
                    o,
                    h,
                    a,
                    Act::Relu,
                    &mut rng,
                )
            })
            .collect();
        let mixer = QMixer::new(&mut params, "mixer", n, n * o, 32, &mut rng);
        let target = params.clone();
        let adam = Adam::new(
            params.len(),
            AdamConfig {
                lr: 7e-4,
                ..AdamConfig::default()
            },
        )?;
        let obs: Vec<Vec<f32>> = (0..n).map(|_| randn(&mut rng, (t + 1) * b * o)).collect();
        // state = concatenation of the agents' observations, [T+1, B, N·O]
        let mut state = vec![0.0; (t + 1) * b * n * o];
        for r in 0..(t + 1) * b {
            for (i, ob) in obs.iter().enumerate() {
                state[r * n * o + i * o..r * n * o + (i + 1) * o]
                    .copy_from_slice(&ob[r * o..(r + 1) * o]);
            }
        }
        let actions = (0..n)
            .map(|_| (0..t * b).map(|_| rng.index(a) as u32).collect())
            .collect();
        let rewards = randn(&mut rng, t * b);
        Ok(QmixUpdate {
            params,
            target,
            agents,
            mixer,
            adam,
            tape: Tape::new(),
            obs,
            actions,
            rewards,
            state,
            t,
            b,
        })
    }

    /// One update; returns the loss.
    pub fn step(&mut self) -> f32 {
        let (n, _, _, o, _, h) = Self::SIZES;
        let (t, b) = (self.t, self.b);
        let tp = &mut self.tape;
        tp.reset();
        let mut q_taken = Vec::with_capacity(n);
        let mut q_next = Vec::with_capacity(n);
        for i in 0..n {
            let obs = tp.input(&self.obs[i], &[t + 1, b, o]);
            let h0 = tp.full(&[b, h], 0.0);
            let q = self.agents[i].forward_seq(tp, &self.params, obs, h0); // [T+1, B, A]
            let a_dim = tp.shape(q).last();
            let q_now = tp.rows(q, 0, t);
            let q_now = tp.reshape(q_now, &[t * b, a_dim]);
            let acts = tp.ids(&self.actions[i]);
            let qa = tp.gather(q_now, acts);
            q_taken.push(tp.reshape(qa, &[t * b, 1]));
            // double Q: greedy next actions from the online net, values from the target net
            let q_after = tp.rows(q, 1, t + 1);
            let q_after = tp.reshape(q_after, &[t * b, a_dim]);
            let greedy = tp.argmax(q_after);
            tp.set_frozen(true);
            let qt = self.agents[i].forward_seq(tp, &self.target, obs, h0);
            let qt = tp.rows(qt, 1, t + 1);
            let qt = tp.reshape(qt, &[t * b, a_dim]);
            let qg = tp.gather(qt, greedy);
            q_next.push(tp.reshape(qg, &[t * b, 1]));
            tp.set_frozen(false);
        }
        let state = tp.input(&self.state, &[t + 1, b, n * o]);
        let s_now = tp.rows(state, 0, t);
        let s_now = tp.reshape(s_now, &[t * b, n * o]);
        let s_next = tp.rows(state, 1, t + 1);
        let s_next = tp.reshape(s_next, &[t * b, n * o]);
        tp.set_frozen(true);
        let qn = tp.concat(&q_next);
        let qtot_next = self.mixer.forward(tp, &self.target, qn, s_next);
        tp.set_frozen(false);
        let qc = tp.concat(&q_taken);
        let qtot = self.mixer.forward(tp, &self.params, qc, s_now);
        let r = tp.input(&self.rewards, &[t * b, 1]);
        let y = tp.affine(qtot_next, 0.99, 0.0);
        let y = tp.add(y, r);
        let d = tp.sub(qtot, y);
        let d2 = tp.square(d);
        let loss = tp.sum(d2);
        self.params.zero_grad();
        tp.backward(loss, &mut self.params);
        clip_grad_norm(&mut self.params.grad, 10.0);
        self.adam.step(&mut self.params.data, &self.params.grad);
        soft_update(&mut self.target.data, &self.params.data, 0.005);
        tp.value(loss)[0]
    }

    /// Floating-point operations of one update's GEMMs (forward online + target, backward),
    /// for GFLOP/s reporting.
    pub fn gemm_flops() -> f64 {
        let (n, t, b, o, a, h) = Self::SIZES;
        let rows_all = ((t + 1) * b) as f64;
        let per_row = (o * h + h * 3 * h + h * 3 * h + h * a) as f64; // MACs per agent-step
        let fwd = 2.0 * rows_all * per_row * n as f64;
        // backward: weight grads for all four products, input grads for all but fc1
        let bwd = 2.0 * rows_all * n as f64 * (per_row + (per_row - (o * h) as f64));
        let s = n * o;
        let mix_rows = (t * b) as f64;
        let mix = 2.0 * mix_rows * (s * (n * 32 + 32 + 32 + 64) + 64) as f64;
        2.0 * fwd + bwd + 3.0 * mix
    }
}

/// Workload (b): one PPO update on one minibatch.
pub struct PpoUpdate {
    /// Policy and value parameters.
    pub params: Params,
    policy: Mlp,
    value: Mlp,
    adam: Adam,
    tape: Tape,
    obs: Vec<f32>,
    joint: Vec<f32>,
    actions: Vec<u32>,
    old_logp: Vec<f32>,
    adv: Vec<f32>,
    returns: Vec<f32>,
    old_v: Vec<f32>,
    n: usize,
}

impl PpoUpdate {
    /// Minibatch size.
    pub const BATCH: usize = 25_000;

    /// Builds networks and a fixed minibatch.
    pub fn new(seed: u64) -> Result<PpoUpdate, NnError> {
        let n = Self::BATCH;
        let mut rng = Rng::new(seed);
        let mut params = Params::new();
        let g = 2f32.sqrt();
        let policy = Mlp::new(
            &mut params,
            "actor",
            &[27, 64, 64, 5],
            Act::Tanh,
            Act::None,
            WeightInit::Orthogonal(g),
            &mut rng,
        );
        let value = Mlp::new(
            &mut params,
            "critic",
            &[108, 64, 64, 1],
            Act::Tanh,
            Act::None,
            WeightInit::Orthogonal(g),
            &mut rng,
        );
        let adam = Adam::new(
            params.len(),
            AdamConfig {
                lr: 5e-4,
                eps: 1e-5,
                ..AdamConfig::default()
            },
        )?;
        Ok(PpoUpdate {
            obs: randn(&mut rng, n * 27),
            joint: randn(&mut rng, n * 108),
            actions: (0..n).map(|_| rng.index(5) as u32).collect(),
            old_logp: (0..n).map(|_| -(1.0 + 0.5 * rng.f32())).collect(),
            adv: randn(&mut rng, n),
            returns: randn(&mut rng, n),
            old_v: randn(&mut rng, n),
            params,
            policy,
            value,
            adam,
            tape: Tape::new(),
            n,
        })
    }

    /// One update; returns the loss.
    pub fn step(&mut self) -> f32 {
        let n = self.n;
        let tp = &mut self.tape;
        tp.reset();
        let obs = tp.input(&self.obs, &[n, 27]);
        let joint = tp.input(&self.joint, &[n, 108]);
        let logits = self.policy.forward(tp, &self.params, obs);
        let lp = tp.log_softmax(logits);
        let acts = tp.ids(&self.actions);
        let logp = tp.gather(lp, acts);
        let old = tp.input(&self.old_logp, &[n]);
        let diff = tp.sub(logp, old);
        let ratio = tp.exp(diff);
        let adv = tp.input(&self.adv, &[n]);
        let s1 = tp.mul(ratio, adv);
        let rc = tp.clamp(ratio, 0.8, 1.2);
        let s2 = tp.mul(rc, adv);
        let surr = tp.minimum(s1, s2);
        let actor = tp.mean(surr);
        let ent = tp.entropy(logits);
        let ent = tp.mean(ent);
        let v = self.value.forward(tp, &self.params, joint);
        let v = tp.reshape(v, &[n]);
        let old_v = tp.input(&self.old_v, &[n]);
        let ret = tp.input(&self.returns, &[n]);
        let dv = tp.sub(v, old_v);
        let dv = tp.clamp(dv, -0.2, 0.2);
        let vc = tp.add(old_v, dv);
        let l1 = tp.huber(v, ret, 10.0);
        let l2 = tp.huber(vc, ret, 10.0);
        let vl = tp.maximum(l1, l2);
        let vl = tp.mean(vl);
        // loss = −actor + value − 0.01 · entropy
        let a = tp.scale(actor, -1.0);
        let e = tp.scale(ent, -0.01);
        let l = tp.add(a, vl);
        let loss = tp.add(l, e);
        self.params.zero_grad();
        tp.backward(loss, &mut self.params);
        clip_grad_norm(&mut self.params.grad, 10.0);
        self.adam.step(&mut self.params.data, &self.params.grad);
        tp.value(loss)[0]
    }

    /// GEMM floating-point operations of one update.
    pub fn gemm_flops() -> f64 {
        let n = Self::BATCH as f64;
        let pol = (27 * 64 + 64 * 64 + 64 * 5) as f64;
        let val = (108 * 64 + 64 * 64 + 64) as f64;
        let fwd = 2.0 * n * (pol + val);
        let bwd = 2.0 * n * (pol + val) + 2.0 * n * (pol - 27.0 * 64.0 + val - 108.0 * 64.0);
        fwd + bwd
    }
}

/// Workload (c): one acting step of the QMIX agent.
pub struct ActStep {
    params: Params,
    agent: GruAgent,
    buf: ActBuffers,
    obs: Vec<f32>,
    h: Vec<f32>,
    q: Vec<f32>,
}

impl ActStep {
    /// An agent and buffers for `batch` parallel environments.
    pub fn new(batch: usize, seed: u64) -> ActStep {
        let (_, _, _, o, a, h) = QmixUpdate::SIZES;
        let mut rng = Rng::new(seed);
        let mut params = Params::new();
        let agent = GruAgent::new(&mut params, "agent", o, h, a, Act::Relu, &mut rng);
        ActStep {
            buf: ActBuffers::new(&agent, batch),
            obs: randn(&mut rng, batch * o),
            h: vec![0.0; batch * h],
            q: vec![0.0; batch * a],
            params,
            agent,
        }
    }

    /// One step; returns a checksum of the Q-values (keeps the work observable).
    pub fn step(&mut self) -> f32 {
        self.agent.step(
            &self.params,
            &self.obs,
            &mut self.h,
            &mut self.q,
            &mut self.buf,
        );
        self.q[0]
    }
}

/// Median wall time in milliseconds of `reps` (≥ 7 enforced) timed runs of workload `name`
/// (`qmix`, `ppo`, `act4`, `act1000`) after warm-up runs.
pub fn run_median_ms(name: &str, reps: usize) -> Result<f64, NnError> {
    let reps = reps.max(7);
    let mut f: Box<dyn FnMut() -> f32> = match name {
        "qmix" => {
            let mut w = QmixUpdate::new(1)?;
            Box::new(move || w.step())
        }
        "ppo" => {
            let mut w = PpoUpdate::new(2)?;
            Box::new(move || w.step())
        }
        "act4" | "act1000" => {
            let mut w = ActStep::new(if name == "act4" { 4 } else { 1000 }, 3);
            Box::new(move || w.step())
        }
        other => {
            return Err(NnError::Param {
                name: other.to_string(),
                reason: "unknown workload (expected qmix, ppo, act4 or act1000)".to_string(),
            })
        }
    };
    // Acting steps are microseconds: time batches of calls so the clock resolution is moot.
    let inner = if name.starts_with("act") { 200 } else { 1 };
    for _ in 0..3 * inner {
        std::hint::black_box(f());
    }
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = Instant::now();
        for _ in 0..inner {
            std::hint::black_box(f());
        }
        times.push(t0.elapsed().as_secs_f64() * 1e3 / inner as f64);
    }
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(times[times.len() / 2])
}
