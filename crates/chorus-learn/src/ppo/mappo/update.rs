//! One update (thesis §3.4.3): GAE over the rollout, then `epochs` × `minibatches` passes of
//! whole environment sequences, each agent's PPO terms (eq. 2.51–2.52) summed into the total loss
//! of eq. 5.6 with the language losses.

use chorus_nn::layers::{LnGru, LnMlp};
use chorus_nn::optim::{clip_grad_norm, clip_grad_norm_multi, Optimizer};
use chorus_nn::{Act, Params, Tape, Var};
use chorus_rng::Rng;

use super::losses::{clipped_surrogate, language_losses, mean_of, value_loss, weighted_total};
use super::nets::{CommNets, Nets};
use super::{Comm, Mappo, MappoConfig, MappoLayout, MappoStats, Rollout};
use crate::comm::language::broadcast_batch;
use crate::error::{invalid, LearnError};
use crate::ppo::gae::{gae, GaeInput};
use crate::ppo::value_norm::ValueNorm;

/// What every agent's part of a minibatch reads: the rollout, the minibatch's environments and
/// their joint observations `[T·b, N, stride]`.
pub(super) struct Batch<'a> {
    pub(super) roll: &'a Rollout,
    pub(super) envs: &'a [usize],
    pub(super) obs: &'a [f32],
    pub(super) n: usize,
    pub(super) h: usize,
}

/// Buffers an agent's part of a minibatch fills (one set per core).
#[derive(Debug, Default)]
pub(super) struct AgentScratch {
    pub(super) x_obs: Vec<f32>,
    pub(super) joint: Vec<f32>,
    pub(super) msg: Vec<f32>,
    pub(super) h: Vec<f32>,
    pub(super) hc: Vec<f32>,
    pub(super) hm: Vec<f32>,
    pub(super) act: Vec<u32>,
    pub(super) f: [Vec<f32>; 4],
    /// The sentences' old log-probabilities and advantages (`mappo.message_pg`).
    pub(super) m: [Vec<f32>; 2],
    /// An Emergent-Continuous context's columns of the heard message's gradient, or the
    /// gradient rows of an agent's sampled joint-observation encodings.
    pub(super) ctx_grad: Vec<f32>,
    /// The steps of those rows.
    pub(super) rows: Vec<u32>,
    /// The gradient rows of its sampled contexts, at the same steps.
    pub(super) cx_grad: Vec<f32>,
}

/// An agent's encodings of the minibatch's sequences `[T·b, ·]`.
#[derive(Clone, Copy)]
pub(super) struct Encoded {
    pub(super) obs: Var,
    pub(super) joint: Var,
    /// The context `c_comm` (speakers).
    pub(super) ctx: Option<Var>,
}

/// An agent's terms of the minibatch loss and their statistics.
pub(super) struct AgentTerms {
    /// `L_actor − c_H·H` and its value.
    pub(super) actor: Var,
    pub(super) actor_val: f32,
    /// `L_value` and its value.
    pub(super) value: Var,
    pub(super) value_val: f32,
    pub(super) actor_loss: f64,
    pub(super) value_loss: f64,
    pub(super) entropy: f64,
    pub(super) clip_frac: f64,
}

impl AgentTerms {
    pub(super) fn add_to(&self, st: &mut MappoStats) {
        st.clip_frac += self.clip_frac;
        st.actor_loss += self.actor_loss;
        st.value_loss += self.value_loss;
        st.entropy += self.entropy;
    }
}

