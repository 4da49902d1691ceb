//! Reverse-mode differentiation over a tape of coarse, fused ops.
//!
//! A [`Tape`] records one forward pass: every op writes its output into a bump arena (one
//! `Vec<f32>`), appends a small `Copy` record of its inputs, and returns a [`Var`] handle.
//! [`Tape::backward`] walks the records in reverse and accumulates gradients into a second arena
//! laid out like the first, then adds the gradients of parameter leaves into
//! [`Params::grad`]. [`Tape::reset`] rewinds both arenas without freeing them, so a training
//! loop that records the same graph every iteration allocates nothing after its first one.
//!
//! Ops are deliberately coarse: a linear layer is one GEMM plus bias and activation, a whole GRU
//! unroll is one op with its own BPTT (big input/weight GEMMs over all time steps at once, only
//! the `h · W_hhᵀ` product inside the time loop), layer norm, softmax/log-softmax, NLL,
//! Gumbel-softmax and entropy are single fused passes. Composite models (the QMIX mixer, the
//! language model of thesis Fig. B.2, PPO losses) are written as ordinary forward code over these
//! ops and get their backward for free.
//!
//! Gradients flow only where needed: a node "requires grad" iff some input does (parameter
//! leaves do, inputs and [`Tape::detach`]ed values do not), so a target network run on the same
//! tape from [`Tape::constant_param`] leaves costs a forward pass only.
//!
//! Differences from PyTorch, on purpose:
//! - [`Tape::nll`] / [`Tape::cross_entropy`] return 0 (not NaN) when every target is ignored,
//!   so an all-padding language batch cannot poison the parameters;
//! - [`Tape::gumbel_softmax`] draws its noise from the caller's [`Rng`] (reproducible from the
//!   experiment seed), not from torch's global generator;
//! - activations use the fast approximations of [`crate::math`] (within 1e-6 relative of libm),
//!   so values agree with PyTorch to float rounding, not bit for bit (the fixtures in
//!   `tests/torch_fixtures.rs` check 2e-6 on values, 2e-5 on gradients).
//!
//! Conventions: shapes are row-major with up to four dims; "rows" means all dims but the last.
//! [`Tape::reshape`], [`Tape::rows`] (first-axis slices) and [`Tape::detach`] are zero-copy
//! views sharing their source's buffers.

use crate::blas::{
    add_bias_rows, add_colsum, axpy1, gemm_nt_packed, gemm_nt_packed_acc, pack_nn, pack_nt,
    packed_len, sgemm,
};
use crate::math::{self, act_inplace, Act};
use crate::params::{ParamId, Params};
use crate::pool::SendPtr;

/// Elementwise passes longer than this are split over both cores.
const PAR_ELEMS: usize = 1 << 16;
use chorus_rng::Rng;

/// Handle to a value recorded on a [`Tape`] (valid until the next [`Tape::reset`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var(u32);

/// Handle to a list of integer ids (tokens, actions, targets) stored on a [`Tape`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ids {
    start: u32,
    len: u32,
}

impl Ids {
    /// Number of ids.
    pub fn len(&self) -> usize {
        self.len as usize
    }
    /// Whether the list is empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Row-major shape with at most four dimensions (stored inline: recording never allocates).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    d: [usize; 4],
    n: u8,
}

impl Shape {
    /// A shape from its dims (1 to 4 of them).
    pub fn new(dims: &[usize]) -> Shape {
        assert!(
            !dims.is_empty() && dims.len() <= 4,
            "shape {dims:?}: 1 to 4 dims"
        );
        let mut d = [1; 4];
        d[..dims.len()].copy_from_slice(dims);
        Shape {
            d,
            n: dims.len() as u8,
        }
    }
    /// The dims.
    pub fn dims(&self) -> &[usize] {
        &self.d[..self.n as usize]
    }
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.dims().iter().product()
    }
    /// Size of the last dim.
    pub fn last(&self) -> usize {
        self.d[self.n as usize - 1]
    }
    /// Product of all dims but the last.
    pub fn rows(&self) -> usize {
        let l = self.last();
        self.numel().checked_div(l).unwrap_or(0)
    }
    /// Same shape with the last dim replaced.
    pub fn with_last(&self, l: usize) -> Shape {
        let mut s = *self;
        s.d[s.n as usize - 1] = l;
        s
    }
}

#[derive(Clone, Copy, Debug)]
struct Node {
    off: usize,
    len: usize,
    shape: Shape,
    req: bool,
}

/// Elementwise unary functions.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Un {
    Act(Act),
    Softplus,
    Abs,
    Exp,
    Log,
    Square,
    Affine(f32, f32),
    Clamp(f32, f32),
}

/// Elementwise binary functions (`b` of the same shape, one value per row, or one scalar).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Bin {
    Add,
    Sub,
    Mul,
    Min,
    Max,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Bcast {
    Same,
    PerRow,
    Scalar,
}

#[derive(Clone, Copy, Debug)]
enum Op {
    Leaf {
        param: Option<usize>,
    },
    View,
    Linear {
        x: Var,
        w: Var,
        b: Option<Var>,
        act: Act,
    },
    MatMul {
        a: Var,
        b: Var,
        ta: bool,
        tb: bool,
        m: usize,
        n: usize,
        k: usize,
    },
    Bmm {
        a: Var,
        b: Var,
        g: usize,
        m: usize,
        n: usize,
        k: usize,
    },
    Unary {
        x: Var,
        f: Un,
    },
    Binary {
        a: Var,
        b: Var,
        f: Bin,
        bc: Bcast,
    },
    Concat {
        start: usize,
        count: usize,
    },
    SliceLast {
        x: Var,
        start: usize,
    },
    Sum {
        x: Var,
        mean: bool,
    },
    SumLast {
        x: Var,
    },
    Softmax {
        x: Var,
        log: bool,
    },
    Nll {
        logp: Var,
        ids: Ids,
        ignore: Option<u32>,
        count: usize,
    },
    Gather {
        x: Var,
        ids: Ids,
    },
    GatherRows {
        x: Var,
        ids: Ids,
    },
    Gumbel {
        logits: Var,
        tau: Option<Var>,
        tau_c: f32,
        soft: usize,
    },
    Normalize {
        x: Var,
        norms: usize,
    },
    LayerNorm {
        x: Var,
        w: Var,
        b: Var,
        stats: usize,
    },
    Entropy {
        x: Var,
        probs: usize,
    },
    Huber {
        a: Var,
        b: Var,
        delta: f32,
    },
    Mse {
        a: Var,
        b: Var,
    },
    QmixMix {
        q: Var,
        hyp: Var,
        b2: Var,
        n: usize,
        e: usize,
        hid: usize,
    },
    MaskedMean {
        x: Var,
        m: Var,
        total: f32,
    },
    Gru(GruRec),
}

