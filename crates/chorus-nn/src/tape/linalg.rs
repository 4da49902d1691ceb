//! Dense products: the fused linear layer (GEMM + bias + activation), 2-D matmul with
//! either operand transposed, and the small batched matmul of the QMIX mixer.

use super::{Op, Shape, Tape, Var, PAR_ELEMS};
use crate::blas::{add_bias_rows, add_colsum, axpy1, sgemm};
use crate::math::{self, act_inplace, Act};

impl Tape {
    /// `act(x · wᵀ + b)` with `x: [.., I]`, `w: [O, I]` (PyTorch's layout), `b: [O]`.
    pub fn linear(&mut self, x: Var, w: Var, b: Option<Var>, act: Act) -> Var {
        let (nx, nw) = (self.node(x), self.node(w));
        let (o, i) = (nw.shape.dims()[0], nw.shape.last());
        assert_eq!(
            nx.shape.last(),
            i,
            "linear: x {:?} w {:?}",
            nx.shape.dims(),
            nw.shape.dims()
        );
        let req = nx.req || nw.req || b.is_some_and(|b| self.node(b).req);
        let rows = nx.shape.rows();
        let y = self.push(nx.shape.with_last(o), req, Op::Linear { x, w, b, act });
        let (rx, rw) = (self.r(x), self.r(w));
        let rb = b.map(|b| self.r(b));
        let (lo, out) = self.split(y);
        sgemm(false, true, rows, o, i, 1.0, &lo[rx], &lo[rw], 0.0, out);
        if rb.is_some() || act != Act::None {
            let bias = rb.map(|rb| &lo[rb]);
            crate::pool::par_halves(out, o, PAR_ELEMS, |part, _| {
                if let Some(bias) = bias {
                    add_bias_rows(part, bias);
                }
                act_inplace(part, act);
            });
        }
        y
    }

    /// `op(a) · op(b)` for 2-D `a`, `b`; `ta`/`tb` transpose the stored matrices.
    pub fn matmul(&mut self, a: Var, b: Var, ta: bool, tb: bool) -> Var {
        let (na, nb) = (self.node(a), self.node(b));
        let (ar, ac) = (na.shape.dims()[0], na.shape.last());
        let (br, bc) = (nb.shape.dims()[0], nb.shape.last());
        let (m, k) = if ta { (ac, ar) } else { (ar, ac) };
        let (k2, n) = if tb { (bc, br) } else { (br, bc) };
        assert_eq!(
            k,
            k2,
            "matmul: {:?} x {:?}",
            na.shape.dims(),
            nb.shape.dims()
        );
        let y = self.push(
            Shape::new(&[m, n]),
            na.req || nb.req,
            Op::MatMul {
                a,
                b,
                ta,
                tb,
                m,
                n,
                k,
            },
        );
        let (ra, rb) = (self.r(a), self.r(b));
        let (lo, out) = self.split(y);
        sgemm(ta, tb, m, n, k, 1.0, &lo[ra], &lo[rb], 0.0, out);
        y
    }

    /// Batched product `[G, M, K] · [G, K, N] -> [G, M, N]` (the QMIX mixer's per-sample
    /// `q · W1` and `h · w2`).
    pub fn bmm(&mut self, a: Var, b: Var) -> Var {
        let (na, nb) = (self.node(a), self.node(b));
        let (da, db) = (na.shape.dims(), nb.shape.dims());
        assert!(
            da.len() == 3 && db.len() == 3 && da[0] == db[0] && da[2] == db[1],
            "bmm: {da:?} x {db:?}"
        );
        let (g, m, k, n) = (da[0], da[1], da[2], db[2]);
        let y = self.push(
            Shape::new(&[g, m, n]),
            na.req || nb.req,
            Op::Bmm { a, b, g, m, n, k },
        );
        let (ra, rb) = (self.r(a), self.r(b));
        let (lo, out) = self.split(y);
        let (av, bv) = (&lo[ra], &lo[rb]);
        for gi in 0..g {
            let (ag, bg) = (
                &av[gi * m * k..(gi + 1) * m * k],
                &bv[gi * k * n..(gi + 1) * k * n],
            );
            let cg = &mut out[gi * m * n..(gi + 1) * m * n];
            small_mm(m, n, k, ag, bg, cg);
        }
        y
    }

