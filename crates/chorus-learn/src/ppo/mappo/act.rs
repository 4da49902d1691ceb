//! One acting step: every agent's messages, actions and values for a batch of environments.

use chorus_nn::Act;
use chorus_rng::Rng;

use crate::comm::language::broadcast_batch;

use super::{ActOut, Comm, Heard, Hidden, Mappo, MappoLayout};

impl Mappo {
    /// Agent `i`'s actor input rows for `rows` joint observations `[rows, N, stride]`.
    pub(super) fn actor_input(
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
    pub(super) fn critic_input(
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
                    // each speaker's sentence: Gumbel samples while training, greedy when not;
                    // with `message_pg` its log-probability is kept for the rollout
                    let gen = &mut self.gen;
                    gen.resize(e * l, 0);
                    let pg = self.cfg.message_pg && !greedy;
                    self.msg_logp.clear();
                    self.msg_logp.resize(if pg { e * n } else { 0 }, 0.0);
                    self.gen_logp.resize(e, 0.0);
                    for (i, &cv) in ctx.iter().enumerate() {
                        self.ctx.clear();
                        self.ctx.extend_from_slice(t.value(cv));
                        if greedy {
                            lm.generate_words(p, &mut self.gen_tape, &self.ctx, l, gen);
                        } else {
                            let lp = pg.then_some(&mut self.gen_logp[..]);
                            lm.sample_words(p, &mut self.gen_tape, &self.ctx, l, rng, lp, gen);
                        }
                        for r in 0..e {
                            let k = (r * n + i) * l;
                            self.msgs[k..k + l].copy_from_slice(&gen[r * l..(r + 1) * l]);
                            if pg {
                                self.msg_logp[r * n + i] = self.gen_logp[r];
                            }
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

pub(super) fn sample(probs: &[f64], rng: &mut Rng) -> usize {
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
