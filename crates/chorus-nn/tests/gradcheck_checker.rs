//! Tests of the gradient checker itself: a wrong backward, a wrong gradient vector and a NaN
//! on either side must all be reported as failures (a checker that passes everything would make
//! every other gradcheck test vacuous).

use chorus_nn::gradcheck::{check, compare, entry_ok, GradCheck};
use chorus_nn::{ParamId, Params, Tape, Var};

fn store(vals: &[f32]) -> (Params, ParamId) {
    let mut p = Params::new();
    let id = p.add("x", &[vals.len()]);
    p.get_mut(id).copy_from_slice(vals);
    (p, id)
}

/// `Σ x²` recorded honestly.
fn sum_sq(t: &mut Tape, p: &Params, id: ParamId) -> Var {
    let x = t.param(p, id);
    let y = t.mul(x, x);
    t.sum(y)
}

/// The tape gradient of `f`, laid out like `Params::grad`.
fn tape_grad(p: &mut Params, f: impl Fn(&mut Tape, &Params) -> Var) -> Vec<f32> {
    let mut t = Tape::new();
    let l = f(&mut t, p);
    p.zero_grad();
    t.backward(l, p);
    p.grad.clone()
}

#[test]
fn checker_catches_a_wrong_backward() {
    let vals = [0.7, -1.2, 0.4, 2.0, -0.9];
    let (mut p, id) = store(&vals);
    check(&mut p, GradCheck::default(), |t, p| sum_sq(t, p, id)).assert_ok("honest x²");
    // Same value `Σ x²`, but one factor is detached: the recorded backward gives `x`, not `2x`.
    let rep = check(&mut p, GradCheck::default(), |t, p| {
        let x = t.param(p, id);
        let xd = t.detach(x);
        let y = t.mul(x, xd);
        t.sum(y)
    });
    assert_eq!(rep.checked, vals.len());
    assert_eq!(rep.failures.len(), vals.len(), "{:?}", rep.failures);
    for &(_, k, a, n) in &rep.failures {
        assert!((a - vals[k]).abs() < 1e-6 && (n - 2.0 * vals[k]).abs() < 1e-2);
    }
}

#[test]
fn checker_catches_a_scaled_gradient_vector() {
    let (mut p, id) = store(&[0.7, -1.2, 0.4, 2.0, -0.9]);
    let good = tape_grad(&mut p, |t, p| sum_sq(t, p, id));
    compare(&mut p, GradCheck::default(), &good, |t, p| sum_sq(t, p, id)).assert_ok("exact");
    let scaled: Vec<f32> = good.iter().map(|g| 1.1 * g).collect();
    let rep = compare(&mut p, GradCheck::default(), &scaled, |t, p| {
        sum_sq(t, p, id)
    });
    assert_eq!(
        rep.failures.len(),
        5,
        "a 10% scale error must fail everywhere"
    );
    // one wrong entry alone is caught, at its index
    let mut one = good.clone();
    one[3] *= 0.5;
    let rep = compare(&mut p, GradCheck::default(), &one, |t, p| sum_sq(t, p, id));
    assert_eq!(rep.failures.len(), 1);
    assert_eq!(rep.failures[0].1, 3);
}

#[test]
fn checker_reports_a_nan_analytic_gradient() {
    let (mut p, id) = store(&[0.7, -1.2, 0.4]);
    for bad in [f32::NAN, f32::INFINITY] {
        let mut g = tape_grad(&mut p, |t, p| sum_sq(t, p, id));
        g[1] = bad;
        let rep = compare(&mut p, GradCheck::default(), &g, |t, p| sum_sq(t, p, id));
        assert_eq!(rep.failures.len(), 1, "{bad}: {:?}", rep.failures);
        assert_eq!(rep.failures[0].1, 1);
        assert!(rep.worst_rel.is_infinite());
    }
}

#[test]
fn checker_reports_a_nan_finite_difference() {
    // `Σ ln x` at x = 0.005: the analytic gradient 1/x = 200 is finite, but the step h = 0.01
    // crosses 0, so `ln(x − h)` is NaN and so is the central difference.
    let (mut p, id) = store(&[0.005, 1.5]);
    let rep = check(&mut p, GradCheck::default(), |t, p| {
        let x = t.param(p, id);
        let y = t.log(x);
        t.sum(y)
    });
    assert_eq!(rep.checked, 2);
    assert_eq!(rep.failures.len(), 1, "{:?}", rep.failures);
    let (_, k, a, n) = rep.failures[0];
    assert_eq!(k, 0);
    assert!(a.is_finite() && n.is_nan());
}

#[test]
fn entry_rule_rejects_every_non_finite_value() {
    let c = GradCheck::default();
    assert!(entry_ok(c, 1.0, 1.0 + 1e-4));
    assert!(!entry_ok(c, 1.0, 1.5));
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        assert!(!entry_ok(c, bad, 1.0));
        assert!(!entry_ok(c, 1.0, bad));
        assert!(!entry_ok(c, bad, bad));
    }
    // both finite, difference overflows
    assert!(!entry_ok(c, f32::MAX, -f32::MAX));
}
