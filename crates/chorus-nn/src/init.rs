//! Parameter initialisers with `torch.nn.init` semantics, drawing from a caller-owned
//! [`chorus_rng::Rng`] so that a seed fixes every network of an experiment.
//!
//! The distributions are PyTorch's; the random streams are ours (bit-equality with torch's
//! Mersenne twister is neither possible nor useful). What the seed code uses:
//! - orthogonal weights with a gain (QMIX linears gain 1, mixer/MAPPO gain √2 or 0.01), bias 0;
//! - PyTorch's default `nn.Linear` init (`kaiming_uniform_(a=√5)`, i.e. `U(±1/√fan_in)` for the
//!   weight, and `U(±1/√fan_in)` for the bias);
//! - PyTorch's default `nn.GRU` init (`U(±1/√hidden)` for every weight and bias).
//!
//! Shapes follow PyTorch: a weight is `[out, in, ...]`, `fan_in = in · receptive field`,
//! `fan_out = out · receptive field`; the orthogonal init views it as `shape[0] × rest`.

use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use crate::{NnError, ParamId, Params};

/// Activation functions whose recommended gain PyTorch tabulates (`calculate_gain`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Nonlinearity {
    /// Identity / linear layers: gain 1.
    Linear,
    /// Gain 1.
    Sigmoid,
    /// Gain 5/3.
    Tanh,
    /// Gain √2.
    Relu,
    /// Gain √(2/(1+slope²)).
    LeakyRelu(f64),
    /// Gain 3/4 (PyTorch's SELU value).
    Selu,
}

/// `torch.nn.init.calculate_gain`.
pub fn gain(nl: Nonlinearity) -> f32 {
    match nl {
        Nonlinearity::Linear | Nonlinearity::Sigmoid => 1.0,
        Nonlinearity::Tanh => 5.0 / 3.0,
        Nonlinearity::Relu => std::f32::consts::SQRT_2,
        Nonlinearity::LeakyRelu(a) => (2.0 / (1.0 + a * a)).sqrt() as f32,
        Nonlinearity::Selu => 0.75,
    }
}

/// `(fan_in, fan_out)` of a weight of `shape` (PyTorch's `_calculate_fan_in_and_fan_out`);
/// tensors of fewer than two dimensions have no fans.
pub fn fans(shape: &[usize]) -> Result<(usize, usize), NnError> {
    if shape.len() < 2 {
        return Err(NnError::Shape {
            context: "fan-in/fan-out needs a weight of at least 2 dimensions".to_string(),
            expected: vec![0, 0],
            got: shape.to_vec(),
        });
    }
    let receptive: usize = shape[2..].iter().product();
    Ok((shape[1] * receptive, shape[0] * receptive))
}

/// Fills with zeros.
pub fn zeros(w: &mut [f32]) {
    w.fill(0.0);
}

/// Fills with one value.
pub fn constant(w: &mut [f32], value: f32) {
    w.fill(value);
}

/// Independent draws from `U[lo, hi)`.
pub fn uniform(w: &mut [f32], lo: f32, hi: f32, rng: &mut Rng) {
    for x in w {
        *x = rng.uniform(lo as f64, hi as f64) as f32;
    }
}

/// Independent draws from `N(mean, std²)`.
pub fn normal(w: &mut [f32], mean: f32, std: f32, rng: &mut Rng) {
    for x in w {
        *x = (mean as f64 + std as f64 * rng.normal()) as f32;
    }
}

/// `kaiming_uniform_`: `U(±gain·√(3/fan))`, where `fan` is the fan-in (PyTorch's default
/// mode) or the fan-out.
pub fn kaiming_uniform(w: &mut [f32], fan: usize, gain: f32, rng: &mut Rng) {
    let bound = if fan == 0 {
        0.0
    } else {
        gain * (3.0 / fan as f32).sqrt()
    };
    uniform(w, -bound, bound, rng);
}

/// `kaiming_normal_`: `N(0, (gain/√fan)²)`.
pub fn kaiming_normal(w: &mut [f32], fan: usize, gain: f32, rng: &mut Rng) {
    let std = if fan == 0 {
        0.0
    } else {
        gain / (fan as f32).sqrt()
    };
    normal(w, 0.0, std, rng);
}

/// `xavier_uniform_`: `U(±gain·√(6/(fan_in+fan_out)))`.
pub fn xavier_uniform(w: &mut [f32], fan_in: usize, fan_out: usize, gain: f32, rng: &mut Rng) {
    let s = fan_in + fan_out;
    let bound = if s == 0 {
        0.0
    } else {
        gain * (6.0 / s as f32).sqrt()
    };
    uniform(w, -bound, bound, rng);
}

