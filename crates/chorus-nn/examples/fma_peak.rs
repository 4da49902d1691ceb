//! The machine's single-thread FMA peak (GFLOP/s) with AVX-512 and with AVX2+FMA: 24 (resp. 12)
//! independent accumulator chains, enough to fill two FMA ports. A ceiling for the GEMM numbers
//! of `gemm_shapes` and of the training updates: a CPU with one 512-bit FMA port (as the 2.0 GHz
//! Xeon the README's numbers come from) peaks near the AVX2 figure.
//! `cargo run --release -p chorus-nn --example fma_peak`
#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn avx512(iters: usize) -> f32 {
        let mut acc = [_mm512_set1_ps(0.0); 24];
        let (a, b) = (_mm512_set1_ps(1.000_000_1), _mm512_set1_ps(0.999_999_9));
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(a, *v, b);
            }
        }
        acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
    }

    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn avx2(iters: usize) -> f32 {
        let mut acc = [_mm256_set1_ps(0.0); 12];
        let (a, b) = (_mm256_set1_ps(1.000_000_1), _mm256_set1_ps(0.999_999_9));
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_ps(a, *v, b);
            }
        }
        let mut t = [0f32; 8];
        let mut s = 0.0;
        for v in acc {
            _mm256_storeu_ps(t.as_mut_ptr(), v);
            s += t.iter().sum::<f32>();
        }
        s
    }
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        let iters = 50_000_000;
        for round in 0..3 {
            if std::arch::is_x86_feature_detected!("avx512f") {
                let t = std::time::Instant::now();
                // SAFETY: AVX-512F was detected.
                let s = unsafe { x86::avx512(iters) };
                let e = t.elapsed().as_secs_f64();
                let g = (iters * 24 * 32) as f64 / e / 1e9;
                println!("round {round}: AVX-512 {g:.1} GFLOP/s (checksum {s:.3e})");
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                let t = std::time::Instant::now();
                // SAFETY: AVX2 and FMA were detected.
                let s = unsafe { x86::avx2(iters) };
                let e = t.elapsed().as_secs_f64();
                let g = (iters * 12 * 16) as f64 / e / 1e9;
                println!("round {round}: AVX2+FMA {g:.1} GFLOP/s (checksum {s:.3e})");
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    println!("fma_peak measures x86-64 vector units only");
}
