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
//! - [`Tape::gumbel_softmax`] draws its noise from the caller's [`Rng`](chorus_rng::Rng)
//!   (reproducible from the experiment seed), not from torch's global generator;
//! - activations use the fast approximations of [`crate::math`] (within 1e-6 relative of libm),
//!   so values agree with PyTorch to float rounding, not bit for bit (the fixtures in
//!   `tests/torch_fixtures.rs` check 2e-6 on values, 2e-5 on gradients).
//!
//! Conventions: shapes are row-major with up to four dims; "rows" means all dims but the last.
//! [`Tape::reshape`], [`Tape::rows`] (first-axis slices) and [`Tape::detach`] are zero-copy
//! views sharing their source's buffers.
//!
//! Layout: this module holds [`Tape`], [`Var`], [`Ids`], [`Shape`], the op records, the arena
//! bookkeeping and the backward dispatch; each op family (its forward methods, its backward and
//! its kernels) lives in a submodule: `leaf`, `shape` (views, concat, slices, gathers), `linalg`,
//! `elementwise`, `reduce`, `softmax`, `loss`, `gumbel`, `norm`, `mixer` (QMIX) and `rnn` (GRU).

mod elementwise;
mod gumbel;
pub use gumbel::gumbel_noise;
mod leaf;
mod linalg;
mod loss;
mod mixer;
mod norm;
mod reduce;
mod rnn;
mod shape;
mod softmax;

use crate::blas::axpy1;
use crate::math::Act;
use crate::params::Params;
use rnn::GruRec;

/// Elementwise passes longer than this are split over both cores (a few hundred µs of work:
/// shorter passes cost less than a fork on a busy machine).
const PAR_ELEMS: usize = 1 << 20;

/// Row-wise passes with an `exp` or `ln` per element (softmax, entropy) over more values than
/// this are split over both cores (PPO's 25 000 × 5 logits: several of them ran on one core).
const PAR_ROW_ELEMS: usize = 1 << 16;

/// Runs `f` on the rows of `outs` and `ins` (each a slice with its row width), in two halves on
/// both cores when the pass covers at least `min_elems` values of the first output or input,
/// else in one call. `f` must treat rows independently, so the floats never depend on the
/// split.
fn par_rows<const M: usize, const N: usize>(
    rows: usize,
    outs: [(&mut [f32], usize); M],
    ins: [(&[f32], usize); N],
    min_elems: usize,
    f: impl Fn([&mut [f32]; M], [&[f32]; N]) + Sync,
) {
    let width = outs
        .first()
        .map_or(0, |o| o.1)
        .max(ins.first().map_or(0, |i| i.1));
    if rows < 2 || rows * width < min_elems || !crate::pool::can_fork() {
        f(outs.map(|o| o.0), ins.map(|i| i.0));
        return;
    }
    let mid = rows / 2;
    let mut o = outs.map(|(s, w)| {
        let (a, b) = s.split_at_mut(mid * w);
        (Some(a), Some(b))
    });
    let i = ins.map(|(s, w)| s.split_at(mid * w));
    let (oa, ob): ([&mut [f32]; M], [&mut [f32]; M]) = (
        std::array::from_fn(|k| o[k].0.take().expect("first half")),
        std::array::from_fn(|k| o[k].1.take().expect("second half")),
    );
    let (ia, ib) = (i.map(|p| p.0), i.map(|p| p.1));
    crate::pool::join(|| f(oa, ia), || f(ob, ib));
}

/// Handle to a value recorded on a [`Tape`] (valid until the next [`Tape::reset`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var(u32);

