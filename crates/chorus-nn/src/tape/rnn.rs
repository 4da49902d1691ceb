//! The GRU: a whole unroll as one op (batched input GEMMs, packed recurrent products in the
//! time loop, split over both cores by batch rows) with its own BPTT, and the single-step cell.

use super::linalg::par_colsum;
use super::{Op, Shape, Tape, Var};
use crate::blas::{axpy1, gemm_nt_packed, gemm_nt_packed_acc, pack_nn, pack_nt, packed_len, sgemm};
use crate::math;
use crate::pool::SendPtr;

/// The record of one GRU unroll ([`Tape::gru`]): its inputs, sizes and saved buffers.
#[derive(Clone, Copy, Debug)]
pub(super) struct GruRec {
    x: Var,
    h0: Var,
    wih: Var,
    whh: Var,
    bih: Var,
    bhh: Var,
    reset: Option<Var>,
    t: usize,
    b: usize,
    i: usize,
    h: usize,
    /// r, z, n gates, `[T, B, 3H]`.
    gates: usize,
    /// `W_hn h + b_hn`, `[T, B, H]`.
    ghn: usize,
}

impl GruRec {
    /// Calls `f` on every input of the unroll.
    pub(super) fn for_inputs(&self, mut f: impl FnMut(Var)) {
        for v in [self.x, self.h0, self.wih, self.whh, self.bih, self.bhh] {
            f(v);
        }
        if let Some(r) = self.reset {
            f(r);
        }
    }
}

impl Tape {
    /// A whole GRU unroll as one op (PyTorch `nn.GRU` gate layout `r, z, n` and semantics
    /// `n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))`, `h' = (1 − z) ⊙ n + z ⊙ h`).
    ///
    /// `x: [T, B, I]`, `h0: [B, H]`, `w_ih: [3H, I]`, `w_hh: [3H, H]`, biases `[3H]`; returns
    /// every hidden state `[T, B, H]`. `reset: [T, B]` (optional, constant) multiplies the
    /// incoming hidden state before step `t` (0 at an episode start, MAPPO's masks). For padded
    /// variable-length batches, pick each sequence's last valid output with
    /// [`Tape::gather_rows`].
    #[allow(clippy::too_many_arguments)]
    pub fn gru(
        &mut self,
        x: Var,
        h0: Var,
        w_ih: Var,
        w_hh: Var,
        b_ih: Var,
        b_hh: Var,
        reset: Option<Var>,
    ) -> Var {
        let nx = self.node(x);
        let d = nx.shape.dims();
        assert_eq!(d.len(), 3, "gru: x must be [T, B, I]");
        let (t, b, i) = (d[0], d[1], d[2]);
        let h = self.node(h0).shape.last();
        assert_eq!(self.node(h0).len, b * h, "gru: h0 must be [B, H]");
        assert_eq!(self.node(w_ih).shape.dims(), &[3 * h, i], "gru: weight_ih");
        assert_eq!(self.node(w_hh).shape.dims(), &[3 * h, h], "gru: weight_hh");
        assert!(
            self.node(b_ih).len == 3 * h && self.node(b_hh).len == 3 * h,
            "gru: biases"
        );
        if let Some(m) = reset {
            assert_eq!(self.node(m).len, t * b, "gru: reset mask must be [T, B]");
        }
        let req = [x, h0, w_ih, w_hh, b_ih, b_hh]
            .iter()
            .any(|&v| self.node(v).req);
        let gates = self.raw(t * b * 3 * h);
        let ghn = self.raw(t * b * h);
        let rec = GruRec {
            x,
            h0,
            wih: w_ih,
            whh: w_hh,
            bih: b_ih,
            bhh: b_hh,
            reset,
            t,
            b,
            i,
            h,
            gates,
            ghn,
        };
        let y = self.push(Shape::new(&[t, b, h]), req, Op::Gru(rec));
        let (rx, rh0, rwih, rwhh, rbih, rbhh) = (
            self.r(x),
            self.r(h0),
            self.r(w_ih),
            self.r(w_hh),
            self.r(b_ih),
            self.r(b_hh),
        );
        let rm = reset.map(|m| self.r(m));
        let oy = self.node(y).off;
        if self.scratch.len() < b * 4 * h {
            self.scratch.resize(b * 4 * h, 0.0);
        }
        let plen = packed_len(3 * h, h);
        if self.packed.len() < plen {
            self.packed.resize(plen, 0.0);
        }
        pack_nt(&self.vals[rwhh.clone()], 3 * h, h, &mut self.packed[..plen]);
        let (lo, out) = self.vals.split_at_mut(oy);
        let out = &mut out[..t * b * h];
        let (lo, rest) = lo.split_at_mut(gates);
        let (gbuf, ghbuf) = rest.split_at_mut(ghn - gates);
        let gbuf = &mut gbuf[..t * b * 3 * h];
        let ghbuf = &mut ghbuf[..t * b * h];
        // All input projections at once: [T·B, I] · W_ihᵀ + b_ih.
        sgemm(
            false,
            true,
            t * b,
            3 * h,
            i,
            1.0,
            &lo[rx],
            &lo[rwih],
            0.0,
            gbuf,
        );
        // (both biases are added inside the gate kernel)
        let bufs = GruFwdBufs {
            gates: SendPtr(gbuf.as_mut_ptr()),
            ghn: SendPtr(ghbuf.as_mut_ptr()),
            out: SendPtr(out.as_mut_ptr()),
            h0: SendPtr(lo[rh0].as_ptr() as *mut f32),
            mask: rm.map(|rm| SendPtr(lo[rm].as_ptr() as *mut f32)),
            whh: SendPtr(self.packed.as_ptr() as *mut f32),
            bhh: SendPtr(lo[rbhh].as_ptr() as *mut f32),
            bih: SendPtr(lo[rbih].as_ptr() as *mut f32),
            scratch: SendPtr(self.scratch.as_mut_ptr()),
        };
        // SAFETY: every pointer covers its buffer for the sizes used; the two halves of a batch
        // split touch disjoint rows of gates/ghn/out/scratch and only read the rest.
        if gru_split(t, b, h) {
            let mid = b / 2;
            crate::pool::join(
                move || unsafe { gru_fwd_rows(bufs, t, b, h, 0, mid) },
                move || unsafe { gru_fwd_rows(bufs, t, b, h, mid, b) },
            );
        } else {
            unsafe { gru_fwd_rows(bufs, t, b, h, 0, b) };
        }
        y
    }

