//! Row-major GEMM on slices, backed by `matrixmultiply` (benchmarked against the `gemm` crate
//! in `benches/gemm.rs`: matrixmultiply was faster on 7 of the 8 workload shapes here, e.g.
//! 69 vs 53 GFLOP/s on `[6464×64]·[64×192]`, and builds in seconds). Products above about
//! 33 million multiply-adds (2^25, a millisecond of one core) are split in two along the rows
//! (or columns) of the output and run on both cores through [`crate::pool`]; smaller ones stay
//! on the calling thread, so threading never slows small products (every product of a
//! thesis-sized QMIX or JIM update is below the threshold). The crate's AVX-512 kernels also
//! split memory-bound products that touch more than 2^20 floats (PPO minibatch output layers),
//! and split weight gradients over at least 8 192 rows along the reduction (see
//! `KSPLIT_MIN_K`); row and column splits never change the floats, and the reduction split is
//! made whatever the thread count.
//!
//! Products with very few rows against a transposed right operand (`x · Wᵀ` at acting time,
//! batch 1–16) skip GEMM packing and use dot products over contiguous weight rows.
//!
//! Larger acting batches use [`gemm_nt_packed`]: the weights are packed by [`pack_nt`] into a
//! caller-owned buffer and register-blocked AVX-512 / AVX2+FMA / portable microkernels run on
//! them, because `matrixmultiply` allocates its packing buffer on every call (and the `gemm`
//! crate allocates per call too). At the acting shapes it is also faster than matrixmultiply
//! (`benches/gemm.rs -- acting`). The GRU unroll packs `W_hh` once per sequence for its
//! per-step products.
//!
//! With AVX-512 or AVX2+FMA, training products go to the crate's kernels too: `A · op(B)`
//! packs `op(B)` into a reused thread-local buffer ([`pack_nt`] / [`pack_nn`]) for the packed
//! kernel, and the weight gradients `Aᵀ · B` run on a BLIS-style blocked kernel that packs both
//! operands into reused thread-local buffers, so a warm training iteration allocates nothing
//! ([`allocation_free`]). When the AVX-512 packed path landed, it took the QMIX update's
//! single-thread time from about 63 to 59 ms (interleaved rounds on a noisy 2-core VM whose CPU
//! reached 100–145 GFLOP/s on the skinny shapes; the 2.0 GHz Xeon of a later session peaks at
//! 48–72 GFLOP/s, so absolute numbers depend on the machine under you). The AVX2 kernels
//! (`6 × 16` tiles) came later, for the 2-core AMD EPYC (Zen 2, AVX2 peak 89 GFLOP/s on one
//! core by `examples/fma_peak.rs`), where `matrixmultiply` had served these products: the PPO
//! minibatch's forward products ran 1.3–2× faster there (`examples/gemm_shapes.rs -- ppo`, three
//! interleaved rounds). Every output of the packed and blocked SIMD kernels is one chain of
//! fused multiply-adds over `k` (over each 256-row block, for the blocked kernel), so the AVX2
//! and AVX-512 kernels give the same floats (tests compare both with a scalar `mul_add`
//! reference, bit for bit). Other CPUs (no AVX2, or not x86-64) keep `matrixmultiply` for these
//! products.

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
    assert_sizes(m, n, k, a, b, c);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        scale_c(&mut c[..m * n], beta);
        return;
    }
    // Few rows (acting batches) or few output columns (a Q head with 3 actions, the mixer's
    // `b2` with 1): dot products over contiguous weight rows, instead of 16-wide panels
    // that would be mostly padding.
    if !ta && tb && (m <= 16 || n <= SMALL_N) && alpha == 1.0 {
        // (rows split over both cores for long, memory-bound ones: a value head over a
        // PPO minibatch; rows are independent, so the floats are the same)
        if m >= 64 && worth_splitting(m, n, k) && pool::can_fork() {
            let m0 = m / 2;
            let (a0, a1) = a[..m * k].split_at(m0 * k);
            let (c0, c1) = c[..m * n].split_at_mut(m0 * n);
            pool::join(
                || sgemm(false, true, m0, n, k, 1.0, a0, b, beta, c0),
                || sgemm(false, true, m - m0, n, k, 1.0, a1, b, beta, c1),
            );
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if crate::math::has_avx2() {
            // SAFETY: AVX2 and FMA are available; the slice lengths were asserted above.
            unsafe { small_nt_avx2(m, n, k, a, b, beta, c) };
            return;
        }
        small_nt(m, n, k, a, b, beta, c);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if ta && alpha == 1.0 && (beta == 0.0 || beta == 1.0) && has_simd() {
        blocked_sgemm(tb, m, n, k, a, b, beta == 1.0, c);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if alpha == 1.0 && (beta == 0.0 || beta == 1.0) && takes_packed_path(ta, tb, m, n, k) {
        packed_sgemm(tb, m, n, k, a, b, beta == 1.0, c, None);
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

/// The operands hold at least `m × k`, `k × n` and `m × n` values (the kernels index them
/// unchecked, so a short slice must stop here).
fn assert_sizes(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &[f32]) {
    assert!(a.len() >= m * k, "sgemm: A has {} < {}x{}", a.len(), m, k);
    assert!(b.len() >= k * n, "sgemm: B has {} < {}x{}", b.len(), k, n);
    assert!(c.len() >= m * n, "sgemm: C has {} < {}x{}", c.len(), m, n);
}

/// A pass over whole rows of a product's output (see [`sgemm_then`]).
pub type RowPost<'a> = dyn Fn(&mut [f32]) + Sync + 'a;

/// `C = op(A) · op(B)`, then `post` on every row of `C`, handed to it in blocks of whole rows.
///
/// On the packed AVX-512 path each block is finished right after its rows are computed, while
/// they are still in L1/L2, so a fused bias + activation costs no extra pass over memory (the
/// linear layer's forward at PPO minibatch sizes read its 6 MB output back twice before). The
/// floats are the same as `sgemm` followed by `post` on the whole of `C`: each row's products
/// do not depend on how rows are grouped, and `post` must treat rows independently.
#[allow(clippy::too_many_arguments)]
pub fn sgemm_then(
    ta: bool,
    tb: bool,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    par_min: usize,
    post: &RowPost<'_>,
) {
    #[cfg(target_arch = "x86_64")]
    if k > 0 && takes_packed_path(ta, tb, m, n, k) {
        assert_sizes(m, n, k, a, b, c);
        if m == 0 || n == 0 {
            return;
        }
        packed_sgemm(tb, m, n, k, a, b, false, c, Some(post));
        return;
    }
    sgemm(ta, tb, m, n, k, 1.0, a, b, 0.0, c);
    crate::pool::par_halves(&mut c[..m * n], n.max(1), par_min, |part, _| post(part));
}

/// Whether [`sgemm`] sends `op(A) · op(B)` (with `alpha` 1, `beta` 0 or 1, `k` > 0) to the
/// packed AVX-512 kernel: not a transposed `A` (the blocked kernel), not the dot-product path
/// of few rows or few output columns, and a reduction short enough for packed panels.
#[cfg(target_arch = "x86_64")]
fn takes_packed_path(ta: bool, tb: bool, m: usize, n: usize, k: usize) -> bool {
    !ta && !(tb && (m <= 16 || n <= SMALL_N)) && k <= PACKED_MAX_K && has_simd()
}

/// Rows of `C` per block handed to [`sgemm_then`]'s `post`: a multiple of the 12-row
/// microkernel block holding about 32 KiB.
fn post_block_rows(n: usize) -> usize {
    ((8192 / n.max(1)) / 12).max(1) * 12
}

thread_local! {
    /// The second half of a k-split product (grown once, then reused).
    static KSPLIT: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The packed right operand of [`packed_sgemm`] (grown once, then reused).
    static PACKBUF: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The packed `KC × n` block of `op(B)` of [`blocked_sgemm`] (grown once, then reused).
    static BPACK: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Output widths up to this go to the dot-product kernel in [`sgemm`] whatever the rows.
const SMALL_N: usize = 4;

/// Longest reduction [`sgemm`] sends to the packed kernels: a panel of `k × 16` values then
/// stays in L1/L2; longer ones (weight gradients) keep matrixmultiply's k-split.
const PACKED_MAX_K: usize = 512;

/// `C = A · op(B) (+ C)` through [`pack_nn`]/[`pack_nt`] into a thread-local buffer and the
/// packed microkernels: no allocation once warm (matrixmultiply allocates per call), AVX-512
/// where available, and both cores by row halves for large products; with `post`, run on
/// blocks of finished rows (see [`sgemm_then`]).
#[allow(clippy::too_many_arguments)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn packed_sgemm(
    tb: bool,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    acc: bool,
    c: &mut [f32],
    post: Option<&RowPost<'_>>,
) {
    // Rows `0..m` of the product, then `post` on each block as soon as it is done.
    let run = |kern: Kern, m: usize, a: &[f32], pk: &[f32], c: &mut [f32]| match post {
        None => packed_run(kern, m, n, k, a, pk, acc, c),
        Some(post) => {
            let rb = post_block_rows(n);
            let mut r0 = 0;
            while r0 < m {
                let rows = rb.min(m - r0);
                let cb = &mut c[r0 * n..(r0 + rows) * n];
                packed_run(kern, rows, n, k, &a[r0 * k..], pk, acc, cb);
                post(cb);
                r0 += rows;
            }
        }
    };
    PACKBUF.with(|buf| {
        let mut buf = buf.borrow_mut();
        let len = packed_len(n, k);
        if buf.len() < len {
            buf.resize(len, 0.0);
        }
        let pk = &mut buf[..len];
        if tb {
            pack_nt(b, n, k, pk);
        } else {
            pack_nn(b, k, n, pk);
        }
        let pk = &*pk;
        let kern = best_kern();
        if m >= 64 && worth_splitting(m, n, k) && pool::can_fork() {
            let m0 = (m / 2).div_ceil(12) * 12;
            let (a0, a1) = a.split_at(m0 * k);
            let (c0, c1) = c[..m * n].split_at_mut(m0 * n);
            pool::join(
                || run(kern, m0, a0, pk, c0),
                || run(kern, m - m0, a1, pk, c1),
            );
        } else {
            run(kern, m, a, pk, c);
        }
    });
}

#[cfg(target_arch = "x86_64")]
fn has_avx512() -> bool {
    crate::math::v512::available()
}

/// Whether training products run on the crate's own kernels (AVX-512, or AVX2 with FMA)
/// rather than `matrixmultiply`.
#[cfg(target_arch = "x86_64")]
fn has_simd() -> bool {
    has_avx512() || crate::math::has_avx2()
}

/// Whether products on this CPU allocate nothing once warm: true with AVX-512 or AVX2+FMA,
/// where training products run on the crate's kernels and pack into reused thread-local
/// buffers; false elsewhere (e.g. aarch64), where `matrixmultiply` allocates its packing
/// buffers on every call. Allocation tests use it to know what to expect.
pub fn allocation_free() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        has_simd()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Reduction rows one pass of [`blocked_avx512`] covers: a `KC × 32` pair of `op(B)` panels
/// (32 KiB) streams from L2 while the packed `12 × KC` block of `op(A)` (12 KiB) stays in L1.
#[cfg(target_arch = "x86_64")]
const KC: usize = 256;

/// Reductions at least this long (weight gradients over a whole PPO minibatch of 25 000 steps)
/// are split into two halves of `k` on the two cores, the second half's product added to `C` at
/// the end: splitting `C` instead had both cores pack all of one operand. The split is made
/// whatever the thread count, so the floats never depend on it; shorter reductions (every
/// product of a QMIX update or of the 50-environment budgets) keep one pass over `k`.
#[cfg(target_arch = "x86_64")]
const KSPLIT_MIN_K: usize = 8192;

/// Largest `C` (values) split along `k`: the second half's buffer stays small.
#[cfg(target_arch = "x86_64")]
const KSPLIT_MAX_MN: usize = 1 << 16;

/// `C = Aᵀ · op(B) (+ C)` (`A: [k, m]`) on AVX-512, blocked as BLIS does: for each block of
/// `KC` reduction rows, `op(B)` is packed into contiguous 16-column panels and each 12-row
/// block of `Aᵀ` into a contiguous `KC × 12` strip, so the microkernel reads both operands
/// sequentially. [`sgemm`] sends it the weight gradients `Aᵀ · B` (`k` = batch rows), split
/// over both cores by rows (or columns) of `C` when large. Reading those operands in place
/// (the kernel before) walked `k` rows 2 KiB apart for a 512-wide layer, whose lines fell in
/// the same few L1 sets: on the 2.0 GHz Xeon here `[512×3232]·[3232×512]` went from 31–42
/// to 48–53 GFLOP/s on one thread (`examples/gemm_shapes.rs`, two interleaved rounds; the
/// machine's AVX-512 FMA peak measured 48–72 GFLOP/s, one 512-bit FMA port). For `A · op(B)`
/// the packed kernel, which reads `A` in place, stays faster (packing `A` costs as much as the
/// product when `op(B)` has only a few panels).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn blocked_sgemm(
    tb: bool,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    acc: bool,
    c: &mut [f32],
) {
    let lda = m;
    let ldb = if tb { k } else { n };
    let g = Blocked {
        tb,
        m,
        n,
        k,
        a: SendPtr(a.as_ptr() as *mut f32),
        lda,
        b: SendPtr(b.as_ptr() as *mut f32),
        ldb,
        acc,
        c: SendPtr(c.as_mut_ptr()),
        ldc: n,
    };
    // SAFETY: `sgemm` checked the slices against the shapes, AVX-512F is present, and the
    // halves of a split write disjoint blocks of C (or, split along k, C and a private buffer).
    unsafe {
        if k >= KSPLIT_MIN_K && m * n <= KSPLIT_MAX_MN {
            KSPLIT.with(|buf| {
                let mut buf = buf.borrow_mut();
                if buf.len() < m * n {
                    buf.resize(m * n, 0.0);
                }
                let k0 = (k / 2).div_ceil(KC) * KC;
                let (first, second) = g.split_k(k0, SendPtr(buf.as_mut_ptr()));
                // (sequential when no fork is possible: the same floats either way)
                pool::join(move || first.run(), move || second.run());
                for (crow, brow) in c[..m * n].chunks_exact_mut(n).zip(buf.chunks_exact(n)) {
                    axpy1(crow, brow);
                }
            });
            return;
        }
        if worth_splitting(m, n, k) && pool::can_fork() {
            if m >= 48 {
                let m0 = (m / 2).div_ceil(12) * 12;
                let (top, bot) = g.split_rows(m0);
                pool::join(move || top.run(), move || bot.run());
                return;
            }
            if n >= 64 {
                let n0 = (n / 2).div_ceil(32) * 32;
                let (left, right) = g.split_cols(n0);
                pool::join(move || left.run(), move || right.run());
                return;
            }
        }
        g.run();
    }
}

/// One product of [`blocked_sgemm`] on strided operands: `Aᵀ[i, p]` is `a[p·lda + i]`,
/// `op(B)[p, j]` is `b[p·ldb + j]` (or `b[j·ldb + p]` when `tb`), `C[i, j]` is `c[i·ldc + j]`.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Blocked {
    tb: bool,
    m: usize,
    n: usize,
    k: usize,
    a: SendPtr,
    lda: usize,
    b: SendPtr,
    ldb: usize,
    acc: bool,
    c: SendPtr,
    ldc: usize,
}

#[cfg(target_arch = "x86_64")]
impl Blocked {
    /// Rows `..m0` and `m0..` of `C`.
    fn split_rows(self, m0: usize) -> (Blocked, Blocked) {
        let mut top = self;
        top.m = m0;
        let mut bot = self;
        bot.m = self.m - m0;
        bot.a = SendPtr(self.a.0.wrapping_add(m0));
        bot.c = SendPtr(self.c.0.wrapping_add(m0 * self.ldc));
        (top, bot)
    }

    /// Columns `..n0` and `n0..` of `C`.
    /// Reduction rows `..k0` into `C` and `k0..` into the private `m × n` buffer `second_c`
    /// (overwritten).
    fn split_k(self, k0: usize, second_c: SendPtr) -> (Blocked, Blocked) {
        let mut first = self;
        first.k = k0;
        let mut second = self;
        second.k = self.k - k0;
        second.a = SendPtr(self.a.0.wrapping_add(k0 * self.lda));
        let off = if self.tb { k0 } else { k0 * self.ldb };
        second.b = SendPtr(self.b.0.wrapping_add(off));
        second.acc = false;
        second.c = second_c;
        second.ldc = self.n;
        (first, second)
    }

    fn split_cols(self, n0: usize) -> (Blocked, Blocked) {
        let mut left = self;
        left.n = n0;
        let mut right = self;
        right.n = self.n - n0;
        let off = if self.tb { n0 * self.ldb } else { n0 };
        right.b = SendPtr(self.b.0.wrapping_add(off));
        right.c = SendPtr(self.c.0.wrapping_add(n0));
        (left, right)
    }

    /// # Safety
    /// AVX-512F or AVX2+FMA must be available and the strides must describe valid matrices,
    /// `c` uniquely written by this call.
    unsafe fn run(self) {
        self.run_with(best_kern())
    }

    /// [`Blocked::run`] on a given kernel family (tests force each one).
    ///
    /// # Safety
    /// As [`Blocked::run`], the CPU having `kern`'s features.
    unsafe fn run_with(self, kern: Kern) {
        BPACK.with(|buf| {
            let mut buf = buf.borrow_mut();
            let len = self.n.div_ceil(PANEL) * PANEL * KC.min(self.k);
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
            match kern {
                Kern::Avx512 => blocked_avx512(self, &mut buf[..len]),
                Kern::Avx2 => blocked_avx2(self, &mut buf[..len]),
                Kern::Portable => unreachable!("the blocked product needs AVX-512 or AVX2"),
            }
        })
    }
}

/// The blocked product (see [`blocked_sgemm`]) with `bpack` holding `⌈n/16⌉·16·min(KC, k)`
/// values.
///
/// # Safety
/// As [`Blocked::run`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn blocked_avx512(g: Blocked, bpack: &mut [f32]) {
    let np = g.n.div_ceil(PANEL);
    let mut apack = [0f32; 12 * KC];
    let mut pc = 0;
    while pc < g.k {
        let kc = (g.k - pc).min(KC);
        pack_b_block(&g, pc, kc, bpack);
        let add = g.acc || pc > 0;
        let mut i = 0;
        while i < g.m {
            let left = g.m - i;
            let mr = if left > 8 {
                12
            } else if left > 4 {
                8
            } else {
                4
            };
            let rows = left.min(mr);
            pack_a_block(&g, i, rows, mr, pc, kc, &mut apack);
            let mut p = 0;
            while p < np {
                let two = p + 2 <= np;
                let bp = bpack.as_ptr().add(p * PANEL * kc);
                match (mr, two) {
                    (12, true) => btile::<12, 2>(&g, kc, &apack, bp, i, rows, p, add),
                    (12, false) => btile::<12, 1>(&g, kc, &apack, bp, i, rows, p, add),
                    (8, true) => btile::<8, 2>(&g, kc, &apack, bp, i, rows, p, add),
                    (8, false) => btile::<8, 1>(&g, kc, &apack, bp, i, rows, p, add),
                    (_, true) => btile::<4, 2>(&g, kc, &apack, bp, i, rows, p, add),
                    (_, false) => btile::<4, 1>(&g, kc, &apack, bp, i, rows, p, add),
                }
                p += if two { 2 } else { 1 };
            }
            i += mr;
        }
        pc += kc;
    }
}

/// One panel of [`pack_b_block`] (and its AVX2 twin) when `B` is stored transposed: columns
/// `j..j+cols` of `op(B)` are rows of `B`, scattered into the panel (zeros past `cols`).
///
/// # Safety
/// As [`Blocked::run`]; `panel` holds `16·kc` values.
#[cfg(target_arch = "x86_64")]
unsafe fn pack_b_panel_transposed(
    g: &Blocked,
    j: usize,
    cols: usize,
    pc: usize,
    kc: usize,
    panel: &mut [f32],
) {
    if cols < PANEL {
        panel.fill(0.0);
    }
    for cc in 0..cols {
        let src = std::slice::from_raw_parts(g.b.0.add((j + cc) * g.ldb + pc), kc);
        for (kk, &v) in src.iter().enumerate() {
            panel[kk * PANEL + cc] = v;
        }
    }
}

/// Packs `op(B)[pc..pc+kc, ..n]` into panels of 16 columns, `kc` rows each, zero-padded.
///
/// # Safety
/// As [`Blocked::run`]; `out` holds `⌈n/16⌉·16·kc` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pack_b_block(g: &Blocked, pc: usize, kc: usize, out: &mut [f32]) {
    for (p, panel) in out[..g.n.div_ceil(PANEL) * PANEL * kc]
        .chunks_exact_mut(PANEL * kc)
        .enumerate()
    {
        let j = p * PANEL;
        let cols = (g.n - j).min(PANEL);
        if g.tb {
            pack_b_panel_transposed(g, j, cols, pc, kc, panel);
        } else {
            // masked vector copies: `copy_from_slice` of 16 values is a libc call each
            use std::arch::x86_64::*;
            let mask = ((1u32 << cols) - 1) as __mmask16;
            for kk in 0..kc {
                let v = _mm512_maskz_loadu_ps(mask, g.b.0.add((pc + kk) * g.ldb + j));
                _mm512_storeu_ps(panel.as_mut_ptr().add(kk * PANEL), v);
            }
        }
    }
}

