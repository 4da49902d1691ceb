//! Softmax and log-softmax over the last dim, and the row kernel shared with the entropy and
//! Gumbel-softmax ops.

use super::{par_rows, Op, Tape, Var, PAR_ROW_ELEMS};
use crate::math;

impl Tape {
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
        let xs = &lo[n.off..n.off + n.len];
        let rows = n.shape.rows();
        par_rows(rows, [(out, c)], [(xs, c)], PAR_ROW_ELEMS, |[out], [xs]| {
            for (orow, xrow) in out.chunks_exact_mut(c).zip(xs.chunks_exact(c)) {
                softmax_row(xrow, orow, log);
            }
        });
        y
    }

    /// Backward of the softmax ops (called by [`Tape::backward_seed`]).
    pub(super) fn softmax_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
            Op::Softmax { x, log } => {
                let c = ny.shape.last();
                let nx = self.node(x);
                let yv = &self.vals[ny.off..ny.off + ny.len];
                let (lo, hi) = self.grads.split_at_mut(ny.off);
                let gy = &hi[..ny.len];
                let gx = &mut lo[nx.off..nx.off + nx.len];
                let rows = ny.shape.rows();
                let ins = [(gy, c), (yv, c)];
                par_rows(rows, [(gx, c)], ins, PAR_ROW_ELEMS, |[gx], [gy, yv]| {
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
                });
            }
            _ => unreachable!("not a softmax op: {op:?}"),
        }
    }
}

pub(super) fn softmax_row(x: &[f32], out: &mut [f32], log: bool) {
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
