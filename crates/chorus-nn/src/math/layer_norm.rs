//! Layer norm over the last dim (PyTorch's: biased variance, affine `w`, `b`), forward and
//! backward row kernels. The portable kernels define the floats (eight partial sums per row,
//! combined in a fixed order); the AVX2 forms in `x86` perform the very same operations in
//! the same order, several rows at a time, and are tested equal to them bit for bit.

/// Sum with eight independent partial sums, so the loop vectorises (a plain `iter().sum()`
/// is one serial dependency chain).
#[inline(always)]
fn sum_lanes(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let ch = x.chunks_exact(8);
    let rem = ch.remainder();
    for c in ch {
        for k in 0..8 {
            acc[k] += f(c[k]);
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for &v in rem {
        s += f(v);
    }
    s
}

/// The row kernel of [`layer_norm_row`] and of the portable row loop (inlined into each).
#[inline(always)]
fn ln_row(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) -> (f32, f32) {
    let c = x.len() as f32;
    let mean = sum_lanes(x, |v| v) / c;
    let var = sum_lanes(x, |v| (v - mean) * (v - mean)) / c;
    let rstd = 1.0 / (var + eps).sqrt();
    for (((o, &xv), &wv), &bv) in out.iter_mut().zip(x).zip(w).zip(b) {
        *o = (xv - mean) * rstd * wv + bv;
    }
    (mean, rstd)
}

multiversion! {
    /// One layer-norm row: `out = (x − mean)·rstd·w + b` (biased variance, PyTorch's);
    /// returns `(mean, rstd)` for the backward pass.
    pub fn layer_norm_row(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) -> (f32, f32) {
        ln_row(x, w, b, eps, out)
    }
}

/// [`layer_norm_rows`] one row at a time with the portable kernel: the reference the AVX2
/// form is tested against.
pub(crate) fn layer_norm_rows_portable(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    eps: f32,
    out: &mut [f32],
    stats: &mut [f32],
) {
    let c = w.len();
    for ((xr, o), st) in x
        .chunks_exact(c)
        .zip(out.chunks_exact_mut(c))
        .zip(stats.chunks_exact_mut(2))
    {
        let (mean, rstd) = ln_row(xr, w, b, eps, o);
        st[0] = mean;
        st[1] = rstd;
    }
}

/// [`layer_norm_row`] on every row of the row-major `x` (rows of `w.len()`), writing each
/// row's `(mean, rstd)` into `stats[2r..2r + 2]`: the same floats as the row kernel, which
/// `layer_norm_rows_portable` runs row by row. On AVX2 CPUs four rows go through the same
/// operations side by side (their dependency chains interleaved; a row alone waits on its
/// serial sums), which is what makes it faster, not a different summation order.
pub fn layer_norm_rows(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    eps: f32,
    out: &mut [f32],
    stats: &mut [f32],
) {
    let c = w.len();
    let rows = x.len() / c.max(1);
    assert!(
        b.len() == c && out.len() >= rows * c && stats.len() >= 2 * rows,
        "layer_norm_rows: sizes"
    );
    #[cfg(target_arch = "x86_64")]
    if c > 0 && super::has_avx2() {
        // SAFETY: the CPU has AVX2 (checked just above); the sizes were checked above.
        unsafe { x86::rows_forward(&x[..rows * c], w, b, eps, out, stats) };
        return;
    }
    layer_norm_rows_portable(x, w, b, eps, out, stats)
}

/// The row kernel of [`layer_norm_row_backward`] (see [`ln_row`]); `write` stores `∂L/∂x`
/// into `gx` instead of adding it.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn ln_row_backward(
    x: &[f32],
    gy: &[f32],
    w: &[f32],
    stats: (f32, f32),
    gx: Option<&mut [f32]>,
    write: bool,
    gw: &mut [f32],
    gb: &mut [f32],
) {
    let c = x.len();
    let (mean, rstd) = stats;
    let (gy, w, gw, gb) = (&gy[..c], &w[..c], &mut gw[..c], &mut gb[..c]);
    let mut a1 = [0.0f32; 8];
    let mut a2 = [0.0f32; 8];
    let n8 = c / 8 * 8;
    for ((((xc, gyc), wc), gwc), gbc) in x[..n8]
        .chunks_exact(8)
        .zip(gy[..n8].chunks_exact(8))
        .zip(w[..n8].chunks_exact(8))
        .zip(gw[..n8].chunks_exact_mut(8))
        .zip(gb[..n8].chunks_exact_mut(8))
    {
        for k in 0..8 {
            let xh = (xc[k] - mean) * rstd;
            let d = gyc[k] * wc[k];
            a1[k] += d;
            a2[k] += d * xh;
            gwc[k] += gyc[k] * xh;
            gbc[k] += gyc[k];
        }
    }
    let mut s1: f32 = a1.iter().sum();
    let mut s2: f32 = a2.iter().sum();
    for j in n8..c {
        let xh = (x[j] - mean) * rstd;
        let d = gy[j] * w[j];
        s1 += d;
        s2 += d * xh;
        gw[j] += gy[j] * xh;
        gb[j] += gy[j];
    }
    if let Some(gx) = gx {
        let (m1, m2) = (s1 / c as f32, s2 / c as f32);
        for (((g, &xv), &gyv), &wv) in gx[..c].iter_mut().zip(x).zip(gy).zip(w) {
            let xh = (xv - mean) * rstd;
            let v = rstd * (gyv * wv - m1 - xh * m2);
            *g = if write { v } else { *g + v };
        }
    }
}

multiversion! {
    /// Backward of one layer-norm row: accumulates `∂L/∂w` and `∂L/∂b` into `gw`, `gb` and,
    /// when `gx` is given, adds `∂L/∂x = rstd·(gy·w − mean(gy·w) − x̂·mean(gy·w·x̂))`.
    pub fn layer_norm_row_backward(
        x: &[f32],
        gy: &[f32],
        w: &[f32],
        stats: (f32, f32),
        gx: Option<&mut [f32]>,
        gw: &mut [f32],
        gb: &mut [f32],
    ) {
        ln_row_backward(x, gy, w, stats, gx, false, gw, gb)
    }
}

/// [`layer_norm_rows_backward`] one row at a time with the portable kernel (the reference
/// of the AVX2 form).
#[allow(clippy::too_many_arguments)]
pub(crate) fn layer_norm_rows_backward_portable(
    x: &[f32],
    gy: &[f32],
    w: &[f32],
    stats: &[f32],
    gx: Option<&mut [f32]>,
    write: bool,
    gw: &mut [f32],
    gb: &mut [f32],
) {
    let c = w.len();
    let mut gx = gx;
    for r in 0..x.len() / c {
        let (xr, gyr) = (&x[r * c..(r + 1) * c], &gy[r * c..(r + 1) * c]);
        let st = (stats[2 * r], stats[2 * r + 1]);
        let gxr = gx.as_deref_mut().map(|g| &mut g[r * c..(r + 1) * c]);
        ln_row_backward(xr, gyr, w, st, gxr, write, gw, gb);
    }
}

/// [`layer_norm_row_backward`] on every row, in row order (`stats` as [`layer_norm_rows`]
/// writes them): the same floats as the row kernel, `w`/`b` gradients summed in row order.
/// With `write`, `∂L/∂x` is stored into `gx` instead of added to it (the caller's buffer
/// then needs no zero fill; the values are those of adding to zeros but for the sign of
/// zero). On AVX2 CPUs four rows are processed per pass over the columns, with the `w`/`b`
/// sums kept in registers across the four (still added row after row).
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_rows_backward(
    x: &[f32],
    gy: &[f32],
    w: &[f32],
    stats: &[f32],
    gx: Option<&mut [f32]>,
    write: bool,
    gw: &mut [f32],
    gb: &mut [f32],
) {
    let c = w.len();
    let rows = x.len() / c.max(1);
    assert!(
        gy.len() >= rows * c
            && stats.len() >= 2 * rows
            && gw.len() >= c
            && gb.len() >= c
            && gx.as_ref().is_none_or(|g| g.len() >= rows * c),
        "layer_norm_rows_backward: sizes"
    );
    #[cfg(target_arch = "x86_64")]
    if c > 0 && super::has_avx2() {
        // SAFETY: the CPU has AVX2 (checked just above); the sizes were checked above.
        unsafe { x86::rows_backward(&x[..rows * c], gy, w, stats, gx, write, gw, gb) };
        return;
    }
    layer_norm_rows_backward_portable(x, gy, w, stats, gx, write, gw, gb)
}

/// The AVX2 forms of the row kernels: each 8-column chunk is one 256-bit vector holding the
/// portable kernels' eight lane accumulators, every operation the same IEEE one in the same
/// order (no fused multiply-adds), so the results are the portable ones bit for bit. What
/// differs is the schedule: `R` rows at a time, so their serial sums overlap and the `w`/`b`
/// gradient sums stay in registers for `R` rows.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// Rows per block.
    const R: usize = 4;

    /// `((a0 + a4) + (a1 + a5)) + ((a2 + a6) + (a3 + a7))`: `sum_lanes`' order.
    #[inline(always)]
    unsafe fn pair_sum(a: __m256) -> f32 {
        let t = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
        let h = _mm_hadd_ps(t, t);
        _mm_cvtss_f32(h) + _mm_cvtss_f32(_mm_movehdup_ps(h))
    }

    /// The lanes summed as `[f32; 8]::iter().sum()` sums them (the backward row kernel's order).
    #[inline(always)]
    unsafe fn seq_sum(a: __m256) -> f32 {
        let mut l = [0.0f32; 8];
        _mm256_storeu_ps(l.as_mut_ptr(), a);
        l.iter().sum()
    }

    /// `N` consecutive rows of `ln_row` from `x`, into `out` and `stats`.
    #[inline(always)]
    unsafe fn forward_block<const N: usize>(
        x: *const f32,
        w: &[f32],
        b: &[f32],
        eps: f32,
        out: *mut f32,
        stats: *mut f32,
    ) {
        let c = w.len();
        let n8 = c / 8 * 8;
        let cf = c as f32;
        let mut acc = [_mm256_setzero_ps(); N];
        let mut j = 0;
        while j < n8 {
            for (r, a) in acc.iter_mut().enumerate() {
                *a = _mm256_add_ps(*a, _mm256_loadu_ps(x.add(r * c + j)));
            }
            j += 8;
        }
        let mut mean = [0.0f32; N];
        for (r, m) in mean.iter_mut().enumerate() {
            let mut s = pair_sum(acc[r]);
            for k in n8..c {
                s += *x.add(r * c + k);
            }
            *m = s / cf;
        }
        let mv: [__m256; N] = std::array::from_fn(|r| _mm256_set1_ps(mean[r]));
        let mut acc = [_mm256_setzero_ps(); N];
        let mut j = 0;
        while j < n8 {
            for (r, a) in acc.iter_mut().enumerate() {
                let d = _mm256_sub_ps(_mm256_loadu_ps(x.add(r * c + j)), mv[r]);
                *a = _mm256_add_ps(*a, _mm256_mul_ps(d, d));
            }
            j += 8;
        }
        for r in 0..N {
            let mut s = pair_sum(acc[r]);
            for k in n8..c {
                let d = *x.add(r * c + k) - mean[r];
                s += d * d;
            }
            let var = s / cf;
            let rstd = 1.0 / (var + eps).sqrt();
            let rs = _mm256_set1_ps(rstd);
            let (xr, or) = (x.add(r * c), out.add(r * c));
            let mut j = 0;
            while j < n8 {
                let xh = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(xr.add(j)), mv[r]), rs);
                let y = _mm256_add_ps(
                    _mm256_mul_ps(xh, _mm256_loadu_ps(w.as_ptr().add(j))),
                    _mm256_loadu_ps(b.as_ptr().add(j)),
                );
                _mm256_storeu_ps(or.add(j), y);
                j += 8;
            }
            for k in n8..c {
                *or.add(k) = (*xr.add(k) - mean[r]) * rstd * w[k] + b[k];
            }
            *stats.add(2 * r) = mean[r];
            *stats.add(2 * r + 1) = rstd;
        }
    }

    /// [`super::layer_norm_rows`] on AVX2.
    ///
    /// # Safety
    /// AVX2 must be available; `w.len() > 0`, `b`, `out` and `stats` sized for
    /// `x.len() / w.len()` rows.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn rows_forward(
        x: &[f32],
        w: &[f32],
        b: &[f32],
        eps: f32,
        out: &mut [f32],
        stats: &mut [f32],
    ) {
        let c = w.len();
        let rows = x.len() / c;
        let (xp, op, sp) = (x.as_ptr(), out.as_mut_ptr(), stats.as_mut_ptr());
        let mut r = 0;
        while r + R <= rows {
            forward_block::<R>(xp.add(r * c), w, b, eps, op.add(r * c), sp.add(2 * r));
            r += R;
        }
        while r < rows {
            forward_block::<1>(xp.add(r * c), w, b, eps, op.add(r * c), sp.add(2 * r));
            r += 1;
        }
    }

    /// `N` consecutive rows of `ln_row_backward`: `gw`/`b` sums added row after row.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn backward_block<const N: usize>(
        x: *const f32,
        gy: *const f32,
        w: &[f32],
        stats: *const f32,
        gx: Option<*mut f32>,
        write: bool,
        gw: &mut [f32],
        gb: &mut [f32],
    ) {
        let c = w.len();
        let n8 = c / 8 * 8;
        let mean: [f32; N] = std::array::from_fn(|r| *stats.add(2 * r));
        let rstd: [f32; N] = std::array::from_fn(|r| *stats.add(2 * r + 1));
        let mv: [__m256; N] = std::array::from_fn(|r| _mm256_set1_ps(mean[r]));
        let rv: [__m256; N] = std::array::from_fn(|r| _mm256_set1_ps(rstd[r]));
        let mut a1 = [_mm256_setzero_ps(); N];
        let mut a2 = [_mm256_setzero_ps(); N];
        let (wp, gwp, gbp) = (w.as_ptr(), gw.as_mut_ptr(), gb.as_mut_ptr());
        let mut j = 0;
        while j < n8 {
            let wv = _mm256_loadu_ps(wp.add(j));
            let mut gwv = _mm256_loadu_ps(gwp.add(j));
            let mut gbv = _mm256_loadu_ps(gbp.add(j));
            for r in 0..N {
                let xv = _mm256_loadu_ps(x.add(r * c + j));
                let g = _mm256_loadu_ps(gy.add(r * c + j));
                let xh = _mm256_mul_ps(_mm256_sub_ps(xv, mv[r]), rv[r]);
                let d = _mm256_mul_ps(g, wv);
                a1[r] = _mm256_add_ps(a1[r], d);
                a2[r] = _mm256_add_ps(a2[r], _mm256_mul_ps(d, xh));
                gwv = _mm256_add_ps(gwv, _mm256_mul_ps(g, xh));
                gbv = _mm256_add_ps(gbv, g);
            }
            _mm256_storeu_ps(gwp.add(j), gwv);
            _mm256_storeu_ps(gbp.add(j), gbv);
            j += 8;
        }
        for r in 0..N {
            let (xr, gr) = (x.add(r * c), gy.add(r * c));
            let mut s1 = seq_sum(a1[r]);
            let mut s2 = seq_sum(a2[r]);
            for k in n8..c {
                let xh = (*xr.add(k) - mean[r]) * rstd[r];
                let d = *gr.add(k) * w[k];
                s1 += d;
                s2 += d * xh;
                gw[k] += *gr.add(k) * xh;
                gb[k] += *gr.add(k);
            }
            let Some(gx) = gx else { continue };
            let gxr = gx.add(r * c);
            let (m1, m2) = (s1 / c as f32, s2 / c as f32);
            let (m1v, m2v) = (_mm256_set1_ps(m1), _mm256_set1_ps(m2));
            let mut j = 0;
            while j < n8 {
                let xh = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(xr.add(j)), mv[r]), rv[r]);
                let gw_ = _mm256_mul_ps(_mm256_loadu_ps(gr.add(j)), _mm256_loadu_ps(wp.add(j)));
                let t = _mm256_sub_ps(_mm256_sub_ps(gw_, m1v), _mm256_mul_ps(xh, m2v));
                let v = _mm256_mul_ps(rv[r], t);
                let g = if write {
                    v
                } else {
                    _mm256_add_ps(_mm256_loadu_ps(gxr.add(j)), v)
                };
                _mm256_storeu_ps(gxr.add(j), g);
                j += 8;
            }
            for k in n8..c {
                let xh = (*xr.add(k) - mean[r]) * rstd[r];
                let v = rstd[r] * (*gr.add(k) * w[k] - m1 - xh * m2);
                *gxr.add(k) = if write { v } else { *gxr.add(k) + v };
            }
        }
    }

    /// [`super::layer_norm_rows_backward`] on AVX2.
    ///
    /// # Safety
    /// AVX2 must be available; `w.len() > 0`; `gy`, `stats`, `gw`, `gb` and `gx` sized for
    /// `x.len() / w.len()` rows.
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn rows_backward(
        x: &[f32],
        gy: &[f32],
        w: &[f32],
        stats: &[f32],
        gx: Option<&mut [f32]>,
        write: bool,
        gw: &mut [f32],
        gb: &mut [f32],
    ) {
        let c = w.len();
        let rows = x.len() / c;
        let (xp, gp, sp) = (x.as_ptr(), gy.as_ptr(), stats.as_ptr());
        let gxp = gx.map(|g| g.as_mut_ptr());
        let at = |r: usize| gxp.map(|p| p.add(r * c));
        let mut r = 0;
        while r + R <= rows {
            backward_block::<R>(
                xp.add(r * c),
                gp.add(r * c),
                w,
                sp.add(2 * r),
                at(r),
                write,
                gw,
                gb,
            );
            r += R;
        }
        while r < rows {
            backward_block::<1>(
                xp.add(r * c),
                gp.add(r * c),
                w,
                sp.add(2 * r),
                at(r),
                write,
                gw,
                gb,
            );
            r += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in [-1, 1) with a few exact zeros and repeats.
    fn vals(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|i| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                if i % 29 == 0 {
                    0.0
                } else {
                    ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
                }
            })
            .collect()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The dispatched kernels (AVX2 where the CPU has it) give the portable kernels' floats
    /// bit for bit, forward and backward (with and without an input gradient, accumulating
    /// into non-zero gradients or writing the input gradient), at widths with and without a
    /// remainder past the last 8-column chunk and row counts with and without a remainder past
    /// the last 4-row block.
    #[test]
    fn row_kernels_match_the_portable_ones_bit_for_bit() {
        for c in [1usize, 3, 8, 13, 27, 64, 67, 108] {
            for rows in [1usize, 3, 4, 9, 50] {
                let n = rows * c;
                let x: Vec<f32> = vals(n, (c * 100 + rows) as u64)
                    .iter()
                    .enumerate()
                    .map(|(i, v)| v * 3.0 + (i % c) as f32 * 0.1)
                    .collect();
                let w = vals(c, 7);
                let b = vals(c, 8);
                let (mut y0, mut y1) = (vec![0.0f32; n], vec![0.0f32; n]);
                let (mut s0, mut s1) = (vec![0.0f32; 2 * rows], vec![0.0f32; 2 * rows]);
                layer_norm_rows_portable(&x, &w, &b, 1e-5, &mut y0, &mut s0);
                layer_norm_rows(&x, &w, &b, 1e-5, &mut y1, &mut s1);
                assert_eq!(bits(&y0), bits(&y1), "forward c {c} rows {rows}");
                assert_eq!(bits(&s0), bits(&s1), "stats c {c} rows {rows}");
                let gy = vals(n, 99 + c as u64);
                for (with_gx, write) in [(false, false), (true, false), (true, true)] {
                    let (mut gx0, mut gx1) = (vals(n, 5), vals(n, 5));
                    let (mut gw0, mut gw1) = (vals(c, 6), vals(c, 6));
                    let (mut gb0, mut gb1) = (vals(c, 9), vals(c, 9));
                    let g0 = with_gx.then_some(&mut gx0[..]);
                    let g1 = with_gx.then_some(&mut gx1[..]);
                    let (gw, gb) = (&mut gw0, &mut gb0);
                    layer_norm_rows_backward_portable(&x, &gy, &w, &s0, g0, write, gw, gb);
                    let (gw, gb) = (&mut gw1, &mut gb1);
                    layer_norm_rows_backward(&x, &gy, &w, &s0, g1, write, gw, gb);
                    let at = format!("backward c {c} rows {rows} gx {with_gx} write {write}");
                    assert_eq!(bits(&gx0), bits(&gx1), "gx {at}");
                    assert_eq!(bits(&gw0), bits(&gw1), "gw {at}");
                    assert_eq!(bits(&gb0), bits(&gb1), "gb {at}");
                    if write {
                        // the values of adding into zeros
                        let mut gz = vec![0.0f32; n];
                        let (mut gw, mut gb) = (vals(c, 6), vals(c, 9));
                        let g = Some(&mut gz[..]);
                        layer_norm_rows_backward(&x, &gy, &w, &s0, g, false, &mut gw, &mut gb);
                        assert_eq!(gz, gx1, "write vs add into zeros, {at}");
                    }
                }
            }
        }
    }

    /// The bit comparison above can fail: a forward that sums each row in plain sequence
    /// (one legitimate order among many) differs from the portable kernel in some output.
    #[test]
    fn the_bit_comparison_sees_another_summation_order() {
        let (c, rows) = (64, 9);
        let x: Vec<f32> = vals(rows * c, 1).iter().map(|v| v * 3.0 + 0.7).collect();
        let (w, b) = (vals(c, 2), vals(c, 3));
        let (mut y0, mut s0) = (vec![0.0; rows * c], vec![0.0; 2 * rows]);
        layer_norm_rows(&x, &w, &b, 1e-5, &mut y0, &mut s0);
        let mut y1 = vec![0.0f32; rows * c];
        for (xr, yr) in x.chunks_exact(c).zip(y1.chunks_exact_mut(c)) {
            let mean = xr.iter().fold(0.0f32, |a, &v| a + v) / c as f32;
            let var = xr.iter().fold(0.0f32, |a, &v| a + (v - mean) * (v - mean)) / c as f32;
            let rstd = 1.0 / (var + 1e-5f32).sqrt();
            for ((o, &v), (&wv, &bv)) in yr.iter_mut().zip(xr).zip(w.iter().zip(&b)) {
                *o = (v - mean) * rstd * wv + bv;
            }
        }
        assert_ne!(bits(&y0), bits(&y1));
    }
}