#[derive(Clone, Copy, Debug)]
struct GruRec {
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

/// A recorded forward pass with its arenas (see the module docs).
#[derive(Default)]
pub struct Tape {
    vals: Vec<f32>,
    grads: Vec<f32>,
    top: usize,
    nodes: Vec<Node>,
    ops: Vec<Op>,
    ints: Vec<u32>,
    vars: Vec<Var>,
    scratch: Vec<f32>,
    scratch2: Vec<f32>,
    /// `W_hh` packed for [`gemm_nt_packed`] once per GRU unroll (forward or backward), so the
    /// per-step recurrent products skip packing and allocate nothing.
    packed: Vec<f32>,
    frozen: bool,
}

impl Tape {
    /// An empty tape; arenas grow on first use and are then reused.
    pub fn new() -> Tape {
        Tape::default()
    }

    /// Forgets the recorded graph, keeping every buffer for the next pass.
    pub fn reset(&mut self) {
        self.top = 0;
        self.nodes.clear();
        self.ops.clear();
        self.ints.clear();
        self.vars.clear();
        self.frozen = false;
    }

    /// Floats currently reserved by the value arena (for allocation tests and sizing).
    pub fn arena_capacity(&self) -> usize {
        self.vals.capacity()
    }

    // ---------------------------------------------------------------- bookkeeping

    fn raw(&mut self, len: usize) -> usize {
        let off = self.top;
        // Keep every buffer 16-float aligned so GEMM rows start on cache lines.
        self.top += len.div_ceil(16) * 16;
        if self.top > self.vals.len() {
            self.vals.resize(self.top, 0.0);
        }
        off
    }

    fn push(&mut self, shape: Shape, req: bool, op: Op) -> Var {
        let len = shape.numel();
        let off = self.raw(len);
        self.push_at(off, shape, req, op)
    }

    fn push_at(&mut self, off: usize, shape: Shape, req: bool, op: Op) -> Var {
        let len = shape.numel();
        self.nodes.push(Node {
            off,
            len,
            shape,
            req,
        });
        self.ops.push(op);
        Var(self.nodes.len() as u32 - 1)
    }

    fn node(&self, v: Var) -> Node {
        self.nodes[v.0 as usize]
    }

    /// Shape of a value.
    pub fn shape(&self, v: Var) -> Shape {
        self.node(v).shape
    }

    /// Whether gradients flow into `v`.
    pub fn requires_grad(&self, v: Var) -> bool {
        self.node(v).req
    }

    /// The value of `v`.
    pub fn value(&self, v: Var) -> &[f32] {
        let n = self.node(v);
        &self.vals[n.off..n.off + n.len]
    }

    /// The gradient of the last [`Tape::backward`] with respect to `v` (zeros if none flowed).
    pub fn grad(&self, v: Var) -> &[f32] {
        let n = self.node(v);
        if !n.req || self.grads.len() < n.off + n.len {
            return &[];
        }
        &self.grads[n.off..n.off + n.len]
    }

    /// The ids behind a handle.
    pub fn ids_slice(&self, ids: Ids) -> &[u32] {
        &self.ints[ids.start as usize..(ids.start + ids.len) as usize]
    }

    /// Mutable access to the output buffer of `out` and read access to everything before it.
    fn split(&mut self, out: Var) -> (&[f32], &mut [f32]) {
        let n = self.nodes[out.0 as usize];
        let (lo, hi) = self.vals.split_at_mut(n.off);
        (lo, &mut hi[..n.len])
    }

    fn r(&self, v: Var) -> std::ops::Range<usize> {
        let n = self.node(v);
        n.off..n.off + n.len
    }

    // ---------------------------------------------------------------- leaves

    /// A constant input (observations, targets, masks); copied into the arena.
    pub fn input(&mut self, data: &[f32], dims: &[usize]) -> Var {
        let s = Shape::new(dims);
        assert_eq!(
            s.numel(),
            data.len(),
            "input: {dims:?} vs {} values",
            data.len()
        );
        let v = self.push(s, false, Op::Leaf { param: None });
        let r = self.r(v);
        self.vals[r].copy_from_slice(data);
        v
    }

    /// A constant filled with `value`.
    pub fn full(&mut self, dims: &[usize], value: f32) -> Var {
        let v = self.push(Shape::new(dims), false, Op::Leaf { param: None });
        let r = self.r(v);
        self.vals[r].fill(value);
        v
    }

    /// A trainable leaf holding a copy of parameter `id`; [`Tape::backward`] adds its gradient
    /// into `params.grad`.
    pub fn param(&mut self, params: &Params, id: ParamId) -> Var {
        let req = !self.frozen;
        self.param_impl(params, id, id, req)
    }

    /// While set, [`Tape::param`] records constant leaves: run a target network's forward
    /// with the same layer code and no gradient bookkeeping. Cleared by [`Tape::reset`].
    pub fn set_frozen(&mut self, frozen: bool) {
        self.frozen = frozen;
    }

    /// Whether [`Tape::param`] currently records trainable leaves (see [`Tape::set_frozen`]).
    pub fn param_trainable(&self) -> bool {
        !self.frozen
    }

    /// Like [`Tape::param`] but without gradient (target networks, frozen modules).
    pub fn constant_param(&mut self, params: &Params, id: ParamId) -> Var {
        self.param_impl(params, id, id, false)
    }

    /// One leaf over the consecutive tensors `first..=last`, seen as a matrix with the rows of
    /// all of them (they must share their trailing dims): fuses several layers that read the
    /// same input into one GEMM, e.g. the four QMIX hypernetworks.
    pub fn param_rows(&mut self, params: &Params, first: ParamId, last: ParamId, req: bool) -> Var {
        self.param_impl(params, first, last, req)
    }

    fn param_impl(&mut self, params: &Params, first: ParamId, last: ParamId, req: bool) -> Var {
        let range = params.range(first, last);
        let fi = params.info(first);
        let shape = if first == last {
            Shape::new(&fi.shape)
        } else {
            let cols: usize = fi.shape[1..].iter().product();
            assert!(
                cols > 0 && range.len().is_multiple_of(cols),
                "param_rows: incompatible tensors"
            );
            Shape::new(&[range.len() / cols, cols])
        };
        let v = self.push(
            shape,
            req,
            Op::Leaf {
                param: if req { Some(range.start) } else { None },
            },
        );
        let r = self.r(v);
        self.vals[r].copy_from_slice(&params.data[range]);
        v
    }

    /// Stores integer ids (tokens, actions, class targets) for the ops that take [`Ids`].
    pub fn ids(&mut self, ids: &[u32]) -> Ids {
        let start = self.ints.len() as u32;
        self.ints.extend_from_slice(ids);
        Ids {
            start,
            len: ids.len() as u32,
        }
    }