/// Packs `Aᵀ[i..i+rows, pc..pc+kc]` (contiguous `rows` values of each row of `A`) as `kc` groups
/// of `mr` values (rows past `rows` zero).
///
/// # Safety
/// As [`Blocked::run`]; `out` holds at least `mr·kc` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn pack_a_block(
    g: &Blocked,
    i: usize,
    rows: usize,
    mr: usize,
    pc: usize,
    kc: usize,
    out: &mut [f32],
) {
    let out = &mut out[..mr * kc];
    use std::arch::x86_64::*;
    let mask = ((1u32 << rows) - 1) as __mmask16;
    let store = ((1u32 << mr) - 1) as __mmask16;
    for kk in 0..kc {
        let v = _mm512_maskz_loadu_ps(mask, g.a.0.add((pc + kk) * g.lda + i));
        _mm512_mask_storeu_ps(out.as_mut_ptr().add(kk * mr), store, v);
    }
}

/// One `MR × NP·16` tile of [`blocked_avx512`] over `kc` reduction rows: rows `i..i+rows`,
/// panels `p..p+NP` of `C` (columns past `n` masked).
///
/// # Safety
/// As [`Blocked::run`]; `bp` points at panel `p` of the packed block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn btile<const MR: usize, const NP: usize>(
    g: &Blocked,
    kc: usize,
    apack: &[f32],
    bp: *const f32,
    i: usize,
    rows: usize,
    p: usize,
    add: bool,
) {
    use std::arch::x86_64::*;
    let ap = apack.as_ptr();
    let mut accs = [[_mm512_setzero_ps(); NP]; MR];
    for kk in 0..kc {
        let mut bv = [_mm512_setzero_ps(); NP];
        for (q, v) in bv.iter_mut().enumerate() {
            *v = _mm512_loadu_ps(bp.add(q * PANEL * kc + kk * PANEL));
        }
        let arow = ap.add(kk * MR);
        for r in 0..MR {
            let av = _mm512_set1_ps(*arow.add(r));
            for q in 0..NP {
                accs[r][q] = _mm512_fmadd_ps(av, bv[q], accs[r][q]);
            }
        }
    }
    for (r, acc_r) in accs.iter().enumerate().take(rows) {
        for (q, v) in acc_r.iter().enumerate() {
            let j = (p + q) * PANEL;
            if j >= g.n {
                break;
            }
            let cols = (g.n - j).min(PANEL);
            let mask = if cols == PANEL {
                0xffff
            } else {
                ((1u32 << cols) - 1) as __mmask16
            };
            let dst = g.c.0.add((i + r) * g.ldc + j);
            let v = if add {
                _mm512_add_ps(*v, _mm512_maskz_loadu_ps(mask, dst))
            } else {
                *v
            };
            _mm512_mask_storeu_ps(dst, mask, v);
        }
    }
}

