//! The (straight-through) Gumbel-softmax, with a constant or learned per-row temperature and
//! noise drawn from the caller's generator.

use super::softmax::softmax_row;
use super::{Op, Tape, Var};
use chorus_rng::Rng;

/// One standard Gumbel draw, `−ln(−ln u)` with `u` uniform in (0, 1) (clamped away from 0):
/// the noise [`Tape::gumbel_softmax`] adds, for callers that need the same draws elsewhere.
#[inline]
pub fn gumbel_noise(rng: &mut Rng) -> f64 {
    let u = rng.f64().max(1e-300);
    -(-(u.ln())).ln()
}

impl Tape {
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
        self.gumbel_softmax_from(logits, tau, tau_c, hard, |_| gumbel_noise(rng))
    }

    /// [`Tape::gumbel_softmax`] with the caller's noise `noise[k]` for entry `k` of `logits`
    /// instead of fresh draws: e.g. noise sampled conditionally on a token already chosen, so
    /// that the soft sample's gradient is that of the draw which chose it.
    pub fn gumbel_softmax_with_noise(
        &mut self,
        logits: Var,
        tau: Option<Var>,
        tau_c: f32,
        hard: bool,
        noise: &[f32],
    ) -> Var {
        assert_eq!(
            noise.len(),
            self.node(logits).len,
            "gumbel_softmax_with_noise: one noise value per logit"
        );
        self.gumbel_softmax_from(logits, tau, tau_c, hard, |k| noise[k] as f64)
    }

    fn gumbel_softmax_from(
        &mut self,
        logits: Var,
        tau: Option<Var>,
        tau_c: f32,
        hard: bool,
        mut noise: impl FnMut(usize) -> f64,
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
            self.vals[soft + k] = noise(k) as f32;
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

    /// Backward of the Gumbel-softmax ops (called by [`Tape::backward_seed`]).
    pub(super) fn gumbel_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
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
            _ => unreachable!("not a Gumbel-softmax op: {op:?}"),
        }
    }
}
