//! Finite-difference gradient checks of every tape op and layer (issue 3, "Tests").
//!
//! Each check puts the differentiable inputs in a `Params` store, records the op, reduces its
//! output with a fixed random linear functional `Σ c ⊙ y` (so every output entry matters) and
//! compares the tape's gradient with central differences. Inputs of ops with kinks (ReLU, abs,
//! clamp, min/max, Huber) are kept away from the kinks.

use chorus_nn::gradcheck::{check, GradCheck};
use chorus_nn::{Act, ParamId, Params, Tape, Var};
use chorus_rng::Rng;

fn rand_param(p: &mut Params, name: &str, shape: &[usize], rng: &mut Rng, scale: f32) -> ParamId {
    let id = p.add(name, shape);
    for v in p.get_mut(id) {
        *v = rng.normal_f32(0.0, scale);
    }
    id
}

/// `Σ c ⊙ y` with `c` drawn from a fixed seed.
fn lin_loss(t: &mut Tape, y: Var) -> Var {
    let n = t.shape(y).numel();
    let mut rng = Rng::new(99);
    let c: Vec<f32> = (0..n).map(|_| rng.normal_f32(0.0, 1.0)).collect();
    let cv = t.input(&c, t.shape(y).dims());
    let m = t.mul(y, cv);
    t.sum(m)
}

fn away_from_zero(p: &mut Params, id: ParamId, margin: f32) {
    for v in p.get_mut(id) {
        if v.abs() < margin {
            *v = if *v >= 0.0 { margin + *v } else { *v - margin };
        }
    }
}

fn cfg() -> GradCheck {
    GradCheck::default()
}

#[test]
fn linear_with_each_activation() {
    for act in [Act::None, Act::Relu, Act::Tanh, Act::Sigmoid, Act::Elu] {
        let mut rng = Rng::new(1);
        let mut p = Params::new();
        let x = rand_param(&mut p, "x", &[2, 3, 4], &mut rng, 1.0);
        let w = rand_param(&mut p, "w", &[5, 4], &mut rng, 0.7);
        let b = rand_param(&mut p, "b", &[5], &mut rng, 0.5);
        let rep = check(&mut p, cfg(), |t, p| {
            let (x, w, b) = (t.param(p, x), t.param(p, w), t.param(p, b));
            let y = t.linear(x, w, Some(b), act);
            lin_loss(t, y)
        });
        rep.assert_ok(&format!("linear {act:?}"));
    }
}

#[test]
fn matmul_all_transposes() {
    for ta in [false, true] {
        for tb in [false, true] {
            let mut rng = Rng::new(2);
            let mut p = Params::new();
            let a = rand_param(
                &mut p,
                "a",
                if ta { &[4, 3] } else { &[3, 4] },
                &mut rng,
                1.0,
            );
            let b = rand_param(
                &mut p,
                "b",
                if tb { &[5, 4] } else { &[4, 5] },
                &mut rng,
                1.0,
            );
            let rep = check(&mut p, cfg(), |t, p| {
                let (a, b) = (t.param(p, a), t.param(p, b));
                let y = t.matmul(a, b, ta, tb);
                lin_loss(t, y)
            });
            rep.assert_ok(&format!("matmul ta={ta} tb={tb}"));
        }
    }
}

#[test]
fn batched_matmul() {
    let mut rng = Rng::new(3);
    let mut p = Params::new();
    let a = rand_param(&mut p, "a", &[3, 2, 4], &mut rng, 1.0);
    let b = rand_param(&mut p, "b", &[3, 4, 5], &mut rng, 1.0);
    check(&mut p, cfg(), |t, p| {
        let (a, b) = (t.param(p, a), t.param(p, b));
        let y = t.bmm(a, b);
        lin_loss(t, y)
    })
    .assert_ok("bmm");
}

