//! Structural ops: zero-copy views ([`Tape::reshape`], [`Tape::rows`], [`Tape::detach`]),
//! concatenation (along the last dim or the first), slicing along the last dim, and row/entry
//! gathers (embeddings).

use super::{Ids, Op, Shape, Tape, Var};
use crate::blas::axpy1;

impl Tape {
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

    /// Concatenation along the first axis of tensors with equal trailing dims (the rows of
    /// each part, in order): reassembles batches that were processed in groups, e.g. the
    /// sentences of a language encoder unrolled once per length.
    pub fn concat_rows(&mut self, parts: &[Var]) -> Var {
        assert!(!parts.is_empty(), "concat_rows of nothing");
        let first = self.node(parts[0]).shape;
        let mut d0 = 0;
        let mut req = false;
        for &p in parts {
            let n = self.node(p);
            let d = n.shape.dims();
            assert!(
                !d.is_empty() && d[1..] == first.dims()[1..],
                "concat_rows: trailing dims differ ({:?} and {:?})",
                first.dims(),
                d
            );
            d0 += d[0];
            req |= n.req;
        }
        let start = self.vars.len();
        self.vars.extend_from_slice(parts);
        let mut shape = first;
        shape.d[0] = d0;
        let y = self.push(
            shape,
            req,
            Op::ConcatRows {
                start,
                count: parts.len(),
            },
        );
        let ny = self.node(y);
        let mut at = ny.off;
        for pi in 0..parts.len() {
            let n = self.node(self.vars[start + pi]);
            let (lo, hi) = self.vals.split_at_mut(ny.off);
            let dst = at - ny.off;
            hi[dst..dst + n.len].copy_from_slice(&lo[n.off..n.off + n.len]);
            at += n.len;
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

    /// Backward of the structural (concat, slice, gather) ops (called by [`Tape::backward_seed`]).
    pub(super) fn shape_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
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
            Op::ConcatRows { start, count } => {
                let mut at = 0;
                for pi in 0..count {
                    let p = self.vars[start + pi];
                    let np = self.node(p);
                    if np.req {
                        let (gp, gy) = self.gio(p, y);
                        axpy1(gp, &gy[at..at + np.len]);
                    }
                    at += np.len;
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
            _ => unreachable!("not a structural op: {op:?}"),
        }
    }
}
