//! "No allocation after warm-up", measured with a counting global allocator.
//!
//! Acting allocates nothing at all, at batch 4 (the dot-product GEMM path) and at batch 1000
//! (weights packed into the caller's `ActBuffers`, `blas::gemm_nt_packed`), on one thread and
//! split over both; that count is process-wide, so the pool's worker thread is included.
//! Training products run on the crate's packed kernels (`blas::sgemm` packs into a reused
//! thread-local buffer; `Aᵀ·B` weight gradients need no packing), so with AVX-512 a warm
//! training iteration allocates nothing on the calling thread. Without AVX-512 the weight
//! gradients still go through `matrixmultiply`, which allocates (and frees) one packing buffer
//! per call and offers no way to pass one in: there a warm iteration allocates a constant
//! number of them (no arena growth), which is checked too.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use chorus_nn::infer::{ActBuffers, GruAgent};
use chorus_nn::optim::{Adam, AdamConfig, Optimizer};
use chorus_nn::{Act, Params, Tape};
use chorus_rng::Rng;

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}
/// Allocations on every thread (this file holds a single test, so nothing else runs).
static ALL_ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        ALL_ALLOCS.fetch_add(1, Ordering::Relaxed);
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        ALL_ALLOCS.fetch_add(1, Ordering::Relaxed);
        System.realloc(p, l, n)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocs() -> usize {
    ALLOCS.with(|c| c.get())
}

fn all_allocs() -> usize {
    ALL_ALLOCS.load(Ordering::Relaxed)
}

#[test]
fn acting_and_warm_training_iterations_allocate_nothing() {
    let mut rng = Rng::new(1);
    let mut p = Params::new();
    let agent = GruAgent::new(&mut p, "agent", 45, 64, 5, Act::Relu, &mut rng);
    for batch in [4usize, 1000] {
        let obs: Vec<f32> = (0..batch * 45).map(|_| rng.normal_f32(0.0, 1.0)).collect();
        let mut buf = ActBuffers::new(&agent, batch);
        let mut h = vec![0.0; batch * 64];
        let mut q = vec![0.0; batch * 5];
        agent.step(&p, &obs, &mut h, &mut q, &mut buf); // warm-up
                                                        // thread pool start-up: the worker allocates once while it starts and first blocks
                                                        // waiting for work (asynchronously, so give it time to get there)
        for _ in 0..3 {
            chorus_nn::pool::join(|| (), || ());
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        // two threads where the pool allows (batch 1000 is split in halves)
        let before = all_allocs();
        for _ in 0..20 {
            agent.step(&p, &obs, &mut h, &mut q, &mut buf);
        }
        assert_eq!(all_allocs() - before, 0, "acting batch {batch} allocated");
        // one thread: inside a fork, nested work runs sequentially on the calling thread, so
        // this thread's count is the whole step's (the idle worker's pool bookkeeping is not)
        let single = chorus_nn::pool::join(
            || {
                let before = allocs();
                for _ in 0..20 {
                    assert!(!chorus_nn::pool::can_fork());
                    agent.step(&p, &obs, &mut h, &mut q, &mut buf);
                }
                allocs() - before
            },
            || (),
        )
        .0;
        assert_eq!(single, 0, "single-thread acting batch {batch} allocated");
    }
    let (tt, bb) = (20, 32);
    let obs: Vec<f32> = (0..tt * bb * 45)
        .map(|_| rng.normal_f32(0.0, 1.0))
        .collect();
    let acts: Vec<u32> = (0..tt * bb).map(|_| rng.index(5) as u32).collect();
    let mut adam = Adam::new(p.len(), AdamConfig::default()).unwrap();
    let mut t = Tape::new();
    let mut counts = Vec::new();
    for _ in 0..3 {
        let before = allocs();
        t.reset();
        let o = t.input(&obs, &[tt, bb, 45]);
        let h0 = t.full(&[bb, 64], 0.0);
        let q = agent.forward_seq(&mut t, &p, o, h0);
        let q = t.reshape(q, &[tt * bb, 5]);
        let ids = t.ids(&acts);
        let loss = t.cross_entropy(q, ids, None);
        p.zero_grad();
        t.backward(loss, &mut p);
        adam.step(&mut p.data, &p.grad);
        counts.push(allocs() - before);
    }
    assert!(
        counts[0] > counts[1],
        "the first iteration sizes the arenas: {counts:?}"
    );
    assert_eq!(
        counts[1], counts[2],
        "warm iterations must not grow anything: {counts:?}"
    );
    // With AVX-512 or AVX2+FMA every training product runs on the crate's own kernels
    // (packing into reused buffers), so a warm iteration allocates nothing at all.
    if chorus_nn::blas::allocation_free() {
        assert_eq!(
            counts[1], 0,
            "warm training iteration allocated: {counts:?}"
        );
    }
    // elsewhere what remains is matrixmultiply's per-call packing buffers for the weight
    // gradients (< 2 per GEMM call here)
    assert!(
        counts[1] <= 2 * (2 + tt + 2 + tt + 4),
        "warm iteration allocated {counts:?}"
    );
}