#[test]
fn unary_ops() {
    type F = fn(&mut Tape, Var) -> Var;
    let ops: [(&str, F); 11] = [
        ("relu", |t, x| t.relu(x)),
        ("tanh", |t, x| t.tanh(x)),
        ("sigmoid", |t, x| t.sigmoid(x)),
        ("elu", |t, x| t.elu(x)),
        ("softplus", |t, x| t.softplus(x)),
        ("abs", |t, x| t.abs(x)),
        ("exp", |t, x| t.exp(x)),
        ("square", |t, x| t.square(x)),
        ("affine", |t, x| t.affine(x, -1.5, 0.3)),
        ("clamp", |t, x| t.clamp(x, -0.5, 0.7)),
        ("log", |t, x| {
            let a = t.abs(x);
            t.log(a)
        }),
    ];
    for (name, f) in ops {
        let mut rng = Rng::new(4);
        let mut p = Params::new();
        let x = rand_param(&mut p, "x", &[4, 6], &mut rng, 1.5);
        away_from_zero(&mut p, x, 0.1);
        if name == "clamp" {
            for v in p.get_mut(x) {
                if (*v + 0.5).abs() < 0.05 || (*v - 0.7).abs() < 0.05 {
                    *v += 0.1;
                }
            }
        }
        check(&mut p, cfg(), |t, p| {
            let x = t.param(p, x);
            let y = f(t, x);
            lin_loss(t, y)
        })
        .assert_ok(name);
    }
}

#[test]
fn binary_ops_with_broadcasting() {
    type F = fn(&mut Tape, Var, Var) -> Var;
    let ops: [(&str, F); 5] = [
        ("add", |t, a, b| t.add(a, b)),
        ("sub", |t, a, b| t.sub(a, b)),
        ("mul", |t, a, b| t.mul(a, b)),
        ("min", |t, a, b| t.minimum(a, b)),
        ("max", |t, a, b| t.maximum(a, b)),
    ];
    for (name, f) in ops {
        for bshape in [&[3usize, 4][..], &[3, 1][..], &[1][..]] {
            let mut rng = Rng::new(5);
            let mut p = Params::new();
            let a = rand_param(&mut p, "a", &[3, 4], &mut rng, 1.0);
            let b = rand_param(&mut p, "b", bshape, &mut rng, 1.0);
            if name == "min" || name == "max" {
                // keep |a - b| > 0.1 so no tie is crossed by the finite difference
                let bv: Vec<f32> = p.get(b).to_vec();
                let nb = bv.len();
                for (k, v) in p.get_mut(a).iter_mut().enumerate() {
                    let o = if nb == 12 {
                        bv[k]
                    } else if nb == 3 {
                        bv[k / 4]
                    } else {
                        bv[0]
                    };
                    if (*v - o).abs() < 0.15 {
                        *v = o + 0.3;
                    }
                }
            }
            check(&mut p, cfg(), |t, p| {
                let (a, b) = (t.param(p, a), t.param(p, b));
                let y = f(t, a, b);
                lin_loss(t, y)
            })
            .assert_ok(&format!("{name} b{bshape:?}"));
        }
    }
}