    /// One GRU step `x: [B, I]`, `h: [B, H]` -> `[B, H]` (a length-1 [`Tape::gru`]).
    #[allow(clippy::too_many_arguments)]
    pub fn gru_cell(&mut self, x: Var, h: Var, w_ih: Var, w_hh: Var, b_ih: Var, b_hh: Var) -> Var {
        let s = self.shape(x);
        let hs = self.shape(h);
        let x3 = self.reshape(x, &[1, s.rows(), s.last()]);
        let y = self.gru(x3, h, w_ih, w_hh, b_ih, b_hh, None);
        self.reshape(y, &[hs.rows(), hs.last()])
    }

    /// Backward of [`Tape::gru`]: BPTT over the whole unroll (called by [`Tape::backward_seed`]).
    pub(super) fn gru_backward(&mut self, y: Var, g: GruRec) {
        let (t, b, i, h) = (g.t, g.b, g.i, g.h);
        let h3 = 3 * h;
        let ny = self.node(y);
        let [nx, nh0, nwih, nwhh, nbih, nbhh] =
            [g.x, g.h0, g.wih, g.whh, g.bih, g.bhh].map(|v| self.node(v));
        // scratch: dgi [T·B, 3H] | dgh [T·B, 3H] | hprev_all [T·B, H] | dh [B, H] | tmp [B, H]
        let need = 2 * t * b * h3 + t * b * h + 2 * b * h;
        if self.scratch2.len() < need {
            self.scratch2.resize(need, 0.0);
        }
        let (dgi, rest) = self.scratch2[..need].split_at_mut(t * b * h3);
        let (dgh, rest) = rest.split_at_mut(t * b * h3);
        let (hprev, rest) = rest.split_at_mut(t * b * h);
        let (dh, tmp) = rest.split_at_mut(b * h);
        let vals = &self.vals;
        let plen = packed_len(h, h3);
        if self.packed.len() < plen {
            self.packed.resize(plen, 0.0);
        }
        pack_nn(
            &vals[nwhh.off..nwhh.off + nwhh.len],
            h3,
            h,
            &mut self.packed[..plen],
        );
        let out = &vals[ny.off..ny.off + ny.len];
        let mask = g.reset.map(|m| {
            let n = self.nodes[m.0 as usize];
            &vals[n.off..n.off + n.len]
        });
        // hprev_all: the (masked) hidden state entering each step.
        for s in 0..t {
            let dst = &mut hprev[s * b * h..(s + 1) * b * h];
            if s == 0 {
                dst.copy_from_slice(&vals[nh0.off..nh0.off + nh0.len]);
            } else {
                dst.copy_from_slice(&out[(s - 1) * b * h..s * b * h]);
            }
            if let Some(m) = mask {
                for (row, &mv) in dst.chunks_exact_mut(h).zip(&m[s * b..(s + 1) * b]) {
                    row.iter_mut().for_each(|v| *v *= mv);
                }
            }
        }
        dh.fill(0.0);
        let bufs = GruBwdBufs {
            gout: SendPtr(self.grads[ny.off..].as_ptr() as *mut f32),
            gates: SendPtr(vals[g.gates..].as_ptr() as *mut f32),
            ghn: SendPtr(vals[g.ghn..].as_ptr() as *mut f32),
            hprev: SendPtr(hprev.as_mut_ptr()),
            mask: mask.map(|m| SendPtr(m.as_ptr() as *mut f32)),
            whh: SendPtr(self.packed.as_ptr() as *mut f32),
            dgi: SendPtr(dgi.as_mut_ptr()),
            dgh: SendPtr(dgh.as_mut_ptr()),
            dh: SendPtr(dh.as_mut_ptr()),
            tmp: SendPtr(tmp.as_mut_ptr()),
        };
        // SAFETY: as in the forward pass; halves own disjoint batch rows of dgi/dgh/dh/tmp.
        if gru_split(t, b, h) {
            let mid = b / 2;
            crate::pool::join(
                move || unsafe { gru_bwd_rows(bufs, t, b, h, 0, mid) },
                move || unsafe { gru_bwd_rows(bufs, t, b, h, mid, b) },
            );
        } else {
            unsafe { gru_bwd_rows(bufs, t, b, h, 0, b) };
        }
        let grads = &mut self.grads;
        if nh0.req {
            axpy1(&mut grads[nh0.off..nh0.off + nh0.len], dh);
        }
        if nx.req {
            sgemm(
                false,
                false,
                t * b,
                i,
                h3,
                1.0,
                dgi,
                &vals[nwih.off..nwih.off + nwih.len],
                1.0,
                &mut grads[nx.off..nx.off + nx.len],
            );
        }
        if nwih.req {
            sgemm(
                true,
                false,
                h3,
                i,
                t * b,
                1.0,
                dgi,
                &vals[nx.off..nx.off + nx.len],
                1.0,
                &mut grads[nwih.off..nwih.off + nwih.len],
            );
        }
        if nwhh.req {
            sgemm(
                true,
                false,
                h3,
                h,
                t * b,
                1.0,
                dgh,
                hprev,
                1.0,
                &mut grads[nwhh.off..nwhh.off + nwhh.len],
            );
        }
        if nbih.req {
            par_colsum(dgi, &mut grads[nbih.off..nbih.off + nbih.len]);
        }
        if nbhh.req {
            par_colsum(dgh, &mut grads[nbhh.off..nbhh.off + nbhh.len]);
        }
    }
}

