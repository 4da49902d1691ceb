//! A step allocates nothing: a counting global allocator around N steps of every registered
//! environment and preset, single (`Env::step`, resets outside the counted window) and batched
//! (`VecEnv::step` with automatic resets inside it, on 1 and 2 threads, with and without the
//! adaptive serial fallback), after a warm-up.
//!
//! Runs without the libtest harness (`harness = false`) so that no other thread allocates
//! while the counter is armed.

use chorus_env::{Env, Rng};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

struct Counting;

static ARMED: AtomicBool = AtomicBool::new(false);
static COUNT: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.load(Ordering::Relaxed) {
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if ARMED.load(Ordering::Relaxed) {
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
        System.alloc_zeroed(layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ARMED.load(Ordering::Relaxed) {
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
        System.realloc(ptr, layout, new_size)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Counts the allocations of `f`.
fn count(f: impl FnOnce()) -> usize {
    COUNT.store(0, Ordering::SeqCst);
    ARMED.store(true, Ordering::SeqCst);
    f();
    ARMED.store(false, Ordering::SeqCst);
    COUNT.load(Ordering::SeqCst)
}

const STEPS: usize = 2_000;

fn main() {
    let mut failures = Vec::new();
    // The counter itself must see allocations, or the test proves nothing.
    let probe = count(|| {
        std::hint::black_box(vec![1u8; 16]);
    });
    assert_eq!(probe, 1, "the counting allocator does not count");
    for info in chorus_zoo::list() {
        let label = format!("{}/{}", info.name, info.preset);
        // Single environment: count steps only.
        let mut env = chorus_zoo::make(info.name, Some(info.preset)).unwrap();
        let spec = env.spec().clone();
        let mut rng = Rng::new(5);
        let acts: Vec<Vec<usize>> = (0..STEPS)
            .map(|_| spec.n_actions.iter().map(|&n| rng.index(n)).collect())
            .collect();
        let mut obs = vec![0.0f32; spec.obs_len()];
        let mut rew = vec![0.0f32; spec.n_agents];
        let mut seed = 0;
        env.reset(seed, &mut obs);
        let mut total = 0;
        for round in 0..2 {
            for a in &acts {
                let mut done = false;
                let n = count(|| done = env.step(a, &mut obs, &mut rew).done());
                if round == 1 {
                    total += n;
                }
                if done {
                    seed += 1;
                    env.reset(seed, &mut obs);
                }
            }
        }
        if total != 0 {
            failures.push(format!(
                "{label}: {total} allocations in {STEPS} single steps"
            ));
        }
        // Resets too, counted separately (a batch resets inside its step).
        let n = count(|| {
            for s in 0..100 {
                env.reset(s, &mut obs);
            }
        });
        if n != 0 {
            failures.push(format!("{label}: {n} allocations in 100 resets"));
        }
        // Batches on one and two threads, automatic resets included.
        for (threads, adaptive) in [(1, true), (2, true), (2, false)] {
            let b = 16;
            let mut v =
                chorus_zoo::make_batch(info.name, Some(info.preset), None, b, threads).unwrap();
            v.set_adaptive(adaptive);
            v.reset(1);
            let n_ag = spec.n_agents;
            let bacts: Vec<Vec<usize>> = (0..64)
                .map(|_| {
                    (0..b * n_ag)
                        .map(|k| rng.index(spec.n_actions[k % n_ag]))
                        .collect()
                })
                .collect();
            for a in bacts.iter().cycle().take(STEPS / 4) {
                v.step(a);
            }
            let n = count(|| {
                for a in bacts.iter().cycle().take(STEPS / 4) {
                    v.step(a);
                }
            });
            if n != 0 {
                failures.push(format!(
                    "{label}: {n} allocations in {} batch steps (B = {b}, {threads} threads, adaptive {adaptive})",
                    STEPS / 4
                ));
            }
        }
        println!("{label}: ok");
    }
    if !failures.is_empty() {
        eprintln!("allocation failures:\n  {}", failures.join("\n  "));
        std::process::exit(1);
    }
    println!("no_alloc: every registered environment steps without allocating");
}
