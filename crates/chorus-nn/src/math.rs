//! Fast, branch-free elementwise functions and the CPU-feature dispatch of the hot loops.
//!
//! libm's scalar `tanh`/`exp` are not vectorisable and made recurrent training several times
//! slower (issue 3), so the activations here are polynomial/rational approximations written
//! with selects instead of branches: LLVM turns the slice loops into 8-wide AVX2 code. Each is
//! accurate to 1e-6 relative against libm over the range the tests below sweep (a dense
//! sweep of about 2 million points per function).
//!
//! `multiversion!` (below) compiles a loop twice, once for baseline x86-64 (SSE2) and once with
//! AVX2+FMA enabled, and picks at run time, so the crate needs no `-C target-cpu` flag.

/// Defines a function whose body is compiled for baseline x86-64 and for AVX2+FMA, choosing
/// the fast one at run time (the detection is a cached atomic load).
#[macro_export]
#[doc(hidden)]
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident : $t:ty),* $(,)?) $(-> $r:ty)? $body:block) => {
        $(#[$m])* $vis fn $name($($a: $t),*) $(-> $r)? {
            #[inline(always)]
            fn body($($a: $t),*) $(-> $r)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($a: $t),*) $(-> $r)? { body($($a),*) }
                if $crate::math::has_avx2() {
                    // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                    return unsafe { avx2($($a),*) };
                }
            }
            body($($a),*)
        }
    };
}

/// The instruction sets the dispatch chooses between, narrowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Simd {
    /// Baseline code (and `matrixmultiply` for training products).
    Portable,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512F.
    Avx512,
}

/// The widest instruction set the dispatch may use. `CHORUS_NN_SIMD` = `portable`, `avx2` or
/// `avx512` caps what the CPU has, so that one machine can take the paths of a CPU without
/// AVX-512 or AVX2: the same computations with other float roundings, e.g. to see whether a
/// learning test's margin survives the kernels of another CPU. Unset, nothing is capped; an
/// unknown value is reported once on stderr and ignored. Read once per process.
pub fn simd_cap() -> Simd {
    static CAP: std::sync::OnceLock<Simd> = std::sync::OnceLock::new();
    *CAP.get_or_init(|| match std::env::var("CHORUS_NN_SIMD").as_deref() {
        Ok("portable") => Simd::Portable,
        Ok("avx2") => Simd::Avx2,
        Ok("avx512") | Ok("") | Err(_) => Simd::Avx512,
        Ok(other) => {
            eprintln!(
                "warning: CHORUS_NN_SIMD={other} is not `portable`, `avx2` or `avx512`; ignored"
            );
            Simd::Avx512
        }
    })
}

/// Whether the dispatch uses AVX2 and FMA: the CPU has them (cached by the standard library)
/// and [`simd_cap`] allows them.
#[inline(always)]
pub fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && simd_cap() >= Simd::Avx2
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[inline(always)]
pub(crate) fn sel(c: bool, a: f32, b: f32) -> f32 {
    if c {
        a
    } else {
        b
    }
}

/// `e^x`, relative error below 1e-6 for x in [-87, 88]; saturates outside (no inf/NaN for
/// finite input, which keeps softmax and ELU finite even on diverging logits).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.336_55, 88.0);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    let scale = f32::from_bits(t.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23);
    p * scale
}

/// `e^x - 1`, accurate in relative terms near 0 (ELU's negative branch needs it).
#[inline(always)]
pub fn expm1(x: f32) -> f32 {
    let small = x
        * (1.0
            + x * (0.5
                + x * (1.0 / 6.0
                    + x * (1.0 / 24.0
                        + x * (1.0 / 120.0
                            + x * (1.0 / 720.0 + x * (1.0 / 5040.0 + x * (1.0 / 40320.0))))))));
    sel(x.abs() < 0.5, small, exp(x) - 1.0)
}

/// `ln(1 + u)` for u in [0, 1] (the range softplus needs), via `2 atanh(u / (2 + u))`.
#[inline(always)]
pub fn log1p_unit(u: f32) -> f32 {
    let s = u / (2.0 + u);
    let s2 = s * s;
    let p = 1.0
        + s2 * (1.0 / 3.0
            + s2 * (1.0 / 5.0
                + s2 * (1.0 / 7.0
                    + s2 * (1.0 / 9.0
                        + s2 * (1.0 / 11.0
                            + s2 * (1.0 / 13.0 + s2 * (1.0 / 15.0 + s2 * (1.0 / 17.0))))))));
    2.0 * s * p
}