/// One GRU step's gates for a batch: `gi` holds `W_i x` on entry and `[r | z | n]` on exit;
/// `gh = W_h h`; `bias = [b_ih, b_hh]` are added here (saving two passes over the
/// pre-activations); writes `W_hn h + b_hn` into `ghn_out` and `h'` into `out`.
fn gru_gates_fwd(
    h: usize,
    bias: [&[f32]; 2],
    gi: &mut [f32],
    gh: &[f32],
    hprev: &[f32],
    ghn_out: &mut [f32],
    out: &mut [f32],
) {
    let h3 = 3 * h;
    let rows = out.len() / h;
    #[cfg(target_arch = "x86_64")]
    if h.is_multiple_of(16) && math::v512::available() {
        assert!(
            gi.len() >= rows * h3
                && gh.len() >= rows * h3
                && hprev.len() >= rows * h
                && ghn_out.len() >= rows * h
                && bias[0].len() >= h3
                && bias[1].len() >= h3
        );
        // SAFETY: AVX-512F is present and every slice holds the rows it is indexed with.
        unsafe { gates_fwd_avx512(h, rows, bias, gi, gh, hprev, ghn_out, out) };
        return;
    }
    for bi in 0..rows {
        let g = &mut gi[bi * h3..(bi + 1) * h3];
        let gg = &gh[bi * h3..(bi + 1) * h3];
        let (gr, rest) = g.split_at_mut(h);
        let (gz, gn) = rest.split_at_mut(h);
        gru_row_fwd(
            gr,
            gz,
            gn,
            &gg[..h],
            &gg[h..2 * h],
            &gg[2 * h..],
            &hprev[bi * h..(bi + 1) * h],
            &mut ghn_out[bi * h..(bi + 1) * h],
            &mut out[bi * h..(bi + 1) * h],
            bias,
        );
    }
}