/// PyTorch's default `nn.Linear` init: weight `[out, in]` from `kaiming_uniform_(a=√5)`, which is
/// `U(±1/√in)`, then the bias from `U(±1/√in)` (drawn in that order, as PyTorch does).
pub fn torch_linear(weight: &mut [f32], bias: Option<&mut [f32]>, fan_in: usize, rng: &mut Rng) {
    // gain(leaky_relu, √5) = √(2/6) and √3·√(1/3) = 1.
    let bound = if fan_in == 0 {
        0.0
    } else {
        1.0 / (fan_in as f32).sqrt()
    };
    uniform(weight, -bound, bound, rng);
    if let Some(b) = bias {
        uniform(b, -bound, bound, rng);
    }
}

/// PyTorch's default `nn.GRU`/`nn.GRUCell` (and `nn.RNN`, `nn.LSTM`) init for one tensor:
/// `U(±1/√hidden)`, the same for weights and biases.
pub fn torch_rnn(w: &mut [f32], hidden: usize, rng: &mut Rng) {
    let bound = if hidden == 0 {
        0.0
    } else {
        1.0 / (hidden as f32).sqrt()
    };
    uniform(w, -bound, bound, rng);
}

/// `orthogonal_`: `w` (row-major `rows × cols`) becomes `gain ·` a random matrix with
/// orthonormal rows (`rows ≤ cols`) or orthonormal columns (`rows ≥ cols`), drawn uniformly (Haar)
/// as PyTorch does: the QR factorisation of a standard normal matrix (transposed when it is wide),
/// with the signs of Q's columns set so that R has a positive diagonal.
///
/// Panics if `w.len() != rows * cols` (sizes come from the model code).
pub fn orthogonal(w: &mut [f32], rows: usize, cols: usize, gain: f32, rng: &mut Rng) {
    assert_eq!(
        w.len(),
        rows * cols,
        "orthogonal: buffer of {} for a {rows}x{cols} matrix",
        w.len()
    );
    if w.is_empty() {
        return;
    }
    // Work on the tall orientation m × n (m ≥ n), column-major (columns contiguous), in f64.
    let (m, n) = if rows >= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    let mut a = vec![0.0f64; m * n];
    // PyTorch draws the rows × cols matrix and transposes it when wide; draw in that order.
    for r in 0..rows {
        for c in 0..cols {
            let x = rng.normal();
            if rows >= cols {
                a[c * m + r] = x;
            } else {
                a[r * m + c] = x;
            }
        }
    }
    let q = householder_q(&mut a, m, n);
    for r in 0..rows {
        for c in 0..cols {
            let v = if rows >= cols {
                q[c * m + r]
            } else {
                q[r * m + c]
            };
            w[r * cols + c] = (gain as f64 * v) as f32;
        }
    }
}