/// Rows of `C` per tile of [`blocked_avx2`]: 6 × 16 outputs are 12 of the 16 AVX2 registers.
#[cfg(target_arch = "x86_64")]
const MR_AVX2: usize = 6;

/// [`blocked_avx512`] for CPUs with AVX2 and FMA but not AVX-512 (the AMD EPYCs seen here):
/// the same `KC`-row blocks and 16-column panels of `op(B)`, 6-row strips of `Aᵀ`, and
/// `6 × 16` tiles of two 8-wide registers per row. Each output is one chain of fused
/// multiply-adds over the `KC` rows of a block, added to `C` block after block, exactly as in
/// the AVX-512 kernel, so both give the same floats (tested against a scalar `mul_add`
/// reference, bit for bit).
///
/// # Safety
/// AVX2 and FMA must be available; otherwise as [`Blocked::run`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn blocked_avx2(g: Blocked, bpack: &mut [f32]) {
    use std::arch::x86_64::*;
    let np = g.n.div_ceil(PANEL);
    // (two spare values: each 6-value group is written by one 8-wide store)
    let mut apack = [0f32; MR_AVX2 * KC + 2];
    let mut pc = 0;
    while pc < g.k {
        let kc = (g.k - pc).min(KC);
        pack_b_block_avx2(&g, pc, kc, bpack);
        let add = g.acc || pc > 0;
        let mut i = 0;
        while i < g.m {
            let rows = (g.m - i).min(MR_AVX2);
            // `Aᵀ[i..i+rows, pc..pc+kc]`: `rows` contiguous values of each row of `A`, read
            // by a masked load (never past them) and stored 8 wide, zeros past `rows`; the
            // two values past the group are overwritten by the next one
            let lanes: [i32; 8] = std::array::from_fn(|r| if r < rows { -1 } else { 0 });
            let mask = _mm256_loadu_si256(lanes.as_ptr() as *const __m256i);
            for kk in 0..kc {
                let src = g.a.0.add((pc + kk) * g.lda + i);
                let v = _mm256_maskload_ps(src, mask);
                _mm256_storeu_ps(apack.as_mut_ptr().add(kk * MR_AVX2), v);
            }
            for p in 0..np {
                let bp = bpack.as_ptr().add(p * PANEL * kc);
                btile_avx2(&g, kc, &apack, bp, i, rows, p, add);
            }
            i += MR_AVX2;
        }
        pc += kc;
    }
}

