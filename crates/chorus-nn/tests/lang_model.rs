//! A small version of the language-augmented agent of thesis Fig. B.2, written as plain
//! forward code on the tape (no hand-written backward anywhere), then gradient-checked end to
//! end.
//!
//! Two agents, each with its own observation encoder (Linear+ReLU → GRU over T steps),
//! communication policy (Linear → tanh context), social-context encoder and action/value
//! heads; one language decoder (GRU from the context, tokens fed back through a
//! Gumbel-softmax and the shared embedding) and one language encoder (embedding → GRU →
//! Linear → LayerNorm) shared by both, plus the CLIP observation encoder. Three losses:
//! - RL: policy gradient + value MSE − entropy, where each agent's policy reads the *other*
//!   agent's generated message through the language encoder: RL gradients flow through the
//!   received message, the Gumbel-softmax and the speaker's decoder into its encoders;
//! - CLIP between the joint-observation encoding and the encoded oracle message
//!   (padded, variable length; each sequence's last valid GRU state is picked);
//! - captioning: teacher-forced decoder NLL on the oracle message, ignoring padding (id 0).

use chorus_nn::gradcheck::{check, GradCheck};
use chorus_nn::layers::{Embedding, Gru, LayerNorm, Linear, Mlp, WeightInit};
use chorus_nn::{Act, Params, Tape, Var};
use chorus_rng::Rng;

const T: usize = 3; // env steps
const B: usize = 2; // parallel envs
const N: usize = T * B; // rows per agent
const OBS: usize = 5;
const H: usize = 6;
const C: usize = 4;
const V: usize = 5; // vocabulary: 0 = pad/<SOS>, 1 = <EOS>, 2.. words
const E: usize = 3;
const L: usize = 3; // message length
const A: usize = 3; // actions

struct Agent {
    obs_in: Linear,
    obs_gru: Gru,
    comm: Linear,
    social: Linear,
    policy: Mlp,
    value: Linear,
}

struct Model {
    agents: Vec<Agent>,
    emb: Embedding,
    dec: Gru,
    dec_out: Linear,
    dec_tau: Linear,
    enc: Gru,
    enc_out: Linear,
    enc_ln: LayerNorm,
    clip_obs: Linear,
}

fn build(p: &mut Params, rng: &mut Rng) -> Model {
    let o = WeightInit::Orthogonal(1.0);
    let agents = (0..2)
        .map(|i| Agent {
            obs_in: Linear::new(
                p,
                &format!("a{i}.obs_in"),
                OBS,
                H,
                true,
                WeightInit::Torch,
                rng,
            ),
            obs_gru: Gru::new(p, &format!("a{i}.obs_gru"), H, H, WeightInit::Torch, rng),
            comm: Linear::new(p, &format!("a{i}.comm"), H, C, true, WeightInit::Torch, rng),
            social: Linear::new(
                p,
                &format!("a{i}.social"),
                C,
                H,
                true,
                WeightInit::Torch,
                rng,
            ),
            policy: Mlp::new(
                p,
                &format!("a{i}.policy"),
                &[2 * H, H, A],
                Act::Tanh,
                Act::None,
                WeightInit::Torch,
                rng,
            ),
            value: Linear::new(p, &format!("a{i}.value"), 2 * H, 1, true, o, rng),
        })
        .collect();
    Model {
        agents,
        emb: Embedding::new(p, "lang.embed", V, E, rng),
        dec: Gru::new(p, "lang.dec", E, C, WeightInit::Torch, rng),
        dec_out: Linear::new(p, "lang.dec_out", C, V, true, WeightInit::Torch, rng),
        dec_tau: Linear::new(p, "lang.dec_tau", C, 1, true, WeightInit::Torch, rng),
        enc: Gru::new(p, "lang.enc", E, C, WeightInit::Torch, rng),
        enc_out: Linear::new(p, "lang.enc_out", C, C, true, WeightInit::Torch, rng),
        enc_ln: LayerNorm::new(p, "lang.enc_ln", C),
        clip_obs: Linear::new(p, "lang.clip_obs", H, C, true, WeightInit::Torch, rng),
    }
}

struct Data {
    obs: Vec<Vec<f32>>, // per agent [T, B, OBS]
    actions: Vec<Vec<u32>>,
    adv: Vec<f32>,
    ret: Vec<f32>,
    /// oracle messages, time-major [L, N] token ids, 0-padded
    oracle: Vec<u32>,
    /// index of each message's last valid token
    last: Vec<u32>,
}

