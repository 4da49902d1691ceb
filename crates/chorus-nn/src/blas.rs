//! Row-major GEMM on slices, backed by `matrixmultiply` (benchmarked against the `gemm` crate
//! in `benches/gemm.rs`: matrixmultiply was faster on 7 of the 8 workload shapes here, e.g.
//! 69 vs 53 GFLOP/s on `[6464×64]·[64×192]`, and builds in seconds). Products above about a
//! million multiply-adds are split in two along the rows (or columns) of the output and run on
//! both cores through [`crate::pool`]; smaller ones stay on the calling thread, so threading
//! never slows small products.
//!
//! Products with very few rows against a transposed right operand (`x · Wᵀ` at acting time,
//! batch 1–16) skip GEMM packing and use dot products over contiguous weight rows.

use crate::pool::{self, SendPtr};

/// `C = alpha · op(A) · op(B) + beta · C` with `op(A)` of shape `[m, k]` and `op(B)` of shape
/// `[k, n]`, all row-major. `ta`/`tb` mean the slice stores the transpose (`A` as `[k, m]`,
/// `B` as `[n, k]`). With `beta == 0` the old contents of `c` are ignored (may be garbage).
///
/// Panics when a slice is shorter than its shape: shapes come from model code, and an
/// out-of-bounds GEMM would be memory-unsafe.
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    ta: bool,
    tb: bool,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    a: &[f32],
    b: &[f32],
    beta: f32,
    c: &mut [f32],
) {
    assert!(a.len() >= m * k, "sgemm: A has {} < {}x{}", a.len(), m, k);
    assert!(b.len() >= k * n, "sgemm: B has {} < {}x{}", b.len(), k, n);
    assert!(c.len() >= m * n, "sgemm: C has {} < {}x{}", c.len(), m, n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        scale_c(&mut c[..m * n], beta);
        return;
    }
    if !ta && tb && m <= 16 && alpha == 1.0 {
        #[cfg(target_arch = "x86_64")]
        if crate::math::has_avx2() {
            // SAFETY: AVX2 and FMA are available; the slice lengths were asserted above.
            unsafe { small_nt_avx2(m, n, k, a, b, beta, c) };
            return;
        }
        small_nt(m, n, k, a, b, beta, c);
        return;
    }
    let (rsa, csa) = if ta { (1, m as isize) } else { (k as isize, 1) };
    let (rsb, csb) = if tb { (1, k as isize) } else { (n as isize, 1) };
    let g = Gemm {
        m,
        n,
        k,
        alpha,
        a: SendPtr(a.as_ptr() as *mut f32),
        rsa,
        csa,
        b: SendPtr(b.as_ptr() as *mut f32),
        rsb,
        csb,
        beta,
        c: SendPtr(c.as_mut_ptr()),
        rsc: n as isize,
    };
    // SAFETY: the asserts above guarantee every index the strides reach is in bounds, and `c`
    // is a unique borrow with non-aliasing strides (n, 1).
    unsafe { g.run_par() }
}