/// [`pack_b_block`] with AVX2 copies (full panels) and scalar edges.
///
/// # Safety
/// As [`blocked_avx2`]; `out` holds `⌈n/16⌉·16·kc` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pack_b_block_avx2(g: &Blocked, pc: usize, kc: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    for (p, panel) in out[..g.n.div_ceil(PANEL) * PANEL * kc]
        .chunks_exact_mut(PANEL * kc)
        .enumerate()
    {
        let j = p * PANEL;
        let cols = (g.n - j).min(PANEL);
        if g.tb {
            pack_b_panel_transposed(g, j, cols, pc, kc, panel);
        } else if cols == PANEL {
            for kk in 0..kc {
                let src = g.b.0.add((pc + kk) * g.ldb + j);
                let dst = panel.as_mut_ptr().add(kk * PANEL);
                _mm256_storeu_ps(dst, _mm256_loadu_ps(src));
                _mm256_storeu_ps(dst.add(8), _mm256_loadu_ps(src.add(8)));
            }
        } else {
            for kk in 0..kc {
                let src = g.b.0.add((pc + kk) * g.ldb + j);
                let dst = &mut panel[kk * PANEL..(kk + 1) * PANEL];
                for (cc, d) in dst.iter_mut().enumerate() {
                    *d = if cc < cols { *src.add(cc) } else { 0.0 };
                }
            }
        }
    }
}