/// [`gru_gates_fwd`] on 16-lane AVX-512 vectors (`h` a multiple of 16): the same formulas as
/// [`gru_row_fwd`] with fused multiply-adds.
///
/// # Safety
/// AVX-512F must be available and the slices must hold `rows` rows (`3h` or `h` wide).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn gates_fwd_avx512(
    h: usize,
    rows: usize,
    bias: [&[f32]; 2],
    gi: &mut [f32],
    gh: &[f32],
    hprev: &[f32],
    ghn_out: &mut [f32],
    out: &mut [f32],
) {
    use math::v512;
    use std::arch::x86_64::*;
    let h3 = 3 * h;
    let (bi, bh) = (bias[0].as_ptr(), bias[1].as_ptr());
    let one = _mm512_set1_ps(1.0);
    for row in 0..rows {
        let g = gi.as_mut_ptr().add(row * h3);
        let gg = gh.as_ptr().add(row * h3);
        let hp = hprev.as_ptr().add(row * h);
        let hn_o = ghn_out.as_mut_ptr().add(row * h);
        let o = out.as_mut_ptr().add(row * h);
        let mut j = 0;
        while j < h {
            macro_rules! ld {
                ($p:expr, $off:expr) => {
                    _mm512_loadu_ps($p.add($off + j))
                };
            }
            let pr = _mm512_add_ps(
                _mm512_add_ps(ld!(g, 0), ld!(bi, 0)),
                _mm512_add_ps(ld!(gg, 0), ld!(bh, 0)),
            );
            let pz = _mm512_add_ps(
                _mm512_add_ps(ld!(g, h), ld!(bi, h)),
                _mm512_add_ps(ld!(gg, h), ld!(bh, h)),
            );
            let r = v512::sigmoid(pr);
            let z = v512::sigmoid(pz);
            let hn = _mm512_add_ps(ld!(gg, 2 * h), ld!(bh, 2 * h));
            let n = v512::tanh(_mm512_fmadd_ps(
                r,
                hn,
                _mm512_add_ps(ld!(g, 2 * h), ld!(bi, 2 * h)),
            ));
            _mm512_storeu_ps(g.add(j), r);
            _mm512_storeu_ps(g.add(h + j), z);
            _mm512_storeu_ps(g.add(2 * h + j), n);
            _mm512_storeu_ps(hn_o.add(j), hn);
            let hv = _mm512_mul_ps(z, ld!(hp, 0));
            _mm512_storeu_ps(o.add(j), _mm512_fmadd_ps(_mm512_sub_ps(one, z), n, hv));
            j += 16;
        }
    }
}

crate::multiversion! {
    /// One row of [`gru_gates_fwd`]. A function of its own so that every slice is a distinct
    /// `noalias` argument: LLVM then vectorises the loop without runtime overlap checks.
    #[allow(clippy::too_many_arguments)]
    fn gru_row_fwd(gr: &mut [f32], gz: &mut [f32], gn: &mut [f32], ghr: &[f32], ghz: &[f32], ghn: &[f32], hp: &[f32], ghn_out: &mut [f32], o: &mut [f32], bias: [&[f32]; 2]) {
        let h = o.len();
        let (gr, gz, gn, ghr, ghz, ghn, hp, ghn_out) = (&mut gr[..h], &mut gz[..h], &mut gn[..h], &ghr[..h], &ghz[..h], &ghn[..h], &hp[..h], &mut ghn_out[..h]);
        let [bi, bh] = bias;
        let (bir, biz, bin) = (&bi[..h], &bi[h..2 * h], &bi[2 * h..3 * h]);
        let (bhr, bhz, bhn) = (&bh[..h], &bh[h..2 * h], &bh[2 * h..3 * h]);
        for j in 0..h {
            let r = math::sigmoid((gr[j] + bir[j]) + (ghr[j] + bhr[j]));
            let z = math::sigmoid((gz[j] + biz[j]) + (ghz[j] + bhz[j]));
            let hn = ghn[j] + bhn[j];
            let n = math::tanh((gn[j] + bin[j]) + r * hn);
            gr[j] = r;
            gz[j] = z;
            gn[j] = n;
            ghn_out[j] = hn;
            o[j] = (1.0 - z) * n + z * hp[j];
        }
    }
}

