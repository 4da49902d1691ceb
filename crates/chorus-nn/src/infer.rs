//! The acting path: forward passes with no tape and no allocation per call.
//!
//! Acting happens at every environment step, so [`GruAgent::step`] works on caller-owned
//! buffers ([`ActBuffers`], sized once for the largest batch) and reads the weights straight from
//! [`Params`]. It computes what the tape records for the same layers (same fast activations;
//! other GEMM kernels), which `tests/infer.rs` checks within 1e-4·(1 + |y|).
//!
//! Batches of up to [`SMALL_BATCH`] rows use the dot-product GEMM path of [`sgemm`], which packs
//! nothing. Larger batches pack the four weight matrices into [`ActBuffers`] (per call and core,
//! since the weights may change between calls; about 28k values for the workload agent) and
//! run [`gemm_nt_packed`], because `matrixmultiply` would allocate a packing buffer per product:
//! so a step allocates nothing at any batch size (`tests/no_alloc.rs`).

use chorus_rng::Rng;

use crate::blas::{add_bias_rows, gemm_nt_packed, pack_nt, packed_len, sgemm};
use crate::layers::{Gru, Linear, WeightInit};
use crate::math::{self, act_inplace, Act};
use crate::params::Params;
use crate::tape::{Tape, Var};

/// `out = act(x · Wᵀ + b)` for a row-major batch `x: [rows, in]` into `out: [rows, out]`.
pub fn linear_into(p: &Params, l: &Linear, x: &[f32], out: &mut [f32], act: Act) {
    let rows = x.len() / l.inp;
    let out = &mut out[..rows * l.out];
    sgemm(
        false,
        true,
        rows,
        l.out,
        l.inp,
        1.0,
        x,
        p.get(l.weight),
        0.0,
        out,
    );
    if let Some(b) = l.bias {
        add_bias_rows(out, p.get(b));
    }
    act_inplace(out, act);
}

/// Largest batch that acts through the dot-product path (no packing); above it the weights are
/// packed into [`ActBuffers`] first.
pub const SMALL_BATCH: usize = 16;

/// Where each layer's packed weights start in one copy of [`ActBuffers::packed`] (fc1, W_ih,
/// W_hh, fc2), and the length of one copy.
fn packed_offsets(agent: &GruAgent) -> ([usize; 4], usize) {
    let (h3, hd) = (3 * agent.gru.hidden, agent.gru.hidden);
    let lens = [
        packed_len(agent.fc1.out, agent.fc1.inp),
        packed_len(h3, agent.gru.inp),
        packed_len(h3, hd),
        packed_len(agent.fc2.out, agent.fc2.inp),
    ];
    let mut offs = [0; 4];
    let mut total = 0;
    for (o, l) in offs.iter_mut().zip(lens) {
        *o = total;
        total += l;
    }
    (offs, total)
}

/// One GRU step in place: `h: [rows, H]` becomes `h'` given the input `x: [rows, I]`; `gi`
/// and `gh` are scratch of at least `rows · 3H` each.
pub fn gru_step_into(
    p: &Params,
    g: &Gru,
    x: &[f32],
    h: &mut [f32],
    gi: &mut [f32],
    gh: &mut [f32],
) {
    let hd = g.hidden;
    let rows = h.len() / hd;
    let (gi, gh) = (&mut gi[..rows * 3 * hd], &mut gh[..rows * 3 * hd]);
    sgemm(
        false,
        true,
        rows,
        3 * hd,
        g.inp,
        1.0,
        x,
        p.get(g.weight_ih),
        0.0,
        gi,
    );
    sgemm(
        false,
        true,
        rows,
        3 * hd,
        hd,
        1.0,
        h,
        p.get(g.weight_hh),
        0.0,
        gh,
    );
    gru_update(hd, gi, gh, [p.get(g.bias_ih), p.get(g.bias_hh)], h);
}

fn gru_update(hd: usize, gi: &[f32], gh: &[f32], bias: [&[f32]; 2], h: &mut [f32]) {
    let h3 = 3 * hd;
    for (bi, hr) in h.chunks_exact_mut(hd).enumerate() {
        let a = &gi[bi * h3..(bi + 1) * h3];
        let c = &gh[bi * h3..(bi + 1) * h3];
        let (ar, ac) = (
            [&a[..hd], &a[hd..2 * hd], &a[2 * hd..]],
            [&c[..hd], &c[hd..2 * hd], &c[2 * hd..]],
        );
        gru_row(ar, ac, bias, hr);
    }
}

