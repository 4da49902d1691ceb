//! Initialisers: orthogonality with torch's sign convention, bounds and moments of the uniform
//! and normal inits, fans from PyTorch shapes, and config-driven initialisation of a store.

use chorus_nn::init::{
    self, fans, gain, init_param, kaiming_normal, kaiming_uniform, orthogonal, torch_linear,
    torch_rnn, xavier_uniform, Init, Nonlinearity,
};
use chorus_nn::{NnError, Params};
use chorus_rng::Rng;

fn matmul_t(a: &[f32], b: &[f32], rows_a: usize, rows_b: usize, inner: usize) -> Vec<f64> {
    // a [rows_a × inner] · bᵀ, b [rows_b × inner].
    let mut out = vec![0.0f64; rows_a * rows_b];
    for i in 0..rows_a {
        for j in 0..rows_b {
            out[i * rows_b + j] = (0..inner)
                .map(|k| a[i * inner + k] as f64 * b[j * inner + k] as f64)
                .sum();
        }
    }
    out
}

fn transpose(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; a.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = a[r * cols + c];
        }
    }
    t
}

fn assert_scaled_identity(m: &[f64], n: usize, g2: f64, tol: f64, what: &str) {
    for i in 0..n {
        for j in 0..n {
            let want = if i == j { g2 } else { 0.0 };
            let got = m[i * n + j];
            assert!(
                (got - want).abs() < tol,
                "{what}: [{i},{j}] = {got}, want {want}"
            );
        }
    }
}

#[test]
fn orthogonal_wide_has_orthonormal_rows() {
    let (rows, cols, g) = (5, 8, 1.0f32);
    let mut w = vec![0.0f32; rows * cols];
    orthogonal(&mut w, rows, cols, g, &mut Rng::new(1));
    assert_scaled_identity(&matmul_t(&w, &w, rows, rows, cols), rows, 1.0, 1e-6, "W Wᵀ");
}

#[test]
fn orthogonal_tall_has_orthonormal_columns_with_gain() {
    let (rows, cols, g) = (9, 4, std::f32::consts::SQRT_2);
    let mut w = vec![0.0f32; rows * cols];
    orthogonal(&mut w, rows, cols, g, &mut Rng::new(2));
    let wt = transpose(&w, rows, cols);
    assert_scaled_identity(
        &matmul_t(&wt, &wt, cols, cols, rows),
        cols,
        2.0,
        1e-6,
        "WᵀW",
    );
}

#[test]
fn orthogonal_square_and_large_sizes() {
    for &(n, g) in &[(1usize, 0.01f32), (6, 3.0), (64, 1.0)] {
        let mut w = vec![0.0f32; n * n];
        orthogonal(&mut w, n, n, g, &mut Rng::new(3));
        let g2 = (g as f64) * (g as f64);
        let tol = 1e-5 * g2.max(1.0);
        assert_scaled_identity(&matmul_t(&w, &w, n, n, n), n, g2, tol, "W Wᵀ");
        let wt = transpose(&w, n, n);
        assert_scaled_identity(&matmul_t(&wt, &wt, n, n, n), n, g2, tol, "WᵀW");
    }
    // A 1×1 matrix: Q·R = x with R > 0 forces Q = sign(x), so W = gain·sign(x).
    for seed in 0..8 {
        let x = Rng::new(seed).normal();
        let mut w = [0.0f32];
        orthogonal(&mut w, 1, 1, 0.5, &mut Rng::new(seed));
        assert_eq!(w[0], 0.5 * x.signum() as f32, "seed {seed}");
    }
}