    /// Stores ids given as floats (PyTorch fixtures store targets as floats).
    pub fn ids_from_f32(&mut self, ids: &[f32]) -> Ids {
        let start = self.ints.len() as u32;
        self.ints.extend(ids.iter().map(|&v| v as u32));
        Ids {
            start,
            len: ids.len() as u32,
        }
    }

    /// Index of the largest entry of every row (first one on ties); not differentiable.
    pub fn argmax(&mut self, x: Var) -> Ids {
        let n = self.node(x);
        let c = n.shape.last();
        let start = self.ints.len() as u32;
        for r in 0..n.shape.rows() {
            let row = &self.vals[n.off + r * c..n.off + (r + 1) * c];
            let mut best = 0;
            for (j, &v) in row.iter().enumerate() {
                if v > row[best] {
                    best = j;
                }
            }
            self.ints.push(best as u32);
        }
        Ids {
            start,
            len: n.shape.rows() as u32,
        }
    }

    // ---------------------------------------------------------------- views

    /// The same buffer with another shape (same number of elements).
    pub fn reshape(&mut self, x: Var, dims: &[usize]) -> Var {
        let n = self.node(x);
        let s = Shape::new(dims);
        assert_eq!(s.numel(), n.len, "reshape {:?} -> {dims:?}", n.shape.dims());
        self.push_at(n.off, s, n.req, Op::View)
    }

    /// The sub-tensor `x[start..end]` along the first axis (contiguous, zero-copy).
    pub fn rows(&mut self, x: Var, start: usize, end: usize) -> Var {
        let n = self.node(x);
        let d0 = n.shape.dims()[0];
        assert!(start <= end && end <= d0, "rows {start}..{end} of {d0}");
        let per = n.len.checked_div(d0).unwrap_or(0);
        let mut s = n.shape;
        s.d[0] = end - start;
        self.push_at(n.off + start * per, s, n.req, Op::View)
    }

    /// The same values with gradients stopped (PyTorch's `.detach()`).
    pub fn detach(&mut self, x: Var) -> Var {
        let n = self.node(x);
        self.push_at(n.off, n.shape, false, Op::View)
    }

    // ---------------------------------------------------------------- dense layers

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

    // ---------------------------------------------------------------- elementwise

    fn unary(&mut self, x: Var, f: Un) -> Var {
        let n = self.node(x);
        let y = self.push(n.shape, n.req, Op::Unary { x, f });
        let rx = self.r(x);
        let (lo, out) = self.split(y);
        let xv = &lo[rx];
        match f {
            Un::Act(a) => {
                out.copy_from_slice(xv);
                act_inplace(out, a);
            }
            Un::Softplus => math::softplus_slice(xv, out),
            Un::Exp => math::exp_slice(xv, out),
            Un::Abs => out.iter_mut().zip(xv).for_each(|(o, x)| *o = x.abs()),
            Un::Log => out.iter_mut().zip(xv).for_each(|(o, x)| *o = x.ln()),
            Un::Square => out.iter_mut().zip(xv).for_each(|(o, x)| *o = x * x),
            Un::Affine(a, b) => out.iter_mut().zip(xv).for_each(|(o, x)| *o = a * x + b),
            Un::Clamp(lo, hi) => out
                .iter_mut()
                .zip(xv)
                .for_each(|(o, x)| *o = x.clamp(lo, hi)),
        }
        y
    }

    /// `max(x, 0)`.
    pub fn relu(&mut self, x: Var) -> Var {
        self.unary(x, Un::Act(Act::Relu))
    }
    /// Hyperbolic tangent.
    pub fn tanh(&mut self, x: Var) -> Var {
        self.unary(x, Un::Act(Act::Tanh))
    }
    /// Logistic sigmoid.
    pub fn sigmoid(&mut self, x: Var) -> Var {
        self.unary(x, Un::Act(Act::Sigmoid))
    }
    /// ELU with alpha 1.
    pub fn elu(&mut self, x: Var) -> Var {
        self.unary(x, Un::Act(Act::Elu))
    }
    /// `ln(1 + e^x)`.
    pub fn softplus(&mut self, x: Var) -> Var {
        self.unary(x, Un::Softplus)
    }
    /// `|x|` (QMIX's monotonic mixing weights); the gradient at 0 is 0, as in PyTorch.
    pub fn abs(&mut self, x: Var) -> Var {
        self.unary(x, Un::Abs)
    }
    /// `e^x`.
    pub fn exp(&mut self, x: Var) -> Var {
        self.unary(x, Un::Exp)
    }
    /// Natural logarithm.
    pub fn log(&mut self, x: Var) -> Var {
        self.unary(x, Un::Log)
    }
    /// `x²`.
    pub fn square(&mut self, x: Var) -> Var {
        self.unary(x, Un::Square)
    }
    /// `s · x`.
    pub fn scale(&mut self, x: Var, s: f32) -> Var {
        self.unary(x, Un::Affine(s, 0.0))
    }
    /// `a · x + b` with constants `a`, `b`.
    pub fn affine(&mut self, x: Var, a: f32, b: f32) -> Var {
        self.unary(x, Un::Affine(a, b))
    }
    /// `min(max(x, lo), hi)`; the gradient passes where `lo ≤ x ≤ hi` (PyTorch's rule).
    pub fn clamp(&mut self, x: Var, lo: f32, hi: f32) -> Var {
        self.unary(x, Un::Clamp(lo, hi))
    }

    fn binary(&mut self, a: Var, b: Var, f: Bin) -> Var {
        let (na, nb) = (self.node(a), self.node(b));
        let bc = if nb.len == na.len {
            Bcast::Same
        } else if nb.len == 1 {
            Bcast::Scalar
        } else if nb.len == na.shape.rows() {
            Bcast::PerRow
        } else {
            panic!(
                "elementwise op: shapes {:?} and {:?} do not broadcast",
                na.shape.dims(),
                nb.shape.dims()
            );
        };
        let y = self.push(na.shape, na.req || nb.req, Op::Binary { a, b, f, bc });
        let (ra, rb) = (self.r(a), self.r(b));
        let c = na.shape.last().max(1);
        let (lo, out) = self.split(y);
        let (av, bv) = (&lo[ra], &lo[rb]);
        let op = |x: f32, y: f32| match f {
            Bin::Add => x + y,
            Bin::Sub => x - y,
            Bin::Mul => x * y,
            Bin::Min => x.min(y),
            Bin::Max => x.max(y),
        };
        match bc {
            Bcast::Same => out
                .iter_mut()
                .zip(av.iter().zip(bv))
                .for_each(|(o, (&x, &y))| *o = op(x, y)),
            Bcast::Scalar => out.iter_mut().zip(av).for_each(|(o, &x)| *o = op(x, bv[0])),
            Bcast::PerRow => {
                for ((orow, arow), &y) in out.chunks_exact_mut(c).zip(av.chunks_exact(c)).zip(bv) {
                    orow.iter_mut().zip(arow).for_each(|(o, &x)| *o = op(x, y));
                }
            }
        }
        y
    }

