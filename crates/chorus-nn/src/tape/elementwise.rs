//! Elementwise ops: activations and other unary functions, and the broadcasting binary ops
//! (add, sub, mul, minimum, maximum) with their derivatives.

use super::{Bcast, Bin, Op, Tape, Un, Var};
use crate::math::{self, act_inplace, Act};

impl Tape {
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

    /// Elementwise minimum; on ties each input gets half the gradient (`torch.minimum`).
    pub fn minimum(&mut self, a: Var, b: Var) -> Var {
        self.binary(a, b, Bin::Min)
    }

    /// Elementwise maximum; on ties each input gets half the gradient (`torch.maximum`).
    pub fn maximum(&mut self, a: Var, b: Var) -> Var {
        self.binary(a, b, Bin::Max)
    }

    /// Backward of the elementwise (unary, binary) ops (called by [`Tape::backward_seed`]).
    pub(super) fn elementwise_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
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
            _ => unreachable!("not an elementwise op: {op:?}"),
        }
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

/// `∂f/∂a`. Min/max follow PyTorch's `torch.minimum`/`torch.maximum` backward exactly:
/// `where(a == b, g/2, g)`, zeroed where the other input wins, so a tie splits the gradient
/// evenly between the inputs.
fn dbin_da(f: Bin, a: f32, b: f32) -> f32 {
    match f {
        Bin::Add | Bin::Sub => 1.0,
        Bin::Mul => b,
        Bin::Min => tie_split(a, b, a > b),
        Bin::Max => tie_split(a, b, a < b),
    }
}

/// `∂f/∂b` (see [`dbin_da`]).
fn dbin_db(f: Bin, a: f32, b: f32) -> f32 {
    match f {
        Bin::Add => 1.0,
        Bin::Sub => -1.0,
        Bin::Mul => a,
        Bin::Min => tie_split(a, b, a < b),
        Bin::Max => tie_split(a, b, a > b),
    }
}

/// PyTorch's min/max gradient factor for one input: 1/2 on a tie, 0 where `loses`, else 1.
fn tie_split(a: f32, b: f32, loses: bool) -> f32 {
    if a == b {
        0.5
    } else if loses {
        0.0
    } else {
        1.0
    }
}
