//! The fused paths of the linear layer at PPO minibatch sizes (above the two-core threshold):
//! the forward's bias + activation applied per block as the GEMM finishes it, the backward's
//! activation derivative and bias gradient in one pass, and an input gradient written whole,
//! without a zero fill, by its last consumer (a linear layer with `beta = 0`, a layer norm
//! with `=`). Each must give the same floats as the
//! unfused reference built from the engine's primitives, on one thread or two, and a reused
//! tape (whose gradient arena holds the previous pass's numbers) must give the same gradients
//! as a fresh one.

use chorus_nn::blas::{add_bias_rows, add_colsum, sgemm};
use chorus_nn::math::{act_backward_into, act_inplace};
use chorus_nn::{Act, ParamId, Params, Tape, Var};
use chorus_rng::Rng;

const ROWS: usize = 20_000;
const IN: usize = 27;
const OUT: usize = 64;

fn rand_vec(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.normal_f32(0.0, 1.0)).collect()
}

struct Case {
    p: Params,
    x: ParamId,
    w: ParamId,
    b: ParamId,
    c: Vec<f32>,
}

fn case(seed: u64) -> Case {
    let mut rng = Rng::new(seed);
    let mut p = Params::new();
    let x = p.add("x", &[ROWS, IN]);
    let w = p.add("w", &[OUT, IN]);
    let b = p.add("b", &[OUT]);
    for id in [x, w, b] {
        let v = rand_vec(&mut rng, p.get(id).len());
        p.get_mut(id).copy_from_slice(&v);
    }
    let c = rand_vec(&mut rng, ROWS * OUT);
    Case { p, x, w, b, c }
}

/// `y = act(x·wᵀ + b)`, loss `Σ c ⊙ y`, through the tape; returns `(y, grads of x, w, b)`.
fn tape_run(t: &mut Tape, k: &mut Case, act: Act) -> (Vec<f32>, Vec<f32>) {
    t.reset();
    let (x, w, b) = (t.param(&k.p, k.x), t.param(&k.p, k.w), t.param(&k.p, k.b));
    let y = t.linear(x, w, Some(b), act);
    let c = t.input(&k.c, &[ROWS, OUT]);
    let m = t.mul(y, c);
    let l = t.sum(m);
    k.p.zero_grad();
    t.backward(l, &mut k.p);
    (t.value(y).to_vec(), k.p.grad.clone())
}

/// The same product, derivative and sums from the unfused primitives: GEMM, then bias and
/// activation over the whole output; then the derivative, the bias column sums of the two
/// row halves added in order, and `beta = 1` products into zeroed gradients.
fn reference(k: &Case, act: Act) -> (Vec<f32>, Vec<f32>) {
    let (xv, wv, bv) = (k.p.get(k.x), k.p.get(k.w), k.p.get(k.b));
    let mut y = vec![0f32; ROWS * OUT];
    sgemm(false, true, ROWS, OUT, IN, 1.0, xv, wv, 0.0, &mut y);
    add_bias_rows(&mut y, bv);
    act_inplace(&mut y, act);
    let mut g = vec![0f32; ROWS * OUT];
    act_backward_into(&k.c, &y, &mut g, act);
    let mut grads = vec![0f32; k.p.len()];
    let off = |id: ParamId| k.p.info(id).offset;
    let (ox, ow, ob) = (off(k.x), off(k.w), off(k.b));
    // above the two-core threshold the bias gradient is summed over two fixed row halves
    add_half_colsums(&g, &mut grads[ob..ob + OUT]);
    add_linear_grads(&g, xv, wv, &mut grads, ox, ow);
    (y, grads)
}

/// `out += Σ rows` of the `[ROWS, out.len()]` matrix `g` as the engine sums it above its
/// two-core threshold: the two row halves apart, then added to `out` first half first.
fn add_half_colsums(g: &[f32], out: &mut [f32]) {
    let n = out.len();
    let mid = g.len() / n / 2 * n;
    let (mut p0, mut p1) = (vec![0f32; n], vec![0f32; n]);
    add_colsum(&g[..mid], &mut p0);
    add_colsum(&g[mid..], &mut p1);
    for (j, o) in out.iter_mut().enumerate() {
        *o += p0[j];
        *o += p1[j];
    }
}

/// A `[ROWS, IN] → [ROWS, OUT]` linear layer's input and weight gradients from its
/// pre-activation gradient `g`, added (`beta = 1`) into `grads` at offsets `ox` and `ow`.
fn add_linear_grads(g: &[f32], x: &[f32], w: &[f32], grads: &mut [f32], ox: usize, ow: usize) {
    let gx = &mut grads[ox..ox + ROWS * IN];
    sgemm(false, false, ROWS, IN, OUT, 1.0, g, w, 1.0, gx);
    let gw = &mut grads[ow..ow + OUT * IN];
    sgemm(true, false, OUT, IN, ROWS, 1.0, g, x, 1.0, gw);
}