/// One `6 × 16` tile of [`blocked_avx2`] over `kc` reduction rows: rows `i..i+rows`, panel `p`
/// of `C` (columns past `n` dropped).
///
/// # Safety
/// As [`blocked_avx2`]; `bp` points at panel `p` of the packed block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn btile_avx2(
    g: &Blocked,
    kc: usize,
    apack: &[f32],
    bp: *const f32,
    i: usize,
    rows: usize,
    p: usize,
    add: bool,
) {
    use std::arch::x86_64::*;
    let ap = apack.as_ptr();
    let mut acc = [[_mm256_setzero_ps(); 2]; MR_AVX2];
    for kk in 0..kc {
        let b0 = _mm256_loadu_ps(bp.add(kk * PANEL));
        let b1 = _mm256_loadu_ps(bp.add(kk * PANEL + 8));
        let arow = ap.add(kk * MR_AVX2);
        for (r, acc_r) in acc.iter_mut().enumerate() {
            let av = _mm256_broadcast_ss(&*arow.add(r));
            acc_r[0] = _mm256_fmadd_ps(av, b0, acc_r[0]);
            acc_r[1] = _mm256_fmadd_ps(av, b1, acc_r[1]);
        }
    }
    let j = p * PANEL;
    let cols = (g.n - j).min(PANEL);
    for (r, acc_r) in acc.iter().enumerate().take(rows) {
        store_row_avx2(g.c.0.add((i + r) * g.ldc + j), acc_r, cols, add);
    }
}

/// Writes (or, with `add`, adds) the first `cols` of the 16 values of one tile row, held in
/// two AVX2 registers, to `dst`.
///
/// # Safety
/// AVX2 must be available and `dst` valid for `cols` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn store_row_avx2(
    dst: *mut f32,
    acc_r: &[std::arch::x86_64::__m256; 2],
    cols: usize,
    add: bool,
) {
    use std::arch::x86_64::*;
    if cols == PANEL {
        let (mut v0, mut v1) = (acc_r[0], acc_r[1]);
        if add {
            v0 = _mm256_add_ps(v0, _mm256_loadu_ps(dst));
            v1 = _mm256_add_ps(v1, _mm256_loadu_ps(dst.add(8)));
        }
        _mm256_storeu_ps(dst, v0);
        _mm256_storeu_ps(dst.add(8), v1);
    } else {
        let mut t = [0f32; PANEL];
        _mm256_storeu_ps(t.as_mut_ptr(), acc_r[0]);
        _mm256_storeu_ps(t.as_mut_ptr().add(8), acc_r[1]);
        for (q, &v) in t.iter().enumerate().take(cols) {
            let d = dst.add(q);
            *d = if add { *d + v } else { v };
        }
    }
}

/// Packs the row-major `b: [k, n]` (the `B` of `A · B`) into the layout [`pack_nt`] gives
/// `Bᵀ`, so that [`gemm_nt_packed`] computes `A · B`. Panics when a slice is too short.
pub fn pack_nn(b: &[f32], k: usize, n: usize, out: &mut [f32]) {
    assert!(b.len() >= k * n, "pack_nn: B has {} < {}x{}", b.len(), k, n);
    let len = packed_len(n, k);
    assert!(out.len() >= len, "pack_nn: buffer {} < {}", out.len(), len);
    for (p, panel) in out[..len].chunks_exact_mut(PANEL * k).enumerate() {
        let j = p * PANEL;
        let cols = (n - j).min(PANEL);
        for (kk, dst) in panel.chunks_exact_mut(PANEL).enumerate() {
            dst[..cols].copy_from_slice(&b[kk * n + j..kk * n + j + cols]);
            dst[cols..].fill(0.0);
        }
    }
}

/// [`gemm_nt_packed`] that adds to `C` instead of overwriting it (`C += A · Wᵀ`), for
/// accumulating gradients and recurrent products.
pub fn gemm_nt_packed_acc(m: usize, n: usize, k: usize, a: &[f32], packed: &[f32], c: &mut [f32]) {
    packed_run(best_kern(), m, n, k, a, packed, true, c);
}

/// Work (multiply-adds) above which a product is split over both cores: about a millisecond
/// on one core. Lower thresholds (2^20 before) forked every product of a thesis-sized QMIX
/// update; on a busy 2-core machine each fork then waited for the worker to be scheduled
/// (`sched_yield` in the profile) and two threads ran slower than one.
const PAR_MIN_MACS: usize = 1 << 25;

/// Floats a product reads and writes above which the AVX-512 kernels split it over both
/// cores even when its multiply-adds are few: a PPO minibatch's output layers (`n` = 5 or 1)
/// and their gradients (`k` = 5 or 1, or `m` = 5 or 1 against 25 000 rows) stream megabytes for
/// a few million multiply-adds, and ran on one core while the other waited.
const PAR_MIN_FLOATS: usize = 1 << 20;

/// Whether a product of the packed, blocked or dot-product kernels is large enough to fork
/// (the splits there are by rows or columns of `C`, so they never change the floats).
fn worth_splitting(m: usize, n: usize, k: usize) -> bool {
    m * n * k >= PAR_MIN_MACS || m * k + k * n + m * n >= PAR_MIN_FLOATS
}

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
        let fork = pool::can_fork();
        if macs >= PAR_MIN_MACS {
            // Long reductions (weight gradients over a whole batch, k = rows): split k, so each
            // core packs half of both operands, and add the second half's product at the end.
            // The split is made on one thread too (inside a fork, `CHORUS_NN_THREADS=1`), one
            // half after the other, so that the floats do not depend on the thread count.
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
                    if fork {
                        // SAFETY: `first` writes C, `second` writes the private buffer.
                        pool::join(
                            move || unsafe { first.run() },
                            move || unsafe { second.run() },
                        );
                    } else {
                        first.run();
                        second.run();
                    }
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
        }
        if macs >= PAR_MIN_MACS && fork {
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

/// Width of one packed weight panel (columns of `op(B)`): one AVX-512 register, two AVX2 ones.
pub const PANEL: usize = 16;

/// Length of the buffer [`pack_nt`] fills for weights `w: [n, k]`.
pub fn packed_len(n: usize, k: usize) -> usize {
    n.div_ceil(PANEL) * PANEL * k
}

/// Packs the row-major weights `w: [n, k]` (the `B` of `x · Wᵀ`) into panels of [`PANEL`]
/// columns of `Wᵀ`, `k` rows each, zero-padded: the layout [`gemm_nt_packed`] streams.
///
/// This exists because `matrixmultiply` packs into a buffer it allocates per call: the acting
/// path packs into a caller-owned buffer instead (once per call, weights may change between
/// calls), so a step allocates nothing. Panics when `w` or `out` is too short.
pub fn pack_nt(w: &[f32], n: usize, k: usize, out: &mut [f32]) {
    assert!(w.len() >= n * k, "pack_nt: W has {} < {}x{}", w.len(), n, k);
    let len = packed_len(n, k);
    assert!(out.len() >= len, "pack_nt: buffer {} < {}", out.len(), len);
    for (p, panel) in out[..len].chunks_exact_mut(PANEL * k).enumerate() {
        let cols = (n - p * PANEL).min(PANEL);
        if cols < PANEL {
            panel.fill(0.0);
        }
        for c in 0..cols {
            let wr = &w[(p * PANEL + c) * k..(p * PANEL + c + 1) * k];
            for (kk, &v) in wr.iter().enumerate() {
                panel[kk * PANEL + c] = v;
            }
        }
    }
}

/// Which microkernel [`gemm_nt_packed`] runs (chosen at run time; tests force each one).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kern {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    Portable,
}

fn best_kern() -> Kern {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            return Kern::Avx512;
        }
        if crate::math::has_avx2() {
            return Kern::Avx2;
        }
    }
    Kern::Portable
}