/// On ties `torch.minimum`/`torch.maximum` give each input half the gradient
/// (`where(a == b, g/2, g)`, zeroed where the other input wins); so does the tape.
#[test]
fn min_max_split_the_gradient_on_ties() {
    type F = fn(&mut Tape, Var, Var) -> Var;
    let ops: [(&str, F, [f32; 4], [f32; 4]); 2] = [
        // a = [1, 2, 3, -1], b = [1, 0, 5, -1]: ties at 0 and 3
        (
            "min",
            |t, a, b| t.minimum(a, b),
            [1.5, 0.0, 1.0, -2.0],
            [1.5, 2.0, 0.0, -2.0],
        ),
        (
            "max",
            |t, a, b| t.maximum(a, b),
            [1.5, 2.0, 0.0, -2.0],
            [1.5, 0.0, 1.0, -2.0],
        ),
    ];
    for (name, f, want_a, want_b) in ops {
        let mut p = Params::new();
        let a = p.add("a", &[4]);
        let b = p.add("b", &[4]);
        p.get_mut(a).copy_from_slice(&[1.0, 2.0, 3.0, -1.0]);
        p.get_mut(b).copy_from_slice(&[1.0, 0.0, 5.0, -1.0]);
        let mut t = Tape::new();
        let (av, bv) = (t.param(&p, a), t.param(&p, b));
        let y = f(&mut t, av, bv);
        // seed g = [3, 2, 1, -4]: a tie hands g/2 to each side
        t.backward_seed(y, &[3.0, 2.0, 1.0, -4.0], &mut p);
        assert_eq!(p.grad(a), &want_a, "{name}: grad a");
        assert_eq!(p.grad(b), &want_b, "{name}: grad b");
    }
    // Broadcast scalar `b`: its gradient sums the halves of every tie it takes part in.
    for max in [false, true] {
        let mut p = Params::new();
        let a = p.add("a", &[3]);
        let b = p.add("b", &[1]);
        p.get_mut(a).copy_from_slice(&[1.0, 1.0, 2.0]);
        p.get_mut(b)[0] = 1.0;
        let mut t = Tape::new();
        let (av, bv) = (t.param(&p, a), t.param(&p, b));
        let y = if max {
            t.maximum(av, bv)
        } else {
            t.minimum(av, bv)
        };
        let l = t.sum(y);
        t.backward(l, &mut p);
        let (ga, gb) = if max {
            ([0.5, 0.5, 1.0], 1.0)
        } else {
            ([0.5, 0.5, 0.0], 2.0)
        };
        assert_eq!(p.grad(a), &ga, "max={max}: grad a");
        assert_eq!(p.grad(b), &[gb], "max={max}: grad b");
    }
}

#[test]
fn concat_slice_views_and_gathers() {
    let mut rng = Rng::new(6);
    let mut p = Params::new();
    let a = rand_param(&mut p, "a", &[3, 2], &mut rng, 1.0);
    let b = rand_param(&mut p, "b", &[3, 4], &mut rng, 1.0);
    let e = rand_param(&mut p, "emb", &[5, 3], &mut rng, 1.0);
    check(&mut p, cfg(), |t, p| {
        let (a, b, e) = (t.param(p, a), t.param(p, b), t.param(p, e));
        let c = t.concat(&[a, b, a]); // [3, 8], `a` used twice
        let s = t.slice_last(c, 1, 5); // [3, 5]
        let r = t.reshape(s, &[5, 3]);
        let r2 = t.rows(r, 1, 4); // [3, 3]
        let ids = t.ids(&[4, 0, 4, 2]);
        let g = t.embedding(e, ids); // [4, 3]
        let g3 = t.rows(g, 0, 3);
        let m = t.mul(r2, g3);
        let pick = t.ids(&[2, 0, 1]);
        let q = t.gather(m, pick); // [3]
        let sl = t.sum_last(m); // [3]
        let both = t.concat(&[q, sl]);
        let l1 = lin_loss(t, both);
        let l2 = t.mean(m);
        // stacking along the first axis, `b` twice: [3 + 2 + 3, 4]
        let b2 = t.rows(b, 1, 3);
        let st = t.concat_rows(&[b, b2, b]);
        let l3 = lin_loss(t, st);
        let l12 = t.add(l1, l2);
        t.add(l12, l3)
    })
    .assert_ok("concat/slice/views/gather");
}

