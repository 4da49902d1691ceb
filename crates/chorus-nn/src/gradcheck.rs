//! Finite-difference gradient checking for anything recorded on a [`Tape`].
//!
//! The model is a closure that records a forward pass and returns a scalar loss; every
//! differentiable input under test lives in a [`Params`] store (inputs too, when their gradient
//! matters). The analytic gradient from [`Tape::backward`] is compared with central
//! differences `(L(θ + h) − L(θ − h)) / 2h` in f32 with `h = eps · max(1, |θ|)`. Reductions
//! accumulate in f64, so with `eps = 1e-2`–`1e-3` the finite-difference noise is ~1e-4 of the
//! loss scale; a wrong backward is off by O(1) and fails.

use crate::params::Params;
use crate::tape::{Tape, Var};

/// Tolerances of a check: an entry passes if both values are finite and
/// `|analytic − numeric| ≤ atol + rtol · max(|a|, |n|)` (see [`entry_ok`]).
#[derive(Clone, Copy, Debug)]
pub struct GradCheck {
    /// Relative step.
    pub eps: f32,
    /// Absolute tolerance.
    pub atol: f32,
    /// Relative tolerance.
    pub rtol: f32,
    /// Check at most this many entries per tensor (evenly spaced), to bound run time.
    pub max_per_tensor: usize,
}

impl Default for GradCheck {
    fn default() -> Self {
        GradCheck {
            eps: 1e-2,
            atol: 1e-3,
            rtol: 2e-2,
            max_per_tensor: 64,
        }
    }
}

/// Outcome of a check.
#[derive(Clone, Debug, Default)]
pub struct GradReport {
    /// Entries compared.
    pub checked: usize,
    /// Failures as `(tensor name, index, analytic, numeric)`.
    pub failures: Vec<(String, usize, f32, f32)>,
    /// Largest `|a − n| / max(|a|, |n|, atol)` seen (infinite once a non-finite entry is seen).
    pub worst_rel: f32,
}

impl GradReport {
    /// Panics with the failures listed (for tests).
    pub fn assert_ok(&self, what: &str) {
        assert!(self.checked > 0, "{what}: nothing was checked");
        assert!(
            self.failures.is_empty(),
            "{what}: {} of {} gradient entries wrong, first: {:?}",
            self.failures.len(),
            self.checked,
            &self.failures[..self.failures.len().min(5)]
        );
    }
}

/// Compares the tape's gradient of `f` against central differences for every tensor of
/// `params` (sampled per [`GradCheck::max_per_tensor`]).
pub fn check<F>(params: &mut Params, cfg: GradCheck, mut f: F) -> GradReport
where
    F: FnMut(&mut Tape, &Params) -> Var,
{
    let mut t = Tape::new();
    let loss = f(&mut t, params);
    params.zero_grad();
    t.backward(loss, params);
    let analytic = params.grad.clone();
    compare_with(&mut t, params, cfg, &analytic, f)
}

/// Compares a given gradient `analytic` (laid out like [`Params::grad`]) against central
/// differences of the loss recorded by `f`: the comparison half of [`check`], exposed so that a
/// gradient from elsewhere (or a deliberately wrong one, in tests) goes through the same rule.
pub fn compare<F>(params: &mut Params, cfg: GradCheck, analytic: &[f32], f: F) -> GradReport
where
    F: FnMut(&mut Tape, &Params) -> Var,
{
    compare_with(&mut Tape::new(), params, cfg, analytic, f)
}

/// Whether an analytic entry `a` and a numeric entry `n` agree under `cfg`. Anything
/// non-finite (either value, or their difference) is a failure: NaN compares false with
/// everything, so a plain `diff > tol` test would let a NaN pass.
pub fn entry_ok(cfg: GradCheck, a: f32, n: f32) -> bool {
    let diff = (a - n).abs();
    let scale = a.abs().max(n.abs());
    a.is_finite() && n.is_finite() && diff.is_finite() && diff <= cfg.atol + cfg.rtol * scale
}

fn compare_with<F>(
    t: &mut Tape,
    params: &mut Params,
    cfg: GradCheck,
    analytic: &[f32],
    mut f: F,
) -> GradReport
where
    F: FnMut(&mut Tape, &Params) -> Var,
{
    assert_eq!(
        analytic.len(),
        params.grad.len(),
        "gradcheck: analytic gradient size"
    );
    let mut eval = |p: &Params| -> f32 {
        t.reset();
        let l = f(t, p);
        t.value(l)[0]
    };
    let mut rep = GradReport::default();
    let infos: Vec<_> = params.infos().to_vec();
    for info in infos {
        let step = (info.len / cfg.max_per_tensor.max(1)).max(1);
        for k in (0..info.len).step_by(step) {
            let i = info.offset + k;
            let v = params.data[i];
            let h = cfg.eps * v.abs().max(1.0);
            params.data[i] = v + h;
            let lp = eval(params);
            params.data[i] = v - h;
            let lm = eval(params);
            params.data[i] = v;
            let num = ((lp as f64 - lm as f64) / (2.0 * h as f64)) as f32;
            let a = analytic[i];
            let ok = entry_ok(cfg, a, num);
            let diff = (a - num).abs();
            let scale = a.abs().max(num.abs());
            let rel = if diff.is_finite() {
                diff / scale.max(cfg.atol)
            } else {
                f32::INFINITY
            };
            rep.checked += 1;
            rep.worst_rel = rep.worst_rel.max(rel);
            if !ok {
                rep.failures.push((info.name.clone(), k, a, num));
            }
        }
    }
    rep
}
