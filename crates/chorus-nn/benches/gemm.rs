//! GEMM shoot-out on the shapes of the thesis workloads: `matrixmultiply` (the engine's backend)
//! against the `gemm` crate, single- and multi-threaded, printing GFLOP/s.
//! Columns: matrixmultiply on one thread, the engine's `blas::sgemm` (matrixmultiply split
//! over both cores above a size threshold), `gemm` on one thread and on two rayon threads.
//! A second table times the acting shapes (`x · Wᵀ`, one half of a 1000 batch per core):
//! matrixmultiply against the engine's allocation-free packed path (`blas::pack_nt` +
//! `blas::gemm_nt_packed`), with and without the per-call packing of the weights.
//! Run: `cargo bench -p chorus-nn --bench gemm --features bench-gemm [-- acting]`.

use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time<F: FnMut()>(flops: f64, mut f: F) -> f64 {
    for _ in 0..3 {
        f();
    }
    let reps = ((2e9 / flops) as usize).clamp(5, 2000);
    let mut ts = Vec::new();
    for _ in 0..9 {
        let t = Instant::now();
        for _ in 0..reps {
            f();
        }
        ts.push(t.elapsed().as_secs_f64() / reps as f64);
    }
    flops / median(ts) / 1e9
}

fn main() {
    let shapes = [
        (64, 64, 192),
        (6464, 64, 192),
        (6464, 192, 64),
        (64, 6464, 192),
        (25000, 27, 64),
        (25000, 64, 64),
        (64, 25000, 64),
        (512, 512, 512),
    ];
    // `-- acting` runs only the acting table
    let shapes: &[_] = if std::env::args().any(|a| a == "acting") {
        &[]
    } else {
        &shapes
    };
    println!("m k n | matrixmultiply 1 thread | chorus blas::sgemm | gemm 1 thread | gemm rayon 2 (GFLOP/s)");
    for &(m, k, n) in shapes {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 13) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 11) as f32 * 0.1).collect();
        let mut c = vec![0f32; m * n];
        let flops = 2.0 * (m * k * n) as f64;
        let g_mm = time(flops, || unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr(),
                k as isize,
                1,
                b.as_ptr(),
                n as isize,
                1,
                0.0,
                c.as_mut_ptr(),
                n as isize,
                1,
            )
        });
        let g_chorus = time(flops, || {
            chorus_nn::blas::sgemm(false, false, m, n, k, 1.0, &a, &b, 0.0, &mut c)
        });
        let mut g_gemm = [0.0; 2];
        for (i, par) in [gemm::Parallelism::None, gemm::Parallelism::Rayon(2)]
            .into_iter()
            .enumerate()
        {
            g_gemm[i] = time(flops, || unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    c.as_mut_ptr(),
                    1,
                    n as isize,
                    false,
                    a.as_ptr(),
                    1,
                    k as isize,
                    b.as_ptr(),
                    1,
                    n as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    par,
                )
            });
        }
        println!(
            "{m} {k} {n} | {g_mm:.1} | {g_chorus:.1} | {:.1} | {:.1}",
            g_gemm[0], g_gemm[1]
        );
    }

    println!(
        "acting x·Wᵀ: m k n | matrixmultiply | pack + packed gemm | packed gemm | pack alone (µs)"
    );
    for &(m, k, n) in &[(500, 45, 64), (500, 64, 192), (500, 64, 5), (1000, 64, 192)] {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 13) as f32 * 0.1).collect();
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 11) as f32 * 0.1).collect();
        let mut c = vec![0f32; m * n];
        let mut packed = vec![0f32; chorus_nn::blas::packed_len(n, k)];
        let flops = 2.0 * (m * k * n) as f64;
        let us = |g: f64| flops / g / 1e3;
        let g_mm = time(flops, || unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr(),
                k as isize,
                1,
                w.as_ptr(),
                1,
                k as isize,
                0.0,
                c.as_mut_ptr(),
                n as isize,
                1,
            )
        });
        let g_both = time(flops, || {
            chorus_nn::blas::pack_nt(&w, n, k, &mut packed);
            chorus_nn::blas::gemm_nt_packed(m, n, k, &a, &packed, &mut c);
        });
        let g_gemm = time(flops, || {
            chorus_nn::blas::gemm_nt_packed(m, n, k, &a, &packed, &mut c)
        });
        let g_pack = time(flops, || chorus_nn::blas::pack_nt(&w, n, k, &mut packed));
        println!(
            "{m} {k} {n} | {:.1} | {:.1} | {:.1} | {:.1}",
            us(g_mm),
            us(g_both),
            us(g_gemm),
            us(g_pack)
        );
    }
}
