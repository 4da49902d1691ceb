//! Learning tests on the tape: with each optimiser (Adam, RMSprop, SGD with momentum), an MLP
//! fits a small nonlinear regression and a GRU learns to recall the first input of a sequence,
//! within a fixed number of steps from a fixed seed.

#![allow(clippy::needless_range_loop)]

use chorus_nn::layers::{Gru, Linear, Mlp, WeightInit};
use chorus_nn::optim::{
    clip_grad_norm, Adam, AdamConfig, OptimizerConfig, RmsPropConfig, SgdConfig,
};
use chorus_nn::{Act, Params, Tape};
use chorus_rng::Rng;

fn optimisers() -> Vec<(&'static str, OptimizerConfig)> {
    vec![
        (
            "adam",
            OptimizerConfig::Adam(AdamConfig {
                lr: 1e-2,
                ..AdamConfig::default()
            }),
        ),
        (
            "rmsprop",
            OptimizerConfig::RmsProp(RmsPropConfig {
                lr: 3e-3,
                ..RmsPropConfig::default()
            }),
        ),
        (
            "sgd",
            OptimizerConfig::Sgd(SgdConfig {
                lr: 0.05,
                momentum: 0.9,
                ..SgdConfig::default()
            }),
        ),
    ]
}

#[test]
fn mlp_fits_a_regression_with_every_optimiser() {
    for (name, cfg) in optimisers() {
        let mut rng = Rng::new(5);
        let n = 128;
        let x: Vec<f32> = (0..2 * n).map(|_| rng.uniform_f32(-1.5, 1.5)).collect();
        let y: Vec<f32> = (0..n)
            .map(|i| x[2 * i].sin() + 0.5 * x[2 * i + 1] * x[2 * i + 1])
            .collect();
        let mut p = Params::new();
        let mlp = Mlp::new(
            &mut p,
            "mlp",
            &[2, 32, 32, 1],
            Act::Tanh,
            Act::None,
            WeightInit::Torch,
            &mut rng,
        );
        let mut opt = cfg.build(p.len()).unwrap();
        let mut t = Tape::new();
        let mut first = 0.0;
        let mut last = 0.0;
        for step in 0..600 {
            t.reset();
            let xv = t.input(&x, &[n, 2]);
            let yv = t.input(&y, &[n, 1]);
            let pred = mlp.forward(&mut t, &p, xv);
            let loss = t.mse(pred, yv);
            p.zero_grad();
            t.backward(loss, &mut p);
            chorus_nn::optim::Optimizer::step(&mut opt, &mut p.data, &p.grad);
            last = t.value(loss)[0];
            if step == 0 {
                first = last;
            }
        }
        eprintln!("{name}: MSE {first} -> {last}");
        assert!(
            last < 0.01 && last < first / 20.0,
            "{name}: MSE {first} -> {last}"
        );
    }
}

#[test]
fn gru_recalls_the_first_input_with_every_optimiser() {
    let (len, classes, hidden, batch) = (6, 4, 16, 64);
    for (name, cfg) in optimisers() {
        let mut rng = Rng::new(11);
        let mut p = Params::new();
        let gru = Gru::new(&mut p, "gru", classes, hidden, WeightInit::Torch, &mut rng);
        let head = Linear::new(
            &mut p,
            "head",
            hidden,
            classes,
            true,
            WeightInit::Torch,
            &mut rng,
        );
        let mut opt = cfg.build(p.len()).unwrap();
        let mut t = Tape::new();
        let sample = |rng: &mut Rng| {
            let mut x = vec![0.0f32; len * batch * classes];
            let mut first = vec![0u32; batch];
            for b in 0..batch {
                for s in 0..len {
                    let c = rng.index(classes);
                    x[(s * batch + b) * classes + c] = 1.0;
                    if s == 0 {
                        first[b] = c as u32;
                    }
                }
            }
            (x, first)
        };
        let run = |t: &mut Tape, p: &Params, x: &[f32], y: &[u32]| {
            t.reset();
            let xv = t.input(x, &[len, batch, classes]);
            let h0 = t.full(&[batch, hidden], 0.0);
            let hs = gru.forward(t, p, xv, h0, None);
            let hl = t.rows(hs, len - 1, len);
            let hl = t.reshape(hl, &[batch, hidden]);
            let logits = head.forward(t, p, hl, Act::None);
            let ids = t.ids(y);
            (t.cross_entropy(logits, ids, None), logits)
        };
        for _ in 0..400 {
            let (x, y) = sample(&mut rng);
            let (loss, _) = run(&mut t, &p, &x, &y);
            p.zero_grad();
            t.backward(loss, &mut p);
            clip_grad_norm(&mut p.grad, 5.0);
            chorus_nn::optim::Optimizer::step(&mut opt, &mut p.data, &p.grad);
        }
        let (x, y) = sample(&mut rng);
        let (_, logits) = run(&mut t, &p, &x, &y);
        let guess = t.argmax(logits);
        let correct = t
            .ids_slice(guess)
            .iter()
            .zip(&y)
            .filter(|(a, b)| a == b)
            .count();
        let acc = correct as f32 / batch as f32;
        eprintln!("{name}: recall accuracy {acc}");
        assert!(acc >= 0.9, "{name}: recall accuracy {acc} (chance 0.25)");
    }
}

#[test]
fn adam_on_the_tape_matches_adam_on_a_closed_form_gradient() {
    // A linear model's MSE gradient is known in closed form: the tape must produce it within
    // 1e-5, and one Adam step from it must move every parameter by lr (within 1e-5).
    let mut rng = Rng::new(3);
    let mut p = Params::new();
    let lin = Linear::new(&mut p, "l", 3, 1, true, WeightInit::Torch, &mut rng);
    let x: Vec<f32> = (0..12).map(|_| rng.normal_f32(0.0, 1.0)).collect();
    let y: Vec<f32> = (0..4).map(|_| rng.normal_f32(0.0, 1.0)).collect();
    let mut t = Tape::new();
    let xv = t.input(&x, &[4, 3]);
    let yv = t.input(&y, &[4, 1]);
    let pred = lin.forward(&mut t, &p, xv, Act::None);
    let loss = t.mse(pred, yv);
    p.zero_grad();
    t.backward(loss, &mut p);
    let w = p.get(lin.weight).to_vec();
    let b = p.get(lin.bias.unwrap())[0];
    let mut gw = [0f32; 3];
    let mut gb = 0f32;
    for r in 0..4 {
        let e = (0..3).map(|j| w[j] * x[r * 3 + j]).sum::<f32>() + b - y[r];
        for j in 0..3 {
            gw[j] += 2.0 * e * x[r * 3 + j] / 4.0;
        }
        gb += 2.0 * e / 4.0;
    }
    for j in 0..3 {
        assert!((p.grad(lin.weight)[j] - gw[j]).abs() < 1e-5);
    }
    assert!((p.grad(lin.bias.unwrap())[0] - gb).abs() < 1e-5);
    let mut adam = Adam::new(p.len(), AdamConfig::default()).unwrap();
    let before = p.data.clone();
    chorus_nn::optim::Optimizer::step(&mut adam, &mut p.data, &p.grad);
    for (a, b) in p.data.iter().zip(&before) {
        // Adam's first step moves every parameter with a nonzero gradient by lr
        assert!(((a - b).abs() - 1e-3).abs() < 1e-5);
    }
}
