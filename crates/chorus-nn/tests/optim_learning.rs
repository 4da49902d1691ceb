//! Learning tests: every optimiser fits a least-squares linear regression, checked against the
//! closed-form solution of the normal equations, within a fixed budget of steps from a fixed seed.

use chorus_nn::optim::{
    Adam, AdamConfig, Optimizer, OptimizerConfig, RmsProp, RmsPropConfig, Sgd, SgdConfig,
};
use chorus_rng::Rng;

const N: usize = 128;
const D: usize = 4;

/// Inputs, noisy targets and the exact least-squares weights `[w; b]` (intercept last).
struct Problem {
    x: Vec<f32>,
    y: Vec<f32>,
    solution: Vec<f64>,
}

fn problem(seed: u64) -> Problem {
    let mut rng = Rng::new(seed);
    let w_true = [1.5, -2.0, 0.5, 3.0];
    let b_true = -1.0;
    let mut x = vec![0.0f32; N * D];
    let mut y = vec![0.0f32; N];
    for i in 0..N {
        let mut t = b_true;
        for j in 0..D {
            let v = rng.normal() as f32;
            x[i * D + j] = v;
            t += w_true[j] * v;
        }
        y[i] = t + 0.1 * rng.normal() as f32;
    }
    // Normal equations AᵀA θ = Aᵀy with A = [x, 1], solved by Gaussian elimination in f64.
    let m = D + 1;
    let mut a = vec![0.0f64; m * (m + 1)];
    for i in 0..N {
        let row: Vec<f64> = (0..m)
            .map(|j| if j < D { x[i * D + j] as f64 } else { 1.0 })
            .collect();
        for r in 0..m {
            for c in 0..m {
                a[r * (m + 1) + c] += row[r] * row[c];
            }
            a[r * (m + 1) + m] += row[r] * y[i] as f64;
        }
    }
    for k in 0..m {
        let piv = (k..m)
            .max_by(|&p, &q| {
                a[p * (m + 1) + k]
                    .abs()
                    .total_cmp(&a[q * (m + 1) + k].abs())
            })
            .unwrap();
        for c in 0..=m {
            a.swap(k * (m + 1) + c, piv * (m + 1) + c);
        }
        for r in 0..m {
            if r != k {
                let f = a[r * (m + 1) + k] / a[k * (m + 1) + k];
                for c in k..=m {
                    a[r * (m + 1) + c] -= f * a[k * (m + 1) + c];
                }
            }
        }
    }
    let solution = (0..m)
        .map(|k| a[k * (m + 1) + m] / a[k * (m + 1) + k])
        .collect();
    Problem { x, y, solution }
}

/// Mean squared error and its gradient with respect to `[w; b]`.
fn loss_and_grad(p: &Problem, theta: &[f32], grad: &mut [f32]) -> f64 {
    grad.fill(0.0);
    let mut loss = 0.0f64;
    for i in 0..N {
        let row = &p.x[i * D..(i + 1) * D];
        let pred = theta[D] + theta[..D].iter().zip(row).map(|(t, x)| t * x).sum::<f32>();
        let r = pred - p.y[i];
        loss += (r * r) as f64;
        let g = 2.0 * r / N as f32;
        for (gj, x) in grad[..D].iter_mut().zip(row) {
            *gj += g * x;
        }
        grad[D] += g;
    }
    loss / N as f64
}

/// Trains from zeros for `steps`, returning the largest distance to the closed-form weights.
fn fit(opt: &mut dyn Optimizer, steps: usize, anneal_at: Option<usize>) -> f64 {
    let p = problem(7);
    let mut theta = vec![0.0f32; D + 1];
    let mut grad = vec![0.0f32; D + 1];
    let initial = loss_and_grad(&p, &theta, &mut grad);
    let mut last = initial;
    for s in 0..steps {
        if Some(s) == anneal_at {
            opt.set_lr_scale(0.05);
        }
        last = loss_and_grad(&p, &theta, &mut grad);
        opt.step(&mut theta, &grad);
    }
    assert!(last < initial * 1e-2, "loss {initial} -> {last}");
    theta
        .iter()
        .zip(&p.solution)
        .map(|(&t, &s)| (t as f64 - s).abs())
        .fold(0.0, f64::max)
}

#[test]
fn closed_form_solution_is_near_the_generating_weights() {
    let p = problem(7);
    let truth = [1.5, -2.0, 0.5, 3.0, -1.0];
    for (s, t) in p.solution.iter().zip(truth) {
        assert!((s - t).abs() < 0.05, "{s} vs {t}");
    }
}

#[test]
fn adam_fits_linear_regression() {
    let cfg = AdamConfig {
        lr: 0.05,
        ..AdamConfig::default()
    };
    let mut opt = Adam::new(D + 1, cfg).unwrap();
    let err = fit(&mut opt, 600, Some(400));
    assert!(
        err < 1e-3,
        "Adam ends {err:e} from the least-squares weights"
    );
}

#[test]
fn rmsprop_fits_linear_regression() {
    let cfg = RmsPropConfig {
        lr: 0.02,
        ..RmsPropConfig::default()
    };
    let mut opt = RmsProp::new(D + 1, cfg).unwrap();
    let err = fit(&mut opt, 600, Some(400));
    assert!(
        err < 1e-3,
        "RMSprop ends {err:e} from the least-squares weights"
    );
}

#[test]
fn sgd_fits_linear_regression() {
    let mut plain = Sgd::new(
        D + 1,
        SgdConfig {
            lr: 0.1,
            ..SgdConfig::default()
        },
    )
    .unwrap();
    let err = fit(&mut plain, 300, None);
    assert!(
        err < 1e-4,
        "SGD ends {err:e} from the least-squares weights"
    );
    let mut heavy = Sgd::new(
        D + 1,
        SgdConfig {
            lr: 0.02,
            momentum: 0.9,
            weight_decay: 0.0,
        },
    )
    .unwrap();
    let err = fit(&mut heavy, 300, None);
    assert!(
        err < 1e-4,
        "SGD+momentum ends {err:e} from the least-squares weights"
    );
}

#[test]
fn config_built_optimisers_learn_and_survive_a_checkpoint() {
    let cfg: OptimizerConfig =
        serde_json::from_str(r#"{"kind": "adam", "lr": 0.05, "eps": 1e-5}"#).unwrap();
    let mut opt = cfg.build(D + 1).unwrap();
    let p = problem(7);
    let mut theta = vec![0.0f32; D + 1];
    let mut grad = vec![0.0f32; D + 1];
    for _ in 0..100 {
        loss_and_grad(&p, &theta, &mut grad);
        opt.step(&mut theta, &grad);
    }
    // Round-trip the state through JSON and continue both copies: they must agree exactly.
    let json = serde_json::to_string(&opt).unwrap();
    let mut restored: chorus_nn::optim::AnyOptimizer = serde_json::from_str(&json).unwrap();
    restored.validate(D + 1).unwrap();
    assert!(restored.validate(D + 2).is_err());
    let mut theta2 = theta.clone();
    for _ in 0..50 {
        loss_and_grad(&p, &theta, &mut grad);
        opt.step(&mut theta, &grad);
        loss_and_grad(&p, &theta2, &mut grad);
        restored.step(&mut theta2, &grad);
    }
    assert_eq!(theta, theta2);
    assert_eq!(restored.steps(), 150);
    assert!(serde_json::from_str::<OptimizerConfig>(r#"{"kind": "adam", "lrr": 1}"#).is_err());
}