fn assert_same(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let bad = got.iter().zip(want).filter(|(a, b)| a != b).count();
    assert_eq!(bad, 0, "{what}: {bad} of {} values differ", got.len());
}

#[test]
fn fused_linear_equals_the_unfused_primitives_on_one_and_two_threads() {
    for (seed, act) in [
        (1, Act::Tanh),
        (2, Act::Relu),
        (3, Act::Sigmoid),
        (4, Act::Elu),
    ] {
        let mut k = case(seed);
        let (want_y, want_g) = reference(&k, act);
        let mut t = Tape::new();
        let (y2, g2) = tape_run(&mut t, &mut k, act);
        assert_same(&format!("{act:?} forward, two threads"), &y2, &want_y);
        assert_same(&format!("{act:?} gradients, two threads"), &g2, &want_g);
        // inside a fork every nested split runs on the calling thread
        let (y1, g1) = chorus_nn::pool::join(
            || {
                let mut t = Tape::new();
                tape_run(&mut t, &mut k, act)
            },
            || (),
        )
        .0;
        assert_same(&format!("{act:?} forward, one thread"), &y1, &want_y);
        assert_same(&format!("{act:?} gradients, one thread"), &g1, &want_g);
    }
}

/// Records a graph where one input feeds a sum and then two linear layers (the last one writes
/// its gradient first, the other must add to it), a hidden layer feeds only the next linear
/// layer (its gradient buffer is left unzeroed and written with `beta = 0`), and a hidden
/// layer feeds a linear layer and then, through a reshaped view, a sum (the view shares its
/// buffer, so it must be zero-filled and added to). A ReLU layer feeds a layer norm and then a
/// sum (the norm is not its last consumer: it must add to the zero-filled gradient), and that
/// norm feeds a sum and then a second norm (the second norm, its last consumer, writes the
/// gradient with `=` and the sum adds to it afterwards). With `guard`, a zero-weighted sum of
/// every linear and norm input comes last, so no linear layer or norm is its input's last
/// consumer and every gradient takes the zero-filled, accumulating path, and each norm reads
/// a private copy of its input: the reference.
fn shared_graph(t: &mut Tape, p: &Params, ids: &[ParamId], c: &[f32], guard: bool) -> Var {
    let v: Vec<Var> = ids.iter().map(|&id| t.param(p, id)).collect();
    let (x, w1, b1, w2, b2, w3, w4) = (v[0], v[1], v[2], v[3], v[4], v[5], v[6]);
    let (w5, b5, g3, e3, g4, e4) = (v[7], v[8], v[9], v[10], v[11], v[12]);
    let sx = t.sum(x);
    let h1 = t.linear(x, w1, Some(b1), Act::Tanh);
    let h2 = t.linear(h1, w2, Some(b2), Act::Relu);
    let side = t.linear(x, w3, None, Act::Sigmoid);
    let o = t.linear(h2, w4, None, Act::None);
    let hv = t.reshape(h2, &[ROWS * OUT]);
    let sh = t.sum(hv);
    let h3 = t.linear(x, w5, Some(b5), Act::Relu);
    // the reference feeds each norm a copy (`· 1`, exact) that has no other consumer, so its
    // gradients never depend on when a norm may write instead of add
    let copy = |t: &mut Tape, v: Var| if guard { t.scale(v, 1.0) } else { v };
    let h3n = copy(t, h3);
    let n3 = t.layer_norm(h3n, g3, e3, 1e-5);
    let sh3 = t.sum(h3);
    let sn3 = t.sum(n3);
    let n3n = copy(t, n3);
    let n4 = t.layer_norm(n3n, g4, e4, 1e-5);
    let cn = t.input(&c[ROWS * 3..], &[ROWS, OUT]);
    let mn = t.mul(n4, cn);
    let sn = t.sum(mn);
    let so = t.input(&c[..ROWS * 3], &[ROWS, 3]);
    let m = t.mul(o, so);
    let a = t.sum(m);
    let s = t.sum(side);
    let mut l = t.add(a, s);
    for part in [sx, sh, sh3, sn3, sn] {
        l = t.add(l, part);
    }
    if guard {
        for inp in [x, h1, h2, h3, n3] {
            let z = t.scale(inp, 0.0);
            let z = t.sum(z);
            l = t.add(l, z);
        }
    }
    l
}

