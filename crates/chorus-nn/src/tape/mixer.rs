//! The fused QMIX mixing step `Q_tot = ELU(q · |W1| + b1) · |w2| + b2` and its backward.

use super::{Node, Op, Shape, Tape, Var};
use crate::math;
use crate::pool::SendPtr;

impl Tape {
    /// The QMIX mixing step as one fused op: with `hyp = [W1 | b1 | w2]` per row (`N·E`, `E`,
    /// `E` columns, the raw hypernetwork outputs) and `b2: [R, 1]`,
    /// `Q_tot = ELU(q · |W1| + b1) · |w2| + b2` for `q: [R, N]` -> `[R, 1]` (W1 row-major
    /// `[N, E]`). Equivalent to abs/reshape/bmm/ELU/bmm on the tape (see
    /// `tests/gradcheck_ops.rs`) without materialising any of the slices.
    pub fn qmix_mix(&mut self, q: Var, hyp: Var, b2: Var, agents: usize, embed: usize) -> Var {
        let (nq, nh, nb) = (self.node(q), self.node(hyp), self.node(b2));
        let (n, e) = (agents, embed);
        let rows = nq.shape.rows();
        assert_eq!(nq.shape.last(), n, "qmix_mix: q must be [R, agents]");
        assert_eq!(
            nh.len,
            rows * (n * e + 2 * e),
            "qmix_mix: hyp must be [R, N·E + 2E]"
        );
        assert_eq!(nb.len, rows, "qmix_mix: b2 must be [R, 1]");
        let hid = self.raw(rows * e);
        let y = self.push(
            Shape::new(&[rows, 1]),
            nq.req || nh.req || nb.req,
            Op::QmixMix {
                q,
                hyp,
                b2,
                n,
                e,
                hid,
            },
        );
        let ny = self.node(y);
        let (lo, out) = self.vals.split_at_mut(ny.off);
        let (lo, hbuf) = lo.split_at_mut(hid);
        let w = n * e + 2 * e;
        let lo: &[f32] = lo;
        let fwd = |out: &mut [f32], hbuf: &mut [f32], r0: usize| {
            for (k, o) in out.iter_mut().enumerate() {
                let r = r0 + k;
                let qr = &lo[nq.off + r * n..nq.off + (r + 1) * n];
                let hr = &lo[nh.off + r * w..nh.off + (r + 1) * w];
                *o = qmix_row_fwd(qr, hr, &mut hbuf[k * e..(k + 1) * e], lo[nb.off + r]);
            }
        };
        let out = &mut out[..rows];
        let hbuf = &mut hbuf[..rows * e];
        if rows >= MIX_PAR_ROWS && crate::pool::can_fork() {
            let m = rows / 2;
            let (o1, o2) = out.split_at_mut(m);
            let (h1, h2) = hbuf.split_at_mut(m * e);
            crate::pool::join(|| fwd(o1, h1, 0), || fwd(o2, h2, m));
        } else {
            fwd(out, hbuf, 0);
        }
        y
    }

    /// Backward of the QMIX mixer ops (called by [`Tape::backward_seed`]).
    pub(super) fn mixer_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
            Op::QmixMix {
                q,
                hyp,
                b2,
                n,
                e,
                hid,
            } => {
                let (nq, nh, nb) = (self.node(q), self.node(hyp), self.node(b2));
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                let v = QmixBwd {
                    q: nq,
                    hyp: nh,
                    b2: nb,
                    n,
                    e,
                    hid,
                    grads: SendPtr(lo.as_mut_ptr()),
                };
                let (vals, gy) = (&self.vals[..], &hi[..ny.len]);
                let rows = ny.len;
                // SAFETY: each half writes the gradient rows of its own batch rows only.
                if rows >= MIX_PAR_ROWS && crate::pool::can_fork() {
                    let m = rows / 2;
                    crate::pool::join(
                        || unsafe { qmix_bwd_rows(v, vals, gy, 0, m) },
                        || unsafe { qmix_bwd_rows(v, vals, gy, m, rows) },
                    );
                } else {
                    unsafe { qmix_bwd_rows(v, vals, gy, 0, rows) };
                }
            }
            _ => unreachable!("not a QMIX mixer op: {op:?}"),
        }
    }
}

