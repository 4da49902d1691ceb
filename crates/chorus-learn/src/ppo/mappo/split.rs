//! The two-tape minibatch: with separate networks, half of the agents are recorded on a second
//! tape on the other core, their meeting points (heard messages, broadcasts, the language
//! losses' sampled rows) exchanged as inputs with gradients, so that the floats equal the
//! one-tape path's.

use chorus_nn::{Params, Tape, Var};
use chorus_rng::Rng;

use super::losses::{language_losses, mean_of, scaled_sum, total_of, weighted_total};
use super::nets::Nets;
use super::update::{
    agent_terms, encode_agent, gather_msgs, sample_items, AgentScratch, AgentTerms, Batch, Encoded,
};
use super::{Comm, Mappo, MappoStats, Rollout};
use crate::comm::language::broadcast_batch;
use crate::error::LearnError;
use crate::ppo::value_norm::ValueNorm;

/// The second core's tape, scratch and gradient store ([`Mappo::minibatch_by_agents`]).
pub(super) struct Side {
    pub(super) tape: Tape,
    pub(super) sc: AgentScratch,
    /// A store laid out like the learner's; only its gradients are used.
    pub(super) grads: Params,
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

impl Mappo {
    /// Whether [`Mappo::minibatch_by_agents`] can record each half of the agents on its own
    /// tape: separate networks, and agents that meet only in values a few copies carry between
    /// the tapes — Emergent-Continuous' heard contexts, the language encoder's encoding of the
    /// token broadcasts (Language, Oracle, Oracle+No-Language), and the few encodings the
    /// language losses sample from the rollout (Language, Oracle, No-Comm+Language).
    /// Not Emergent-Discrete (its speakers' straight-through decoders share the language
    /// model's parameters, so two tapes would sum their gradients in another float order) nor
    /// language losses on the dataset's examples (they re-encode every agent's examples on one
    /// tape).
    pub(super) fn agents_split(comm: Comm, share: bool, from_dataset: bool) -> bool {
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
    pub(super) fn minibatch_by_agents(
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
                    tp, p, nt, cn, cfg, comm, &mb, cont, i, msg, None, e, vn, sc,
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
}
