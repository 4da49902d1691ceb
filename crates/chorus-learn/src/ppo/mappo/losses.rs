//! The PPO losses (clipped surrogate, clipped Huber value loss) and the total loss of
//! eq. 5.6 with the dynamic weights of eq. 5.7 and the language losses (eq. 5.1–5.5).

use chorus_nn::{Params, Tape, Var};

use super::{MappoConfig, MappoStats};
use crate::comm::language::{broadcast_batch, LanguageModel};
use crate::error::LearnError;

/// The total loss `Σ_k w_k L_k` (eq. 5.6) on `tp` from the agents' mean actor and value
/// losses and, for language variants, the CLIP and captioning losses with their values;
/// records the weights (eq. 5.7) and the total in `st`. A non-finite total is an error
/// naming update `updates`.
#[allow(clippy::too_many_arguments)]
pub(super) fn weighted_total(
    tp: &mut Tape,
    cfg: &MappoConfig,
    language: Option<&LanguageModel>,
    prev: &mut [f64; 4],
    updates: u64,
    l_actor: Var,
    l_value: Var,
    lang: Option<((Var, f64), (Var, f64))>,
    st: &mut MappoStats,
) -> Result<Var, LearnError> {
    let (lc, lk) = lang.map_or((0.0, 0.0), |((_, c), (_, k))| (c, k));
    let cur = [
        tp.value(l_actor)[0] as f64,
        tp.value(l_value)[0] as f64,
        lc,
        lk,
    ];
    let w = loss_weights(cfg, language, prev, cur);
    st.weights = w;
    let total = total_of(tp, l_actor, l_value, lang.map(|((c, _), (k, _))| (c, k)), w);
    let lv = tp.value(total)[0];
    st.total_loss = lv as f64;
    if !lv.is_finite() {
        return Err(LearnError::NonFinite {
            what: "MAPPO loss",
            value: lv,
            update: updates,
        });
    }
    Ok(total)
}

/// `w_actor·L_actor + w_value·L_value` (+ `w_clip·L_clip + w_capt·L_capt` with the language
/// losses `lang`) on the tape: eq. 5.6 with the weights `w` of [`loss_weights`].
pub(super) fn total_of(
    tp: &mut Tape,
    l_actor: Var,
    l_value: Var,
    lang: Option<(Var, Var)>,
    w: [f64; 4],
) -> Var {
    let a = tp.scale(l_actor, w[0] as f32);
    let v = tp.scale(l_value, w[1] as f32);
    let mut total = tp.add(a, v);
    if let Some((lc, lk)) = lang {
        let lc = tp.scale(lc, w[2] as f32);
        let lk = tp.scale(lk, w[3] as f32);
        total = tp.add(total, lc);
        total = tp.add(total, lk);
    }
    total
}

/// `s · Σ xs` on the tape, summed in order.
pub(super) fn scaled_sum(tp: &mut Tape, xs: &[Var], s: f32) -> Var {
    let mut acc = xs[0];
    for &x in &xs[1..] {
        acc = tp.add(acc, x);
    }
    tp.scale(acc, s)
}

/// `Σ xs / |xs|` on the tape, summed in order (the agents' mean loss).
pub(super) fn mean_of(tp: &mut Tape, xs: &[Var]) -> Var {
    scaled_sum(tp, xs, 1.0 / xs.len() as f32)
}

/// The weights `w_k` of the total loss `Σ_k w_k L_k` (eq. 5.6) for the losses `cur`
/// `[actor, value, clip, capt]`: `1/|L_{k−1}|` (eq. 5.7; `1/|L_k|` with
/// `dynamic_weights_current`) when dynamic, else 1, 1 and the language table's weights;
/// records `cur` as the next minibatch's previous losses.
fn loss_weights(
    cfg: &MappoConfig,
    language: Option<&LanguageModel>,
    prev: &mut [f64; 4],
    cur: [f64; 4],
) -> [f64; 4] {
    let (clip_w, capt_w) = language.map_or((1.0, 1.0), |l| (l.cfg.clip_weight, l.cfg.capt_weight));
    let w: [f64; 4] = if cfg.dynamic_weights {
        let base = if cfg.dynamic_weights_current {
            cur
        } else {
            *prev
        };
        base.map(|b| {
            if b.abs() > 1e-12 && b.is_finite() {
                1.0 / b.abs()
            } else {
                1.0
            }
        })
    } else {
        [1.0, 1.0, clip_w, capt_w]
    };
    for (pv, &c) in prev.iter_mut().zip(&cur) {
        if c != 0.0 && c.is_finite() {
            *pv = c;
        }
    }
    w
}