#[test]
fn skipped_zero_fills_give_the_gradients_of_the_accumulating_path() {
    let mut rng = Rng::new(7);
    let mut p = Params::new();
    let shapes: [(&str, &[usize]); 13] = [
        ("x", &[ROWS, IN]),
        ("w1", &[OUT, IN]),
        ("b1", &[OUT]),
        ("w2", &[OUT, OUT]),
        ("b2", &[OUT]),
        ("w3", &[5, IN]),
        ("w4", &[3, OUT]),
        ("w5", &[OUT, IN]),
        ("b5", &[OUT]),
        ("g3", &[OUT]),
        ("e3", &[OUT]),
        ("g4", &[OUT]),
        ("e4", &[OUT]),
    ];
    let ids: Vec<ParamId> = shapes.iter().map(|(n, s)| p.add(n, s)).collect();
    let fill = |p: &mut Params, rng: &mut Rng| {
        for &id in &ids {
            let v = rand_vec(rng, p.get(id).len());
            p.get_mut(id).copy_from_slice(&v);
        }
    };
    let c = rand_vec(&mut rng, ROWS * (3 + OUT));
    let grads = |t: &mut Tape, p: &mut Params, guard: bool| {
        t.reset();
        let l = shared_graph(t, p, &ids, &c, guard);
        p.zero_grad();
        t.backward(l, p);
        p.grad.clone()
    };
    // a first pass on other values leaves its numbers in the reused tape's gradient arena
    fill(&mut p, &mut rng);
    let mut reused = Tape::new();
    grads(&mut reused, &mut p, false);
    fill(&mut p, &mut rng);
    let got = grads(&mut reused, &mut p, false);
    let want = grads(&mut Tape::new(), &mut p, true);
    assert!(got.iter().all(|g| g.is_finite()), "non-finite gradient");
    assert_same(
        "skipped fills (reused tape) vs accumulating path",
        &got,
        &want,
    );
}

/// Layer norm at a PPO minibatch's size: rows in two halves over both cores, forward values and
/// the `x`, `w`, `b` gradients equal to the per-row kernels with the `w`/`b` sums of the two row
/// halves added first half first; a linear layer without activation (bias gradient by row halves)
/// feeds it. Same floats on one thread and on two.
#[test]
fn layer_norm_and_plain_linear_at_ppo_size_equal_the_row_kernels() {
    use chorus_nn::math::{layer_norm_row, layer_norm_row_backward};
    let mut rng = Rng::new(11);
    let mut p = Params::new();
    let x = p.add("x", &[ROWS, IN]);
    let w = p.add("w", &[OUT, IN]);
    let b = p.add("b", &[OUT]);
    let lw = p.add("ln.w", &[OUT]);
    let lb = p.add("ln.b", &[OUT]);
    for id in [x, w, b, lw, lb] {
        let v = rand_vec(&mut rng, p.get(id).len());
        p.get_mut(id).copy_from_slice(&v);
    }
    let c = rand_vec(&mut rng, ROWS * OUT);
    let run = |p: &mut Params| {
        let mut t = Tape::new();
        let v: Vec<Var> = [x, w, b, lw, lb].iter().map(|&id| t.param(p, id)).collect();
        let h = t.linear(v[0], v[1], Some(v[2]), Act::None);
        let y = t.layer_norm(h, v[3], v[4], 1e-5);
        let cv = t.input(&c, &[ROWS, OUT]);
        let m = t.mul(y, cv);
        let l = t.sum(m);
        p.zero_grad();
        t.backward(l, p);
        (t.value(y).to_vec(), p.grad.clone())
    };
    // reference
    let off = |id: ParamId| p.info(id).offset;
    let mut h = vec![0f32; ROWS * OUT];
    sgemm(
        false,
        true,
        ROWS,
        OUT,
        IN,
        1.0,
        p.get(x),
        p.get(w),
        0.0,
        &mut h,
    );
    add_bias_rows(&mut h, p.get(b));
    let (lwv, lbv) = (p.get(lw), p.get(lb));
    let mut y = vec![0f32; ROWS * OUT];
    let mut stats = Vec::new();
    for r in 0..ROWS {
        let rr = r * OUT..(r + 1) * OUT;
        stats.push(layer_norm_row(&h[rr.clone()], lwv, lbv, 1e-5, &mut y[rr]));
    }
    let mut want = vec![0f32; p.len()];
    let mut gh = vec![0f32; ROWS * OUT];
    let half = ROWS / 2;
    for (r0, r1) in [(0, half), (half, ROWS)] {
        let (mut gw, mut gb) = (vec![0f32; OUT], vec![0f32; OUT]);
        for (r, &st) in stats.iter().enumerate().take(r1).skip(r0) {
            let rr = r * OUT..(r + 1) * OUT;
            let ghr = Some(&mut gh[rr.clone()]);
            layer_norm_row_backward(&h[rr.clone()], &c[rr], lwv, st, ghr, &mut gw, &mut gb);
        }
        for j in 0..OUT {
            want[off(lw) + j] += gw[j];
            want[off(lb) + j] += gb[j];
        }
    }
    add_half_colsums(&gh, &mut want[off(b)..off(b) + OUT]);
    add_linear_grads(&gh, p.get(x), p.get(w), &mut want, off(x), off(w));
    let (y2, g2) = run(&mut p);
    assert_same("layer norm forward, two threads", &y2, &y);
    assert_same("gradients, two threads", &g2, &want);
    let (y1, g1) = chorus_nn::pool::join(|| run(&mut p), || ()).0;
    assert_same("layer norm forward, one thread", &y1, &y);
    assert_same("gradients, one thread", &g1, &want);
}