crate::multiversion! {
    /// One row of the GRU update; every slice a separate (noalias) argument so it vectorises.
    fn gru_row(a: [&[f32]; 3], c: [&[f32]; 3], bias: [&[f32]; 2], h: &mut [f32]) {
        let n = h.len();
        let [ar, az, an] = a;
        let [cr, cz, cn] = c;
        let (ar, az, an, cr, cz, cn) = (&ar[..n], &az[..n], &an[..n], &cr[..n], &cz[..n], &cn[..n]);
        let [bi, bh] = bias;
        let (bir, biz, bin) = (&bi[..n], &bi[n..2 * n], &bi[2 * n..3 * n]);
        let (bhr, bhz, bhn) = (&bh[..n], &bh[n..2 * n], &bh[2 * n..3 * n]);
        for j in 0..n {
            let r = math::sigmoid((ar[j] + bir[j]) + (cr[j] + bhr[j]));
            let z = math::sigmoid((az[j] + biz[j]) + (cz[j] + bhz[j]));
            let nn = math::tanh((an[j] + bin[j]) + r * (cn[j] + bhn[j]));
            h[j] = (1.0 - z) * nn + z * h[j];
        }
    }
}

/// The recurrent Q-agent of workload (a): `Linear(obs → H) + act → GRUCell(H) → Linear(H → A)`.
#[derive(Clone, Copy, Debug)]
pub struct GruAgent {
    /// Input layer.
    pub fc1: Linear,
    /// Activation after the input layer (issue 3 uses ReLU; the JIM code uses none).
    pub act1: Act,
    /// Recurrent core.
    pub gru: Gru,
    /// Output head (one value per action).
    pub fc2: Linear,
}

impl GruAgent {
    /// Registers `{name}.fc1`, `{name}.gru`, `{name}.fc2` (orthogonal gain-1 linears with zero
    /// bias, PyTorch-default GRU, as the JIM code initialises `DRQNetwork`).
    pub fn new(
        p: &mut Params,
        name: &str,
        obs: usize,
        hidden: usize,
        actions: usize,
        act1: Act,
        rng: &mut Rng,
    ) -> GruAgent {
        let fc1 = Linear::new(
            p,
            &format!("{name}.fc1"),
            obs,
            hidden,
            true,
            WeightInit::Orthogonal(1.0),
            rng,
        );
        let gru = Gru::new(
            p,
            &format!("{name}.gru"),
            hidden,
            hidden,
            WeightInit::Torch,
            rng,
        );
        let fc2 = Linear::new(
            p,
            &format!("{name}.fc2"),
            hidden,
            actions,
            true,
            WeightInit::Orthogonal(1.0),
            rng,
        );
        GruAgent {
            fc1,
            act1,
            gru,
            fc2,
        }
    }

    /// Hidden size.
    pub fn hidden(&self) -> usize {
        self.gru.hidden
    }

