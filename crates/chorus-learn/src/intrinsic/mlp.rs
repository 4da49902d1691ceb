//! The authors' `MLPNetwork` (seed-code §2.2) and its tape-free forward for acting-time
//! rewards.

use chorus_nn::infer::linear_into;
use chorus_nn::layers::{Mlp, WeightInit};
use chorus_nn::optim::{Adam, Optimizer};
use chorus_nn::{Act, Params};
use chorus_nn::{Tape, Var};
use chorus_rng::Rng;

use crate::error::LearnError;

/// `Linear(in,h) → ReLU → [Linear(h,h) → ReLU]×hidden_layers → Linear(h,out)`, orthogonal
/// init with gain √2 on every layer (output included), zero biases, no output activation.
pub fn authors_mlp(
    p: &mut Params,
    name: &str,
    inp: usize,
    hidden: usize,
    hidden_layers: usize,
    out: usize,
    rng: &mut Rng,
) -> Mlp {
    let mut sizes = vec![inp];
    sizes.extend(std::iter::repeat_n(hidden, hidden_layers + 1));
    sizes.push(out);
    Mlp::new(
        p,
        name,
        &sizes,
        Act::Relu,
        Act::None,
        WeightInit::Orthogonal(2f32.sqrt()),
        rng,
    )
}

/// Scratch for [`forward_into`]: two ping-pong buffers as wide as the widest layer times the
/// rows of the largest batch seen.
#[derive(Clone, Debug, Default)]
pub struct MlpScratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

/// Forward of `rows` input rows (`x: [rows, inp]`); returns the output rows (inside `s`).
/// Allocates nothing once `s` has seen a batch this large. One row at a time is a
/// memory-bound matrix-vector product per layer; a whole episode's rows at once is a GEMM
/// that reads each weight once, which is why collection batches its rewards
/// ([`super::Novelty::rewards_rows`]).
pub fn forward_into<'s>(
    p: &Params,
    mlp: &Mlp,
    x: &[f32],
    rows: usize,
    s: &'s mut MlpScratch,
) -> &'s [f32] {
    let width = mlp.layers.iter().map(|l| l.out).max().unwrap_or(0) * rows;
    if s.a.len() < width {
        s.a.resize(width, 0.0);
        s.b.resize(width, 0.0);
    }
    let n = mlp.layers.len();
    let mut src_is_a = false;
    for (k, l) in mlp.layers.iter().enumerate() {
        let act = if k + 1 == n { mlp.out_act } else { mlp.act };
        let (i, o) = (rows * l.inp, rows * l.out);
        if k == 0 {
            linear_into(p, l, &x[..i], &mut s.a[..o], act);
            src_is_a = true;
        } else if src_is_a {
            linear_into(p, l, &s.a[..i], &mut s.b[..o], act);
            src_is_a = false;
        } else {
            linear_into(p, l, &s.b[..i], &mut s.a[..o], act);
            src_is_a = true;
        }
    }
    let out = rows * mlp.layers.last().map_or(0, |l| l.out);
    if src_is_a {
        &s.a[..out]
    } else {
        &s.b[..out]
    }
}

/// One Adam step on the masked mean squared error between `pred` and the constant `target`
/// (mask `m` of their size): the training step of the RND predictor and of E3B's inverse
/// model. A non-finite loss is an error and leaves the parameters untouched.
pub fn masked_mse_step(
    tp: &mut Tape,
    pred: Var,
    target: Var,
    m: Var,
    params: &mut Params,
    opt: &mut Adam,
    what: &'static str,
) -> Result<f32, LearnError> {
    let d = tp.sub(pred, target);
    let d2 = tp.square(d);
    let loss = tp.masked_mean(d2, m);
    let l = tp.value(loss)[0];
    if !l.is_finite() {
        return Err(LearnError::NonFinite {
            what,
            value: l,
            update: opt.steps(),
        });
    }
    params.zero_grad();
    tp.backward(loss, params);
    opt.step(&mut params.data, &params.grad);
    Ok(l)
}