/// `C[m, n] = A[m, k] · Wᵀ` with `W: [n, k]` already packed by [`pack_nt`] into `packed`
/// (row-major `A` and `C`, old contents of `C` ignored). Runs on the calling thread and
/// allocates nothing; register-blocked microkernels (AVX-512, AVX2+FMA or portable, detected
/// at run time) read `A` in place and stream the packed panels, which stay in L2.
///
/// Panics when a slice is shorter than its shape.
pub fn gemm_nt_packed(m: usize, n: usize, k: usize, a: &[f32], packed: &[f32], c: &mut [f32]) {
    packed_run(best_kern(), m, n, k, a, packed, false, c);
}

#[cfg(test)]
fn gemm_nt_packed_with(
    kern: Kern,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    packed: &[f32],
    c: &mut [f32],
) {
    packed_run(kern, m, n, k, a, packed, false, c);
}

/// The packed product with an explicit kernel; `acc` adds to `C` instead of overwriting it.
#[allow(clippy::too_many_arguments)]
fn packed_run(
    kern: Kern,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    packed: &[f32],
    acc: bool,
    c: &mut [f32],
) {
    assert!(
        a.len() >= m * k,
        "gemm_nt_packed: A has {} < {}x{}",
        a.len(),
        m,
        k
    );
    assert!(
        packed.len() >= packed_len(n, k),
        "gemm_nt_packed: packed B has {} < {}",
        packed.len(),
        packed_len(n, k)
    );
    assert!(
        c.len() >= m * n,
        "gemm_nt_packed: C has {} < {}x{}",
        c.len(),
        m,
        n
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !acc {
            c[..m * n].fill(0.0);
        }
        return;
    }
    match kern {
        // SAFETY: the CPU has the features (checked by `best_kern` or the test that forces
        // the kernel), and the asserts above bound every index the drivers touch.
        #[cfg(target_arch = "x86_64")]
        Kern::Avx512 => unsafe { drive_avx512(m, n, k, a, packed, acc, c) },
        #[cfg(target_arch = "x86_64")]
        Kern::Avx2 => unsafe { drive_avx2(m, n, k, a, packed, acc, c) },
        Kern::Portable => drive_portable(m, n, k, a, packed, acc, c),
    }
}

/// Row pointers of one block of `MR` rows of `A` starting at `i`; rows past `m` repeat the
/// last row (their results are computed and dropped), so the kernels need no row edge case.
#[inline(always)]
fn row_ptrs<const MR: usize>(a: &[f32], m: usize, k: usize, i: usize) -> [*const f32; MR] {
    std::array::from_fn(|r| a[(i + r).min(m - 1) * k..].as_ptr())
}

/// # Safety
/// AVX-512F must be available; slices as asserted in [`gemm_nt_packed_with`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn drive_avx512(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    packed: &[f32],
    acc: bool,
    c: &mut [f32],
) {
    let mut i = 0;
    if n.div_ceil(PANEL) == 4 && m >= 6 {
        // exactly four panels (64 columns, the thesis' hidden size): 6 × 64 tiles load each
        // row of A once per block and 10 operands per 24 multiply-adds, where 12 × 32 tiles
        // read A twice and load 14
        while m - i >= 6 {
            let ap = row_ptrs::<6>(a, m, k, i);
            tile_avx512::<6, 4>(k, &ap, packed.as_ptr(), c, n, i, 6, 0, acc);
            i += 6;
        }
    }
    while i < m {
        // 12-row blocks, and a narrower last block when few rows remain (the 32-row halves
        // of a GRU step would otherwise compute 36)
        let left = m - i;
        if left > 8 {
            block_avx512::<12>(m, n, k, a, packed, acc, c, i);
            i += 12;
        } else if left > 4 {
            block_avx512::<8>(m, n, k, a, packed, acc, c, i);
            i += 8;
        } else {
            block_avx512::<4>(m, n, k, a, packed, acc, c, i);
            i += 4;
        }
    }
}

/// Rows `i..i+MR` (clipped to `m`) of [`drive_avx512`] across every panel.
///
/// # Safety
/// As [`drive_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn block_avx512<const MR: usize>(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    packed: &[f32],
    acc: bool,
    c: &mut [f32],
    i: usize,
) {
    let np = n.div_ceil(PANEL);
    let rows = (m - i).min(MR);
    let ap = row_ptrs::<MR>(a, m, k, i);
    let mut p = 0;
    while p + 2 <= np {
        let b = packed.as_ptr().add(p * PANEL * k);
        tile_avx512::<MR, 2>(k, &ap, b, c, n, i, rows, p, acc);
        p += 2;
    }
    if p < np {
        let b = packed.as_ptr().add(p * PANEL * k);
        tile_avx512::<MR, 1>(k, &ap, b, c, n, i, rows, p, acc);
    }
}

/// One `MR × (NP·16)` tile of `C` (rows `i..i+rows`, panels `p..p+NP`).
///
/// # Safety
/// As [`drive_avx512`]; `b` points at panel `p` of a buffer holding panels `p..p+NP`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_avx512<const MR: usize, const NP: usize>(
    k: usize,
    ap: &[*const f32; MR],
    b: *const f32,
    c: &mut [f32],
    n: usize,
    i: usize,
    rows: usize,
    p: usize,
    add: bool,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); NP]; MR];
    for kk in 0..k {
        let mut bv = [_mm512_setzero_ps(); NP];
        for (q, v) in bv.iter_mut().enumerate() {
            *v = _mm512_loadu_ps(b.add(q * PANEL * k + kk * PANEL));
        }
        for r in 0..MR {
            let av = _mm512_set1_ps(*ap[r].add(kk));
            for q in 0..NP {
                acc[r][q] = _mm512_fmadd_ps(av, bv[q], acc[r][q]);
            }
        }
    }
    let cp = c.as_mut_ptr();
    for (r, acc_r) in acc.iter().enumerate().take(rows) {
        for (q, v) in acc_r.iter().enumerate() {
            let j = (p + q) * PANEL;
            let dst = cp.add((i + r) * n + j);
            let cols = n - j;
            if cols >= PANEL {
                let v = if add {
                    _mm512_add_ps(*v, _mm512_loadu_ps(dst))
                } else {
                    *v
                };
                _mm512_storeu_ps(dst, v);
            } else {
                let mask = ((1u32 << cols) - 1) as __mmask16;
                let v = if add {
                    _mm512_add_ps(*v, _mm512_maskz_loadu_ps(mask, dst))
                } else {
                    *v
                };
                _mm512_mask_storeu_ps(dst, mask, v);
            }
        }
    }
}

/// # Safety
/// AVX2 and FMA must be available; slices as asserted in [`gemm_nt_packed_with`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn drive_avx2(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    packed: &[f32],
    add: bool,
    c: &mut [f32],
) {
    use std::arch::x86_64::*;
    const MR: usize = 6;
    let np = n.div_ceil(PANEL);
    let cp = c.as_mut_ptr();
    let mut i = 0;
    while i < m {
        let rows = (m - i).min(MR);
        let ap = row_ptrs::<MR>(a, m, k, i);
        for p in 0..np {
            let b = packed.as_ptr().add(p * PANEL * k);
            let mut acc = [[_mm256_setzero_ps(); 2]; MR];
            for kk in 0..k {
                let b0 = _mm256_loadu_ps(b.add(kk * PANEL));
                let b1 = _mm256_loadu_ps(b.add(kk * PANEL + 8));
                for r in 0..MR {
                    let av = _mm256_set1_ps(*ap[r].add(kk));
                    acc[r][0] = _mm256_fmadd_ps(av, b0, acc[r][0]);
                    acc[r][1] = _mm256_fmadd_ps(av, b1, acc[r][1]);
                }
            }
            let j = p * PANEL;
            let cols = (n - j).min(PANEL);
            for (r, acc_r) in acc.iter().enumerate().take(rows) {
                store_row_avx2(cp.add((i + r) * n + j), acc_r, cols, add);
            }
        }
        i += MR;
    }
}

