//! Times each GEMM shape of one thesis-sized QMIX update (2 agents, T = 40, B = 32, hidden 64,
//! state 80, embed 32) and the packed kernel on L1-resident tiles, single-threaded:
//! `CHORUS_NN_THREADS=1 cargo run --release -p chorus-nn --example hc_shapes`.
use chorus_nn::blas::{gemm_nt_packed, gemm_nt_packed_acc, pack_nn, pack_nt, packed_len, sgemm};
use std::time::Instant;

fn med(mut f: impl FnMut(), reps: usize) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut v: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let shapes: &[(&str, bool, bool, usize, usize, usize, usize)] = &[
        ("fc1 fwd", false, true, 1312, 64, 43, 4),
        ("ih fwd", false, true, 1312, 192, 64, 4),
        ("fc2 fwd", false, true, 1312, 3, 64, 4),
        ("fc2 dx", false, false, 1312, 64, 3, 2),
        ("fc2 dW", true, false, 3, 64, 1312, 2),
        ("gru dx", false, false, 1312, 64, 192, 2),
        ("dWih", true, false, 192, 64, 1312, 2),
        ("dWhh", true, false, 192, 64, 1312, 2),
        ("fc1 dW", true, false, 64, 43, 1312, 2),
        ("hyp fwd", false, true, 1280, 128, 80, 2),
        ("b2h fwd", false, true, 1280, 64, 80, 2),
        ("b2o fwd", false, true, 1280, 1, 64, 2),
        ("hyp dW", true, false, 128, 80, 1280, 1),
        ("b2h dW", true, false, 64, 80, 1280, 1),
        ("b2o dx", false, false, 1280, 64, 1, 1),
        ("b2o dW", true, false, 1, 64, 1280, 1),
    ];
    let mut total = 0.0;
    for &(name, ta, tb, m, n, k, cnt) in shapes {
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7) % 13) as f32 * 0.1 - 0.6)
            .collect();
        let b: Vec<f32> = (0..k * n)
            .map(|i| ((i * 5) % 11) as f32 * 0.1 - 0.5)
            .collect();
        let mut c = vec![0f32; m * n];
        let us = med(|| sgemm(ta, tb, m, n, k, 1.0, &a, &b, 1.0, &mut c), 50);
        let gmacs = (m * n * k) as f64 / us / 1e3;
        total += us * cnt as f64;
        println!(
            "{name:10} {m:5}x{n:4}x{k:5} {us:8.1} us  {gmacs:6.1} GMAC/s  x{cnt} = {:8.1}",
            us * cnt as f64
        );
    }
    // recurrent steps
    let (t, bb, h) = (41usize, 32usize, 64usize);
    let w: Vec<f32> = (0..3 * h * h)
        .map(|i| ((i * 5) % 11) as f32 * 0.01)
        .collect();
    let mut pk = vec![0f32; packed_len(3 * h, h)];
    let hp: Vec<f32> = (0..bb * h).map(|i| (i % 7) as f32 * 0.1).collect();
    let mut gh = vec![0f32; bb * 3 * h];
    let us = med(
        || {
            pack_nt(&w, 3 * h, h, &mut pk);
            for _ in 0..t {
                gemm_nt_packed(bb, 3 * h, h, &hp, &pk, &mut gh);
            }
        },
        50,
    );
    println!(
        "hh fwd     41 x 32x192x64 {us:8.1} us {:6.1} GMAC/s x4 = {:8.1}",
        (t * bb * 3 * h * h) as f64 / us / 1e3,
        us * 4.0
    );
    total += us * 4.0;
    let mut pk2 = vec![0f32; packed_len(h, 3 * h)];
    let dg: Vec<f32> = (0..bb * 3 * h).map(|i| (i % 7) as f32 * 0.1).collect();
    let mut dh = vec![0f32; bb * h];
    let us = med(
        || {
            pack_nn(&w, 3 * h, h, &mut pk2);
            for _ in 0..t {
                gemm_nt_packed_acc(bb, h, 3 * h, &dg, &pk2, &mut dh);
            }
        },
        50,
    );
    println!(
        "hh bwd     41 x 32x64x192 {us:8.1} us {:6.1} GMAC/s x2 = {:8.1}",
        (t * bb * 3 * h * h) as f64 / us / 1e3,
        us * 2.0
    );
    total += us * 2.0;
    for &(m, n, k) in &[
        (12usize, 32usize, 64usize),
        (24, 32, 64),
        (12, 192, 64),
        (120, 32, 64),
        (1312, 192, 64),
        (1312, 32, 64),
    ] {
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7) % 13) as f32 * 0.1 - 0.6)
            .collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 5) % 11) as f32 * 0.01).collect();
        let mut pk = vec![0f32; packed_len(n, k)];
        pack_nt(&w, n, k, &mut pk);
        let mut c = vec![0f32; m * n];
        let reps = (20_000_000 / (m * n * k)).max(1);
        let us = med(
            || {
                for _ in 0..reps {
                    gemm_nt_packed(m, n, k, &a, &pk, &mut c)
                }
            },
            20,
        );
        println!(
            "prepacked {m}x{n}x{k}: {:.1} GMAC/s",
            (reps * m * n * k) as f64 / us / 1e3
        );
    }
    println!("total GEMM per update: {:.2} ms", total / 1e3);
}