    /// `a + b` (`b` of `a`'s size, one value per row of `a`, or a single value).
    pub fn add(&mut self, a: Var, b: Var) -> Var {
        self.binary(a, b, Bin::Add)
    }
    /// `a - b` (broadcasting like [`Tape::add`]).
    pub fn sub(&mut self, a: Var, b: Var) -> Var {
        self.binary(a, b, Bin::Sub)
    }
    /// `a ⊙ b` (broadcasting like [`Tape::add`]); also applies constant masks.
    pub fn mul(&mut self, a: Var, b: Var) -> Var {
        self.binary(a, b, Bin::Mul)
    }
    /// Elementwise minimum (gradient to `a` on ties, like `torch.min`).
    pub fn minimum(&mut self, a: Var, b: Var) -> Var {
        self.binary(a, b, Bin::Min)
    }
    /// Elementwise maximum (gradient to `a` on ties).
    pub fn maximum(&mut self, a: Var, b: Var) -> Var {
        self.binary(a, b, Bin::Max)
    }

    // ---------------------------------------------------------------- structure

    /// Concatenation along the last dim of tensors with equal leading dims.
    pub fn concat(&mut self, parts: &[Var]) -> Var {
        assert!(!parts.is_empty(), "concat of nothing");
        let rows = self.node(parts[0]).shape.rows();
        let mut total = 0;
        let mut req = false;
        for &p in parts {
            let n = self.node(p);
            assert_eq!(n.shape.rows(), rows, "concat: leading dims differ");
            total += n.shape.last();
            req |= n.req;
        }
        let start = self.vars.len();
        self.vars.extend_from_slice(parts);
        let shape = self.node(parts[0]).shape.with_last(total);
        let y = self.push(
            shape,
            req,
            Op::Concat {
                start,
                count: parts.len(),
            },
        );
        let mut col = 0;
        for pi in 0..parts.len() {
            let p = self.vars[start + pi];
            let n = self.node(p);
            let c = n.shape.last();
            let ny = self.node(y);
            let (lo, hi) = self.vals.split_at_mut(ny.off);
            let src = &lo[n.off..n.off + n.len];
            for r in 0..rows {
                hi[r * total + col..r * total + col + c].copy_from_slice(&src[r * c..(r + 1) * c]);
            }
            col += c;
        }
        y
    }

    /// Columns `start..start + len` of the last dim (use several for a split).
    pub fn slice_last(&mut self, x: Var, start: usize, len: usize) -> Var {
        let n = self.node(x);
        let c = n.shape.last();
        assert!(start + len <= c, "slice_last {start}+{len} of {c}");
        let y = self.push(n.shape.with_last(len), n.req, Op::SliceLast { x, start });
        let rows = n.shape.rows();
        let (lo, out) = self.split(y);
        let src = &lo[n.off..n.off + n.len];
        for r in 0..rows {
            out[r * len..(r + 1) * len].copy_from_slice(&src[r * c + start..r * c + start + len]);
        }
        y
    }

    /// Rows of `x` (seen as `[R, F]`) picked by `ids`: embedding lookup, or selecting each
    /// sequence's last valid GRU output.
    pub fn gather_rows(&mut self, x: Var, ids: Ids) -> Var {
        let n = self.node(x);
        let (rcount, f) = (n.shape.rows(), n.shape.last());
        let y = self.push(
            Shape::new(&[ids.len(), f]),
            n.req,
            Op::GatherRows { x, ids },
        );
        let ny = self.node(y);
        let (lo, hi) = self.vals.split_at_mut(ny.off);
        for (k, &id) in self.ints[ids.start as usize..(ids.start + ids.len) as usize]
            .iter()
            .enumerate()
        {
            let id = id as usize;
            assert!(id < rcount, "gather_rows: id {id} >= {rcount}");
            hi[k * f..(k + 1) * f].copy_from_slice(&lo[n.off + id * f..n.off + (id + 1) * f]);
        }
        y
    }

    /// Embedding lookup: rows of the table `[V, E]` for each token -> `[N, E]`.
    pub fn embedding(&mut self, table: Var, ids: Ids) -> Var {
        self.gather_rows(table, ids)
    }

    /// `x[r, ids[r]]` for every row `r` of `x` -> `[rows]` (Q of the taken action, log-prob
    /// of the sampled action).
    pub fn gather(&mut self, x: Var, ids: Ids) -> Var {
        let n = self.node(x);
        let (rows, c) = (n.shape.rows(), n.shape.last());
        assert_eq!(ids.len(), rows, "gather: {} ids for {rows} rows", ids.len());
        let y = self.push(Shape::new(&[rows]), n.req, Op::Gather { x, ids });
        let ny = self.node(y);
        let (lo, hi) = self.vals.split_at_mut(ny.off);
        for (r, &id) in self.ints[ids.start as usize..(ids.start + ids.len) as usize]
            .iter()
            .enumerate()
        {
            let id = id as usize;
            assert!(id < c, "gather: id {id} >= {c}");
            hi[r] = lo[n.off + r * c + id];
        }
        y
    }

    // ---------------------------------------------------------------- reductions

    /// Sum of all elements -> `[1]`.
    pub fn sum(&mut self, x: Var) -> Var {
        self.reduce(x, false)
    }
    /// Mean of all elements -> `[1]`.
    pub fn mean(&mut self, x: Var) -> Var {
        self.reduce(x, true)
    }
    fn reduce(&mut self, x: Var, mean: bool) -> Var {
        let n = self.node(x);
        let y = self.push(Shape::new(&[1]), n.req, Op::Sum { x, mean });
        let s: f64 = self.value(x).iter().map(|&v| v as f64).sum();
        let r = self.r(y);
        self.vals[r][0] = if mean {
            (s / n.len.max(1) as f64) as f32
        } else {
            s as f32
        };
        y
    }

    /// Sum over the last dim -> the leading dims.
    pub fn sum_last(&mut self, x: Var) -> Var {
        let n = self.node(x);
        let c = n.shape.last();
        let rows = n.shape.rows();
        let y = self.push(Shape::new(&[rows]), n.req, Op::SumLast { x });
        let (lo, out) = self.split(y);
        for (o, row) in out
            .iter_mut()
            .zip(lo[n.off..n.off + n.len].chunks_exact(c.max(1)))
        {
            *o = row.iter().sum();
        }
        y
    }

