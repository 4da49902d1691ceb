//! Losses: NLL / cross-entropy with an ignore index, categorical entropy, the symmetric CLIP
//! loss, elementwise Huber and the mean squared error.

use super::softmax::softmax_row;
use super::{par_rows, Ids, Op, Shape, Tape, Var, PAR_ROW_ELEMS};
use crate::math;

impl Tape {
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
        let xs = &lo[n.off..n.off + n.len];
        let outs = [(&mut pbuf[..rows * c], c), (&mut hi[..rows], 1)];
        par_rows(rows, outs, [(xs, c)], PAR_ROW_ELEMS, |[pbuf, h], [xs]| {
            for r in 0..h.len() {
                let xr = &xs[r * c..(r + 1) * c];
                let pr = &mut pbuf[r * c..(r + 1) * c];
                softmax_row(xr, pr, false);
                let m = xr.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                let lse = m + xr.iter().map(|&v| math::exp(v - m)).sum::<f32>().ln();
                h[r] = pr.iter().zip(xr).map(|(&p, &x)| -p * (x - lse)).sum();
            }
        });
        y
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

    /// Backward of the loss (nll, entropy, huber, mse) ops (called by [`Tape::backward_seed`]).
    pub(super) fn loss_backward(&mut self, y: Var, op: Op) {
        let ny = self.node(y);
        match op {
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
                let rows = nx.shape.rows();
                let ins = [
                    (&self.vals[nx.off..nx.off + nx.len], c),
                    (&self.vals[probs..probs + nx.len], c),
                    (&hi[..rows], 1),
                    (&self.vals[ny.off..ny.off + rows], 1),
                ];
                let gx = &mut lo[nx.off..nx.off + nx.len];
                par_rows(
                    rows,
                    [(gx, c)],
                    ins,
                    PAR_ROW_ELEMS,
                    |[gx], [xs, ps, gy, hv]| {
                        for r in 0..gy.len() {
                            let (g, hval) = (gy[r], hv[r]);
                            let xr = &xs[r * c..(r + 1) * c];
                            let pr = &ps[r * c..(r + 1) * c];
                            let m = xr.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                            let lse = m + xr.iter().map(|&v| math::exp(v - m)).sum::<f32>().ln();
                            let gx = &mut gx[r * c..(r + 1) * c];
                            for j in 0..c {
                                gx[j] += -g * pr[j] * ((xr[j] - lse) + hval);
                            }
                        }
                    },
                );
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
            _ => unreachable!("not a loss op: {op:?}"),
        }
    }
}