#[test]
fn concat_rows_stacks_the_parts_in_order() {
    let mut t = Tape::new();
    let a = t.input(&[1.0, 2.0, 3.0, 4.0], &[2, 2]);
    let b = t.input(&[5.0, 6.0], &[1, 2]);
    let y = t.concat_rows(&[b, a, b]);
    assert_eq!(t.shape(y).dims(), &[4, 2]);
    assert_eq!(t.value(y), &[5.0, 6.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
}

#[test]
fn detach_stops_gradients() {
    let mut p = Params::new();
    let x = p.add("x", &[2]);
    p.get_mut(x).copy_from_slice(&[1.5, -2.0]);
    let mut t = Tape::new();
    let xv = t.param(&p, x);
    let d = t.detach(xv);
    let y = t.mul(xv, d); // d/dx (x · stop(x)) = stop(x)
    let l = t.sum(y);
    p.zero_grad();
    t.backward(l, &mut p);
    assert_eq!(p.grad(x), &[1.5, -2.0]);
}

#[test]
fn softmax_log_softmax_entropy() {
    for which in 0..3 {
        let mut rng = Rng::new(7);
        let mut p = Params::new();
        let x = rand_param(&mut p, "x", &[4, 5], &mut rng, 1.5);
        check(&mut p, cfg(), |t, p| {
            let x = t.param(p, x);
            let y = match which {
                0 => t.softmax(x),
                1 => t.log_softmax(x),
                _ => t.entropy(x),
            };
            lin_loss(t, y)
        })
        .assert_ok(["softmax", "log_softmax", "entropy"][which]);
    }
}

#[test]
fn nll_and_cross_entropy_with_ignore_index() {
    let mut rng = Rng::new(8);
    let mut p = Params::new();
    let x = rand_param(&mut p, "x", &[6, 4], &mut rng, 1.5);
    check(&mut p, cfg(), |t, p| {
        let x = t.param(p, x);
        let ids = t.ids(&[0, 3, 1, 0, 2, 3]);
        let lp = t.log_softmax(x);
        let a = t.nll(lp, ids, Some(0));
        let b = t.cross_entropy(x, ids, None);
        let b = t.scale(b, 0.5);
        t.add(a, b)
    })
    .assert_ok("nll/cross-entropy");
    // Hand-computed: logits all zero over 4 classes -> loss ln 4 whatever the targets.
    let mut t = Tape::new();
    let z = t.full(&[3, 4], 0.0);
    let ids = t.ids(&[1, 0, 3]);
    let l = t.cross_entropy(z, ids, Some(0));
    assert!((t.value(l)[0] - 4f32.ln()).abs() < 1e-6);
}

#[test]
fn gumbel_softmax_soft_and_straight_through() {
    // The soft sample is a smooth function of logits and τ: plain finite differences.
    let mut rng = Rng::new(9);
    let mut p = Params::new();
    let x = rand_param(&mut p, "x", &[4, 5], &mut rng, 1.0);
    let tl = rand_param(&mut p, "tau_logit", &[4, 1], &mut rng, 1.0);
    let soft_loss = |t: &mut Tape, p: &Params, hard: bool| {
        let x = t.param(p, x);
        let tl = t.param(p, tl);
        let sp = t.softplus(tl);
        let den = t.affine(sp, 1.0, 0.5);
        let l = t.log(den);
        let nl = t.scale(l, -1.0);
        let tau = t.exp(nl); // τ = 1 / (softplus(l) + 0.5)
        let mut noise = Rng::new(1234);
        let y = t.gumbel_softmax(x, Some(tau), 0.0, hard, &mut noise);
        lin_loss(t, y)
    };
    check(&mut p, cfg(), |t, p| soft_loss(t, p, false)).assert_ok("gumbel soft");
    // Straight-through: the hard sample's gradient equals the soft sample's gradient (same
    // noise, linear loss), and its value is one-hot at the soft argmax.
    let mut t = Tape::new();
    let l = soft_loss(&mut t, &p, false);
    p.zero_grad();
    t.backward(l, &mut p);
    let g_soft = p.grad.clone();
    t.reset();
    let l = soft_loss(&mut t, &p, true);
    p.zero_grad();
    t.backward(l, &mut p);
    for (a, b) in p.grad.iter().zip(&g_soft) {
        assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "{a} vs {b}");
    }
    let mut t = Tape::new();
    let xv = t.param(&p, x);
    let mut noise = Rng::new(5);
    let hard = t.gumbel_softmax(xv, None, 0.7, true, &mut noise);
    let mut noise = Rng::new(5);
    let soft = t.gumbel_softmax(xv, None, 0.7, false, &mut noise);
    let (h, s) = (t.value(hard).to_vec(), t.value(soft).to_vec());
    for r in 0..4 {
        let row = &s[r * 5..(r + 1) * 5];
        let am = (0..5).fold(0, |b, j| if row[j] > row[b] { j } else { b });
        for j in 0..5 {
            assert_eq!(h[r * 5 + j], if j == am { 1.0 } else { 0.0 });
        }
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
}

#[test]
fn cosine_similarity_and_clip_loss() {
    let mut rng = Rng::new(10);
    let mut p = Params::new();
    let a = rand_param(&mut p, "a", &[5, 4], &mut rng, 1.0);
    let b = rand_param(&mut p, "b", &[5, 4], &mut rng, 1.0);
    check(&mut p, cfg(), |t, p| {
        let (a, b) = (t.param(p, a), t.param(p, b));
        let c = t.cosine_matrix(a, b);
        lin_loss(t, c)
    })
    .assert_ok("cosine matrix");
    check(&mut p, cfg(), |t, p| {
        let (a, b) = (t.param(p, a), t.param(p, b));
        t.clip_loss(a, b, 2.0)
    })
    .assert_ok("clip loss");
}

#[test]
fn layer_norm_op() {
    let mut rng = Rng::new(11);
    let mut p = Params::new();
    let x = rand_param(&mut p, "x", &[3, 6], &mut rng, 1.0);
    let w = rand_param(&mut p, "w", &[6], &mut rng, 1.0);
    let b = rand_param(&mut p, "b", &[6], &mut rng, 1.0);
    check(&mut p, cfg(), |t, p| {
        let (x, w, b) = (t.param(p, x), t.param(p, w), t.param(p, b));
        let y = t.layer_norm(x, w, b, 1e-5);
        lin_loss(t, y)
    })
    .assert_ok("layer norm");
}

/// Rows of 21 (two 8-lane chunks and a remainder of 5) exercise the vectorised row kernels:
/// gradients against finite differences, values against a plain f64 computation (1e-5).
#[test]
fn layer_norm_op_wide_rows() {
    let mut rng = Rng::new(13);
    let mut p = Params::new();
    let x = rand_param(&mut p, "x", &[5, 21], &mut rng, 2.0);
    let w = rand_param(&mut p, "w", &[21], &mut rng, 1.0);
    let b = rand_param(&mut p, "b", &[21], &mut rng, 1.0);
    check(&mut p, cfg(), |t, p| {
        let (x, w, b) = (t.param(p, x), t.param(p, w), t.param(p, b));
        let y = t.layer_norm(x, w, b, 1e-5);
        lin_loss(t, y)
    })
    .assert_ok("layer norm, wide rows");
    let mut t = Tape::new();
    let (xv, wv, bv) = (t.param(&p, x), t.param(&p, w), t.param(&p, b));
    let y = t.layer_norm(xv, wv, bv, 1e-5);
    let (xd, wd, bd) = (p.get(x), p.get(w), p.get(b));
    for r in 0..5 {
        let row: Vec<f64> = xd[r * 21..(r + 1) * 21].iter().map(|&v| v as f64).collect();
        let m = row.iter().sum::<f64>() / 21.0;
        let var = row.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / 21.0;
        for j in 0..21 {
            let want = (row[j] - m) / (var + 1e-5).sqrt() * wd[j] as f64 + bd[j] as f64;
            let got = t.value(y)[r * 21 + j] as f64;
            assert!(
                (got - want).abs() < 1e-5,
                "row {r} col {j}: {got} vs {want}"
            );
        }
    }
}

#[test]
fn losses_huber_mse_masked_mean() {
    let mut rng = Rng::new(12);
    let mut p = Params::new();
    let a = rand_param(&mut p, "a", &[4, 3], &mut rng, 2.0);
    let b = rand_param(&mut p, "b", &[4, 3], &mut rng, 2.0);
    // keep |a - b| away from δ = 1 (the Huber kink)
    let bv = p.get(b).to_vec();
    for (k, v) in p.get_mut(a).iter_mut().enumerate() {
        if ((*v - bv[k]).abs() - 1.0).abs() < 0.1 {
            *v += 0.3;
        }
    }
    check(&mut p, cfg(), |t, p| {
        let (a, b) = (t.param(p, a), t.param(p, b));
        let h = t.huber(a, b, 1.0);
        let l1 = lin_loss(t, h);
        let l2 = t.mse(a, b);
        let m = t.input(&[1., 0., 1., 1., 1., 0., 0., 1., 1., 1., 0., 1.], &[4, 3]);
        let l3 = t.masked_mean(a, m);
        let s = t.add(l1, l2);
        t.add(s, l3)
    })
    .assert_ok("huber/mse/masked mean");
    // Hand-computed values.
    let mut t = Tape::new();
    let x = t.input(&[0.0, 3.0, -0.5], &[3]);
    let y = t.input(&[0.0, 0.0, 0.0], &[3]);
    let h = t.huber(x, y, 1.0);
    assert_eq!(t.value(h), &[0.0, 2.5, 0.125]);
    let m = t.mse(x, y);
    assert!((t.value(m)[0] - (9.25 / 3.0)).abs() < 1e-6);
}

#[test]
fn gru_bptt_over_twelve_steps_with_reset_mask() {
    let (tt, bb, ii, hh) = (12, 3, 4, 5);
    let mut rng = Rng::new(13);
    let mut p = Params::new();
    let x = rand_param(&mut p, "x", &[tt, bb, ii], &mut rng, 1.0);
    let h0 = rand_param(&mut p, "h0", &[bb, hh], &mut rng, 0.5);
    let wih = rand_param(&mut p, "wih", &[3 * hh, ii], &mut rng, 0.5);
    let whh = rand_param(&mut p, "whh", &[3 * hh, hh], &mut rng, 0.5);
    let bih = rand_param(&mut p, "bih", &[3 * hh], &mut rng, 0.3);
    let bhh = rand_param(&mut p, "bhh", &[3 * hh], &mut rng, 0.3);
    for use_mask in [false, true] {
        let rep = check(
            &mut p,
            GradCheck {
                max_per_tensor: 200,
                ..cfg()
            },
            |t, p| {
                let [x, h0, a, b, c, d] = [x, h0, wih, whh, bih, bhh].map(|id| t.param(p, id));
                let mask = use_mask.then(|| {
                    let m: Vec<f32> = (0..tt * bb)
                        .map(|k| if k % 7 == 3 { 0.0 } else { 1.0 })
                        .collect();
                    t.input(&m, &[tt, bb])
                });
                let y = t.gru(x, h0, a, b, c, d, mask);
                lin_loss(t, y)
            },
        );
        rep.assert_ok(&format!("gru mask={use_mask}"));
    }
    // the one-step cell
    check(&mut p, cfg(), |t, p| {
        let [x, h0, a, b, c, d] = [x, h0, wih, whh, bih, bhh].map(|id| t.param(p, id));
        let x1 = t.rows(x, 0, 1);
        let x1 = t.reshape(x1, &[bb, ii]);
        let h1 = t.gru_cell(x1, h0, a, b, c, d);
        let h2 = t.gru_cell(x1, h1, a, b, c, d);
        lin_loss(t, h2)
    })
    .assert_ok("gru cell");
}

/// The QMIX mixer built from tape ops: hypernetworks on the state (one fused GEMM over four
/// consecutive weight tensors), abs weights, ELU, batched matmuls.
#[test]
fn qmix_mixer_with_abs_hypernet_weights() {
    let (b, n, e, s) = (4, 3, 5, 6);
    let mut rng = Rng::new(14);
    let mut p = Params::new();
    let q = rand_param(&mut p, "q", &[b, n], &mut rng, 1.0);
    let st = rand_param(&mut p, "state", &[b, s], &mut rng, 1.0);
    let w1 = rand_param(&mut p, "hyper_w1.weight", &[n * e, s], &mut rng, 0.5);
    // hyper_b1 and hyper_w2 sit between w1 and v1, so `param_rows(w1, v1)` covers all four
    let _b1 = rand_param(&mut p, "hyper_b1.weight", &[e, s], &mut rng, 0.5);
    let _w2 = rand_param(&mut p, "hyper_w2.weight", &[e, s], &mut rng, 0.5);
    let v1 = rand_param(&mut p, "hyper_b2.0.weight", &[8, s], &mut rng, 0.5);
    let bias = rand_param(&mut p, "hyper.bias", &[n * e + e + e + 8], &mut rng, 0.5);
    let v2 = rand_param(&mut p, "hyper_b2.2.weight", &[1, 8], &mut rng, 0.5);
    let v2b = rand_param(&mut p, "hyper_b2.2.bias", &[1], &mut rng, 0.5);
    // ReLU kinks in the b2 hidden layer: a smaller step keeps the differences on one side.
    check(
        &mut p,
        GradCheck {
            max_per_tensor: 200,
            eps: 1e-3,
            ..cfg()
        },
        |t, p| {
            let qv = t.param(p, q);
            let sv = t.param(p, st);
            let hw = t.param_rows(p, w1, v1, true);
            let hb = t.param(p, bias);
            let hyp = t.linear(sv, hw, Some(hb), Act::None); // [b, n·e + e + e + 8]
            let w1v = t.slice_last(hyp, 0, n * e);
            let w1v = t.abs(w1v);
            let w1v = t.reshape(w1v, &[b, n, e]);
            let b1v = t.slice_last(hyp, n * e, e);
            let w2v = t.slice_last(hyp, n * e + e, e);
            let w2v = t.abs(w2v);
            let w2v = t.reshape(w2v, &[b, e, 1]);
            let hid = t.slice_last(hyp, n * e + 2 * e, 8);
            let hid = t.relu(hid);
            let v2w = t.param(p, v2);
            let v2bv = t.param(p, v2b);
            let vb = t.linear(hid, v2w, Some(v2bv), Act::None); // [b, 1]
            let q3 = t.reshape(qv, &[b, 1, n]);
            let h = t.bmm(q3, w1v);
            let h = t.reshape(h, &[b, e]);
            let h = t.add(h, b1v);
            let h = t.elu(h);
            let h = t.reshape(h, &[b, 1, e]);
            let y = t.bmm(h, w2v);
            let y = t.reshape(y, &[b, 1]);
            let qt = t.add(y, vb);
            lin_loss(t, qt)
        },
    )
    .assert_ok("qmix mixer");
}

#[test]
fn arena_is_reused_without_growth() {
    let mut rng = Rng::new(15);
    let mut p = Params::new();
    let x = rand_param(&mut p, "x", &[10, 3, 4], &mut rng, 1.0);
    let g = chorus_nn::layers::Gru::new(
        &mut p,
        "gru",
        4,
        6,
        chorus_nn::layers::WeightInit::Torch,
        &mut rng,
    );
    let mut t = Tape::new();
    let mut caps = Vec::new();
    for _ in 0..3 {
        t.reset();
        let xv = t.param(&p, x);
        let h0 = t.full(&[3, 6], 0.0);
        let y = g.forward(&mut t, &p, xv, h0, None);
        let l = t.sum(y);
        p.zero_grad();
        t.backward(l, &mut p);
        caps.push(t.arena_capacity());
    }
    assert_eq!(caps[1], caps[2]);
    assert_eq!(caps[0], caps[1]);
}

/// The fused mixing op: finite differences, and the same values as the composite
/// abs/reshape/bmm/ELU/bmm formulation.
#[test]
fn fused_qmix_mix_matches_composite_and_gradchecks() {
    let (b, n, e) = (5, 3, 4);
    let mut rng = Rng::new(16);
    let mut p = Params::new();
    let q = rand_param(&mut p, "q", &[b, n], &mut rng, 1.0);
    let hyp = rand_param(&mut p, "hyp", &[b, n * e + 2 * e], &mut rng, 1.0);
    away_from_zero(&mut p, hyp, 0.05);
    let b2 = rand_param(&mut p, "b2", &[b, 1], &mut rng, 1.0);
    check(&mut p, cfg(), |t, p| {
        let (q, h, b2) = (t.param(p, q), t.param(p, hyp), t.param(p, b2));
        let y = t.qmix_mix(q, h, b2, n, e);
        lin_loss(t, y)
    })
    .assert_ok("qmix_mix");
    let mut t = Tape::new();
    let (qv, hv, bv) = (t.param(&p, q), t.param(&p, hyp), t.param(&p, b2));
    let fused = t.qmix_mix(qv, hv, bv, n, e);
    let w1 = t.slice_last(hv, 0, n * e);
    let w1 = t.abs(w1);
    let w1 = t.reshape(w1, &[b, n, e]);
    let b1 = t.slice_last(hv, n * e, e);
    let w2 = t.slice_last(hv, n * e + e, e);
    let w2 = t.abs(w2);
    let w2 = t.reshape(w2, &[b, e, 1]);
    let q3 = t.reshape(qv, &[b, 1, n]);
    let h = t.bmm(q3, w1);
    let h = t.reshape(h, &[b, e]);
    let h = t.add(h, b1);
    let h = t.elu(h);
    let h = t.reshape(h, &[b, 1, e]);
    let y = t.bmm(h, w2);
    let y = t.reshape(y, &[b, 1]);
    let comp = t.add(y, bv);
    for (a, c) in t.value(fused).iter().zip(t.value(comp)) {
        assert!((a - c).abs() < 1e-5 * (1.0 + c.abs()), "{a} vs {c}");
    }
}

/// The whole QMIX mixer module (fused hypernetwork GEMM + fused mixing + b2 MLP).
#[test]
fn qmix_mixer_module_gradchecks() {
    let (b, n, s) = (4, 2, 6);
    let mut rng = Rng::new(17);
    let mut p = Params::new();
    let q = rand_param(&mut p, "q", &[b, n], &mut rng, 1.0);
    let st = rand_param(&mut p, "state", &[b, s], &mut rng, 1.0);
    let mixer = chorus_nn::layers::QMixer::new(&mut p, "mixer", n, s, 8, &mut rng);
    check(
        &mut p,
        GradCheck {
            eps: 1e-3,
            max_per_tensor: 200,
            ..cfg()
        },
        |t, p| {
            let (qv, sv) = (t.param(p, q), t.param(p, st));
            let y = mixer.forward(t, p, qv, sv);
            lin_loss(t, y)
        },
    )
    .assert_ok("QMixer");
}

/// Above 1024 rows the fused mixing op splits its rows over both cores: values and gradients
/// must equal the composite formulation's.
#[test]
fn fused_qmix_mix_split_path_matches_composite() {
    let (b, n, e) = (2048, 2, 8);
    let mut rng = Rng::new(18);
    let mut p = Params::new();
    let q = rand_param(&mut p, "q", &[b, n], &mut rng, 1.0);
    let hyp = rand_param(&mut p, "hyp", &[b, n * e + 2 * e], &mut rng, 1.0);
    let b2 = rand_param(&mut p, "b2", &[b, 1], &mut rng, 1.0);
    let mut t = Tape::new();
    let (qv, hv, bv) = (t.param(&p, q), t.param(&p, hyp), t.param(&p, b2));
    let fused = t.qmix_mix(qv, hv, bv, n, e);
    let l = lin_loss(&mut t, fused);
    let fused_vals = t.value(fused).to_vec();
    p.zero_grad();
    t.backward(l, &mut p);
    let g_fused = p.grad.clone();
    let mut t = Tape::new();
    let (qv, hv, bv) = (t.param(&p, q), t.param(&p, hyp), t.param(&p, b2));
    let w1 = t.slice_last(hv, 0, n * e);
    let w1 = t.abs(w1);
    let w1 = t.reshape(w1, &[b, n, e]);
    let b1 = t.slice_last(hv, n * e, e);
    let w2 = t.slice_last(hv, n * e + e, e);
    let w2 = t.abs(w2);
    let w2 = t.reshape(w2, &[b, e, 1]);
    let q3 = t.reshape(qv, &[b, 1, n]);
    let h = t.bmm(q3, w1);
    let h = t.reshape(h, &[b, e]);
    let h = t.add(h, b1);
    let h = t.elu(h);
    let h = t.reshape(h, &[b, 1, e]);
    let y = t.bmm(h, w2);
    let y = t.reshape(y, &[b, 1]);
    let comp = t.add(y, bv);
    for (a, c) in fused_vals.iter().zip(t.value(comp)) {
        assert!((a - c).abs() < 1e-5 * (1.0 + c.abs()), "{a} vs {c}");
    }
    let l = lin_loss(&mut t, comp);
    p.zero_grad();
    t.backward(l, &mut p);
    for (a, c) in g_fused.iter().zip(&p.grad) {
        assert!((a - c).abs() < 1e-4 * (1.0 + c.abs()), "grad {a} vs {c}");
    }
}
