//! Dense products: the fused linear layer (GEMM + bias + activation), 2-D matmul with
//! either operand transposed, and the small batched matmul of the QMIX mixer.

use super::{Op, Shape, Tape, Var, PAR_ELEMS};
use crate::blas::{add_bias_rows, add_colsum, add_colsum_cols, axpy1, sgemm, sgemm_then};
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
        if rb.is_some() || act != Act::None {
            let bias = rb.map(|rb| &lo[rb]);
            // Bias and activation on each block of rows as the GEMM finishes it.
            let post = |block: &mut [f32]| {
                if let Some(bias) = bias {
                    add_bias_rows(block, bias);
                }
                act_inplace(block, act);
            };
            sgemm_then(
                false, true, rows, o, i, &lo[rx], &lo[rw], out, PAR_ELEMS, &post,
            );
        } else {
            sgemm(false, true, rows, o, i, 1.0, &lo[rx], &lo[rw], 0.0, out);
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
                let bias_req = nb.is_some_and(|nb| nb.req);
                if !act_none && bias_req {
                    // activation backward and bias gradient in one pass
                    let nb = nb.expect("bias");
                    if self.scratch.len() < ny.len {
                        self.scratch.resize(ny.len, 0.0);
                    }
                    let (lo, hi) = self.grads.split_at_mut(ny.off);
                    let gy = &hi[..ny.len];
                    let yv = &self.vals[ny.off..ny.off + ny.len];
                    let gb = &mut lo[nb.off..nb.off + nb.len];
                    let out = &mut self.scratch[..ny.len];
                    par_act_backward_colsum(gy, yv, out, gb, &mut self.colsum_parts, act);
                } else if !act_none {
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
                    // written whole when this layer is x's last consumer (see `backward_seed`)
                    let beta = if self.grad_writer[x.0 as usize] == y.0 {
                        0.0
                    } else {
                        1.0
                    };
                    sgemm(
                        false,
                        false,
                        rows,
                        i,
                        o,
                        1.0,
                        g,
                        wv,
                        beta,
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
                    if nb.req && act_none {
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

/// Widest output [`par_colsum`] sums by row halves (the partial sums live on the stack).
const HALVES_MAX_COLS: usize = 256;

/// [`add_colsum`] over both cores for large matrices: below [`PAR_ELEMS`] values one pass in
/// row order; above, two fixed halves of the rows summed apart and added to `out` first half
/// first (on one thread too, so the floats never depend on the thread count), or, for outputs
/// wider than [`HALVES_MAX_COLS`], column halves each in row order.
pub(super) fn par_colsum(g: &[f32], out: &mut [f32]) {
    let n = out.len();
    if g.len() < PAR_ELEMS || n == 0 {
        add_colsum(g, out);
        return;
    }
    let rows = g.len() / n;
    if n <= HALVES_MAX_COLS && rows >= 2 {
        let mut parts = [0f32; 2 * HALVES_MAX_COLS];
        let (p0, p1) = parts.split_at_mut(HALVES_MAX_COLS);
        let (p0, p1) = (&mut p0[..n], &mut p1[..n]);
        let mid = rows / 2 * n;
        crate::pool::join(
            || add_colsum(&g[..mid], p0),
            || add_colsum(&g[mid..rows * n], p1),
        );
        axpy1(out, p0);
        axpy1(out, p1);
        return;
    }
    if n < 16 || !crate::pool::can_fork() {
        add_colsum(g, out);
        return;
    }
    // Split by columns, each summed in row order: the same floats as one thread's
    // `add_colsum`, whatever the thread count.
    let mid = n / 2;
    let (a, b) = out.split_at_mut(mid);
    crate::pool::join(
        || add_colsum_cols(g, n, 0, a),
        || add_colsum_cols(g, n, mid, b),
    );
}

/// `out = gy ⊙ act'(y)` (as [`math::act_backward_into`]) and `gb[j] += Σ_r out[r, j]` in one
/// pass over the `[rows, gb.len()]` matrices.
///
/// Below [`PAR_ELEMS`] this is one sweep summing each column in row order (the floats of the
/// two separate passes it replaces). Above, the rows are cut into two fixed halves, each summed
/// on its own (on the two cores when they are free) and added to `gb` first half first, so the
/// result is the same whatever the thread count. Splitting by columns instead kept the old
/// summation order but had each core stream half of every cache line, and ran slower than the
/// two passes.
fn par_act_backward_colsum(
    gy: &[f32],
    y: &[f32],
    out: &mut [f32],
    gb: &mut [f32],
    partial: &mut Vec<f32>,
    act: Act,
) {
    let n = gb.len();
    assert!(n > 0 && gy.len() == out.len() && y.len() == out.len() && out.len().is_multiple_of(n));
    if out.len() < PAR_ELEMS {
        act_backward_colsum(gy, y, out, gb, act);
        return;
    }
    partial.clear();
    partial.resize(2 * n, 0.0);
    let mid = (out.len() / n / 2) * n;
    let (o0, o1) = out.split_at_mut(mid);
    let (p0, p1) = partial.split_at_mut(n);
    let (gy0, gy1) = gy.split_at(mid);
    let (y0, y1) = y.split_at(mid);
    crate::pool::join(
        || act_backward_colsum(gy0, y0, o0, p0, act),
        || act_backward_colsum(gy1, y1, o1, p1, act),
    );
    axpy1(gb, p0);
    axpy1(gb, p1);
}

crate::multiversion! {
    /// One sweep of [`par_act_backward_colsum`]: each row's derivative, then its values added
    /// to `acc` (the expressions of `math::act_backward_into`, so `out` matches it exactly).
    fn act_backward_colsum(gy: &[f32], y: &[f32], out: &mut [f32], acc: &mut [f32], act: Act) {
        #[inline(always)]
        fn rows(
            gy: &[f32],
            y: &[f32],
            out: &mut [f32],
            acc: &mut [f32],
            d: impl Fn(f32, f32) -> f32,
        ) {
            let n = acc.len();
            for ((g, yy), o) in gy.chunks_exact(n).zip(y.chunks_exact(n)).zip(out.chunks_exact_mut(n)) {
                for j in 0..n {
                    let v = d(g[j], yy[j]);
                    o[j] = v;
                    acc[j] += v;
                }
            }
        }
        use math::sel;
        match act {
            Act::None => rows(gy, y, out, acc, |g, _| g),
            Act::Relu => rows(gy, y, out, acc, |g, y| sel(y > 0.0, g, 0.0)),
            Act::Tanh => rows(gy, y, out, acc, |g, y| g * (1.0 - y * y)),
            Act::Sigmoid => rows(gy, y, out, acc, |g, y| g * y * (1.0 - y)),
            Act::Elu => rows(gy, y, out, acc, |g, y| g * sel(y > 0.0, 1.0, y + 1.0)),
        }
    }
}