/// A point in a [`Tape`]'s recording ([`Tape::mark`]): the nodes recorded before it and after
/// it are the two parts [`Tape::backward_until`] and [`Tape::backward_rest`] sweep.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Mark(u32);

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
    ConcatRows {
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
    /// `W_hh` packed for [`gemm_nt_packed`](crate::blas::gemm_nt_packed) once per GRU unroll
    /// (forward or backward), so the per-step recurrent products skip packing and allocate
    /// nothing.
    packed: Vec<f32>,
    frozen: bool,
    /// The `(node, writer op)` pairs `mark_grad_writers` selected, for its check against
    /// views.
    init_candidates: Vec<(u32, u32)>,
    /// The two half-batch bias-gradient sums of a large linear layer's backward.
    colsum_parts: Vec<f32>,
    /// Per node, during a backward pass: the linear layer or layer norm (its op index) that
    /// writes the node's gradient whole before anything else touches it, so the buffer needs
    /// no zero fill; `u32::MAX` for every other node (see `mark_grad_writers`).
    grad_writer: Vec<u32>,
    /// The mark of a [`Tape::backward_until`] whose [`Tape::backward_rest`] has not run.
    pending: Option<u32>,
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
        self.pending = None;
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
        if self.seed_grads(out, seed) {
            self.sweep(0, out.0 as usize + 1, params);
        }
    }

    /// The current end of the recording, for [`Tape::backward_until`].
    pub fn mark(&self) -> Mark {
        Mark(self.nodes.len() as u32)
    }

    /// The first half of [`Tape::backward`]: back-propagates from the scalar `loss` through the
    /// nodes recorded after `stop` only. The nodes before it hold the gradient that reached
    /// them, not yet passed on: [`Tape::add_grad`] may add more (what the other half of a graph
    /// split over two tapes sent them), then [`Tape::backward_rest`] passes it all on. The two
    /// calls visit the nodes in [`Tape::backward`]'s order, so with nothing added in between
    /// they give its floats. Why: one core's tape can then take gradient from a value that was
    /// copied to the other core's tape mid-graph (the messages of Emergent-Continuous
    /// agents) without recording both halves on one tape.
    pub fn backward_until(&mut self, loss: Var, stop: Mark, params: &mut Params) {
        assert_eq!(
            self.node(loss).len,
            1,
            "backward_until: the loss must be a scalar"
        );
        assert!(
            stop.0 <= loss.0 + 1,
            "backward_until: the mark is after the loss"
        );
        self.pending = None;
        if self.seed_grads(loss, &[1.0]) {
            self.sweep(stop.0 as usize, loss.0 as usize + 1, params);
            self.pending = Some(stop.0);
        }
    }

    /// Adds `g` to the gradient held by `v`, recorded before the mark of the
    /// [`Tape::backward_until`] call just made; [`Tape::backward_rest`] passes it on.
    pub fn add_grad(&mut self, v: Var, g: &[f32]) {
        let dst = self.held_grad(v, "add_grad");
        assert_eq!(dst.len(), g.len(), "add_grad: gradient size");
        axpy1(dst, g);
    }

    /// [`Tape::add_grad`] for some rows of `v` (rows of its last dim): adds row `j` of `g` to
    /// row `rows[j]` of `v`'s gradient, in the order given.
    pub fn add_grad_rows(&mut self, v: Var, rows: &[u32], g: &[f32]) {
        let w = self.node(v).shape.last();
        let dst = self.held_grad(v, "add_grad_rows");
        assert_eq!(g.len(), rows.len() * w, "add_grad_rows: gradient size");
        for (&r, src) in rows.iter().zip(g.chunks_exact(w.max(1))) {
            let r = r as usize;
            assert!(r * w < dst.len(), "add_grad_rows: row {r} out of range");
            axpy1(&mut dst[r * w..(r + 1) * w], src);
        }
    }

    /// The gradient buffer of `v` between [`Tape::backward_until`] and
    /// [`Tape::backward_rest`], for `what` to add to; panics outside that window, on a node
    /// after the mark, or on one that takes no gradient.
    fn held_grad(&mut self, v: Var, what: &str) -> &mut [f32] {
        let n = self.node(v);
        assert!(
            self.pending.is_some_and(|stop| v.0 < stop),
            "{what}: only between backward_until and backward_rest, on a node before the mark"
        );
        assert!(n.req, "{what}: the node takes no gradient");
        &mut self.grads[n.off..n.off + n.len]
    }

    /// The second half of [`Tape::backward_until`]: back-propagates the gradients held by the
    /// nodes before its mark (adding parameter gradients into `params.grad`). Does nothing
    /// when no gradient flowed (a loss that needs none).
    pub fn backward_rest(&mut self, params: &mut Params) {
        if let Some(stop) = self.pending.take() {
            self.sweep(0, stop as usize, params);
        }
    }

    /// Zero-fills the gradient buffers up to `out` (except those their consumer writes whole)
    /// and seeds `out`'s; false when no gradient flows into `out`.
    fn seed_grads(&mut self, out: Var, seed: &[f32]) -> bool {
        let no = self.node(out);
        assert_eq!(no.len, seed.len(), "backward_seed: seed size");
        if self.grads.len() < self.vals.len() {
            self.grads.resize(self.vals.len(), 0.0);
        }
        self.mark_grad_writers(out);
        for (n, &writer) in self.nodes.iter().zip(&self.grad_writer) {
            if writer != u32::MAX {
                // written whole by its linear or layer-norm consumer before anything reads it;
                // poisoned in debug builds so a wrong skip shows up as NaN in the tests
                if cfg!(debug_assertions) {
                    self.grads[n.off..n.off + n.len].fill(f32::NAN);
                }
                continue;
            }
            if n.req {
                // (both cores on large buffers: at PPO minibatch sizes this fill was 5% of
                // the update, on one thread)
                let g = &mut self.grads[n.off..n.off + n.len];
                crate::pool::par_halves(g, 1, PAR_ELEMS, |part, _| part.fill(0.0));
            }
        }
        if !no.req {
            return false;
        }
        self.grads[no.off..no.off + no.len].copy_from_slice(seed);
        true
    }

    /// Runs the backward of nodes `lo..hi`, last first.
    fn sweep(&mut self, lo: usize, hi: usize, params: &mut Params) {
        for idx in (lo..hi).rev() {
            if !self.nodes[idx].req {
                continue;
            }
            let op = self.ops[idx];
            self.backward_op(Var(idx as u32), op, params);
        }
    }

    /// Finds the nodes whose gradient buffer the backward pass up to `out` may leave unzeroed:
    /// the data input `x` of a linear layer or layer norm that is `x`'s last consumer, whose
    /// backward then writes `dx` whole (`beta = 0`; the layer norm with `=` instead of `+=`)
    /// before any other consumer (processed later, in reverse order) adds to it. Views share
    /// their source's memory, so no node a view overlaps qualifies, nor a view itself. At PPO
    /// minibatch sizes the fill of these activations' gradients was about 5% of an update, and
    /// the `beta = 1` products read them back.
    fn mark_grad_writers(&mut self, out: Var) {
        // `grad_writer` first holds every node's last consumer, then only the selected ones
        let end = out.0 as usize;
        let last = &mut self.grad_writer;
        last.clear();
        last.resize(self.nodes.len(), u32::MAX);
        for (idx, op) in self.ops[..=end].iter().enumerate() {
            for_inputs(&self.vars, op, |v| last[v.0 as usize] = idx as u32);
        }
        self.init_candidates.clear();
        for (idx, op) in self.ops[..=end].iter().enumerate() {
            let (x, writes) = match *op {
                Op::Linear { x, w, b, .. } => (x, x != w && b != Some(x)),
                Op::LayerNorm { x, w, b, .. } => (x, x != w && x != b),
                _ => continue,
            };
            let xi = x.0 as usize;
            if writes
                && self.grad_writer[xi] == idx as u32
                && self.nodes[xi].req
                && !matches!(self.ops[xi], Op::View)
            {
                self.init_candidates.push((xi as u32, idx as u32));
            }
        }
        // no view may overlap a skipped buffer (each view against the few candidates)
        for (vi, op) in self.ops.iter().enumerate() {
            if !matches!(op, Op::View) || self.init_candidates.is_empty() {
                continue;
            }
            let v = self.nodes[vi];
            let nodes = &self.nodes;
            self.init_candidates.retain(|&(xi, _)| {
                let x = nodes[xi as usize];
                !(v.off < x.off + x.len && x.off < v.off + v.len)
            });
        }
        self.grad_writer.fill(u32::MAX);
        for &(xi, writer) in &self.init_candidates {
            self.grad_writer[xi as usize] = writer;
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

    /// Backward of one recorded op: leaves and views here, every other op in its family's file.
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
            Op::Linear { .. } | Op::MatMul { .. } | Op::Bmm { .. } => self.linalg_backward(y, op),
            Op::Unary { .. } | Op::Binary { .. } => self.elementwise_backward(y, op),
            Op::Concat { .. }
            | Op::ConcatRows { .. }
            | Op::SliceLast { .. }
            | Op::GatherRows { .. }
            | Op::Gather { .. } => self.shape_backward(y, op),
            Op::Sum { .. } | Op::SumLast { .. } | Op::MaskedMean { .. } => {
                self.reduce_backward(y, op)
            }
            Op::Softmax { .. } => self.softmax_backward(y, op),
            Op::Nll { .. } | Op::Entropy { .. } | Op::Huber { .. } | Op::Mse { .. } => {
                self.loss_backward(y, op)
            }
            Op::Gumbel { .. } => self.gumbel_backward(y, op),
            Op::Normalize { .. } | Op::LayerNorm { .. } => self.norm_backward(y, op),
            Op::QmixMix { .. } => self.mixer_backward(y, op),
            Op::Gru(rec) => self.gru_backward(y, rec),
        }
    }
}