fn data(rng: &mut Rng) -> Data {
    let lens = [3usize, 1, 2, 3, 2, 1];
    let mut oracle = vec![0u32; L * N];
    for (n, &len) in lens.iter().enumerate() {
        for l in 0..len {
            oracle[l * N + n] = if l + 1 == len {
                1
            } else {
                2 + rng.index(V - 2) as u32
            };
        }
    }
    Data {
        obs: (0..2)
            .map(|_| (0..N * OBS).map(|_| rng.normal_f32(0.0, 1.0)).collect())
            .collect(),
        actions: (0..2)
            .map(|_| (0..N).map(|_| rng.index(A) as u32).collect())
            .collect(),
        adv: (0..N).map(|_| rng.normal_f32(0.0, 1.0)).collect(),
        ret: (0..N).map(|_| rng.normal_f32(0.0, 1.0)).collect(),
        last: lens
            .iter()
            .enumerate()
            .map(|(n, &len)| ((len - 1) * N + n) as u32)
            .collect(),
        oracle,
    }
}

/// Generates one agent's message from its context: `L` Gumbel-softmax tokens `[N, V]`.
fn speak(t: &mut Tape, p: &Params, m: &Model, ctx: Var, hard: bool, rng: &mut Rng) -> Vec<Var> {
    let sos = t.ids(&[0; N]);
    let mut x = m.emb.forward(t, p, sos);
    let mut h = ctx;
    let mut tokens = Vec::with_capacity(L);
    for _ in 0..L {
        h = m.dec.cell(t, p, x, h);
        let logits = m.dec_out.forward(t, p, h, Act::None);
        // learned temperature τ = 1 / (softplus(Linear(h)) + 0.5)
        let tl = m.dec_tau.forward(t, p, h, Act::None);
        let sp = t.softplus(tl);
        let den = t.affine(sp, 1.0, 0.5);
        let lden = t.log(den);
        let ninv = t.scale(lden, -1.0);
        let tau = t.exp(ninv);
        let tok = t.gumbel_softmax(logits, Some(tau), 0.0, hard, rng);
        x = m.emb.forward_onehot(t, p, tok);
        tokens.push(tok);
    }
    tokens
}

/// Encodes a generated message (one-hot/soft token rows) with the shared language encoder.
fn listen(t: &mut Tape, p: &Params, m: &Model, tokens: &[Var]) -> Var {
    let mut h = t.full(&[N, C], 0.0);
    for &tok in tokens {
        let x = m.emb.forward_onehot(t, p, tok);
        h = m.enc.cell(t, p, x, h);
    }
    let y = m.enc_out.forward(t, p, h, Act::None);
    m.enc_ln.forward(t, p, y)
}