/// The portable kernel (4 × 16 tiles in plain arrays, vectorised by the compiler).
fn drive_portable(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    packed: &[f32],
    add: bool,
    c: &mut [f32],
) {
    const MR: usize = 4;
    let np = n.div_ceil(PANEL);
    let mut i = 0;
    while i < m {
        let rows = (m - i).min(MR);
        let ar: [&[f32]; MR] = std::array::from_fn(|r| {
            let row = (i + r).min(m - 1);
            &a[row * k..(row + 1) * k]
        });
        for p in 0..np {
            let b = &packed[p * PANEL * k..(p + 1) * PANEL * k];
            let mut acc = [[0f32; PANEL]; MR];
            for (kk, bk) in b.chunks_exact(PANEL).enumerate() {
                for r in 0..MR {
                    let av = ar[r][kk];
                    for (x, &w) in acc[r].iter_mut().zip(bk) {
                        *x += av * w;
                    }
                }
            }
            let j = p * PANEL;
            let cols = (n - j).min(PANEL);
            for (r, acc_r) in acc.iter().enumerate().take(rows) {
                let dst = &mut c[(i + r) * n + j..(i + r) * n + j + cols];
                if add {
                    dst.iter_mut().zip(acc_r).for_each(|(d, v)| *d += v);
                } else {
                    dst.copy_from_slice(&acc_r[..cols]);
                }
            }
        }
        i += MR;
    }
}

/// `out[j] += Σ_i g[i, j]` over the `rows` rows of a row-major `[rows, out.len()]` matrix
/// (bias gradients), each column in row order.
pub fn add_colsum(g: &[f32], out: &mut [f32]) {
    add_colsum_cols(g, out.len(), 0, out)
}

