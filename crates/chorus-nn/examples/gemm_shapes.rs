//! GFLOP/s of `blas::sgemm` at the intrinsic modules' training shapes (coordinated placement JIM:
//! 3232 rows = 32 episodes × 101 steps, hidden 512; climbing: hidden 128). Run with
//! `CHORUS_NN_THREADS=1 cargo run --release -p chorus-nn --example gemm_shapes`; numbers on a
//! shared VM vary by tens of percent between runs, so compare interleaved runs.
use chorus_nn::blas::sgemm;
use std::time::Instant;
fn main() {
    let shapes: &[(bool, bool, usize, usize, usize)] = &[
        (false, true, 3232, 512, 512),
        (false, false, 3232, 512, 512),
        (true, false, 512, 512, 3232),
        (false, true, 3232, 128, 128),
        (true, false, 128, 128, 3232),
        (false, true, 3232, 64, 512),
        (false, false, 3232, 512, 64),
        (true, false, 64, 512, 3232),
    ];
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
