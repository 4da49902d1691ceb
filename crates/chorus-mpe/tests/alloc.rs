//! A step allocates nothing: a counting global allocator watches 2,000 steps of every scenario
//! (allocations of the stepping thread; the harness' threads are not counted).

use chorus_env::Env;
use chorus_mpe::*;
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

#[test]
fn steps_and_resets_do_not_allocate() {
    let mut envs: Vec<Box<dyn Env>> = vec![
        Box::new(SimpleSpread::new(Default::default()).unwrap()),
        Box::new(SimpleReference::new(Default::default()).unwrap()),
        Box::new(SpeakerListener::new(Default::default()).unwrap()),
        Box::new(Placement::new(Default::default()).unwrap()),
        Box::new(BoxPushing::new(Default::default()).unwrap()),
    ];
    for env in envs.iter_mut() {
        let spec = env.spec().clone();
        let mut obs = vec![0.0f32; spec.obs_len()];
        let mut rew = vec![0.0f32; spec.n_agents];
        let mut acts = vec![0usize; spec.n_agents];
        let before = allocs();
        env.reset(5, &mut obs);
        for t in 0..2000usize {
            for (i, a) in acts.iter_mut().enumerate() {
                *a = (t * 31 + i * 17) % spec.n_actions[i];
            }
            if env.step(&acts, &mut obs, &mut rew).done() {
                env.reset(t as u64, &mut obs);
            }
        }
        let after = allocs();
        assert_eq!(after - before, 0, "{} allocated", spec.name);
    }
}