fn dot(x: &[f64], y: &[f64]) -> f64 {
    // Four independent sums so the loop vectorises (a strict left-to-right sum cannot).
    let mut acc = [0.0f64; 4];
    let (xc, yc) = (x.chunks_exact(4), y.chunks_exact(4));
    let tail: f64 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in xc.zip(yc) {
        for l in 0..4 {
            acc[l] += a[l] * b[l];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// `y ← y − f·x`.
fn axpy(y: &mut [f64], f: f64, x: &[f64]) {
    y.iter_mut().zip(x).for_each(|(y, x)| *y -= f * x);
}

/// Thin Q (m × n, column-major) of the QR factorisation of `a` (m × n, m ≥ n, column-major,
/// overwritten), with column signs chosen so that diag(R) ≥ 0 (PyTorch's `q * sign(diag(r))`).
fn householder_q(a: &mut [f64], m: usize, n: usize) -> Vec<f64> {
    // Unit Householder vectors (rows k..m of column k of `vs`) and R's diagonal.
    let mut vs = vec![0.0f64; m * n];
    let mut rd = vec![0.0f64; n];
    for k in 0..n {
        let col = &a[k * m + k..(k + 1) * m];
        let norm = dot(col, col).sqrt();
        let akk = col[0];
        // Reflect x onto −sign(x₀)·‖x‖·e₁ (the stable choice); R_kk is that value.
        let alpha = if akk >= 0.0 { -norm } else { norm };
        let v = &mut vs[k * m + k..(k + 1) * m];
        v.copy_from_slice(col);
        v[0] -= alpha;
        let vnorm = dot(v, v).sqrt();
        if vnorm > 0.0 {
            v.iter_mut().for_each(|x| *x /= vnorm);
            rd[k] = alpha;
            // Apply H = I − 2vvᵀ to the remaining columns.
            for j in k..n {
                let cj = &mut a[j * m + k..(j + 1) * m];
                let f = 2.0 * dot(v, cj);
                axpy(cj, f, v);
            }
        } else {
            // The column is already zero from the diagonal down: H = I.
            rd[k] = akk;
        }
    }
    // Q = H₀ H₁ … H_{n−1} applied to the first n columns of the identity.
    let mut q = vec![0.0f64; m * n];
    for j in 0..n {
        q[j * m + j] = 1.0;
    }
    for k in (0..n).rev() {
        let v = &vs[k * m + k..(k + 1) * m];
        // Columns j < k are still e_j, which H_k (acting on rows ≥ k) leaves alone.
        for j in k..n {
            let qj = &mut q[j * m + k..(j + 1) * m];
            let f = 2.0 * dot(v, qj);
            axpy(qj, f, v);
        }
    }
    for (j, &d) in rd.iter().enumerate() {
        if d < 0.0 {
            q[j * m..(j + 1) * m].iter_mut().for_each(|x| *x = -*x);
        }
    }
    q
}

/// An initialiser chosen by name in model or experiment configs, applied to one tensor of a
/// [`Params`] store with [`init_param`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Init {
    /// All zeros (the seed code's biases).
    Zeros,
    /// One value everywhere (e.g. layer-norm weights 1).
    Constant {
        /// The value.
        value: f32,
    },
    /// `U[lo, hi)`.
    Uniform {
        /// Lower bound.
        lo: f32,
        /// Upper bound.
        hi: f32,
    },
    /// `N(mean, std²)`.
    Normal {
        /// Mean.
        mean: f32,
        /// Standard deviation.
        std: f32,
    },
    /// `orthogonal_(gain)` over `shape[0] × rest`.
    Orthogonal {
        /// Gain (1, √2 = `gain(Relu)`, 0.01 for policy heads).
        gain: f32,
    },
    /// `kaiming_uniform_` in fan-in mode with an explicit gain.
    KaimingUniform {
        /// Gain.
        gain: f32,
    },
    /// `kaiming_normal_` in fan-in mode with an explicit gain.
    KaimingNormal {
        /// Gain.
        gain: f32,
    },
    /// PyTorch's default Linear weight init, `U(±1/√fan_in)`.
    TorchLinear,
    /// `U(±1/√fan_in)` for a bias, given the fan-in of its layer's weight.
    TorchLinearBias {
        /// Fan-in of the layer the bias belongs to.
        fan_in: usize,
    },
    /// PyTorch's default recurrent init, `U(±1/√hidden)`.
    TorchRnn {
        /// Hidden size of the recurrent layer.
        hidden: usize,
    },
}

/// Initialises tensor `id` of `params`. Fails with [`NnError::Shape`] when the initialiser needs
/// a weight (orthogonal, Kaiming, default Linear) and the tensor has fewer than two dimensions.
pub fn init_param(
    params: &mut Params,
    id: ParamId,
    init: Init,
    rng: &mut Rng,
) -> Result<(), NnError> {
    let shape = params.info(id).shape.clone();
    let w = params.get_mut(id);
    match init {
        Init::Zeros => zeros(w),
        Init::Constant { value } => constant(w, value),
        Init::Uniform { lo, hi } => uniform(w, lo, hi, rng),
        Init::Normal { mean, std } => normal(w, mean, std, rng),
        Init::Orthogonal { gain } => {
            fans(&shape)?;
            let rows = shape[0];
            let cols = w.len().checked_div(rows).unwrap_or(0);
            orthogonal(w, rows, cols, gain, rng);
        }
        Init::KaimingUniform { gain } => kaiming_uniform(w, fans(&shape)?.0, gain, rng),
        Init::KaimingNormal { gain } => kaiming_normal(w, fans(&shape)?.0, gain, rng),
        Init::TorchLinear => torch_linear(w, None, fans(&shape)?.0, rng),
        Init::TorchLinearBias { fan_in } => torch_linear(&mut [], Some(w), fan_in, rng),
        Init::TorchRnn { hidden } => torch_rnn(w, hidden, rng),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gains_match_torch_table() {
        assert_eq!(gain(Nonlinearity::Linear), 1.0);
        assert!((gain(Nonlinearity::Tanh) - 5.0 / 3.0).abs() < 1e-7);
        assert!((gain(Nonlinearity::Relu) - 2f32.sqrt()).abs() < 1e-7);
        // leaky_relu with a = √5 is the gain hidden in PyTorch's default Linear init: √(1/3).
        let g = gain(Nonlinearity::LeakyRelu(5f64.sqrt()));
        assert!((g - (1.0f32 / 3.0).sqrt()).abs() < 1e-7);
    }

    #[test]
    fn fans_of_linear_and_conv_shapes() {
        assert_eq!(fans(&[64, 45]).unwrap(), (45, 64));
        assert_eq!(fans(&[8, 3, 2, 2]).unwrap(), (12, 32));
        assert!(matches!(fans(&[5]), Err(NnError::Shape { .. })));
    }
}