/// `tanh(x)`: a 13/6 rational approximation on [-7.9, 7.9] (beyond, tanh is 1 to f32
/// precision), returning `x` itself where |x| < 4e-4.
#[inline(always)]
pub fn tanh(x0: f32) -> f32 {
    let x = x0.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    let p = x2 * p + -8.604_672e-11;
    let p = x2 * p + 5.122_297e-8;
    let p = x2 * p + 1.485_722_4e-5;
    let p = x2 * p + 6.372_619_3e-4;
    let p = x2 * p + 4.893_524_6e-3;
    let p = x * p;
    let q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    let q = x2 * q + 2.268_434_6e-3;
    let q = x2 * q + 4.893_525e-3;
    sel(x0.abs() < 4e-4, x0, p / q)
}

/// Logistic sigmoid `1 / (1 + e^-x)` (relative accuracy holds in both tails).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// ELU with alpha 1 (PyTorch's default, used by the QMIX mixer).
#[inline(always)]
pub fn elu(x: f32) -> f32 {
    sel(x > 0.0, x, expm1(x))
}

/// `ln(1 + e^x)`, computed as `max(x, 0) + ln(1 + e^-|x|)` so both tails are accurate.
/// (PyTorch switches to `x` above 20; the difference there is below 1e-9 relative.)
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + log1p_unit(exp(-x.abs()))
}

/// Activation fused into linear layers and available as a tape op.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    /// Identity.
    None,
    /// `max(x, 0)`.
    Relu,
    /// Hyperbolic tangent.
    Tanh,
    /// Logistic sigmoid.
    Sigmoid,
    /// ELU (alpha 1).
    Elu,
}

multiversion! {
    /// Applies `act` in place.
    pub fn act_inplace(x: &mut [f32], act: Act) {
        match act {
            Act::None => {}
            Act::Relu => x.iter_mut().for_each(|v| *v = v.max(0.0)),
            Act::Tanh => x.iter_mut().for_each(|v| *v = tanh(*v)),
            Act::Sigmoid => x.iter_mut().for_each(|v| *v = sigmoid(*v)),
            Act::Elu => x.iter_mut().for_each(|v| *v = elu(*v)),
        }
    }
}

multiversion! {
    /// Turns the gradient w.r.t. an activation's output into the gradient w.r.t. its input,
    /// in place, using only the output `y` (every supported activation allows that).
    pub fn act_backward_inplace(g: &mut [f32], y: &[f32], act: Act) {
        match act {
            Act::None => {}
            Act::Relu => g.iter_mut().zip(y).for_each(|(g, &y)| *g = sel(y > 0.0, *g, 0.0)),
            Act::Tanh => g.iter_mut().zip(y).for_each(|(g, &y)| *g *= 1.0 - y * y),
            Act::Sigmoid => g.iter_mut().zip(y).for_each(|(g, &y)| *g *= y * (1.0 - y)),
            Act::Elu => g.iter_mut().zip(y).for_each(|(g, &y)| *g *= sel(y > 0.0, 1.0, y + 1.0)),
        }
    }
}

multiversion! {
    /// `out[i] = g[i] · act'(y[i])` from the activation's output `y` (the out-of-place form of
    /// [`act_backward_inplace`]).
    pub fn act_backward_into(g: &[f32], y: &[f32], out: &mut [f32], act: Act) {
        let n = out.len();
        let (g, y) = (&g[..n], &y[..n]);
        match act {
            Act::None => out.copy_from_slice(g),
            Act::Relu => (0..n).for_each(|i| out[i] = sel(y[i] > 0.0, g[i], 0.0)),
            Act::Tanh => (0..n).for_each(|i| out[i] = g[i] * (1.0 - y[i] * y[i])),
            Act::Sigmoid => (0..n).for_each(|i| out[i] = g[i] * y[i] * (1.0 - y[i])),
            Act::Elu => (0..n).for_each(|i| out[i] = g[i] * sel(y[i] > 0.0, 1.0, y[i] + 1.0)),
        }
    }
}

multiversion! {
    /// `out[i] = softplus(x[i])`.
    pub fn softplus_slice(x: &[f32], out: &mut [f32]) {
        out.iter_mut().zip(x).for_each(|(o, &x)| *o = softplus(x));
    }
}

multiversion! {
    /// `out[i] = exp(x[i])`.
    pub fn exp_slice(x: &[f32], out: &mut [f32]) {
        out.iter_mut().zip(x).for_each(|(o, &x)| *o = exp(x));
    }
}

multiversion! {
    /// `out[i] = sigmoid(x[i])`.
    pub fn sigmoid_slice(x: &[f32], out: &mut [f32]) {
        out.iter_mut().zip(x).for_each(|(o, &x)| *o = sigmoid(x));
    }
}