crate::multiversion! {
    /// `out[j] += Σ_i g[i, c0 + j]` over the rows of a row-major `[rows, n]` matrix: the
    /// column sums of columns `c0..c0 + out.len()`, each added in row order (so any split of
    /// the columns gives the same floats as [`add_colsum`] on the whole matrix). One call
    /// covers every row, so the dispatch is paid once, not once per row.
    pub fn add_colsum_cols(g: &[f32], n: usize, c0: usize, out: &mut [f32]) {
        let w = out.len();
        if w == 0 || n == 0 {
            return;
        }
        for row in g.chunks_exact(n) {
            out.iter_mut().zip(&row[c0..c0 + w]).for_each(|(o, v)| *o += v);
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
    fn packed_nt_matches_naive_for_every_kernel_and_acting_shape() {
        let mut kerns = vec![Kern::Portable];
        #[cfg(target_arch = "x86_64")]
        kerns.extend(simd_kerns());
        // acting shapes (fc1 45→64, GRU 64→192, fc2 64→5, both halves of a 1000 batch) and
        // edges: rows not a multiple of any MR, columns not a multiple of 16, odd panel counts
        let ms = [1usize, 5, 6, 7, 12, 13, 17, 500, 1000];
        let nks = [
            (64usize, 45usize),
            (192, 64),
            (5, 64),
            (16, 1),
            (17, 3),
            (48, 9),
            (33, 64),
        ];
        for &kern in &kerns {
            for &m in &ms {
                for &(n, k) in &nks {
                    let a: Vec<f32> = (0..m * k)
                        .map(|i| ((i * 7) % 13) as f32 * 0.3 - 1.7)
                        .collect();
                    let w: Vec<f32> = (0..n * k)
                        .map(|i| ((i * 5) % 11) as f32 * 0.2 - 0.9)
                        .collect();
                    let mut packed = vec![f32::NAN; packed_len(n, k) + 3];
                    pack_nt(&w, n, k, &mut packed);
                    let mut c = vec![f32::NAN; m * n + 2];
                    gemm_nt_packed_with(kern, m, n, k, &a, &packed, &mut c);
                    for i in 0..m {
                        for j in 0..n {
                            let (mut s, mut mag) = (0f64, 0f64);
                            for p in 0..k {
                                let t = a[i * k + p] as f64 * w[j * k + p] as f64;
                                s += t;
                                mag += t.abs();
                            }
                            let got = c[i * n + j] as f64;
                            assert!(
                                (got - s).abs() <= 1e-5 * mag.max(1e-30),
                                "{kern:?} {m}x{n}x{k} [{i},{j}]: {got} vs {s}"
                            );
                        }
                    }
                    assert!(
                        c[m * n..].iter().all(|v| v.is_nan()),
                        "{kern:?} wrote past C"
                    );
                    // the accumulating form adds the same product to what C holds
                    let mut c3: Vec<f32> = (0..m * n).map(|i| (i % 3) as f32 - 1.0).collect();
                    packed_run(kern, m, n, k, &a, &packed, true, &mut c3);
                    for (i, (x, y)) in c3.iter().zip(&c[..m * n]).enumerate() {
                        let want = y + ((i % 3) as f32 - 1.0);
                        assert!(
                            (x - want).abs() <= 1e-5 * (1.0 + want.abs()),
                            "{kern:?} acc"
                        );
                    }
                    // the sgemm path the training code uses agrees too
                    let mut c2 = vec![0f32; m * n];
                    sgemm(false, true, m, n, k, 1.0, &a, &w, 0.0, &mut c2);
                    for (x, y) in c[..m * n].iter().zip(&c2) {
                        assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{kern:?} vs sgemm");
                    }
                }
            }
        }
    }

    /// Deterministic test values `((i·mul) mod modulus)·scale + offset`, exact in f32.
    #[cfg(target_arch = "x86_64")]
    fn pattern(len: usize, mul: usize, modulus: usize, scale: f32, offset: f32) -> Vec<f32> {
        (0..len)
            .map(|i| ((i * mul) % modulus) as f32 * scale + offset)
            .collect()
    }

    /// The SIMD kernels available on this CPU (training products need one of them).
    #[cfg(target_arch = "x86_64")]
    fn simd_kerns() -> Vec<Kern> {
        // what the CPU has, whatever `CHORUS_NN_SIMD` caps: these tests call the kernels directly
        let mut kerns = Vec::new();
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            kerns.push(Kern::Avx2);
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            kerns.push(Kern::Avx512);
        }
        kerns
    }

    /// `C (+)= Aᵀ · op(B)` as the blocked kernels define it, in scalar code: per output, one
    /// `mul_add` chain over each block of `KC` reduction rows, added to `C` block by block.
    #[cfg(target_arch = "x86_64")]
    #[allow(clippy::too_many_arguments)]
    fn blocked_reference(
        tb: bool,
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        b: &[f32],
        acc: bool,
        c: &mut [f32],
    ) {
        for i in 0..m {
            for j in 0..n {
                let mut out = c[i * n + j];
                let mut pc = 0;
                while pc < k {
                    let mut s = 0f32;
                    for p in pc..(pc + KC).min(k) {
                        let bv = if tb { b[j * k + p] } else { b[p * n + j] };
                        s = a[p * m + i].mul_add(bv, s);
                    }
                    out = if acc || pc > 0 { out + s } else { s };
                    pc += KC;
                }
                c[i * n + j] = out;
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn blocked_kernels_equal_a_scalar_fma_reference_bit_for_bit() {
        // ragged rows (not multiples of 4, 6, 8 or 12), ragged panels, reductions across the
        // 256-row blocks, both layouts of B, overwrite and accumulate
        for &(m, n, k) in &[
            (1usize, 1usize, 1usize),
            (5, 16, 7),
            (6, 17, 256),
            (13, 35, 257),
            (27, 64, 600),
            (64, 192, 300),
            (31, 5, 513),
        ] {
            let a = pattern(m * k, 7, 13, 0.31, -1.7);
            let b = pattern(k * n, 5, 11, 0.23, -0.9);
            for tb in [false, true] {
                for acc in [false, true] {
                    let c0 = pattern(m * n, 1, 3, 0.7, -0.5);
                    let mut want = c0.clone();
                    blocked_reference(tb, m, n, k, &a, &b, acc, &mut want);
                    for kern in simd_kerns() {
                        let mut c = c0.clone();
                        c.push(f32::NAN);
                        let g = Blocked {
                            tb,
                            m,
                            n,
                            k,
                            a: SendPtr(a.as_ptr() as *mut f32),
                            lda: m,
                            b: SendPtr(b.as_ptr() as *mut f32),
                            ldb: if tb { k } else { n },
                            acc,
                            c: SendPtr(c.as_mut_ptr()),
                            ldc: n,
                        };
                        // SAFETY: the CPU has `kern`'s features; the buffers match the shapes.
                        unsafe { g.run_with(kern) };
                        assert!(c[m * n].is_nan(), "{kern:?} wrote past C");
                        for (idx, (x, y)) in c.iter().zip(&want).enumerate() {
                            assert_eq!(
                                x.to_bits(),
                                y.to_bits(),
                                "{kern:?} tb={tb} acc={acc} {m}x{n}x{k} [{idx}]: {x} vs {y}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn blocked_reference_check_fails_on_another_summation_order() {
        // the bit-for-bit check above can fail: one chain over all of k (no 256-row blocks)
        // rounds differently from the blocked kernels
        let (m, n, k) = (6usize, 16usize, 700usize);
        let a = pattern(m * k, 7, 13, 0.31, -1.7);
        let b = pattern(k * n, 5, 11, 0.23, -0.9);
        let mut want = vec![0f32; m * n];
        blocked_reference(false, m, n, k, &a, &b, false, &mut want);
        let one_chain: Vec<f32> = (0..m * n)
            .map(|o| {
                let (i, j) = (o / n, o % n);
                (0..k).fold(0f32, |s, p| a[p * m + i].mul_add(b[p * n + j], s))
            })
            .collect();
        assert!(want
            .iter()
            .zip(&one_chain)
            .any(|(x, y)| x.to_bits() != y.to_bits()));
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn packed_simd_kernels_equal_a_scalar_fma_reference_bit_for_bit() {
        // every output of the packed kernels is one `mul_add` chain over k, so the AVX2 and
        // AVX-512 drivers give the same floats; 64 columns take the AVX-512 6 × 64 tiles
        for &(m, n, k) in &[
            (1usize, 5usize, 3usize),
            (7, 64, 45),
            (13, 192, 64),
            (50, 33, 130),
        ] {
            let a = pattern(m * k, 7, 13, 0.31, -1.7);
            let w = pattern(n * k, 5, 11, 0.23, -0.9);
            let mut packed = vec![0f32; packed_len(n, k)];
            pack_nt(&w, n, k, &mut packed);
            for acc in [false, true] {
                let c0 = pattern(m * n, 1, 3, 0.7, -0.5);
                let want: Vec<f32> = (0..m * n)
                    .map(|o| {
                        let (i, j) = (o / n, o % n);
                        let s = (0..k).fold(0f32, |s, p| a[i * k + p].mul_add(w[j * k + p], s));
                        if acc {
                            c0[o] + s
                        } else {
                            s
                        }
                    })
                    .collect();
                for kern in simd_kerns() {
                    let mut c = c0.clone();
                    packed_run(kern, m, n, k, &a, &packed, acc, &mut c);
                    for (idx, (x, y)) in c.iter().zip(&want).enumerate() {
                        assert_eq!(
                            x.to_bits(),
                            y.to_bits(),
                            "{kern:?} acc={acc} {m}x{n}x{k} [{idx}]"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn all_transposes_match_naive() {
        // narrow outputs (n ≤ 4) take the dot-product kernel, short reductions the packed one;
        // (48, 40, 20 000) and (1100, 72, 440) take the parallel paths
        for &(m, n, k) in &[
            (3, 5, 7),
            (20, 9, 33),
            (1, 4, 17),
            (40, 40, 40),
            (37, 3, 64),
            (50, 1, 9),
            (40, 33, 3),
            (9, 20, 1),
            (48, 40, 20_000),
            (1100, 72, 440),
            // reductions across the blocked kernel's 256-row blocks, ragged rows and panels
            (13, 35, 257),
            (30, 40, 600),
            (605, 17, 300),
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

    /// The bias gradients of a layer split over two cores (`tape/linalg.rs`) add each half's
    /// columns with [`add_colsum_cols`]: every split must give the whole matrix's floats, bit
    /// for bit, each column summed in row order; a pairwise sum (another order) must not.
    #[test]
    fn column_sums_do_not_depend_on_the_column_split() {
        let (rows, n) = (37, 23);
        let mut s = 0x9e37_79b9_u32;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s as f32 / u32::MAX as f32) * 2.0 - 1.0
        };
        let g: Vec<f32> = (0..rows * n).map(|_| next() * 1e3).collect();
        let init: Vec<f32> = (0..n).map(|_| next()).collect();
        let mut whole = init.clone();
        add_colsum(&g, &mut whole);
        let in_order: Vec<f32> = (0..n)
            .map(|j| (0..rows).fold(init[j], |acc, i| acc + g[i * n + j]))
            .collect();
        assert_eq!(
            whole.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            in_order.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        for mid in 0..=n {
            let mut split = init.clone();
            let (a, b) = split.split_at_mut(mid);
            add_colsum_cols(&g, n, 0, a);
            add_colsum_cols(&g, n, mid, b);
            for (j, (x, y)) in split.iter().zip(&whole).enumerate() {
                assert_eq!(x.to_bits(), y.to_bits(), "split at {mid}, column {j}");
            }
        }
        // the comparison sees another summation order
        let pairwise: Vec<f32> = (0..n)
            .map(|j| {
                let col: Vec<f32> = (0..rows).map(|i| g[i * n + j]).collect();
                let half = rows / 2;
                let lo: f32 = col[..half].iter().sum();
                let hi: f32 = col[half..].iter().sum();
                init[j] + (lo + hi)
            })
            .collect();
        assert!(pairwise
            .iter()
            .zip(&whole)
            .any(|(x, y)| x.to_bits() != y.to_bits()));
    }
}