/// Rows from which the mixer's passes are split over both cores.
const MIX_PAR_ROWS: usize = 1 << 14;

/// Sign with `sgn(0) = 0` (the gradient of `|x|` PyTorch uses).
fn sgn(x: f32) -> f32 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

crate::multiversion! {
    /// One row of [`Tape::qmix_mix`]: fills `hb` with `ELU(q · |W1| + b1)` and returns
    /// `hb · |w2| + b2`.
    fn qmix_row_fwd(qr: &[f32], hr: &[f32], hb: &mut [f32], b2: f32) -> f32 {
        let (n, e) = (qr.len(), hb.len());
        hb.copy_from_slice(&hr[n * e..n * e + e]);
        for (a, &qa) in qr.iter().enumerate() {
            let w1 = &hr[a * e..(a + 1) * e];
            hb.iter_mut().zip(w1).for_each(|(h, &wv)| *h += qa * wv.abs());
        }
        hb.iter_mut().for_each(|h| *h = math::elu(*h));
        let w2 = &hr[n * e + e..n * e + 2 * e];
        let mut acc = [0f32; 8];
        let (hc, wc) = (hb.chunks_exact(8), w2.chunks_exact(8));
        let (hr_, wr_) = (hc.remainder(), wc.remainder());
        for (h8, w8) in hc.zip(wc) {
            for l in 0..8 {
                acc[l] += h8[l] * w8[l].abs();
            }
        }
        let mut s = b2 + acc.iter().sum::<f32>();
        for (h, w) in hr_.iter().zip(wr_) {
            s += h * w.abs();
        }
        s
    }
}

/// What the backward of [`Tape::qmix_mix`] needs, copyable into both halves of a split.
#[derive(Clone, Copy)]
struct QmixBwd {
    q: Node,
    hyp: Node,
    b2: Node,
    n: usize,
    e: usize,
    hid: usize,
    grads: SendPtr,
}

/// Backward of [`Tape::qmix_mix`] for rows `r0..r1`.
///
/// # Safety
/// `v.grads` must point at the tape's gradient arena (below the op's output); concurrent calls
/// must use disjoint row ranges.
unsafe fn qmix_bwd_rows(v: QmixBwd, vals: &[f32], gy: &[f32], r0: usize, r1: usize) {
    let (n, e) = (v.n, v.e);
    let w = n * e + 2 * e;
    let gp = v.grads.0;
    for r in r0..r1 {
        let g = gy[r];
        if v.b2.req {
            *gp.add(v.b2.off + r) += g;
        }
        let qr = &vals[v.q.off + r * n..v.q.off + (r + 1) * n];
        let hr = &vals[v.hyp.off + r * w..v.hyp.off + (r + 1) * w];
        let hb = &vals[v.hid + r * e..v.hid + (r + 1) * e];
        for j in 0..e {
            let w2 = hr[n * e + e + j];
            let dh = g * w2.abs();
            let dpre = dh * if hb[j] > 0.0 { 1.0 } else { hb[j] + 1.0 };
            if v.hyp.req {
                let base = gp.add(v.hyp.off + r * w);
                *base.add(n * e + e + j) += g * hb[j] * sgn(w2);
                *base.add(n * e + j) += dpre;
                for a in 0..n {
                    *base.add(a * e + j) += dpre * qr[a] * sgn(hr[a * e + j]);
                }
            }
            if v.q.req {
                for a in 0..n {
                    *gp.add(v.q.off + r * n + a) += dpre * hr[a * e + j].abs();
                }
            }
        }
    }
}
