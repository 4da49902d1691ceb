//! A graph recorded on two tapes (one per core) whose halves exchange a value mid-graph:
//! `Tape::input_with_grad` on the reading side, `Tape::backward_until` / `add_grad` /
//! `backward_rest` on the producing side. The split must give the one-tape graph's gradients,
//! and the two-part backward with nothing added must be `Tape::backward` itself.

use chorus_nn::{Act, ParamId, Params, Tape};
use chorus_rng::Rng;

const ROWS: usize = 6;
const IN: usize = 5;
const HID: usize = 8;
const OUT: usize = 3;

struct Net {
    p: Params,
    w1: ParamId,
    w2: ParamId,
    x: Vec<f32>,
    c: Vec<f32>,
    d: Vec<f32>,
}

fn net() -> Net {
    let mut rng = Rng::new(7);
    let mut p = Params::new();
    let w1 = p.add("w1", &[HID, IN]);
    let w2 = p.add("w2", &[OUT, HID]);
    for v in p.data.iter_mut() {
        *v = rng.normal_f32(0.0, 0.5);
    }
    let mut r = |n: usize| {
        (0..n)
            .map(|_| rng.normal_f32(0.0, 1.0))
            .collect::<Vec<f32>>()
    };
    let (x, c, d) = (r(ROWS * IN), r(ROWS * OUT), r(ROWS * HID));
    Net { p, w1, w2, x, c, d }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// `h = tanh(x·w1ᵀ)`, loss `Σ c ⊙ (h·w2ᵀ) + Σ d ⊙ h` on one tape: the gradients of `w1, w2`.
fn one_tape(n: &mut Net) -> Vec<f32> {
    let mut t = Tape::new();
    let x = t.input(&n.x, &[ROWS, IN]);
    let w1 = t.param(&n.p, n.w1);
    let h = t.linear(x, w1, None, Act::Tanh);
    let w2 = t.param(&n.p, n.w2);
    let y = t.linear(h, w2, None, Act::None);
    let c = t.input(&n.c, &[ROWS, OUT]);
    let yc = t.mul(y, c);
    let l1 = t.sum(yc);
    let d = t.input(&n.d, &[ROWS, HID]);
    let hd = t.mul(h, d);
    let l2 = t.sum(hd);
    let l = t.add(l1, l2);
    n.p.zero_grad();
    t.backward(l, &mut n.p);
    n.p.grad.clone()
}

/// The same loss with `h·w2ᵀ` on a second tape that reads a copy of `h`; `send` says whether
/// the copy's gradient is sent back before the first tape finishes its backward pass.
fn two_tapes(n: &mut Net, send: bool) -> Vec<f32> {
    let (mut a, mut b) = (Tape::new(), Tape::new());
    let x = a.input(&n.x, &[ROWS, IN]);
    let w1 = a.param(&n.p, n.w1);
    let h = a.linear(x, w1, None, Act::Tanh);
    let mark = a.mark();
    let d = a.input(&n.d, &[ROWS, HID]);
    let hd = a.mul(h, d);
    let l2 = a.sum(hd);

    let hb = b.input_with_grad(a.value(h), &[ROWS, HID]);
    let w2 = b.param(&n.p, n.w2);
    let y = b.linear(hb, w2, None, Act::None);
    let c = b.input(&n.c, &[ROWS, OUT]);
    let yc = b.mul(y, c);
    let l1 = b.sum(yc);

    n.p.zero_grad();
    b.backward(l1, &mut n.p);
    a.backward_until(l2, mark, &mut n.p);
    if send {
        let g = b.grad(hb).to_vec();
        a.add_grad(h, &g);
    }
    a.backward_rest(&mut n.p);
    n.p.grad.clone()
}

#[test]
fn a_graph_split_over_two_tapes_gives_the_one_tape_gradients() {
    let mut n = net();
    let one = one_tape(&mut n);
    let split = two_tapes(&mut n, true);
    assert!(one.iter().any(|&g| g != 0.0));
    for (k, (a, b)) in one.iter().zip(&split).enumerate() {
        assert!(
            (a - b).abs() <= 1e-6 * (1.0 + a.abs()),
            "grad {k}: {a} vs {b}"
        );
    }
    // the check can fail: without the copy's gradient, w1 misses the second tape's part
    let cut = two_tapes(&mut n, false);
    let w1 = n.p.range(n.w1, n.w1);
    let off = one[w1.clone()]
        .iter()
        .zip(&cut[w1])
        .filter(|(a, b)| (*a - *b).abs() > 1e-6 * (1.0 + a.abs()))
        .count();
    assert!(off > 0, "dropping the sent gradient changed nothing");
}

#[test]
fn the_two_part_backward_with_nothing_added_is_backward() {
    let mut n = net();
    let run = |n: &mut Net, parts: bool| {
        let mut t = Tape::new();
        let x = t.input(&n.x, &[ROWS, IN]);
        let w1 = t.param(&n.p, n.w1);
        let h = t.linear(x, w1, None, Act::Tanh);
        let mark = t.mark();
        let w2 = t.param(&n.p, n.w2);
        let y = t.linear(h, w2, None, Act::None);
        let l = t.sum(y);
        n.p.zero_grad();
        if parts {
            t.backward_until(l, mark, &mut n.p);
            t.backward_rest(&mut n.p);
        } else {
            t.backward(l, &mut n.p);
        }
        n.p.grad.clone()
    };
    let (whole, parts) = (run(&mut n, false), run(&mut n, true));
    assert!(whole.iter().any(|&g| g != 0.0));
    assert_eq!(bits(&whole), bits(&parts));
}

#[test]
#[should_panic(expected = "add_grad")]
fn add_grad_outside_a_two_part_backward_panics() {
    let mut n = net();
    let mut t = Tape::new();
    let x = t.input(&n.x, &[ROWS, IN]);
    let w1 = t.param(&n.p, n.w1);
    let h = t.linear(x, w1, None, Act::Tanh);
    let l = t.sum(h);
    t.backward(l, &mut n.p);
    t.add_grad(h, &[0.0; ROWS * HID]);
}
