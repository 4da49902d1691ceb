//! GFLOP/s of `blas::sgemm` at the intrinsic modules' training shapes (coordinated placement JIM:
//! 3232 rows = 32 episodes × 101 steps, hidden 512; climbing: hidden 128). Run with
//! `CHORUS_NN_THREADS=1 cargo run --release -p chorus-nn --example gemm_shapes` (append `-- ppo`
//! for the PPO workload's products instead); numbers on a
//! shared VM vary by tens of percent between runs, so compare interleaved runs.
use chorus_nn::blas::sgemm;
use std::time::Instant;
fn main() {
    // `ppo`: the products of `chorus bench nn ppo` (minibatch 25 000, policy 27→64→64→5,
    // value 108→64→64→1): forward, input gradients, weight gradients
    let ppo: &[(bool, bool, usize, usize, usize)] = &[
        (false, true, 25_000, 64, 27),
        (false, true, 25_000, 64, 64),
        (false, true, 25_000, 5, 64),
        (false, true, 25_000, 64, 108),
        (false, false, 25_000, 64, 5),
        (false, false, 25_000, 64, 64),
        (false, false, 25_000, 64, 1),
        (true, false, 64, 27, 25_000),
        (true, false, 64, 64, 25_000),
        (true, false, 5, 64, 25_000),
        (true, false, 64, 108, 25_000),
        (true, false, 1, 64, 25_000),
    ];
    let jim: &[(bool, bool, usize, usize, usize)] = &[
        (false, true, 3232, 512, 512),
        (false, false, 3232, 512, 512),
        (true, false, 512, 512, 3232),
        (false, true, 3232, 128, 128),
        (true, false, 128, 128, 3232),
        (false, true, 3232, 64, 512),
        (false, false, 3232, 512, 64),
        (true, false, 64, 512, 3232),
    ];
    let shapes = if std::env::args().any(|a| a == "ppo") {
        ppo
    } else {
        jim
    };
    for &(ta, tb, m, n, k) in shapes {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..n * k).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0f32; m * n];
        for _ in 0..3 {
            sgemm(ta, tb, m, n, k, 1.0, &a, &b, 0.0, &mut c);
        }
        let it = 20;
        let t = Instant::now();
        for _ in 0..it {
            sgemm(ta, tb, m, n, k, 1.0, &a, &b, 0.0, &mut c);
        }
        let s = t.elapsed().as_secs_f64() / it as f64;
        println!(
            "ta={ta} tb={tb} m={m} n={n} k={k}: {:.2} ms {:.1} GFLOP/s",
            s * 1e3,
            2.0 * (m * n * k) as f64 / s / 1e9
        );
    }
}