    /// One acting step for a batch: `obs: [B, obs]`, `h: [B, H]` updated in place, `q: [B, A]`.
    /// Allocates nothing; `buf` must have been made for at least `B` rows.
    pub fn step(
        &self,
        p: &Params,
        obs: &[f32],
        h: &mut [f32],
        q: &mut [f32],
        buf: &mut ActBuffers,
    ) {
        let rows = h.len() / self.gru.hidden;
        assert!(
            rows <= buf.rows,
            "GruAgent::step: batch {rows} > buffers for {}",
            buf.rows
        );
        let (hd, h3) = (self.gru.hidden, 3 * self.gru.hidden);
        let (o, i, a) = (self.fc1.out, self.fc1.inp, self.fc2.out);
        let obs = &obs[..rows * i];
        let q = &mut q[..rows * a];
        let x1 = &mut buf.x1[..rows * o];
        let gi = &mut buf.gi[..rows * h3];
        let gh = &mut buf.gh[..rows * h3];
        // One packed copy of the weights per core: packing on the core that reads them is
        // cheaper than one copy packed before the fork and pulled across to the other core.
        let (pk1, pk2) = if rows > SMALL_BATCH {
            let (a, b) = buf.packed.split_at_mut(packed_offsets(self).1);
            (Some(a), Some(b))
        } else {
            (None, None)
        };
        // Large batches: each core takes half of the rows (rows are independent).
        if rows >= 128 && crate::pool::can_fork() {
            let m = rows / 2;
            let (o1, o2) = obs.split_at(m * i);
            let (h1, h2) = h.split_at_mut(m * hd);
            let (q1, q2) = q.split_at_mut(m * a);
            let (x11, x12) = x1.split_at_mut(m * o);
            let (gi1, gi2) = gi.split_at_mut(m * h3);
            let (gh1, gh2) = gh.split_at_mut(m * h3);
            crate::pool::join(
                || self.step_rows(p, pk1, o1, h1, q1, x11, gi1, gh1),
                || self.step_rows(p, pk2, o2, h2, q2, x12, gi2, gh2),
            );
        } else {
            self.step_rows(p, pk1, obs, h, q, x1, gi, gh);
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn step_rows(
        &self,
        p: &Params,
        packed: Option<&mut [f32]>,
        obs: &[f32],
        h: &mut [f32],
        q: &mut [f32],
        x1: &mut [f32],
        gi: &mut [f32],
        gh: &mut [f32],
    ) {
        let Some(pk) = packed else {
            linear_into(p, &self.fc1, obs, x1, self.act1);
            gru_step_into(p, &self.gru, x1, h, gi, gh);
            linear_into(p, &self.fc2, h, q, Act::None);
            return;
        };
        let (hd, h3) = (self.gru.hidden, 3 * self.gru.hidden);
        let rows = h.len() / hd;
        let (fc1, fc2, gru) = (&self.fc1, &self.fc2, &self.gru);
        let offs = packed_offsets(self).0;
        // each layer's weights are packed right before their product, so they are still in L1/L2
        let (pk_fc1, rest) = pk.split_at_mut(offs[1]);
        let (pk_ih, rest) = rest.split_at_mut(offs[2] - offs[1]);
        let (pk_hh, pk_fc2) = rest.split_at_mut(offs[3] - offs[2]);
        pack_nt(p.get(fc1.weight), fc1.out, fc1.inp, pk_fc1);
        gemm_nt_packed(rows, fc1.out, fc1.inp, obs, pk_fc1, x1);
        if let Some(b) = fc1.bias {
            add_bias_rows(x1, p.get(b));
        }
        act_inplace(x1, self.act1);
        pack_nt(p.get(gru.weight_ih), h3, gru.inp, pk_ih);
        gemm_nt_packed(rows, h3, gru.inp, x1, pk_ih, gi);
        pack_nt(p.get(gru.weight_hh), h3, hd, pk_hh);
        gemm_nt_packed(rows, h3, hd, h, pk_hh, gh);
        let bias = [p.get(gru.bias_ih), p.get(gru.bias_hh)];
        gru_update(hd, gi, gh, bias, h);
        pack_nt(p.get(fc2.weight), fc2.out, fc2.inp, pk_fc2);
        gemm_nt_packed(rows, fc2.out, fc2.inp, h, pk_fc2, q);
        if let Some(b) = fc2.bias {
            add_bias_rows(q, p.get(b));
        }
    }

    /// The whole-sequence forward on a tape: `obs: [T, B, obs]`, `h0: [B, H]` -> `[T, B, A]`.
    pub fn forward_seq(&self, t: &mut Tape, p: &Params, obs: Var, h0: Var) -> Var {
        let x = self.fc1.forward(t, p, obs, self.act1);
        let hs = self.gru.forward(t, p, x, h0, None);
        self.fc2.forward(t, p, hs, Act::None)
    }
}

/// Scratch for [`GruAgent::step`], sized once for a maximum batch.
#[derive(Clone, Debug)]
pub struct ActBuffers {
    rows: usize,
    x1: Vec<f32>,
    gi: Vec<f32>,
    gh: Vec<f32>,
    /// The agent's weights packed for [`gemm_nt_packed`], one copy per core (large batches
    /// only).
    packed: Vec<f32>,
}

impl ActBuffers {
    /// Buffers for batches of up to `max_rows`.
    pub fn new(agent: &GruAgent, max_rows: usize) -> ActBuffers {
        let h3 = 3 * agent.gru.hidden;
        ActBuffers {
            rows: max_rows,
            x1: vec![0.0; max_rows * agent.fc1.out],
            gi: vec![0.0; max_rows * h3],
            gh: vec![0.0; max_rows * h3],
            packed: if max_rows > SMALL_BATCH {
                vec![0.0; 2 * packed_offsets(agent).1]
            } else {
                Vec::new()
            },
        }
    }
}