/// Backward of one GRU step's gates: from `dh` (gradient of `h'`) and the saved `[r|z|n]`,
/// `ghn` and `hprev`, writes the pre-activation gradients of the input side `dgi` and the
/// hidden side `dgh`, and the direct part `z ⊙ dh` of the gradient of `hprev` into `dhp`.
#[allow(clippy::too_many_arguments)]
fn gru_gates_bwd(
    h: usize,
    dh: &[f32],
    gates: &[f32],
    ghn: &[f32],
    hprev: &[f32],
    dgi: &mut [f32],
    dgh: &mut [f32],
    dhp: &mut [f32],
) {
    let h3 = 3 * h;
    let rows = dh.len() / h;
    for bi in 0..rows {
        let g = &gates[bi * h3..(bi + 1) * h3];
        let (dir, rest) = dgi[bi * h3..(bi + 1) * h3].split_at_mut(h);
        let (diz, din) = rest.split_at_mut(h);
        let (dgr, rest) = dgh[bi * h3..(bi + 1) * h3].split_at_mut(h);
        let (dgz, dgn) = rest.split_at_mut(h);
        let r = bi * h..(bi + 1) * h;
        gru_row_bwd(
            &dh[r.clone()],
            [&g[..h], &g[h..2 * h], &g[2 * h..]],
            &ghn[r.clone()],
            &hprev[r.clone()],
            [dir, diz, din],
            [dgr, dgz, dgn],
            &mut dhp[r],
        );
    }
}

crate::multiversion! {
    /// One row of [`gru_gates_bwd`] (separate for the same reason as [`gru_row_fwd`]).
    fn gru_row_bwd(d: &[f32], g: [&[f32]; 3], gh: &[f32], hp: &[f32], di: [&mut [f32]; 3], dg: [&mut [f32]; 3], dp: &mut [f32]) {
        let h = d.len();
        let [gr, gz, gn] = g;
        let [dir, diz, din] = di;
        let [dgr, dgz, dgn] = dg;
        let (gr, gz, gn, gh, hp, dp) = (&gr[..h], &gz[..h], &gn[..h], &gh[..h], &hp[..h], &mut dp[..h]);
        let (dir, diz, din, dgr, dgz, dgn) = (&mut dir[..h], &mut diz[..h], &mut din[..h], &mut dgr[..h], &mut dgz[..h], &mut dgn[..h]);
        for j in 0..h {
            let (r, z, n) = (gr[j], gz[j], gn[j]);
            let dj = d[j];
            let dn = dj * (1.0 - z) * (1.0 - n * n);
            let dz = dj * (hp[j] - n) * z * (1.0 - z);
            let dr = dn * gh[j] * r * (1.0 - r);
            dir[j] = dr;
            diz[j] = dz;
            din[j] = dn;
            dgr[j] = dr;
            dgz[j] = dz;
            dgn[j] = dn * r;
            dp[j] = dj * z;
        }
    }
}

/// Whether a GRU unroll is worth splitting over two threads by batch rows.
fn gru_split(t: usize, b: usize, h: usize) -> bool {
    b >= 16 && t * b * 3 * h * h >= 1 << 25 && crate::pool::can_fork()
}

/// Raw views of a GRU forward's buffers, shared by the halves of a batch split.
#[derive(Clone, Copy)]
struct GruFwdBufs {
    gates: SendPtr,
    ghn: SendPtr,
    out: SendPtr,
    h0: SendPtr,
    mask: Option<SendPtr>,
    /// `W_hh` packed by [`pack_nt`].
    whh: SendPtr,
    bhh: SendPtr,
    bih: SendPtr,
    /// `[B, 3H]` hidden projections then `[B, H]` incoming states, per row block.
    scratch: SendPtr,
}