    /// Backward of the dense (linear, matmul, bmm) ops (called by [`Tape::backward_seed`]).
    pub(super) fn linalg_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
            Op::Linear { x, w, b, act } => {
                let (nx, nw) = (self.node(x), self.node(w));
                let (o, i) = (nw.shape.dims()[0], nw.shape.last());
                let rows = nx.shape.rows();
                let nb = b.map(|b| self.node(b));
                let act_none = act == Act::None;
                if !act_none {
                    if self.scratch.len() < ny.len {
                        self.scratch.resize(ny.len, 0.0);
                    }
                    let gy = &self.grads[ny.off..ny.off + ny.len];
                    let yv = &self.vals[ny.off..ny.off + ny.len];
                    crate::pool::par_halves(
                        &mut self.scratch[..ny.len],
                        o,
                        PAR_ELEMS,
                        |part, off| {
                            let r = off..off + part.len();
                            math::act_backward_into(&gy[r.clone()], &yv[r], part, act)
                        },
                    );
                }
                // all inputs live below the output, so their gradients are in `lo`
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                let g: &[f32] = if act_none {
                    &hi[..ny.len]
                } else {
                    &self.scratch[..ny.len]
                };
                if nx.req {
                    let wv = &self.vals[nw.off..nw.off + nw.len];
                    sgemm(
                        false,
                        false,
                        rows,
                        i,
                        o,
                        1.0,
                        g,
                        wv,
                        1.0,
                        &mut lo[nx.off..nx.off + nx.len],
                    );
                }
                if nw.req {
                    let xv = &self.vals[nx.off..nx.off + nx.len];
                    sgemm(
                        true,
                        false,
                        o,
                        i,
                        rows,
                        1.0,
                        g,
                        xv,
                        1.0,
                        &mut lo[nw.off..nw.off + nw.len],
                    );
                }
                if let Some(nb) = nb {
                    if nb.req {
                        par_colsum(g, &mut lo[nb.off..nb.off + nb.len]);
                    }
                }
            }
            Op::MatMul {
                a,
                b,
                ta,
                tb,
                m,
                n,
                k,
            } => {
                let (na, nb) = (self.node(a), self.node(b));
                if na.req {
                    let (lo, hi) = self.grads.split_at_mut(ny.off);
                    let gc = &hi[..ny.len];
                    let bv = &self.vals[nb.off..nb.off + nb.len];
                    let ga = &mut lo[na.off..na.off + na.len];
                    if !ta {
                        sgemm(false, !tb, m, k, n, 1.0, gc, bv, 1.0, ga);
                    } else {
                        sgemm(tb, true, k, m, n, 1.0, bv, gc, 1.0, ga);
                    }
                }
                if nb.req {
                    let (lo, hi) = self.grads.split_at_mut(ny.off);
                    let gc = &hi[..ny.len];
                    let av = &self.vals[na.off..na.off + na.len];
                    let gb = &mut lo[nb.off..nb.off + nb.len];
                    if !tb {
                        sgemm(!ta, false, k, n, m, 1.0, av, gc, 1.0, gb);
                    } else {
                        sgemm(true, ta, n, k, m, 1.0, gc, av, 1.0, gb);
                    }
                }
            }
            Op::Bmm { a, b, g, m, n, k } => {
                let (na, nb) = (self.node(a), self.node(b));
                for (inp, other, is_a) in [(na, nb, true), (nb, na, false)] {
                    if !inp.req {
                        continue;
                    }
                    let (lo, hi) = self.grads.split_at_mut(ny.off);
                    let gc = &hi[..ny.len];
                    let ov = &self.vals[other.off..other.off + other.len];
                    let gi = &mut lo[inp.off..inp.off + inp.len];
                    for q in 0..g {
                        let gcq = &gc[q * m * n..(q + 1) * m * n];
                        if is_a {
                            // dA[m,k] += dC[m,n] · B[k,n]ᵀ
                            let bq = &ov[q * k * n..(q + 1) * k * n];
                            let gaq = &mut gi[q * m * k..(q + 1) * m * k];
                            for r in 0..m {
                                for p in 0..k {
                                    let mut s = 0.0;
                                    for j in 0..n {
                                        s += gcq[r * n + j] * bq[p * n + j];
                                    }
                                    gaq[r * k + p] += s;
                                }
                            }
                        } else {
                            // dB[k,n] += A[m,k]ᵀ · dC[m,n]
                            let aq = &ov[q * m * k..(q + 1) * m * k];
                            let gbq = &mut gi[q * k * n..(q + 1) * k * n];
                            for r in 0..m {
                                for p in 0..k {
                                    let av = aq[r * k + p];
                                    let gr = &gcq[r * n..(r + 1) * n];
                                    gbq[p * n..(p + 1) * n]
                                        .iter_mut()
                                        .zip(gr)
                                        .for_each(|(o, &gv)| *o += av * gv);
                                }
                            }
                        }
                    }
                }
            }
            _ => unreachable!("not a dense op: {op:?}"),
        }
    }
}

/// Small dense `C[m,n] = A[m,k] · B[k,n]` by direct loops (batched-matmul groups are tiny).
fn small_mm(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    if m * n * k >= 32 * 32 * 32 {
        sgemm(false, false, m, n, k, 1.0, a, b, 0.0, c);
        return;
    }
    for r in 0..m {
        let cr = &mut c[r * n..(r + 1) * n];
        cr.fill(0.0);
        for p in 0..k {
            let av = a[r * k + p];
            cr.iter_mut()
                .zip(&b[p * n..(p + 1) * n])
                .for_each(|(o, &bv)| *o += av * bv);
        }
    }
}

/// [`add_colsum`] split over both cores by column halves for large matrices.
pub(super) fn par_colsum(g: &[f32], out: &mut [f32]) {
    let n = out.len();
    if g.len() < PAR_ELEMS || n < 16 || !crate::pool::can_fork() {
        add_colsum(g, out);
        return;
    }
    let mid = n / 2;
    let (a, b) = out.split_at_mut(mid);
    let rows = g.len() / n;
    crate::pool::join(
        || {
            for r in 0..rows {
                axpy1(a, &g[r * n..r * n + mid]);
            }
        },
        || {
            for r in 0..rows {
                axpy1(b, &g[r * n + mid..(r + 1) * n]);
            }
        },
    );
}
