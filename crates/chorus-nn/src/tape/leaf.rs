//! Leaves of the graph: constant inputs, parameter copies (trainable or frozen) and the
//! integer id lists (tokens, actions, targets) that the gather/loss ops take.

use super::{Ids, Op, Shape, Tape, Var};
use crate::params::{ParamId, Params};

impl Tape {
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
        crate::pool::par_halves(&mut self.vals[r], 1, super::PAR_ELEMS, |part, off| {
            part.copy_from_slice(&data[off..off + part.len()])
        });
        v
    }

    /// An input like [`Tape::input`] whose gradient is kept: [`Tape::grad`] reads it after a
    /// backward pass (a value copied from another tape, whose gradient goes back there).
    pub fn input_with_grad(&mut self, data: &[f32], dims: &[usize]) -> Var {
        let v = self.input(data, dims);
        self.nodes[v.0 as usize].req = true;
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
}
