//! A step allocates nothing: a counting global allocator around many steps of every preset.

use chorus_env::Env;
use chorus_gridworld::{ClimbingGrid, PredatorPrey, CLIMBING_PRESETS, PREDATOR_PREY_PRESETS};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;
thread_local! {
    /// Allocations made by this thread only: the test harness' own threads may allocate at any
    /// time (it did once under heavy load), and the environment steps on the test's thread.
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn allocs() -> usize {
    ALLOCS.with(|c| c.get())
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Steps `env` with a fixed action pattern, resetting when done; returns allocations counted.
fn count_allocs(env: &mut dyn Env, scripted: Option<usize>) -> usize {
    let spec = env.spec().clone();
    let mut obs = vec![0.0; spec.obs_len()];
    let mut rew = vec![0.0; spec.n_agents];
    let mut actions = vec![0usize; spec.n_agents];
    let prey = vec![4usize; scripted.unwrap_or(0)];
    env.reset(3, &mut obs);
    let before = allocs();
    for t in 0..20_000usize {
        for (i, a) in actions.iter_mut().enumerate() {
            *a = (t * 7 + i * 3 + t / 5) % spec.n_actions[i];
        }
        let out = match scripted {
            Some(_) => env
                .step_scripted(&actions, &prey, &mut obs, &mut rew)
                .unwrap(),
            None => env.step(&actions, &mut obs, &mut rew),
        };
        if out.done() {
            env.reset(t as u64, &mut obs);
        }
    }
    allocs() - before
}

#[test]
fn steps_and_resets_allocate_nothing() {
    for name in PREDATOR_PREY_PRESETS {
        let mut env = PredatorPrey::from_preset(name).unwrap();
        assert_eq!(count_allocs(&mut env, None), 0, "{name}");
        let n_preys = env.config().n_preys;
        assert_eq!(count_allocs(&mut env, Some(n_preys)), 0, "{name} scripted");
    }
    for name in CLIMBING_PRESETS {
        let mut env = ClimbingGrid::from_preset(name).unwrap();
        assert_eq!(count_allocs(&mut env, None), 0, "{name}");
    }
}
