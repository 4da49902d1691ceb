//! The tape-free acting path computes what the tape computes, and the batch-split (two-core)
//! paths of the GRU and of acting agree with their single-threaded equivalents.

use chorus_nn::infer::{ActBuffers, GruAgent};
use chorus_nn::layers::{Gru, WeightInit};
use chorus_nn::{Act, Params, Tape};
use chorus_rng::Rng;

fn randn(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.normal_f32(0.0, 1.0)).collect()
}

#[test]
fn acting_steps_match_the_tape_unroll() {
    for batch in [1usize, 4, 300] {
        let (steps, obs_dim) = (5, 45);
        let mut rng = Rng::new(21);
        let mut p = Params::new();
        let agent = GruAgent::new(&mut p, "agent", obs_dim, 64, 5, Act::Relu, &mut rng);
        let obs = randn(&mut rng, steps * batch * obs_dim);
        // tape: whole sequence
        let mut t = Tape::new();
        let o = t.input(&obs, &[steps, batch, obs_dim]);
        let h0 = t.full(&[batch, 64], 0.0);
        let q = agent.forward_seq(&mut t, &p, o, h0);
        let q_tape = t.value(q).to_vec();
        // inference: one step at a time on caller-owned buffers
        let mut buf = ActBuffers::new(&agent, batch);
        let mut h = vec![0.0; batch * 64];
        let mut qs = vec![0.0; batch * 5];
        for s in 0..steps {
            agent.step(
                &p,
                &obs[s * batch * obs_dim..(s + 1) * batch * obs_dim],
                &mut h,
                &mut qs,
                &mut buf,
            );
            let want = &q_tape[s * batch * 5..(s + 1) * batch * 5];
            for (a, b) in qs.iter().zip(want) {
                assert!(
                    (a - b).abs() < 1e-4 * (1.0 + b.abs()),
                    "batch {batch} step {s}: {a} vs {b}"
                );
            }
        }
    }
}

#[test]
fn batch_split_gru_matches_step_by_step_cells() {
    // B = 32, T = 12, H = 32 is above the split threshold for the unroll but each single cell
    // (T = 1) is below it, so this compares the two-thread path with the one-thread path.
    let (tt, bb, ii, hh) = (12, 32, 8, 32);
    let mut rng = Rng::new(4);
    let mut p = Params::new();
    let g = Gru::new(&mut p, "g", ii, hh, WeightInit::Torch, &mut rng);
    let xid = p.add("x", &[tt, bb, ii]);
    let xd = randn(&mut rng, tt * bb * ii);
    p.get_mut(xid).copy_from_slice(&xd);
    let seed = randn(&mut rng, tt * bb * hh);
    let mask: Vec<f32> = (0..tt * bb)
        .map(|k| if k % 5 == 2 { 0.0 } else { 1.0 })
        .collect();

    let mut t = Tape::new();
    let x = t.param(&p, xid);
    let h0 = t.full(&[bb, hh], 0.0);
    let m = t.input(&mask, &[tt, bb]);
    let y = g.forward(&mut t, &p, x, h0, Some(m));
    let y_seq = t.value(y).to_vec();
    p.zero_grad();
    t.backward_seed(y, &seed, &mut p);
    let g_seq = p.grad.clone();

    let mut t = Tape::new();
    let x = t.param(&p, xid);
    let mut h = t.full(&[bb, hh], 0.0);
    let mut outs = Vec::new();
    for s in 0..tt {
        let xs = t.rows(x, s, s + 1);
        let xs = t.reshape(xs, &[bb, ii]);
        let ms = t.input(&mask[s * bb..(s + 1) * bb], &[bb]);
        let hm = t.mul(h, ms); // the reset mask multiplies the incoming state
        h = g.cell(&mut t, &p, xs, hm);
        outs.push(h);
    }
    let mut y_cells = Vec::new();
    for &o in &outs {
        y_cells.extend_from_slice(t.value(o));
    }
    for (a, b) in y_seq.iter().zip(&y_cells) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
    // Σ seed ⊙ y over the cells, as one scalar
    let mut loss = t.full(&[1], 0.0);
    for (s, &o) in outs.iter().enumerate() {
        let c = t.input(&seed[s * bb * hh..(s + 1) * bb * hh], &[bb, hh]);
        let prod = t.mul(o, c);
        let sum = t.sum(prod);
        loss = t.add(loss, sum);
    }
    p.zero_grad();
    t.backward(loss, &mut p);
    for (k, (a, b)) in g_seq.iter().zip(&p.grad).enumerate() {
        assert!(
            (a - b).abs() < 1e-4 * (1.0 + b.abs()),
            "grad {k}: {a} vs {b}"
        );
    }
}

#[test]
fn acting_refuses_batches_larger_than_its_buffers() {
    let mut rng = Rng::new(8);
    let mut p = Params::new();
    let agent = GruAgent::new(&mut p, "agent", 10, 16, 3, Act::Relu, &mut rng);
    let mut buf = ActBuffers::new(&agent, 8);
    let r = std::panic::catch_unwind(move || {
        let mut h = vec![0.0; 9 * 16];
        let mut q = vec![0.0; 9 * 3];
        let obs = vec![0.0; 9 * 10];
        agent.step(&p, &obs, &mut h, &mut q, &mut buf);
    });
    assert!(r.is_err());
}

#[test]
fn large_linear_parallel_paths_match_serial_chunks() {
    // 4096 x 48 outputs is above every split threshold (GEMM, bias/activation pass, bias
    // gradient column sums); 64-row chunks are below all of them.
    use chorus_nn::layers::Linear;
    let (rows, inp, out, chunk) = (4096, 40, 48, 64);
    let mut rng = Rng::new(9);
    let mut p = Params::new();
    let lin = Linear::new(&mut p, "l", inp, out, true, WeightInit::Torch, &mut rng);
    let x = randn(&mut rng, rows * inp);
    let seed = randn(&mut rng, rows * out);
    for act in [Act::Tanh, Act::Relu, Act::None] {
        let mut t = Tape::new();
        let xv = t.input(&x, &[rows, inp]);
        let y = lin.forward(&mut t, &p, xv, act);
        let y_full = t.value(y).to_vec();
        p.zero_grad();
        t.backward_seed(y, &seed, &mut p);
        let g_full = p.grad.clone();
        p.zero_grad();
        for c in 0..rows / chunk {
            let mut t = Tape::new();
            let xv = t.input(&x[c * chunk * inp..(c + 1) * chunk * inp], &[chunk, inp]);
            let y = lin.forward(&mut t, &p, xv, act);
            for (a, b) in t
                .value(y)
                .iter()
                .zip(&y_full[c * chunk * out..(c + 1) * chunk * out])
            {
                assert!(
                    (a - b).abs() < 1e-5 * (1.0 + b.abs()),
                    "{act:?} value {a} vs {b}"
                );
            }
            t.backward_seed(y, &seed[c * chunk * out..(c + 1) * chunk * out], &mut p);
        }
        for (a, b) in g_full.iter().zip(&p.grad) {
            assert!(
                (a - b).abs() < 1e-3 * (1.0 + b.abs()),
                "{act:?} grad {a} vs {b}"
            );
        }
    }
}