    /// `Σ x·m / Σ m` with a constant 0/1 mask `m` of `x`'s size (mean over valid entries of a
    /// padded batch; 0 when nothing is valid).
    pub fn masked_mean(&mut self, x: Var, m: Var) -> Var {
        let (nx, nm) = (self.node(x), self.node(m));
        assert_eq!(nx.len, nm.len, "masked_mean: mask size");
        let total: f64 = self.value(m).iter().map(|&v| v as f64).sum();
        let s: f64 = self
            .value(x)
            .iter()
            .zip(self.value(m))
            .map(|(&a, &b)| (a * b) as f64)
            .sum();
        let y = self.push(
            Shape::new(&[1]),
            nx.req,
            Op::MaskedMean {
                x,
                m,
                total: total as f32,
            },
        );
        let r = self.r(y);
        self.vals[r][0] = if total > 0.0 { (s / total) as f32 } else { 0.0 };
        y
    }

    // ---------------------------------------------------------------- probabilities

    /// Softmax over the last dim.
    pub fn softmax(&mut self, x: Var) -> Var {
        self.softmax_impl(x, false)
    }
    /// Log-softmax over the last dim.
    pub fn log_softmax(&mut self, x: Var) -> Var {
        self.softmax_impl(x, true)
    }
    fn softmax_impl(&mut self, x: Var, log: bool) -> Var {
        let n = self.node(x);
        let c = n.shape.last();
        let y = self.push(n.shape, n.req, Op::Softmax { x, log });
        let (lo, out) = self.split(y);
        for (orow, xrow) in out
            .chunks_exact_mut(c)
            .zip(lo[n.off..n.off + n.len].chunks_exact(c))
        {
            softmax_row(xrow, orow, log);
        }
        y
    }

    /// Mean negative log-likelihood of `logp: [N, C]` (log-probabilities) at `targets`, over
    /// the targets that are not `ignore` (PyTorch's `nll_loss(ignore_index=..)`, mean
    /// reduction). When every target is ignored the loss is 0 (PyTorch returns NaN).
    pub fn nll(&mut self, logp: Var, targets: Ids, ignore: Option<u32>) -> Var {
        let n = self.node(logp);
        let (rows, c) = (n.shape.rows(), n.shape.last());
        assert_eq!(
            targets.len(),
            rows,
            "nll: {} targets for {rows} rows",
            targets.len()
        );
        let mut s = 0.0f64;
        let mut count = 0;
        for (r, &t) in self.ids_slice(targets).iter().enumerate() {
            if Some(t) == ignore {
                continue;
            }
            assert!((t as usize) < c, "nll: target {t} >= {c}");
            s -= self.vals[n.off + r * c + t as usize] as f64;
            count += 1;
        }
        let y = self.push(
            Shape::new(&[1]),
            n.req,
            Op::Nll {
                logp,
                ids: targets,
                ignore,
                count,
            },
        );
        let r = self.r(y);
        self.vals[r][0] = if count > 0 {
            (s / count as f64) as f32
        } else {
            0.0
        };
        y
    }

    /// Cross-entropy of raw `logits` at `targets` (log-softmax then [`Tape::nll`]).
    pub fn cross_entropy(&mut self, logits: Var, targets: Ids, ignore: Option<u32>) -> Var {
        let lp = self.log_softmax(logits);
        self.nll(lp, targets, ignore)
    }

    /// Entropy `-Σ p log p` of the categorical distribution with these logits, per row.
    pub fn entropy(&mut self, logits: Var) -> Var {
        let n = self.node(logits);
        let (rows, c) = (n.shape.rows(), n.shape.last());
        let probs = self.raw(n.len);
        let y = self.push(Shape::new(&[rows]), n.req, Op::Entropy { x: logits, probs });
        let ny = self.node(y);
        let (lo, hi) = self.vals.split_at_mut(ny.off);
        let (lo, pbuf) = lo.split_at_mut(probs);
        for r in 0..rows {
            let xr = &lo[n.off + r * c..n.off + (r + 1) * c];
            let pr = &mut pbuf[r * c..(r + 1) * c];
            softmax_row(xr, pr, false);
            let m = xr.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let lse = m + xr.iter().map(|&v| math::exp(v - m)).sum::<f32>().ln();
            hi[r] = pr.iter().zip(xr).map(|(&p, &x)| -p * (x - lse)).sum();
        }
        y
    }

    /// Straight-through hard Gumbel-softmax (PyTorch `gumbel_softmax(hard=True)`): the value is
    /// the one-hot argmax of `softmax((logits + g) / τ)` with Gumbel noise `g` drawn from `rng`;
    /// the gradient is that of the soft sample. `tau` is either a per-row learned temperature
    /// `[N, 1]`/`[N]` (thesis: `τ = 1/(softplus(Linear(h)) + 0.5)`) or the constant `tau_c`.
    /// `hard = false` returns the soft sample itself.
    pub fn gumbel_softmax(
        &mut self,
        logits: Var,
        tau: Option<Var>,
        tau_c: f32,
        hard: bool,
        rng: &mut Rng,
    ) -> Var {
        let n = self.node(logits);
        let (rows, c) = (n.shape.rows(), n.shape.last());
        if let Some(t) = tau {
            assert_eq!(
                self.node(t).len,
                rows,
                "gumbel_softmax: one temperature per row"
            );
        }
        let req = n.req || tau.is_some_and(|t| self.node(t).req);
        // soft: [u = (logits+g)/τ | y_soft], 2·N·C floats
        let soft = self.raw(2 * n.len);
        for k in 0..n.len {
            let u = rng.f64().max(1e-300);
            let g = -(-(u.ln())).ln();
            self.vals[soft + k] = g as f32;
        }
        for r in 0..rows {
            let t = match tau {
                Some(tv) => self.vals[self.node(tv).off + r],
                None => tau_c,
            };
            for j in 0..c {
                let k = r * c + j;
                self.vals[soft + k] = (self.vals[n.off + k] + self.vals[soft + k]) / t;
            }
            let (a, b) = self.vals.split_at_mut(soft + n.len);
            softmax_row(
                &a[soft + r * c..soft + (r + 1) * c],
                &mut b[r * c..(r + 1) * c],
                false,
            );
        }
        let y = self.push(
            n.shape,
            req,
            Op::Gumbel {
                logits,
                tau,
                tau_c,
                soft,
            },
        );
        let ny = self.node(y);
        let (lo, out) = self.vals.split_at_mut(ny.off);
        let ys = &lo[soft + n.len..soft + 2 * n.len];
        for r in 0..rows {
            let row = &ys[r * c..(r + 1) * c];
            let o = &mut out[r * c..(r + 1) * c];
            if hard {
                let mut best = 0;
                for j in 1..c {
                    if row[j] > row[best] {
                        best = j;
                    }
                }
                o.fill(0.0);
                o[best] = 1.0;
            } else {
                o.copy_from_slice(row);
            }
        }
        y
    }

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