thread_local! {
    /// The second half of a k-split product (grown once, then reused).
    static KSPLIT: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Work (multiply-adds) above which a product is split over both cores: about 20 µs on one
/// core, against a fork cost of a few microseconds.
const PAR_MIN_MACS: usize = 1 << 20;

/// One strided GEMM call, splittable into two along rows or columns of `C`.
#[derive(Clone, Copy)]
struct Gemm {
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    a: SendPtr,
    rsa: isize,
    csa: isize,
    b: SendPtr,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: SendPtr,
    rsc: isize,
}

impl Gemm {
    /// # Safety
    /// The pointers and strides must describe valid matrices of the stated sizes, `c` uniquely.
    unsafe fn run_par(self) {
        let macs = self.m * self.n * self.k;
        if macs >= PAR_MIN_MACS && pool::can_fork() {
            // Long reductions (weight gradients over a whole batch, k = rows): split k, so each
            // core packs half of both operands, and add the second half's product at the end.
            if self.k >= 256 && self.k >= 4 * self.m.max(self.n) {
                let k0 = (self.k / 2).div_ceil(8) * 8;
                let len = self.m * self.n;
                KSPLIT.with(|buf| {
                    let mut buf = buf.borrow_mut();
                    if buf.len() < len {
                        buf.resize(len, 0.0);
                    }
                    let mut first = self;
                    first.k = k0;
                    let mut second = self;
                    second.k = self.k - k0;
                    second.a = SendPtr(self.a.0.offset(k0 as isize * self.csa));
                    second.b = SendPtr(self.b.0.offset(k0 as isize * self.rsb));
                    second.beta = 0.0;
                    second.c = SendPtr(buf.as_mut_ptr());
                    second.rsc = self.n as isize;
                    // SAFETY: `first` writes C, `second` writes the private buffer.
                    pool::join(
                        move || unsafe { first.run() },
                        move || unsafe { second.run() },
                    );
                    for i in 0..self.m {
                        let crow = std::slice::from_raw_parts_mut(
                            self.c.0.offset(i as isize * self.rsc),
                            self.n,
                        );
                        axpy1(crow, &buf[i * self.n..(i + 1) * self.n]);
                    }
                });
                return;
            }
            if self.m >= 64 {
                let m0 = (self.m / 2).div_ceil(8) * 8;
                let mut top = self;
                top.m = m0;
                let mut bot = self;
                bot.m = self.m - m0;
                bot.a = SendPtr(self.a.0.offset(m0 as isize * self.rsa));
                bot.c = SendPtr(self.c.0.offset(m0 as isize * self.rsc));
                // SAFETY: the halves write disjoint rows of C.
                pool::join(move || unsafe { top.run() }, move || unsafe { bot.run() });
                return;
            }
            if self.n >= 64 {
                let n0 = (self.n / 2).div_ceil(8) * 8;
                let mut left = self;
                left.n = n0;
                let mut right = self;
                right.n = self.n - n0;
                right.b = SendPtr(self.b.0.offset(n0 as isize * self.csb));
                right.c = SendPtr(self.c.0.add(n0));
                // SAFETY: the halves write disjoint columns of C.
                pool::join(
                    move || unsafe { left.run() },
                    move || unsafe { right.run() },
                );
                return;
            }
        }
        self.run()
    }

    /// # Safety
    /// As [`Gemm::run_par`].
    unsafe fn run(self) {
        matrixmultiply::sgemm(
            self.m, self.k, self.n, self.alpha, self.a.0, self.rsa, self.csa, self.b.0, self.rsb,
            self.csb, self.beta, self.c.0, self.rsc, 1,
        );
    }
}

fn scale_c(c: &mut [f32], beta: f32) {
    if beta == 0.0 {
        c.fill(0.0);
    } else {
        c.iter_mut().for_each(|v| *v *= beta);
    }
}

crate::multiversion! {
    /// `C[m,n] = A[m,k] · B[n,k]ᵀ + beta C` by dot products (no packing: cheap for tiny `m`).
    /// Rows of `A` are taken four at a time so that each weight row is loaded once per block.
    fn small_nt(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) {
        let mut i = 0;
        while i < m {
            let rows = (m - i).min(4);
            for j in 0..n {
                let br = &b[j * k..(j + 1) * k];
                let mut acc = [[0f32; 8]; 4];
                let chunks = k / 8;
                for r in 0..rows {
                    let ar = &a[(i + r) * k..(i + r + 1) * k];
                    let acc_r = &mut acc[r];
                    for q in 0..chunks {
                        let (x, y) = (&ar[q * 8..q * 8 + 8], &br[q * 8..q * 8 + 8]);
                        for l in 0..8 {
                            acc_r[l] += x[l] * y[l];
                        }
                    }
                }
                for r in 0..rows {
                    let ar = &a[(i + r) * k..(i + r + 1) * k];
                    let v = &acc[r];
                    let mut s = (v[0] + v[4]) + (v[1] + v[5]) + (v[2] + v[6]) + (v[3] + v[7]);
                    for q in chunks * 8..k {
                        s += ar[q] * br[q];
                    }
                    let cv = &mut c[(i + r) * n + j];
                    *cv = if beta == 0.0 { s } else { beta * *cv + s };
                }
            }
            i += rows;
        }
    }
}

/// [`small_nt`] with AVX2/FMA intrinsics: blocks of 2 rows of `A` × 4 rows of `B` keep eight
/// accumulators in registers and share one horizontal reduction per four outputs.
///
/// # Safety
/// The CPU must support AVX2 and FMA; `a`, `b`, `c` must hold `m·k`, `n·k`, `m·n` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn small_nt_avx2(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    beta: f32,
    c: &mut [f32],
) {
    use std::arch::x86_64::*;
    let k8 = k / 8 * 8;
    let (ap, bp) = (a.as_ptr(), b.as_ptr());
    let mut i = 0;
    while i < m {
        let i1 = if i + 1 < m { i + 1 } else { i };
        let mut j = 0;
        while j < n {
            let js = [
                j,
                (j + 1).min(n - 1),
                (j + 2).min(n - 1),
                (j + 3).min(n - 1),
            ];
            let mut acc0 = [_mm256_setzero_ps(); 4];
            let mut acc1 = [_mm256_setzero_ps(); 4];
            let mut kk = 0;
            while kk < k8 {
                let x0 = _mm256_loadu_ps(ap.add(i * k + kk));
                let x1 = _mm256_loadu_ps(ap.add(i1 * k + kk));
                for q in 0..4 {
                    let w = _mm256_loadu_ps(bp.add(js[q] * k + kk));
                    acc0[q] = _mm256_fmadd_ps(x0, w, acc0[q]);
                    acc1[q] = _mm256_fmadd_ps(x1, w, acc1[q]);
                }
                kk += 8;
            }
            let mut sums = [[0f32; 4]; 2];
            for (r, acc) in [acc0, acc1].iter().enumerate() {
                let t0 = _mm256_hadd_ps(acc[0], acc[1]);
                let t1 = _mm256_hadd_ps(acc[2], acc[3]);
                let t2 = _mm256_hadd_ps(t0, t1);
                let s4 = _mm_add_ps(_mm256_castps256_ps128(t2), _mm256_extractf128_ps(t2, 1));
                _mm_storeu_ps(sums[r].as_mut_ptr(), s4);
            }
            for (r, &row) in [i, i1].iter().enumerate() {
                if r == 1 && i1 == i {
                    break;
                }
                for q in 0..4 {
                    if j + q >= n {
                        break;
                    }
                    let mut s = sums[r][q];
                    for p in k8..k {
                        s += a[row * k + p] * b[js[q] * k + p];
                    }
                    let cv = &mut c[row * n + j + q];
                    *cv = if beta == 0.0 { s } else { beta * *cv + s };
                }
            }
            j += 4;
        }
        i += 2;
    }
}