multiversion! {
    /// Dot product with eight independent accumulators (vectorises without fast-math).
    pub fn dot(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (a, b) = (&a[..n], &b[..n]);
        let mut acc = [0f32; 8];
        let ca = a.chunks_exact(8);
        let cb = b.chunks_exact(8);
        let (ra, rb) = (ca.remainder(), cb.remainder());
        for (x, y) in ca.zip(cb) {
            for i in 0..8 {
                acc[i] += x[i] * y[i];
            }
        }
        let mut s = (acc[0] + acc[4]) + (acc[1] + acc[5]) + (acc[2] + acc[6]) + (acc[3] + acc[7]);
        for (x, y) in ra.iter().zip(rb) {
            s += x * y;
        }
        s
    }
}

/// AVX-512 forms of [`exp`], [`sigmoid`] and [`tanh`] on 16 lanes: the same polynomials,
/// clamps and selects as the scalar functions, with fused multiply-adds (so results agree with
/// them to float rounding). NaN inputs stay NaN, as in the scalar forms.
#[cfg(target_arch = "x86_64")]
pub(crate) mod v512 {
    use std::arch::x86_64::*;

    /// Whether the dispatch uses AVX-512F: the CPU has it and [`super::simd_cap`] allows it
    /// (cached).
    pub(crate) fn available() -> bool {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx512f")
                && super::simd_cap() >= super::Simd::Avx512
        })
    }

    /// `clamp(x, lo, hi)` keeping NaN (`max_ps`/`min_ps` return their second operand on NaN).
    #[inline(always)]
    unsafe fn clamp(x: __m512, lo: f32, hi: f32) -> __m512 {
        _mm512_min_ps(_mm512_set1_ps(hi), _mm512_max_ps(_mm512_set1_ps(lo), x))
    }

    /// [`super::exp`] on 16 lanes.
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[inline(always)]
    pub(crate) unsafe fn exp(x: __m512) -> __m512 {
        const LOG2E: f32 = std::f32::consts::LOG2_E;
        const MAGIC: f32 = 12_582_912.0;
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        let x = clamp(x, -87.336_55, 88.0);
        let magic = _mm512_set1_ps(MAGIC);
        let t = _mm512_fmadd_ps(x, _mm512_set1_ps(LOG2E), magic);
        let n = _mm512_sub_ps(t, magic);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        let mut p = _mm512_set1_ps(1.0 / 5040.0);
        for c in [
            1.0 / 720.0,
            1.0 / 120.0,
            1.0 / 24.0,
            1.0 / 6.0,
            0.5,
            1.0,
            1.0,
        ] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let bits = _mm512_slli_epi32::<23>(_mm512_add_epi32(
            _mm512_sub_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(0x4B40_0000)),
            _mm512_set1_epi32(127),
        ));
        _mm512_mul_ps(p, _mm512_castsi512_ps(bits))
    }

    /// [`super::sigmoid`] on 16 lanes.
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[inline(always)]
    pub(crate) unsafe fn sigmoid(x: __m512) -> __m512 {
        let one = _mm512_set1_ps(1.0);
        let e = exp(_mm512_sub_ps(_mm512_setzero_ps(), x));
        _mm512_div_ps(one, _mm512_add_ps(one, e))
    }

    /// [`super::tanh`] on 16 lanes.
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[inline(always)]
    pub(crate) unsafe fn tanh(x0: __m512) -> __m512 {
        let x = clamp(x0, -7.905_311, 7.905_311);
        let x2 = _mm512_mul_ps(x, x);
        let mut p = _mm512_set1_ps(-2.760_768_5e-16);
        for c in [
            2.000_188e-13,
            -8.604_672e-11,
            5.122_297e-8,
            1.485_722_4e-5,
            6.372_619_3e-4,
            4.893_524_6e-3,
        ] {
            p = _mm512_fmadd_ps(x2, p, _mm512_set1_ps(c));
        }
        let p = _mm512_mul_ps(x, p);
        let mut q = _mm512_set1_ps(1.198_258_4e-6);
        for c in [1.185_347_1e-4, 2.268_434_6e-3, 4.893_525e-3] {
            q = _mm512_fmadd_ps(x2, q, _mm512_set1_ps(c));
        }
        let small = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(_mm512_abs_ps(x0), _mm512_set1_ps(4e-4));
        _mm512_mask_blend_ps(small, _mm512_div_ps(p, q), x0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(name: &str, f: fn(f32) -> f32, g: fn(f64) -> f64, lo: f32, hi: f32, n: usize) {
        let mut worst = 0.0f64;
        let mut at = 0.0;
        for i in 0..=n {
            let x = lo + (hi - lo) * (i as f32 / n as f32);
            let want = g(x as f64);
            let got = f(x) as f64;
            let err = (got - want).abs() / want.abs().max(1e-30);
            if err > worst {
                worst = err;
                at = x;
            }
        }
        assert!(worst < 1e-6, "{name}: relative error {worst:e} at x = {at}");
    }

    #[test]
    fn exp_matches_libm() {
        check("exp", exp, f64::exp, -87.0, 88.0, 2_000_000);
        check("exp", exp, f64::exp, -1.0, 1.0, 200_000);
    }

    #[test]
    fn tanh_matches_libm() {
        check("tanh", tanh, f64::tanh, -20.0, 20.0, 2_000_000);
        check("tanh", tanh, f64::tanh, -0.01, 0.01, 200_000);
    }

    #[test]
    fn sigmoid_matches_libm() {
        check(
            "sigmoid",
            sigmoid,
            |x| 1.0 / (1.0 + (-x).exp()),
            -80.0,
            80.0,
            2_000_000,
        );
    }

    #[test]
    fn elu_matches_libm() {
        check(
            "elu",
            elu,
            |x| if x > 0.0 { x } else { x.exp_m1() },
            -30.0,
            10.0,
            2_000_000,
        );
        check(
            "elu",
            elu,
            |x| if x > 0.0 { x } else { x.exp_m1() },
            -1e-3,
            1e-3,
            200_000,
        );
    }

    #[test]
    fn softplus_matches_libm() {
        let sp = |x: f64| x.max(0.0) + (-x.abs()).exp().ln_1p();
        check("softplus", softplus, sp, -80.0, 80.0, 2_000_000);
        check("softplus", softplus, sp, -1.0, 1.0, 200_000);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx512_forms_match_scalar() {
        if !v512::available() {
            return;
        }
        #[target_feature(enable = "avx512f")]
        unsafe fn run(
            f: unsafe fn(std::arch::x86_64::__m512) -> std::arch::x86_64::__m512,
            x: &[f32; 16],
        ) -> [f32; 16] {
            use std::arch::x86_64::*;
            let mut o = [0f32; 16];
            _mm512_storeu_ps(o.as_mut_ptr(), f(_mm512_loadu_ps(x.as_ptr())));
            o
        }
        #[target_feature(enable = "avx512f")]
        unsafe fn e(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
            v512::exp(x)
        }
        #[target_feature(enable = "avx512f")]
        unsafe fn s(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
            v512::sigmoid(x)
        }
        #[target_feature(enable = "avx512f")]
        unsafe fn t(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
            v512::tanh(x)
        }
        type V = unsafe fn(std::arch::x86_64::__m512) -> std::arch::x86_64::__m512;
        type Case = (&'static str, V, fn(f32) -> f32, fn(f64) -> f64);
        let fs: [Case; 3] = [
            ("exp", e, exp, f64::exp),
            ("sigmoid", s, sigmoid, |x| 1.0 / (1.0 + (-x).exp())),
            ("tanh", t, tanh, f64::tanh),
        ];
        for (name, vf, sf, truth) in fs {
            for chunk in 0..20_000 {
                let x: [f32; 16] = std::array::from_fn(|l| (chunk * 16 + l) as f32 * 5e-4 - 80.0);
                // SAFETY: AVX-512F checked above.
                let got = unsafe { run(vf, &x) };
                // as accurate as the scalar form (1e-6 relative), and within rounding of it
                for l in 0..16 {
                    let (want, exact) = (sf(x[l]), truth(x[l] as f64));
                    let g = got[l] as f64;
                    // (exp saturates below -87.3, as the scalar form does)
                    let in_range = name != "exp" || (-87.0..=88.0).contains(&x[l]);
                    assert!(
                        (!in_range || (g - exact).abs() <= 1e-6 * exact.abs())
                            && (got[l] - want).abs() <= 1e-6 * want.abs(),
                        "{name}({}) = {} vs {want} (exact {exact})",
                        x[l],
                        got[l]
                    );
                }
            }
            let nan = [f32::NAN; 16];
            // SAFETY: as above.
            assert!(
                unsafe { run(vf, &nan) }.iter().all(|v| v.is_nan()),
                "{name}(NaN)"
            );
        }
    }

    #[test]
    fn slice_kernels_match_scalar() {
        let x: Vec<f32> = (0..1003).map(|i| (i as f32 - 500.0) * 0.013).collect();
        for act in [Act::Relu, Act::Tanh, Act::Sigmoid, Act::Elu] {
            let mut y = x.clone();
            act_inplace(&mut y, act);
            for (a, b) in x.iter().zip(&y) {
                let want = match act {
                    Act::Relu => a.max(0.0),
                    Act::Tanh => tanh(*a),
                    Act::Sigmoid => sigmoid(*a),
                    Act::Elu => elu(*a),
                    Act::None => *a,
                };
                assert_eq!(*b, want);
            }
        }
        let d = dot(&x, &x);
        let want: f64 = x.iter().map(|v| (*v as f64) * (*v as f64)).sum();
        assert!((d as f64 - want).abs() / want < 1e-5);
    }
}

mod layer_norm;
pub use layer_norm::{
    layer_norm_row, layer_norm_row_backward, layer_norm_rows, layer_norm_rows_backward,
};