/// The time loop of a GRU forward for batch rows `r0..r1`.
///
/// # Safety
/// The buffers must have the sizes [`Tape::gru`] gives them, and concurrent calls must use
/// disjoint row ranges.
unsafe fn gru_fwd_rows(v: GruFwdBufs, t: usize, b: usize, h: usize, r0: usize, r1: usize) {
    use std::slice::{from_raw_parts, from_raw_parts_mut};
    let (nb, h3) = (r1 - r0, 3 * h);
    let gh = from_raw_parts_mut(v.scratch.0.add(r0 * 4 * h), nb * h3);
    let hp_buf = v.scratch.0.add(r0 * 4 * h + nb * h3);
    let whh = from_raw_parts(v.whh.0, packed_len(h3, h));
    let bhh = from_raw_parts(v.bhh.0, h3);
    let bih = from_raw_parts(v.bih.0, h3);
    for s in 0..t {
        // The incoming state: read in place from the previous output when no mask applies.
        let hp: &[f32] = if s > 0 && v.mask.is_none() {
            from_raw_parts(v.out.0.add(((s - 1) * b + r0) * h), nb * h)
        } else {
            let buf = from_raw_parts_mut(hp_buf, nb * h);
            if s == 0 {
                buf.copy_from_slice(from_raw_parts(v.h0.0.add(r0 * h), nb * h));
            } else {
                buf.copy_from_slice(from_raw_parts(v.out.0.add(((s - 1) * b + r0) * h), nb * h));
            }
            if let Some(m) = v.mask {
                let m = from_raw_parts(m.0.add(s * b + r0), nb);
                for (row, &mv) in buf.chunks_exact_mut(h).zip(m) {
                    row.iter_mut().for_each(|x| *x *= mv);
                }
            }
            buf
        };
        gemm_nt_packed(nb, h3, h, hp, whh, gh);
        gru_gates_fwd(
            h,
            [bih, bhh],
            from_raw_parts_mut(v.gates.0.add((s * b + r0) * h3), nb * h3),
            gh,
            hp,
            from_raw_parts_mut(v.ghn.0.add((s * b + r0) * h), nb * h),
            from_raw_parts_mut(v.out.0.add((s * b + r0) * h), nb * h),
        );
    }
}

/// Raw views of a GRU backward's buffers.
#[derive(Clone, Copy)]
struct GruBwdBufs {
    gout: SendPtr,
    gates: SendPtr,
    ghn: SendPtr,
    hprev: SendPtr,
    mask: Option<SendPtr>,
    /// `W_hh` packed by [`pack_nn`].
    whh: SendPtr,
    dgi: SendPtr,
    dgh: SendPtr,
    dh: SendPtr,
    tmp: SendPtr,
}

/// The BPTT loop of a GRU backward for batch rows `r0..r1`.
///
/// # Safety
/// As [`gru_fwd_rows`].
unsafe fn gru_bwd_rows(v: GruBwdBufs, t: usize, b: usize, h: usize, r0: usize, r1: usize) {
    use std::slice::{from_raw_parts, from_raw_parts_mut};
    let (nb, h3) = (r1 - r0, 3 * h);
    let dh = from_raw_parts_mut(v.dh.0.add(r0 * h), nb * h);
    let tmp = from_raw_parts_mut(v.tmp.0.add(r0 * h), nb * h);
    let whh = from_raw_parts(v.whh.0, packed_len(h, h3));
    for s in (0..t).rev() {
        let go = from_raw_parts(v.gout.0.add((s * b + r0) * h), nb * h);
        dh.iter_mut().zip(go).for_each(|(d, g)| *d += g);
        let dgh = from_raw_parts_mut(v.dgh.0.add((s * b + r0) * h3), nb * h3);
        gru_gates_bwd(
            h,
            dh,
            from_raw_parts(v.gates.0.add((s * b + r0) * h3), nb * h3),
            from_raw_parts(v.ghn.0.add((s * b + r0) * h), nb * h),
            from_raw_parts(v.hprev.0.add((s * b + r0) * h), nb * h),
            from_raw_parts_mut(v.dgi.0.add((s * b + r0) * h3), nb * h3),
            dgh,
            tmp,
        );
        // dh_prev = direct (z ⊙ dh, left in tmp) + dgh · W_hh
        gemm_nt_packed_acc(nb, h, h3, dgh, whh, tmp);
        if let Some(m) = v.mask {
            let m = from_raw_parts(m.0.add(s * b + r0), nb);
            for (row, &mv) in tmp.chunks_exact_mut(h).zip(m) {
                row.iter_mut().for_each(|x| *x *= mv);
            }
        }
        dh.copy_from_slice(tmp);
    }
}