crate::multiversion! {
    /// `out[j] += Σ_i g[i, j]` over the `rows` rows of a row-major `[rows, out.len()]` matrix
    /// (bias gradients).
    pub fn add_colsum(g: &[f32], out: &mut [f32]) {
        let n = out.len();
        if n == 0 {
            return;
        }
        for row in g.chunks_exact(n) {
            out.iter_mut().zip(row).for_each(|(o, v)| *o += v);
        }
    }
}

crate::multiversion! {
    /// Adds `bias` to every row of the row-major matrix `y`.
    pub fn add_bias_rows(y: &mut [f32], bias: &[f32]) {
        let n = bias.len();
        if n == 0 {
            return;
        }
        for row in y.chunks_exact_mut(n) {
            row.iter_mut().zip(bias).for_each(|(o, b)| *o += b);
        }
    }
}

crate::multiversion! {
    /// `y[i] += x[i]`.
    pub fn axpy1(y: &mut [f32], x: &[f32]) {
        y.iter_mut().zip(x).for_each(|(y, x)| *y += x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(ta: bool, tb: bool, m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0;
                for p in 0..k {
                    let av = if ta { a[p * m + i] } else { a[i * k + p] };
                    let bv = if tb { b[j * k + p] } else { b[p * n + j] };
                    s += av * bv;
                }
                c[i * n + j] = s;
            }
        }
        c
    }

    #[test]
    fn all_transposes_match_naive() {
        // the last two shapes take the k-split and m-split parallel paths
        for &(m, n, k) in &[
            (3, 5, 7),
            (20, 9, 33),
            (1, 4, 17),
            (40, 40, 40),
            (48, 40, 3000),
            (512, 72, 40),
        ] {
            let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 - 3.0).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.5 - 1.0).collect();
            for ta in [false, true] {
                for tb in [false, true] {
                    let want = naive(ta, tb, m, n, k, &a, &b);
                    let mut c = vec![1.0f32; m * n];
                    sgemm(ta, tb, m, n, k, 1.0, &a, &b, 1.0, &mut c);
                    for (x, y) in c.iter().zip(&want) {
                        assert!(
                            (x - (y + 1.0)).abs() < 1e-3 * (1.0 + y.abs()),
                            "{ta} {tb} {m}x{n}x{k}"
                        );
                    }
                }
            }
        }
    }
}