/// Calls `f` on every input of `op` (views record none: they share their source's memory);
/// `vars` is the tape's list of concatenated parts.
fn for_inputs(vars: &[Var], op: &Op, mut f: impl FnMut(Var)) {
    match *op {
        Op::Leaf { .. } | Op::View => {}
        Op::Linear { x, w, b, .. } => {
            f(x);
            f(w);
            if let Some(b) = b {
                f(b);
            }
        }
        Op::MatMul { a, b, .. } | Op::Bmm { a, b, .. } => {
            f(a);
            f(b);
        }
        Op::Binary { a, b, .. } | Op::Huber { a, b, .. } | Op::Mse { a, b } => {
            f(a);
            f(b);
        }
        Op::Unary { x, .. }
        | Op::SliceLast { x, .. }
        | Op::Sum { x, .. }
        | Op::SumLast { x }
        | Op::Softmax { x, .. }
        | Op::Gather { x, .. }
        | Op::GatherRows { x, .. }
        | Op::Normalize { x, .. }
        | Op::Entropy { x, .. } => f(x),
        Op::Nll { logp, .. } => f(logp),
        Op::Concat { start, count } | Op::ConcatRows { start, count } => {
            vars[start..start + count].iter().for_each(|&v| f(v))
        }
        Op::Gumbel { logits, tau, .. } => {
            f(logits);
            if let Some(t) = tau {
                f(t);
            }
        }
        Op::LayerNorm { x, w, b, .. } => {
            f(x);
            f(w);
            f(b);
        }
        Op::QmixMix { q, hyp, b2, .. } => {
            f(q);
            f(hyp);
            f(b2);
        }
        Op::MaskedMean { x, m, .. } => {
            f(x);
            f(m);
        }
        Op::Gru(rec) => rec.for_inputs(f),
    }
}