    /// Symmetric CLIP loss `(CE(s, diag) + CE(sᵀ, diag)) / 2` with `s = cos(a_i, b_j) · temp`.
    pub fn clip_loss(&mut self, a: Var, b: Var, temperature: f32) -> Var {
        let n = self.node(a).shape.rows();
        let an = self.normalize(a, 1e-8);
        let bn = self.normalize(b, 1e-8);
        let cos = self.matmul(an, bn, false, true);
        let s = self.scale(cos, temperature);
        let diag: Ids = {
            let start = self.ints.len() as u32;
            self.ints.extend(0..n as u32);
            Ids {
                start,
                len: n as u32,
            }
        };
        let l1 = self.cross_entropy(s, diag, None);
        let cos_t = self.matmul(bn, an, false, true);
        let st = self.scale(cos_t, temperature);
        let l2 = self.cross_entropy(st, diag, None);
        let tot = self.add(l1, l2);
        self.scale(tot, 0.5)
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
        for r in 0..rows {
            let xr = &lo[n.off + r * c..n.off + (r + 1) * c];
            let mean = xr.iter().sum::<f32>() / c as f32;
            let var = xr.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / c as f32;
            let rstd = 1.0 / (var + eps).sqrt();
            let o = &mut out[r * c..(r + 1) * c];
            for j in 0..c {
                o[j] = (xr[j] - mean) * rstd * lo[rw.start + j] + lo[rb.start + j];
            }
            lo_set(lo, stats + 2 * r, mean);
            lo_set(lo, stats + 2 * r + 1, rstd);
        }
        y
    }

    // ---------------------------------------------------------------- losses

    /// Elementwise Huber loss `0.5 d²` if `|d| ≤ δ` else `δ(|d| − δ/2)`, `d = a − b`.
    pub fn huber(&mut self, a: Var, b: Var, delta: f32) -> Var {
        let (na, nb) = (self.node(a), self.node(b));
        assert_eq!(na.len, nb.len, "huber: sizes");
        let y = self.push(na.shape, na.req || nb.req, Op::Huber { a, b, delta });
        let (ra, rb) = (self.r(a), self.r(b));
        let (lo, out) = self.split(y);
        for ((o, &x), &t) in out.iter_mut().zip(&lo[ra]).zip(&lo[rb]) {
            let d = x - t;
            *o = if d.abs() <= delta {
                0.5 * d * d
            } else {
                delta * (d.abs() - 0.5 * delta)
            };
        }
        y
    }

    /// Mean squared error `mean((a − b)²)` -> `[1]`.
    pub fn mse(&mut self, a: Var, b: Var) -> Var {
        let (na, nb) = (self.node(a), self.node(b));
        assert_eq!(na.len, nb.len, "mse: sizes");
        let s: f64 = self
            .value(a)
            .iter()
            .zip(self.value(b))
            .map(|(&x, &t)| ((x - t) as f64).powi(2))
            .sum();
        let y = self.push(Shape::new(&[1]), na.req || nb.req, Op::Mse { a, b });
        let r = self.r(y);
        self.vals[r][0] = (s / na.len.max(1) as f64) as f32;
        y
    }

    // ---------------------------------------------------------------- QMIX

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
        if rows >= 1024 && crate::pool::can_fork() {
            let m = rows / 2;
            let (o1, o2) = out.split_at_mut(m);
            let (h1, h2) = hbuf.split_at_mut(m * e);
            crate::pool::join(|| fwd(o1, h1, 0), || fwd(o2, h2, m));
        } else {
            fwd(out, hbuf, 0);
        }
        y
    }

    // ---------------------------------------------------------------- recurrent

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

    // ---------------------------------------------------------------- backward

    /// Back-propagates from the scalar `loss` (gradient 1) and adds parameter gradients into
    /// `params.grad` (accumulating: call [`Params::zero_grad`] between updates).
    pub fn backward(&mut self, loss: Var, params: &mut Params) {
        assert_eq!(
            self.node(loss).len,
            1,
            "backward: the loss must be a scalar"
        );
        self.backward_seed(loss, &[1.0], params);
    }

    /// Back-propagates from `out` with the given output gradient (the gradient of
    /// `Σ out ⊙ seed`).
    pub fn backward_seed(&mut self, out: Var, seed: &[f32], params: &mut Params) {
        let no = self.node(out);
        assert_eq!(no.len, seed.len(), "backward_seed: seed size");
        if self.grads.len() < self.vals.len() {
            self.grads.resize(self.vals.len(), 0.0);
        }
        for n in &self.nodes {
            if n.req {
                self.grads[n.off..n.off + n.len].fill(0.0);
            }
        }
        if !no.req {
            return;
        }
        self.grads[no.off..no.off + no.len].copy_from_slice(seed);
        for idx in (0..=out.0 as usize).rev() {
            if !self.nodes[idx].req {
                continue;
            }
            let op = self.ops[idx];
            self.backward_op(Var(idx as u32), op, params);
        }
    }

    /// `(grad of input, grad of output)` for accumulation: inputs live below outputs.
    fn gio(&mut self, inp: Var, out: Var) -> (&mut [f32], &[f32]) {
        let (ni, no) = (self.node(inp), self.node(out));
        let (lo, hi) = self.grads.split_at_mut(no.off);
        (&mut lo[ni.off..ni.off + ni.len], &hi[..no.len])
    }

    fn req(&self, v: Var) -> bool {
        self.node(v).req
    }

