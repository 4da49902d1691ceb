//! Reductions: sum and mean of everything, sum over the last dim, and the masked mean of a
//! padded batch.

use super::{Op, Shape, Tape, Var};

impl Tape {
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

    /// Backward of the reduction (sum, mean, masked mean) ops (called by [`Tape::backward_seed`]).
    pub(super) fn reduce_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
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
            _ => unreachable!("not a reduction op: {op:?}"),
        }
    }
}
