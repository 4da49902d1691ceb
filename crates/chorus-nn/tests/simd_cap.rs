//! `CHORUS_NN_SIMD` caps the dispatch. The cap is read once per process, so every test here
//! sets the same value first.

fn portable() {
    std::env::set_var("CHORUS_NN_SIMD", "portable");
}

#[test]
fn the_portable_cap_turns_the_simd_paths_off() {
    portable();
    assert_eq!(chorus_nn::math::simd_cap(), chorus_nn::math::Simd::Portable);
    assert!(!chorus_nn::math::has_avx2());
    // training products leave the crate's SIMD kernels for `matrixmultiply`, which allocates
    #[cfg(target_arch = "x86_64")]
    assert!(!chorus_nn::blas::allocation_free());
}

/// On the portable path (`matrixmultiply`, as on CPUs without AVX2) a long reduction gives the
/// same floats whether the product may use both cores or runs inside a fork on one.
#[test]
fn portable_long_reductions_do_not_depend_on_the_thread_count() {
    portable();
    let mut rng = chorus_rng::Rng::new(3);
    let (m, n, k) = (64, 27, 20_000);
    let a: Vec<f32> = (0..k * m).map(|_| rng.normal_f32(0.0, 1.0)).collect();
    let b: Vec<f32> = (0..k * n).map(|_| rng.normal_f32(0.0, 1.0)).collect();
    // a weight gradient (`Aᵀ·B` over k rows) and a plain product with the same long reduction
    for ta in [true, false] {
        let run = || {
            let mut c = vec![0.5f32; m * n];
            if ta {
                chorus_nn::blas::sgemm(true, false, m, n, k, 1.0, &a, &b, 1.0, &mut c);
            } else {
                // A as [m, k] (the same values), B as [k, n]
                chorus_nn::blas::sgemm(false, false, m, n, k, 1.0, &a, &b, 1.0, &mut c);
            }
            c
        };
        let two = run();
        let one = chorus_nn::pool::join(run, || ()).0;
        let differ = two.iter().zip(&one).filter(|(x, y)| x != y).count();
        assert_eq!(differ, 0, "ta = {ta}: {differ} of {} values differ", m * n);
    }
}