/// torch.nn.init.orthogonal_ is the Q of the QR of the drawn normal matrix with R's diagonal
/// made positive: so Qᵀ·A must be upper triangular with a positive diagonal.
#[test]
fn orthogonal_follows_torch_sign_convention() {
    // Tall: A is rows × cols as drawn (row-major).
    let (rows, cols) = (7, 4);
    let mut draw = Rng::new(11);
    let a: Vec<f32> = (0..rows * cols).map(|_| draw.normal() as f32).collect();
    let mut w = vec![0.0f32; rows * cols];
    orthogonal(&mut w, rows, cols, 1.0, &mut Rng::new(11));
    // R = Wᵀ A (cols × cols).
    let wt = transpose(&w, rows, cols);
    let at = transpose(&a, rows, cols);
    let r = matmul_t(&wt, &at, cols, cols, rows);
    for i in 0..cols {
        assert!(r[i * cols + i] > 0.1, "R[{i},{i}] = {}", r[i * cols + i]);
        for j in 0..i {
            assert!(
                r[i * cols + j].abs() < 1e-5,
                "R[{i},{j}] = {}",
                r[i * cols + j]
            );
        }
    }
    // Wide: torch draws rows × cols, QR-factorises the transpose Aᵀ = Q'R, W = Q'ᵀ;
    // so W·Aᵀ = R (rows × rows) is upper triangular with a positive diagonal.
    let (rows, cols) = (3, 6);
    let mut draw = Rng::new(12);
    let a: Vec<f32> = (0..rows * cols).map(|_| draw.normal() as f32).collect();
    let mut w = vec![0.0f32; rows * cols];
    orthogonal(&mut w, rows, cols, 1.0, &mut Rng::new(12));
    let r = matmul_t(&w, &a, rows, rows, cols);
    for i in 0..rows {
        assert!(r[i * rows + i] > 0.1, "R[{i},{i}] = {}", r[i * rows + i]);
        for j in 0..i {
            assert!(
                r[i * rows + j].abs() < 1e-5,
                "R[{i},{j}] = {}",
                r[i * rows + j]
            );
        }
    }
}

#[test]
fn orthogonal_entries_have_haar_moments() {
    // Entries of a Haar orthogonal n×n matrix have mean 0 and variance 1/n.
    let n = 64;
    let mut w = vec![0.0f32; n * n];
    orthogonal(&mut w, n, n, 1.0, &mut Rng::new(4));
    let (mean, var) = moments(&w);
    assert!(
        mean.abs() < 3.0 * (1.0 / (n * n * n) as f64).sqrt(),
        "mean {mean}"
    );
    assert!(
        (var * n as f64 - 1.0).abs() < 0.01,
        "n·var = {}",
        var * n as f64
    );
}

#[test]
fn seeds_determine_the_draws() {
    let mut a = vec![0.0f32; 12];
    let mut b = vec![0.0f32; 12];
    orthogonal(&mut a, 3, 4, 1.0, &mut Rng::new(5));
    orthogonal(&mut b, 3, 4, 1.0, &mut Rng::new(5));
    assert_eq!(a, b);
    orthogonal(&mut b, 3, 4, 1.0, &mut Rng::new(6));
    assert_ne!(a, b);
}

fn moments(w: &[f32]) -> (f64, f64) {
    let n = w.len() as f64;
    let mean = w.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = w.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean, var)
}

/// Bounds, spread and the first two moments of a U(±bound) sample.
fn check_uniform(w: &[f32], bound: f64, what: &str) {
    let max = w.iter().map(|x| x.abs() as f64).fold(0.0, f64::max);
    assert!(max <= bound, "{what}: |x| = {max} beyond bound {bound}");
    assert!(
        max > 0.95 * bound,
        "{what}: max |x| = {max} far inside bound {bound}"
    );
    let (mean, var) = moments(w);
    let n = w.len() as f64;
    // Standard errors: mean bound/√(3n), variance (b²/3)·√(0.8/n); allow 4 of them.
    assert!(
        mean.abs() < 4.0 * bound / (3.0 * n).sqrt(),
        "{what}: mean {mean}"
    );
    let want = bound * bound / 3.0;
    assert!(
        (var - want).abs() < 4.0 * want * (0.8 / n).sqrt(),
        "{what}: var {var}, want {want}"
    );
}

#[test]
fn torch_linear_init_is_uniform_over_inverse_sqrt_fan_in() {
    // QMIX's agent input layer: Linear(45 → 64).
    let (fan_in, out) = (45, 64);
    let mut w = vec![0.0f32; out * fan_in];
    let mut b = vec![0.0f32; out];
    torch_linear(&mut w, Some(&mut b), fan_in, &mut Rng::new(7));
    let bound = 1.0 / (fan_in as f64).sqrt(); // 0.149
    check_uniform(&w, bound, "weight");
    assert!(b.iter().all(|x| (x.abs() as f64) <= bound));
    assert!(b.iter().any(|&x| x != 0.0));
}

