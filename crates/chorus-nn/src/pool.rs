//! Two-way fork/join on a persistent worker thread (the `thread-tree` pool matrixmultiply
//! uses), for the few places where splitting work over both cores pays: large GEMMs (split
//! by rows or columns of the output), GRU unrolls and acting steps (split by batch), and large
//! elementwise passes.
//!
//! Every call site only forks above a size threshold (around a millisecond of work: on a busy
//! machine a fork can wait a scheduler slice for the worker, far more than its nominal few
//! microseconds), and nested forks run sequentially, so threading never
//! makes small work slower. `CHORUS_NN_THREADS=1` disables it (read once).

use std::cell::Cell;
use std::sync::OnceLock;

use thread_tree::ThreadTree;

struct Pool(Option<Box<ThreadTree>>);

fn pool() -> &'static Pool {
    static POOL: OnceLock<Pool> = OnceLock::new();
    POOL.get_or_init(|| {
        let env_off = std::env::var("CHORUS_NN_THREADS")
            .map(|v| v.trim() == "1")
            .unwrap_or(false);
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        if env_off || cores < 2 {
            Pool(None)
        } else {
            Pool(Some(ThreadTree::new_with_level(1)))
        }
    })
}

thread_local! {
    static INSIDE: Cell<bool> = const { Cell::new(false) };
}

/// Whether a fork would run in parallel here (a pool exists and we are not inside a fork).
pub fn can_fork() -> bool {
    pool().0.is_some() && !INSIDE.with(|c| c.get())
}

/// Runs `a` and `b`, on two threads when possible (see the module docs), and returns both
/// results.
pub fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    match &pool().0 {
        Some(tp) if can_fork() => tp.top().join(
            |_| {
                INSIDE.with(|c| c.set(true));
                let r = a();
                INSIDE.with(|c| c.set(false));
                r
            },
            |_| {
                INSIDE.with(|c| c.set(true));
                let r = b();
                INSIDE.with(|c| c.set(false));
                r
            },
        ),
        _ => (a(), b()),
    }
}

/// A raw pointer that may cross into a forked job. Users guarantee that the two jobs touch
/// disjoint elements.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub *mut f32);
// SAFETY: only used to hand disjoint sub-ranges of one buffer to the two sides of `join`.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// Applies `f` to two halves of `x` (split at a multiple of `align`) in parallel when
/// `x.len() >= min_len`, else to all of `x`.
pub fn par_halves<F>(x: &mut [f32], align: usize, min_len: usize, f: F)
where
    F: Fn(&mut [f32], usize) + Sync,
{
    if x.len() < min_len || !can_fork() {
        f(x, 0);
        return;
    }
    let align = align.max(1);
    let mid = (x.len() / align / 2) * align;
    let (a, b) = x.split_at_mut(mid);
    join(|| f(a, 0), || f(b, mid));
}