    fn backward_op(&mut self, y: Var, op: Op, params: &mut Params) {
        let ny = self.node(y);
        match op {
            Op::Leaf { param } => {
                if let Some(off) = param {
                    axpy1(
                        &mut params.grad[off..off + ny.len],
                        &self.grads[ny.off..ny.off + ny.len],
                    );
                }
            }
            Op::View => {}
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
            Op::Unary { x, f } => {
                if !self.req(x) {
                    return;
                }
                let nx = self.node(x);
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                let gy = &hi[..ny.len];
                let gx = &mut lo[nx.off..nx.off + nx.len];
                let xv = &self.vals[nx.off..nx.off + nx.len];
                let yv = &self.vals[ny.off..ny.off + ny.len];
                unary_backward(f, gx, gy, xv, yv);
            }
            Op::Binary { a, b, f, bc } => {
                let (na, nb) = (self.node(a), self.node(b));
                let c = na.shape.last().max(1);
                let av = &self.vals[na.off..na.off + na.len];
                let bv = &self.vals[nb.off..nb.off + nb.len];
                if na.req {
                    let (lo, hi) = self.grads.split_at_mut(ny.off);
                    let gy = &hi[..ny.len];
                    let ga = &mut lo[na.off..na.off + na.len];
                    for (idx, (g, &gyv)) in ga.iter_mut().zip(gy).enumerate() {
                        let bvv = match bc {
                            Bcast::Same => bv[idx],
                            Bcast::Scalar => bv[0],
                            Bcast::PerRow => bv[idx / c],
                        };
                        *g += gyv * dbin_da(f, av[idx], bvv);
                    }
                }
                if nb.req {
                    let (lo, hi) = self.grads.split_at_mut(ny.off);
                    let gy = &hi[..ny.len];
                    let gb = &mut lo[nb.off..nb.off + nb.len];
                    for (idx, &gyv) in gy.iter().enumerate() {
                        let bi = match bc {
                            Bcast::Same => idx,
                            Bcast::Scalar => 0,
                            Bcast::PerRow => idx / c,
                        };
                        gb[bi] += gyv * dbin_db(f, av[idx], bv[bi]);
                    }
                }
            }
            Op::Concat { start, count } => {
                let total = ny.shape.last();
                let rows = ny.shape.rows();
                let mut col = 0;
                for pi in 0..count {
                    let p = self.vars[start + pi];
                    let np = self.node(p);
                    let c = np.shape.last();
                    if np.req {
                        let (gp, gy) = self.gio(p, y);
                        for r in 0..rows {
                            axpy1(
                                &mut gp[r * c..(r + 1) * c],
                                &gy[r * total + col..r * total + col + c],
                            );
                        }
                    }
                    col += c;
                }
            }
            Op::SliceLast { x, start } => {
                let c = self.node(x).shape.last();
                let len = ny.shape.last();
                let rows = ny.shape.rows();
                let (gx, gy) = self.gio(x, y);
                for r in 0..rows {
                    axpy1(
                        &mut gx[r * c + start..r * c + start + len],
                        &gy[r * len..(r + 1) * len],
                    );
                }
            }
            Op::GatherRows { x, ids } => {
                let f = ny.shape.last();
                let nx = self.node(x);
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                for (k, &id) in self.ints[ids.start as usize..(ids.start + ids.len) as usize]
                    .iter()
                    .enumerate()
                {
                    let id = id as usize;
                    axpy1(
                        &mut lo[nx.off + id * f..nx.off + (id + 1) * f],
                        &hi[k * f..(k + 1) * f],
                    );
                }
            }
            Op::Gather { x, ids } => {
                let c = self.node(x).shape.last();
                let nx = self.node(x);
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                for (r, &id) in self.ints[ids.start as usize..(ids.start + ids.len) as usize]
                    .iter()
                    .enumerate()
                {
                    lo[nx.off + r * c + id as usize] += hi[r];
                }
            }
            Op::Sum { x, mean } => {
                let nx = self.node(x);
                let (gx, gy) = self.gio(x, y);
                let g = if mean {
                    gy[0] / nx.len.max(1) as f32
                } else {
                    gy[0]
                };
                gx.iter_mut().for_each(|v| *v += g);
            }
            Op::SumLast { x } => {
                let c = self.node(x).shape.last().max(1);
                let (gx, gy) = self.gio(x, y);
                for (row, &g) in gx.chunks_exact_mut(c).zip(gy) {
                    row.iter_mut().for_each(|v| *v += g);
                }
            }
            Op::MaskedMean { x, m, total } => {
                if total <= 0.0 {
                    return;
                }
                let nm = self.node(m);
                let mv = &self.vals[nm.off..nm.off + nm.len];
                let nx = self.node(x);
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                let g = hi[0] / total;
                lo[nx.off..nx.off + nx.len]
                    .iter_mut()
                    .zip(mv)
                    .for_each(|(o, &mk)| *o += g * mk);
            }
            Op::Softmax { x, log } => {
                let c = ny.shape.last();
                let nx = self.node(x);
                let yv = &self.vals[ny.off..ny.off + ny.len];
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                let gy = &hi[..ny.len];
                let gx = &mut lo[nx.off..nx.off + nx.len];
                for ((gxr, gyr), yr) in gx
                    .chunks_exact_mut(c)
                    .zip(gy.chunks_exact(c))
                    .zip(yv.chunks_exact(c))
                {
                    if log {
                        let s: f32 = gyr.iter().sum();
                        for j in 0..c {
                            gxr[j] += gyr[j] - math::exp(yr[j]) * s;
                        }
                    } else {
                        let s: f32 = gyr.iter().zip(yr).map(|(a, b)| a * b).sum();
                        for j in 0..c {
                            gxr[j] += yr[j] * (gyr[j] - s);
                        }
                    }
                }
            }
            Op::Nll {
                logp,
                ids,
                ignore,
                count,
            } => {
                if count == 0 {
                    return;
                }
                let c = self.node(logp).shape.last();
                let nl = self.node(logp);
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                let g = hi[0] / count as f32;
                for (r, &t) in self.ints[ids.start as usize..(ids.start + ids.len) as usize]
                    .iter()
                    .enumerate()
                {
                    if Some(t) != ignore {
                        lo[nl.off + r * c + t as usize] -= g;
                    }
                }
            }
            Op::Entropy { x, probs } => {
                let nx = self.node(x);
                let c = nx.shape.last();
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                for r in 0..nx.shape.rows() {
                    let g = hi[r];
                    let hval = self.vals[ny.off + r];
                    let xr = &self.vals[nx.off + r * c..nx.off + (r + 1) * c];
                    let pr = &self.vals[probs + r * c..probs + (r + 1) * c];
                    let m = xr.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                    let lse = m + xr.iter().map(|&v| math::exp(v - m)).sum::<f32>().ln();
                    let gx = &mut lo[nx.off + r * c..nx.off + (r + 1) * c];
                    for j in 0..c {
                        gx[j] += -g * pr[j] * ((xr[j] - lse) + hval);
                    }
                }
            }
            Op::Gumbel {
                logits,
                tau,
                tau_c,
                soft,
            } => {
                let nl = self.node(logits);
                let c = nl.shape.last();
                let rows = nl.shape.rows();
                let nt = tau.map(|t| self.node(t));
                if self.scratch.len() < c {
                    self.scratch.resize(c, 0.0);
                }
                for r in 0..rows {
                    let t = match nt {
                        Some(nt) => self.vals[nt.off + r],
                        None => tau_c,
                    };
                    let ys = &self.vals[soft + nl.len + r * c..soft + nl.len + (r + 1) * c];
                    let u = &self.vals[soft + r * c..soft + (r + 1) * c];
                    let gy = &self.grads[ny.off + r * c..ny.off + (r + 1) * c];
                    let s: f32 = gy.iter().zip(ys).map(|(a, b)| a * b).sum();
                    let du = &mut self.scratch[..c];
                    for j in 0..c {
                        du[j] = ys[j] * (gy[j] - s);
                    }
                    if nl.req {
                        for j in 0..c {
                            self.grads[nl.off + r * c + j] += du[j] / t;
                        }
                    }
                    if let Some(nt) = nt {
                        if nt.req {
                            let dt: f32 = du.iter().zip(u).map(|(d, u)| -d * u / t).sum();
                            self.grads[nt.off + r] += dt;
                        }
                    }
                }
            }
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
                    let mut s1 = 0.0f32;
                    let mut s2 = 0.0f32;
                    for j in 0..c {
                        let xh = (xr[j] - mean) * rstd;
                        let dxh = gy[j] * wv[j];
                        s1 += dxh;
                        s2 += dxh * xh;
                        gwacc[j] += gy[j] * xh;
                        gbacc[j] += gy[j];
                    }
                    if nx.req {
                        let (m1, m2) = (s1 / c as f32, s2 / c as f32);
                        let gx = &mut lo[nx.off + r * c..nx.off + (r + 1) * c];
                        for j in 0..c {
                            let xh = (xr[j] - mean) * rstd;
                            gx[j] += rstd * (gy[j] * wv[j] - m1 - xh * m2);
                        }
                    }
                }
                if nw.req {
                    axpy1(&mut self.grads[nw.off..nw.off + nw.len], gwacc);
                }
                if nb.req {
                    axpy1(&mut self.grads[nb.off..nb.off + nb.len], gbacc);
                }
            }
            Op::Huber { a, b, delta } => {
                let (na, nb) = (self.node(a), self.node(b));
                for (inp, sign) in [(na, 1.0f32), (nb, -1.0)] {
                    if !inp.req {
                        continue;
                    }
                    let (lo, hi) = self.grads.split_at_mut(ny.off);
                    let gy = &hi[..ny.len];
                    let av = &self.vals[na.off..na.off + na.len];
                    let bv = &self.vals[nb.off..nb.off + nb.len];
                    let gi = &mut lo[inp.off..inp.off + inp.len];
                    for k in 0..ny.len {
                        gi[k] += sign * gy[k] * (av[k] - bv[k]).clamp(-delta, delta);
                    }
                }
            }
            Op::Mse { a, b } => {
                let (na, nb) = (self.node(a), self.node(b));
                let scale = 2.0 * self.grads[ny.off] / na.len.max(1) as f32;
                for (inp, sign) in [(na, 1.0f32), (nb, -1.0)] {
                    if !inp.req {
                        continue;
                    }
                    let (lo, _) = self.grads.split_at_mut(ny.off);
                    let av = &self.vals[na.off..na.off + na.len];
                    let bv = &self.vals[nb.off..nb.off + nb.len];
                    let gi = &mut lo[inp.off..inp.off + inp.len];
                    for k in 0..na.len {
                        gi[k] += sign * scale * (av[k] - bv[k]);
                    }
                }
            }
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
                if rows >= 1024 && crate::pool::can_fork() {
                    let m = rows / 2;
                    crate::pool::join(
                        || unsafe { qmix_bwd_rows(v, vals, gy, 0, m) },
                        || unsafe { qmix_bwd_rows(v, vals, gy, m, rows) },
                    );
                } else {
                    unsafe { qmix_bwd_rows(v, vals, gy, 0, rows) };
                }
            }
            Op::Gru(rec) => self.gru_backward(y, rec),
        }
    }

    fn gru_backward(&mut self, y: Var, g: GruRec) {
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

fn lo_set(lo: &mut [f32], idx: usize, v: f32) {
    lo[idx] = v;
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

fn softmax_row(x: &[f32], out: &mut [f32], log: bool) {
    let m = x.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0f32;
    for (o, &v) in out.iter_mut().zip(x) {
        *o = math::exp(v - m);
        s += *o;
    }
    if log {
        let lse = m + s.ln();
        out.iter_mut().zip(x).for_each(|(o, &v)| *o = v - lse);
    } else {
        let inv = 1.0 / s;
        out.iter_mut().for_each(|o| *o *= inv);
    }
}

fn unary_backward(f: Un, gx: &mut [f32], gy: &[f32], x: &[f32], y: &[f32]) {
    match f {
        Un::Act(a) => {
            for k in 0..gx.len() {
                let d = match a {
                    Act::None => 1.0,
                    Act::Relu => (y[k] > 0.0) as i32 as f32,
                    Act::Tanh => 1.0 - y[k] * y[k],
                    Act::Sigmoid => y[k] * (1.0 - y[k]),
                    Act::Elu => {
                        if y[k] > 0.0 {
                            1.0
                        } else {
                            y[k] + 1.0
                        }
                    }
                };
                gx[k] += gy[k] * d;
            }
        }
        Un::Softplus => gx
            .iter_mut()
            .zip(gy)
            .zip(x)
            .for_each(|((g, &gy), &x)| *g += gy * math::sigmoid(x)),
        Un::Abs => gx.iter_mut().zip(gy).zip(x).for_each(|((g, &gy), &x)| {
            *g += gy
                * if x > 0.0 {
                    1.0
                } else if x < 0.0 {
                    -1.0
                } else {
                    0.0
                }
        }),
        Un::Exp => gx
            .iter_mut()
            .zip(gy)
            .zip(y)
            .for_each(|((g, &gy), &y)| *g += gy * y),
        Un::Log => gx
            .iter_mut()
            .zip(gy)
            .zip(x)
            .for_each(|((g, &gy), &x)| *g += gy / x),
        Un::Square => gx
            .iter_mut()
            .zip(gy)
            .zip(x)
            .for_each(|((g, &gy), &x)| *g += 2.0 * gy * x),
        Un::Affine(a, _) => gx.iter_mut().zip(gy).for_each(|(g, &gy)| *g += a * gy),
        Un::Clamp(lo, hi) => gx.iter_mut().zip(gy).zip(x).for_each(|((g, &gy), &x)| {
            if x >= lo && x <= hi {
                *g += gy
            }
        }),
    }
}

fn dbin_da(f: Bin, a: f32, b: f32) -> f32 {
    match f {
        Bin::Add | Bin::Sub => 1.0,
        Bin::Mul => b,
        Bin::Min => (a <= b) as i32 as f32,
        Bin::Max => (a >= b) as i32 as f32,
    }
}

fn dbin_db(f: Bin, a: f32, b: f32) -> f32 {
    match f {
        Bin::Add => 1.0,
        Bin::Sub => -1.0,
        Bin::Mul => a,
        Bin::Min => (a > b) as i32 as f32,
        Bin::Max => (a < b) as i32 as f32,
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
    b >= 16 && t * b * 3 * h * h >= 1 << 20 && crate::pool::can_fork()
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

/// [`add_colsum`] split over both cores by column halves for large matrices.
fn par_colsum(g: &[f32], out: &mut [f32]) {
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
