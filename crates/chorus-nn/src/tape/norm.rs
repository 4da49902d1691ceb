//! Normalisation: rows scaled to unit L2 norm (and the cosine-similarity matrix built on it)
//! and layer norm with an affine transform.

use super::{par_rows, Op, Tape, Var, PAR_ELEMS, PAR_ROW_ELEMS};
use crate::blas::axpy1;
use crate::math::layer_norm_rows_backward;

impl Tape {
    /// Rows scaled to unit L2 norm, `x / max(‖x‖, eps)` (PyTorch's `F.normalize`).
    pub fn normalize(&mut self, x: Var, eps: f32) -> Var {
        let n = self.node(x);
        let (rows, c) = (n.shape.rows(), n.shape.last());
        let norms = self.raw(rows);
        let y = self.push(n.shape, n.req, Op::Normalize { x, norms });
        let ny = self.node(y);
        let (lo, out) = self.vals.split_at_mut(ny.off);
        for r in 0..rows {
            let xr = &lo[n.off + r * c..n.off + (r + 1) * c];
            let nrm = (xr
                .iter()
                .map(|&v| (v as f64) * (v as f64))
                .sum::<f64>()
                .sqrt() as f32)
                .max(eps);
            lo_set(lo, norms + r, nrm);
            let xr = &lo[n.off + r * c..n.off + (r + 1) * c];
            out[r * c..(r + 1) * c]
                .iter_mut()
                .zip(xr)
                .for_each(|(o, &v)| *o = v / nrm);
        }
        y
    }

    /// Cosine-similarity matrix `[N, M]` between the rows of `a: [N, D]` and `b: [M, D]`
    /// (norms clamped at 1e-8), as used by the CLIP loss.
    pub fn cosine_matrix(&mut self, a: Var, b: Var) -> Var {
        let an = self.normalize(a, 1e-8);
        let bn = self.normalize(b, 1e-8);
        self.matmul(an, bn, false, true)
    }

    /// Layer norm over the last dim with affine `w`, `b` (biased variance, like PyTorch).
    pub fn layer_norm(&mut self, x: Var, w: Var, b: Var, eps: f32) -> Var {
        let n = self.node(x);
        let (rows, c) = (n.shape.rows(), n.shape.last());
        assert!(
            self.node(w).len == c && self.node(b).len == c,
            "layer_norm: affine size"
        );
        let req = n.req || self.node(w).req || self.node(b).req;
        let stats = self.raw(2 * rows);
        let y = self.push(n.shape, req, Op::LayerNorm { x, w, b, stats });
        let (rw, rb) = (self.r(w), self.r(b));
        let ny = self.node(y);
        let (lo, out) = self.vals.split_at_mut(ny.off);
        // every input was recorded before the statistics' buffer, so it lies below it
        let (lo, st) = lo.split_at_mut(stats);
        let (wv, bv) = (&lo[rw], &lo[rb]);
        let xs = &lo[n.off..n.off + n.len];
        let outs = [(&mut out[..rows * c], c), (&mut st[..2 * rows], 2)];
        par_rows(rows, outs, [(xs, c)], PAR_ROW_ELEMS, |[o, st], [xs]| {
            crate::math::layer_norm_rows(xs, wv, bv, eps, o, st)
        });
        y
    }

    /// Backward of the normalisation (L2 normalize, layer norm) ops (called by
    /// [`Tape::backward_seed`]).
    pub(super) fn norm_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
            Op::Normalize { x, norms } => {
                let nx = self.node(x);
                let c = nx.shape.last();
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                for r in 0..nx.shape.rows() {
                    let nrm = self.vals[norms + r];
                    let yr = &self.vals[ny.off + r * c..ny.off + (r + 1) * c];
                    let xr = &self.vals[nx.off + r * c..nx.off + (r + 1) * c];
                    let gy = &hi[r * c..(r + 1) * c];
                    let gx = &mut lo[nx.off + r * c..nx.off + (r + 1) * c];
                    let raw_norm = xr
                        .iter()
                        .map(|&v| (v as f64) * (v as f64))
                        .sum::<f64>()
                        .sqrt() as f32;
                    if raw_norm >= nrm {
                        let s: f32 = gy.iter().zip(yr).map(|(a, b)| a * b).sum();
                        for j in 0..c {
                            gx[j] += (gy[j] - yr[j] * s) / nrm;
                        }
                    } else {
                        for j in 0..c {
                            gx[j] += gy[j] / nrm;
                        }
                    }
                }
            }
            Op::LayerNorm { x, w, b, stats } => {
                let (nx, nw, nb) = (self.node(x), self.node(w), self.node(b));
                let c = nx.shape.last();
                let rows = nx.shape.rows();
                let wv = &self.vals[nw.off..nw.off + nw.len];
                if self.scratch.len() < 4 * c {
                    self.scratch.resize(4 * c, 0.0);
                }
                let acc = &mut self.scratch[..4 * c];
                acc.fill(0.0);
                let xs = &self.vals[nx.off..nx.off + nx.len];
                let st = &self.vals[stats..stats + 2 * rows];
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                let gy = &hi[..ny.len];
                let gx = nx.req.then(|| &mut lo[nx.off..nx.off + nx.len]);
                // written, not added to, when this norm is x's last consumer (`backward_seed`)
                let write = self.grad_writer[x.0 as usize] == y.0;
                let halves = rows >= 2 && rows * c >= PAR_ELEMS;
                let (acc0, acc1) = acc.split_at_mut(2 * c);
                if !halves {
                    let (gw, gb) = acc0.split_at_mut(c);
                    layer_norm_rows_backward(xs, gy, wv, st, gx, write, gw, gb);
                } else {
                    // Two fixed halves of the rows, each with its own `w`/`b` sums (added
                    // first half first below), on both cores when free: the floats do not
                    // depend on the thread count. Smaller ones sum every row in order.
                    let mid = rows / 2;
                    let (x0, x1) = xs.split_at(mid * c);
                    let (g0, g1) = gy.split_at(mid * c);
                    let (s0, s1) = st.split_at(2 * mid);
                    let (gx0, gx1) = match gx {
                        Some(gx) => {
                            let (a, b) = gx.split_at_mut(mid * c);
                            (Some(a), Some(b))
                        }
                        None => (None, None),
                    };
                    let ((gw0, gb0), (gw1, gb1)) = (acc0.split_at_mut(c), acc1.split_at_mut(c));
                    crate::pool::join(
                        || layer_norm_rows_backward(x0, g0, wv, s0, gx0, write, gw0, gb0),
                        || layer_norm_rows_backward(x1, g1, wv, s1, gx1, write, gw1, gb1),
                    );
                }
                let (acc0, acc1) = self.scratch[..4 * c].split_at(2 * c);
                for part in [acc0, acc1].into_iter().take(if halves { 2 } else { 1 }) {
                    let (gw, gb) = part.split_at(c);
                    if nw.req {
                        axpy1(&mut self.grads[nw.off..nw.off + nw.len], gw);
                    }
                    if nb.req {
                        axpy1(&mut self.grads[nb.off..nb.off + nb.len], gb);
                    }
                }
            }
            _ => unreachable!("not a normalisation op: {op:?}"),
        }
    }
}

fn lo_set(lo: &mut [f32], idx: usize, v: f32) {
    lo[idx] = v;
}