/// The language losses of one minibatch on `items` (`r·N + i`: agent `i` at environment step
/// `r` of `msgs: [R, N, ml]`, the oracle's messages): CLIP (eq. 5.1–5.4) between each item's
/// joint-observation encoding (`enc.0`, one row per item) and the encoded oracle broadcast of
/// its step, and captioning (eq. 5.5) of each item's own oracle message from its context
/// `c_comm` (`enc.1`, one row per item; 0 when the variant has none). `scratch` holds the
/// padded broadcasts.
pub(super) fn language_losses(
    lm: &LanguageModel,
    tp: &mut Tape,
    p: &Params,
    enc: (Var, Option<Var>),
    batch: (&[u32], &[u32], usize, usize),
    scratch: (&mut Vec<u32>, &mut Vec<usize>),
) -> (Var, Var) {
    let (msgs, items, n, ml) = batch;
    let (tokens, lengths) = scratch;
    let mut item_msgs = Vec::with_capacity(items.len() * n * ml);
    let mut targets = Vec::with_capacity(items.len() * ml);
    for &it in items {
        let (r, i) = (it as usize / n, it as usize % n);
        item_msgs.extend_from_slice(&msgs[r * n * ml..(r + 1) * n * ml]);
        targets.extend_from_slice(&msgs[(r * n + i) * ml..(r * n + i + 1) * ml]);
    }
    let width = broadcast_batch(&item_msgs, n, ml, tokens, lengths);
    let be = lm.encode_ids(tp, p, tokens, lengths, width);
    let l_clip = lm.clip_loss(tp, p, enc.0, be);
    let l_capt = match enc.1 {
        Some(cx) => lm.caption_loss(tp, p, cx, &targets, ml),
        None => tp.full(&[1], 0.0),
    };
    (l_clip, l_capt)
}

/// Clipped Huber value loss (MAPPO): `mean(max(huber(v − R), huber(v_old + clip(v − v_old,
/// ±ε) − R)))` with `v` the critic's output and `R` the normalised return.
pub fn value_loss(tp: &mut Tape, v: Var, old_v: &[f32], ret: &[f32], clip: f32, delta: f32) -> Var {
    let rows = old_v.len();
    let old = tp.input(old_v, &[rows]);
    let r = tp.input(ret, &[rows]);
    let dv = tp.sub(v, old);
    let dv = tp.clamp(dv, -clip, clip);
    let vc = tp.add(old, dv);
    let l1 = tp.huber(v, r, delta);
    let l2 = tp.huber(vc, r, delta);
    let l = tp.maximum(l1, l2);
    tp.mean(l)
}

/// PPO's clipped surrogate `mean(min(ρ A, clip(ρ, 1 ± ε) A))` with `ρ = exp(logp − old)`
/// (eq. 2.51); returns it and `ρ`.
pub fn clipped_surrogate(
    tp: &mut Tape,
    logp: Var,
    old_logp: &[f32],
    adv: &[f32],
    clip: f32,
) -> (Var, Var) {
    let rows = adv.len();
    let old = tp.input(old_logp, &[rows]);
    let diff = tp.sub(logp, old);
    let ratio = tp.exp(diff);
    let a = tp.input(adv, &[rows]);
    let s1 = tp.mul(ratio, a);
    let rc = tp.clamp(ratio, 1.0 - clip, 1.0 + clip);
    let s2 = tp.mul(rc, a);
    let s = tp.minimum(s1, s2);
    (tp.mean(s), ratio)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-computed: ρ = e^{ln 1.5} = 1.5 with A = 2 is clipped to 1.2·2 = 2.4 (min of 3 and
    /// 2.4); ρ = 0.5 with A = −1 gives min(−0.5, −0.8) = −0.8; ρ = 1 with A = 4 gives 4.
    /// Mean = (2.4 − 0.8 + 4)/3; gradient flows only through the unclipped terms.
    #[test]
    fn clipped_surrogate_matches_hand_values() {
        let mut p = Params::new();
        let id = p.add("logp", &[3]);
        p.get_mut(id)
            .copy_from_slice(&[1.5f32.ln(), 0.5f32.ln(), 0.0]);
        let mut tp = Tape::new();
        let lp = tp.param(&p, id);
        let (s, _) = clipped_surrogate(&mut tp, lp, &[0.0, 0.0, 0.0], &[2.0, -1.0, 4.0], 0.2);
        let v = tp.value(s)[0];
        assert!((v - (2.4 - 0.8 + 4.0) / 3.0).abs() < 1e-6, "{v}");
        tp.backward(s, &mut p);
        // d/dlogp of ρA/3 = ρA/3 for the unclipped row 3; rows 1 and 2 are clipped: 0
        let g = p.grad(id);
        assert!(g[0].abs() < 1e-7 && g[1].abs() < 1e-7, "{g:?}");
        assert!((g[2] - 4.0 / 3.0).abs() < 1e-6, "{g:?}");
    }

    /// Hand-computed with δ = 1: v = 1.0, v_old = 0.5, R = 2: unclipped huber(−1) = 0.5,
    /// clipped v' = 0.7, huber(−1.3) = 1.3 − 0.5 = 0.8 → 0.8 (the max). v = 3, v_old = 2.9,
    /// R = 0: huber(3) = 2.5 both (not clipped) → 2.5. Mean 1.65.
    #[test]
    fn clipped_value_loss_matches_hand_values() {
        let mut p = Params::new();
        let id = p.add("v", &[2]);
        p.get_mut(id).copy_from_slice(&[1.0, 3.0]);
        let mut tp = Tape::new();
        let v = tp.param(&p, id);
        let l = value_loss(&mut tp, v, &[0.5, 2.9], &[2.0, 0.0], 0.2, 1.0);
        let x = tp.value(l)[0];
        assert!((x - 1.65).abs() < 1e-5, "{x}");
        tp.backward(l, &mut p);
        // row 1: the clipped branch wins and is flat in v: 0; row 2: d huber(3)/dv = δ = 1, /2
        let g = p.grad(id);
        assert!(g[0].abs() < 1e-6 && (g[1] - 0.5).abs() < 1e-6, "{g:?}");
    }
}