/// The messages `src: [T, E, N, ml]` of the minibatch's environments `envs`, `[T·b, N, ml]`
/// in the minibatch's row order.
pub(super) fn gather_msgs(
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
pub(super) fn encode_agent(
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
/// `msg`, when it has a communication encoder) and its PPO terms (eq. 2.51–2.52); normalises its
/// returns with `vn` first when `value_norm`. `spoken`: its sent sentences' log-probabilities
/// and entropies (`mappo.message_pg`).
#[allow(clippy::too_many_arguments)]
pub(super) fn agent_terms(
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
    spoken: Option<(Var, Var)>,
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
    let (mut surr, ratio) = clipped_surrogate(tp, logp, old_logp, adv, clip);
    let mut ent = tp.entropy(logits);
    if let Some((sent_logp, sent_entropy)) = spoken {
        // `mappo.message_pg`: the sentence is a second action of the speaker, with its own
        // clipped surrogate on its own advantages (see `message_advantages`) and its words'
        // entropy in the bonus
        let [old_mlp, madv] = &mut sc.m;
        gather(&roll.msg_logp, old_mlp);
        gather(&roll.msg_adv, madv);
        let (ms, _) = clipped_surrogate(tp, sent_logp, old_mlp, madv, clip);
        surr = tp.add(surr, ms);
        ent = tp.add(ent, sent_entropy);
    }
    let actor = tp.scale(surr, -1.0);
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

impl Mappo {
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
            let (m, s) = mean_and_scale(roll.adv.iter().copied());
            for a in &mut roll.adv {
                *a = ((*a as f64 - m) / s) as f32;
            }
        }
        if self.cfg.message_pg {
            message_advantages(&roll.ret, n, &mut roll.msg_adv);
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
        if self.cfg.message_pg && roll.msg_logp.len() != roll.logp.len() {
            return Err(invalid(
                "mappo.message_pg",
                "the rollout holds no sentence log-probabilities (collect it with this setting on)",
            ));
        }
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
        // the received message sequence [T·b, ·]; under `message_pg`, what each speaker said
        let mut spoken = Vec::new();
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
                    let pg = self.cfg.message_pg;
                    let sp = lm.straight_through(tp, p, cv, &own, ml, rng, pg);
                    toks.push(sp.tokens);
                    if let (Some(lp), Some(en)) = (sp.logp, sp.entropy) {
                        spoken.push((lp, en));
                    }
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
                spoken.get(i).copied(),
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
    pub(super) fn finish(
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
}

/// The advantages of the sampled sentences under `mappo.message_pg`: each agent's λ-returns
/// `ret: [T, E, N]` less their mean over the rollout, over their standard deviation.
///
/// Not the actions' GAE advantages: the critics read the messages heard at the same step,
/// the speaker's own among them, so `V(s_t, m_t)` already holds what the sentence `m_t` is
/// worth and `R_t − V(s_t, m_t)` gives the choice of sentence no credit on average. A
/// baseline that does not depend on the sentence keeps its policy gradient unbiased; the
/// rollout mean is the simplest one (REINFORCE with a constant baseline).
pub(super) fn message_advantages(ret: &[f32], n: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(ret.len(), 0.0);
    let rows = ret.len() / n;
    for i in 0..n {
        let (m, s) = mean_and_scale(ret.iter().skip(i).step_by(n).copied());
        for r in 0..rows {
            out[r * n + i] = ((ret[r * n + i] as f64 - m) / s) as f32;
        }
    }
}

/// The mean of `xs` and their standard deviation + 1e-5, the scale of the advantage
/// normalisations (in f64).
fn mean_and_scale(xs: impl Iterator<Item = f32> + Clone) -> (f64, f64) {
    let len = xs.clone().count() as f64;
    let m = xs.clone().map(|x| x as f64).sum::<f64>() / len;
    let var = xs.map(|x| (x as f64 - m).powi(2)).sum::<f64>() / len;
    (m, var.sqrt() + 1e-5)
}

/// Sets `items` to a uniform sample of `k` of `0..total` drawn without replacement, in draw
/// order (the language losses' items).
pub(super) fn sample_items(items: &mut Vec<u32>, total: usize, k: usize, rng: &mut Rng) {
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

#[cfg(test)]
mod tests {
    use super::message_advantages;

    /// Per agent column: returns 1, 3 (agent 0) and 10, 10 (agent 1) of two rows give
    /// (x − mean)/(std + 1e-5): −1, 1 for agent 0 (mean 2, std 1) and 0, 0 for agent 1.
    #[test]
    fn message_advantages_are_per_agent_standardised_returns() {
        let mut out = Vec::new();
        message_advantages(&[1.0, 10.0, 3.0, 10.0], 2, &mut out);
        let want = [-1.0 / (1.0 + 1e-5), 0.0, 1.0 / (1.0 + 1e-5), 0.0];
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{out:?}");
        }
    }
}