#[test]
fn torch_gru_init_is_uniform_over_inverse_sqrt_hidden() {
    let hidden = 64;
    let mut w = vec![0.0f32; 3 * hidden * hidden];
    torch_rnn(&mut w, hidden, &mut Rng::new(8));
    check_uniform(&w, 0.125, "weight_hh");
}

#[test]
fn kaiming_and_xavier_scales() {
    let fan = 100;
    let mut w = vec![0.0f32; 200 * fan];
    let g = gain(Nonlinearity::Relu);
    kaiming_uniform(&mut w, fan, g, &mut Rng::new(9));
    // bound = √2·√(3/100) = 0.2449, variance = 2/fan.
    check_uniform(&w, (6.0f64 / 100.0).sqrt(), "kaiming_uniform");
    kaiming_normal(&mut w, fan, g, &mut Rng::new(10));
    let (mean, var) = moments(&w);
    assert!(
        mean.abs() < 4.0 * (0.02f64 / w.len() as f64).sqrt(),
        "mean {mean}"
    );
    assert!(
        (var / 0.02 - 1.0).abs() < 4.0 * (2.0 / w.len() as f64).sqrt(),
        "var {var}"
    );
    xavier_uniform(&mut w, 100, 200, 1.0, &mut Rng::new(11));
    check_uniform(&w, (6.0f64 / 300.0).sqrt(), "xavier_uniform");
}

#[test]
fn constant_and_zeros() {
    let mut w = vec![3.0f32; 5];
    init::zeros(&mut w);
    assert!(w.iter().all(|&x| x == 0.0));
    init::constant(&mut w, 1.5);
    assert!(w.iter().all(|&x| x == 1.5));
}

#[test]
fn fans_follow_pytorch_shapes() {
    assert_eq!(fans(&[64, 45]).unwrap(), (45, 64));
    assert_eq!(fans(&[3, 64, 64]).unwrap(), (64 * 64, 3 * 64));
    assert!(matches!(fans(&[7]), Err(NnError::Shape { .. })));
}

#[test]
fn init_param_uses_each_tensor_shape() {
    let mut p = Params::new();
    let w = p.add("mixer.hyper_w1.weight", &[128, 90]);
    let b = p.add("mixer.hyper_w1.bias", &[128]);
    let ln = p.add("ln.weight", &[6]);
    let mut rng = Rng::new(12);
    init_param(&mut p, w, Init::Orthogonal { gain: 2.0 }, &mut rng).unwrap();
    init_param(&mut p, b, Init::TorchLinearBias { fan_in: 90 }, &mut rng).unwrap();
    init_param(&mut p, ln, Init::Constant { value: 1.0 }, &mut rng).unwrap();
    // 128 × 90 is tall: columns orthogonal with norm² = gain² = 4.
    let wt = transpose(p.get(w), 128, 90);
    assert_scaled_identity(&matmul_t(&wt, &wt, 90, 90, 128), 90, 4.0, 1e-4, "WᵀW");
    let bound = 1.0 / 90f32.sqrt();
    assert!(p.get(b).iter().all(|x| x.abs() <= bound));
    assert!(p.get(ln).iter().all(|&x| x == 1.0));
    // A 1-D tensor has no fans: an orthogonal or default-Linear init of it is an error.
    let err = init_param(&mut p, ln, Init::Orthogonal { gain: 1.0 }, &mut rng).unwrap_err();
    assert!(matches!(err, NnError::Shape { got, .. } if got == vec![6]));
    assert!(init_param(&mut p, ln, Init::TorchLinear, &mut rng).is_err());
    // Configs name initialisers as tagged JSON.
    let i: Init = serde_json::from_str(r#"{"kind": "orthogonal", "gain": 0.01}"#).unwrap();
    assert_eq!(i, Init::Orthogonal { gain: 0.01 });
    assert!(serde_json::from_str::<Init>(r#"{"kind": "orthogonal", "gian": 1}"#).is_err());
}