fn total_loss(t: &mut Tape, p: &Params, m: &Model, d: &Data, hard: bool) -> Var {
    let mut noise = Rng::new(77); // the same Gumbel noise on every evaluation
    let mut enc = Vec::new();
    let mut msgs = Vec::new();
    let mut ctxs = Vec::new();
    for (i, ag) in m.agents.iter().enumerate() {
        let o = t.input(&d.obs[i], &[T, B, OBS]);
        // tanh rather than the thesis' ReLU: no kinks for the finite differences to straddle
        let x = ag.obs_in.forward(t, p, o, Act::Tanh);
        let h0 = t.full(&[B, H], 0.0);
        let e = ag.obs_gru.forward(t, p, x, h0, None);
        let e = t.reshape(e, &[N, H]);
        let ctx = ag.comm.forward(t, p, e, Act::Tanh);
        msgs.push(speak(t, p, m, ctx, hard, &mut noise));
        enc.push(e);
        ctxs.push(ctx);
    }
    // RL loss: each agent acts on its observation and the other agent's message.
    let adv = t.input(&d.adv, &[N]);
    let ret = t.input(&d.ret, &[N, 1]);
    let mut rl = t.full(&[1], 0.0);
    for (i, ag) in m.agents.iter().enumerate() {
        let heard = listen(t, p, m, &msgs[1 - i]);
        let soc = ag.social.forward(t, p, heard, Act::Tanh);
        let inp = t.concat(&[soc, enc[i]]);
        let logits = ag.policy.forward(t, p, inp);
        let lp = t.log_softmax(logits);
        let acts = t.ids(&d.actions[i]);
        let la = t.gather(lp, acts);
        let pg = t.mul(la, adv);
        let pg = t.mean(pg);
        let v = ag.value.forward(t, p, inp, Act::None);
        let vl = t.mse(v, ret);
        let ent = t.entropy(logits);
        let ent = t.mean(ent);
        let a = t.scale(pg, -1.0);
        let b = t.scale(ent, -0.01);
        let s = t.add(a, vl);
        let s = t.add(s, b);
        rl = t.add(rl, s);
    }
    // CLIP: joint-observation side vs the encoded oracle message (padded, variable length).
    let joint = t.add(enc[0], enc[1]);
    let obs_side = m.clip_obs.forward(t, p, joint, Act::None);
    let ids = t.ids(&d.oracle);
    let emb = m.emb.forward(t, p, ids);
    let emb = t.reshape(emb, &[L, N, E]);
    let h0 = t.full(&[N, C], 0.0);
    let hs = m.enc.forward(t, p, emb, h0, None);
    let hs = t.reshape(hs, &[L * N, C]);
    let last = t.ids(&d.last);
    let hl = t.gather_rows(hs, last);
    let lang = m.enc_out.forward(t, p, hl, Act::None);
    let lang = m.enc_ln.forward(t, p, lang);
    let clip = t.clip_loss(obs_side, lang, 1.0);
    // Captioning: teacher forcing from <SOS> (id 0), targets = oracle tokens, padding ignored.
    let mut inputs = vec![0u32; L * N];
    inputs[N..].copy_from_slice(&d.oracle[..(L - 1) * N]);
    let in_ids = t.ids(&inputs);
    let x = m.emb.forward(t, p, in_ids);
    let x = t.reshape(x, &[L, N, E]);
    let mut cap = t.full(&[1], 0.0);
    for ctx in &ctxs {
        let hs = m.dec.forward(t, p, x, *ctx, None);
        let logits = m.dec_out.forward(t, p, hs, Act::None);
        let logits = t.reshape(logits, &[L * N, V]);
        let tg = t.ids(&d.oracle);
        let ce = t.cross_entropy(logits, tg, Some(0));
        cap = t.add(cap, ce);
    }
    let s = t.add(rl, clip);
    t.add(s, cap)
}

#[test]
fn language_model_gradients_check_end_to_end() {
    let mut rng = Rng::new(2024);
    let mut p = Params::new();
    let m = build(&mut p, &mut rng);
    let d = data(&mut rng);
    let rep = check(
        &mut p,
        GradCheck {
            eps: 1e-2,
            max_per_tensor: 12,
            ..GradCheck::default()
        },
        |t, p| total_loss(t, p, &m, &d, false),
    );
    rep.assert_ok("Fig. B.2 language model");
    assert!(rep.checked > 300, "checked only {}", rep.checked);
}

#[test]
fn rl_gradient_reaches_the_speaker_through_hard_gumbel_messages() {
    let mut rng = Rng::new(2024);
    let mut p = Params::new();
    let m = build(&mut p, &mut rng);
    let d = data(&mut rng);
    let mut t = Tape::new();
    let loss = total_loss(&mut t, &p, &m, &d, true);
    assert!(t.value(loss)[0].is_finite());
    p.zero_grad();
    t.backward(loss, &mut p);
    // the temperature head is only used by message generation, whose only path to any loss is
    // the listener's RL loss through the straight-through samples
    let tau_w = p.grad(m.dec_tau.weight);
    assert!(
        tau_w.iter().any(|g| g.abs() > 1e-7),
        "no gradient through the Gumbel-softmax: {tau_w:?}"
    );
    let social = p.grad(m.agents[0].social.weight);
    assert!(social.iter().any(|g| g.abs() > 1e-7));
    // and the hard message values really are one-hot rows
    let mut t2 = Tape::new();
    let mut noise = Rng::new(1);
    let ctx = t2.full(&[N, C], 0.1);
    let toks = speak(&mut t2, &p, &m, ctx, true, &mut noise);
    for tok in toks {
        for row in t2.value(tok).chunks(V) {
            assert_eq!(row.iter().sum::<f32>(), 1.0);
            assert_eq!(row.iter().filter(|&&v| v == 1.0).count(), 1);
        }
    }
}
