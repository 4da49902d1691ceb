//! Normalisation: rows scaled to unit L2 norm (and the cosine-similarity matrix built on it)
//! and layer norm with an affine transform.

use super::{Op, Tape, Var};
use crate::blas::axpy1;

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
        let (wv, bv) = (&lo[rw.clone()], &lo[rb.clone()]);
        let mut st = Vec::new();
        std::mem::swap(&mut st, &mut self.scratch);
        st.clear();
        for r in 0..rows {
            let xr = &lo[n.off + r * c..n.off + (r + 1) * c];
            let (mean, rstd) =
                crate::math::layer_norm_row(xr, wv, bv, eps, &mut out[r * c..(r + 1) * c]);
            st.push(mean);
            st.push(rstd);
        }
        self.vals[stats..stats + 2 * rows].copy_from_slice(&st);
        self.scratch = st;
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
                if self.scratch.len() < 2 * c {
                    self.scratch.resize(2 * c, 0.0);
                }
                let (gwacc, gbacc) = self.scratch[..2 * c].split_at_mut(c);
                gwacc.fill(0.0);
                gbacc.fill(0.0);
                for r in 0..rows {
                    let mean = self.vals[stats + 2 * r];
                    let rstd = self.vals[stats + 2 * r + 1];
                    let xr = &self.vals[nx.off + r * c..nx.off + (r + 1) * c];
                    let (lo, hi) = self.grads.split_at_mut(ny.off);
                    let gy = &hi[r * c..(r + 1) * c];
                    let gx = nx
                        .req
                        .then(|| &mut lo[nx.off + r * c..nx.off + (r + 1) * c]);
                    crate::math::layer_norm_row_backward(
                        xr,
                        gy,
                        wv,
                        (mean, rstd),
                        gx,
                        gwacc,
                        gbacc,
                    );
                }
                if nw.req {
                    axpy1(&mut self.grads[nw.off..nw.off + nw.len], gwacc);
                }
                if nb.req {
                    axpy1(&mut self.grads[nb.off..nb.off + nb.len], gbacc);
                }
            }
            _ => unreachable!("not a normalisation op: {op:?}"),
        }
    }
}

fn lo_set(lo: &mut [f32], idx: usize, v: f32) {
    lo[idx] = v;
}
