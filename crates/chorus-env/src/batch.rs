//! Batched environments: B copies of one environment stepped together into preallocated
//! structure-of-arrays buffers, as every learner consumes batches.
//!
//! ## Layout
//! After [`VecEnv::reset`] or [`VecEnv::step`] the buffers hold, for copy `b`:
//! - [`VecEnv::obs`] `[B, n, stride]`: the observation to act on next (for a copy whose episode
//!   just ended, the first observation of its *new* episode);
//! - [`VecEnv::final_obs`] `[B, n, stride]`: for a copy with `terminated[b] || truncated[b]`,
//!   the last observation of the episode that just ended (what gymnasium's vector envs and
//!   PettingZoo's wrappers report as `final_observation`, needed to bootstrap truncated
//!   episodes). Rows of copies that did not finish keep stale values;
//! - [`VecEnv::rewards`] `[B, n]`, [`VecEnv::team_reward`] `[B]`, [`VecEnv::terminated`] `[B]`,
//!   [`VecEnv::truncated`] `[B]`: what the step produced;
//! - [`VecEnv::episode_return`] / [`VecEnv::episode_len`] `[B]`: for a copy that finished, the
//!   undiscounted team return and length of the episode that just ended.
//!
//! ## Seeds and determinism
//! [`VecEnv::reset`]`(seed)` builds a master [`Rng`]`::new(seed)` and gives copy `b` the stream
//! obtained by the `b`-th call of [`Rng::split`] on it. Every episode of copy `b` (the first one
//! and every automatic reset) starts from `reset(stream_b.next_u64())`. Seeds therefore depend
//! only on the copy index and the number of episodes it finished, never on threads or timing:
//! the same seed and actions give bit-identical buffers for any thread count.
//!
//! ## Threads
//! With `threads = T > 1`, `T - 1` persistent worker threads (started once; between steps
//! they watch for the next one for 200 µs, then park on a condition variable) and the calling
//! thread each own a contiguous segment of
//! the batch, split into chunks of about `B / 16T` copies claimed from an atomic counter; a
//! thread that finishes its segment claims the remaining chunks of the others. A worker the OS
//! schedules late finds the work done instead of stalling the step. On a machine busy with other work a worker
//! can still be descheduled in the middle of its chunk and stall every step; so by default the
//! batch times 8 steps on the pool and 8 on the caller alone every 512 steps and uses the
//! faster (serial only when it is more than 12.5% faster; see [`VecEnv::set_adaptive`]), which
//! keeps several threads from being slower than one. Which thread steps a copy never changes
//! its result. A step allocates nothing, with or without threads.

use crate::{Env, EnvError, Rng};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

/// Units of work per thread and step: small enough that a thread the OS runs late leaves its
/// share to the others, large enough that claiming a chunk (one atomic add) stays negligible.
const CHUNKS_PER_THREAD: usize = 16;

/// B copies of an environment with structure-of-arrays buffers and automatic resets.
pub struct VecEnv<E: Env> {
    envs: Vec<E>,
    n_agents: usize,
    stride: usize,
    obs: Vec<f32>,
    final_obs: Vec<f32>,
    rewards: Vec<f32>,
    team_reward: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    running_return: Vec<f32>,
    running_len: Vec<u32>,
    episode_return: Vec<f32>,
    episode_len: Vec<u32>,
    streams: Vec<Rng>,
    threads: usize,
    /// Copies per unit of work claimed by a thread.
    chunk: usize,
    /// Per-thread claim counters of the chunk segments (see `step_parallel`).
    claims: Vec<Padded>,
    pool: Option<Pool>,
    adapt: Adapt,
}

/// A counter on its own cache line, so threads claiming work do not slow each other down.
#[repr(align(64))]
struct Padded(AtomicUsize);

/// Steps between two comparisons of serial and parallel stepping.
const ADAPT_PERIOD: u32 = 512;
/// Steps timed in each mode per comparison.
const ADAPT_PROBE: u32 = 8;

/// Chooses, per period, between stepping on the pool and on the caller alone by timing a few
/// steps of each: on a machine busy with other work, a worker the OS has descheduled in the
/// middle of its chunk stalls every step, and then one thread is faster. Never changes results.
struct Adapt {
    enabled: bool,
    /// Position in the cycle: `0..2·PROBE` probing (serial first), then `PERIOD` running.
    phase: u32,
    use_parallel: bool,
    serial_ns: u128,
    parallel_ns: u128,
    steps: u64,
    parallel_steps: u64,
}

impl Adapt {
    fn new(enabled: bool) -> Self {
        Self {
            enabled,
            phase: 0,
            use_parallel: true,
            serial_ns: 0,
            parallel_ns: 0,
            steps: 0,
            parallel_steps: 0,
        }
    }

    fn measuring(&self) -> bool {
        self.enabled && self.phase < 2 * ADAPT_PROBE
    }

    /// Whether this step runs on the pool (and counts it).
    fn parallel(&mut self) -> bool {
        let p = if !self.enabled {
            true
        } else if self.phase < 2 * ADAPT_PROBE {
            self.phase >= ADAPT_PROBE
        } else {
            self.use_parallel
        };
        self.steps += 1;
        self.parallel_steps += p as u64;
        if self.enabled && !self.measuring() {
            self.phase += 1;
            if self.phase >= 2 * ADAPT_PROBE + ADAPT_PERIOD {
                self.phase = 0;
            }
        }
        p
    }

    fn record(&mut self, dt: std::time::Duration) {
        if self.phase < ADAPT_PROBE {
            self.serial_ns += dt.as_nanos();
        } else {
            self.parallel_ns += dt.as_nanos();
        }
        self.phase += 1;
        if self.phase == 2 * ADAPT_PROBE {
            // Serial only when clearly faster: timing noise should not undo a real speed-up.
            self.use_parallel = self.parallel_ns <= self.serial_ns + self.serial_ns / 8;
            self.serial_ns = 0;
            self.parallel_ns = 0;
        }
    }
}

/// Mutable views of one shard's part of every buffer.
struct Shard<'a, E> {
    envs: &'a mut [E],
    obs: &'a mut [f32],
    final_obs: &'a mut [f32],
    rewards: &'a mut [f32],
    team_reward: &'a mut [f32],
    terminated: &'a mut [bool],
    truncated: &'a mut [bool],
    running_return: &'a mut [f32],
    running_len: &'a mut [u32],
    episode_return: &'a mut [f32],
    episode_len: &'a mut [u32],
    streams: &'a mut [Rng],
}

impl<E: Env> Shard<'_, E> {
    fn step(&mut self, actions: &[usize], n: usize, stride: usize) {
        let ol = n * stride;
        for (k, env) in self.envs.iter_mut().enumerate() {
            let obs = &mut self.obs[k * ol..(k + 1) * ol];
            let out = env.step(
                &actions[k * n..(k + 1) * n],
                obs,
                &mut self.rewards[k * n..(k + 1) * n],
            );
            self.team_reward[k] = out.team_reward;
            self.terminated[k] = out.terminated;
            self.truncated[k] = out.truncated;
            self.running_return[k] += out.team_reward;
            self.running_len[k] += 1;
            if out.done() {
                self.final_obs[k * ol..(k + 1) * ol].copy_from_slice(obs);
                self.episode_return[k] = self.running_return[k];
                self.episode_len[k] = self.running_len[k];
                self.running_return[k] = 0.0;
                self.running_len[k] = 0;
                let seed = self.streams[k].next_u64();
                env.reset(seed, obs);
            }
        }
    }
}

/// A raw pointer that may cross threads; only used for disjoint shards of buffers that the
/// dispatching call keeps borrowed until every worker has finished.
#[derive(Clone, Copy)]
struct SyncPtr<T>(*mut T);
unsafe impl<T> Send for SyncPtr<T> {}
unsafe impl<T> Sync for SyncPtr<T> {}

impl<T> SyncPtr<T> {
    /// # Safety
    /// `lo..hi` must lie inside the allocation and no other live reference may overlap it.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice<'a>(&self, lo: usize, hi: usize) -> &'a mut [T] {
        std::slice::from_raw_parts_mut(self.0.add(lo), hi - lo)
    }
}

impl<E: Env> VecEnv<E> {
    /// Wraps the given copies (at least one; all must share the first one's spec sizes) and
    /// steps them on `threads` threads (clamped to `1..=B`). Call [`VecEnv::reset`] before the
    /// first step.
    pub fn new(envs: Vec<E>, threads: usize) -> Result<Self, EnvError> {
        let first = envs.first().ok_or_else(|| EnvError::BadConfig {
            env: "batch".into(),
            reason: "a batch needs at least one environment".into(),
        })?;
        let spec = first.spec().clone();
        for e in &envs[1..] {
            let s = e.spec();
            if s.n_agents != spec.n_agents
                || s.obs_stride != spec.obs_stride
                || s.n_actions != spec.n_actions
            {
                return Err(EnvError::bad_config(
                    &spec.name,
                    format!("batch copy '{}' has different sizes from the first", s.name),
                ));
            }
        }
        let b = envs.len();
        let (n, stride) = (spec.n_agents, spec.obs_stride);
        let t = threads.clamp(1, b);
        Ok(Self {
            envs,
            n_agents: n,
            stride,
            obs: vec![0.0; b * n * stride],
            final_obs: vec![0.0; b * n * stride],
            rewards: vec![0.0; b * n],
            team_reward: vec![0.0; b],
            terminated: vec![false; b],
            truncated: vec![false; b],
            running_return: vec![0.0; b],
            running_len: vec![0; b],
            episode_return: vec![0.0; b],
            episode_len: vec![0; b],
            streams: vec![Rng::new(0); b],
            threads: t,
            chunk: b.div_ceil(t * CHUNKS_PER_THREAD).max(1),
            pool: if t > 1 { Some(Pool::new(t - 1)) } else { None },
            claims: (0..t).map(|_| Padded(AtomicUsize::new(0))).collect(),
            adapt: Adapt::new(true),
        })
    }

    /// `b` copies made by `make` (called with the copy index), on `threads` threads.
    pub fn from_fn(
        b: usize,
        threads: usize,
        mut make: impl FnMut(usize) -> Result<E, EnvError>,
    ) -> Result<Self, EnvError> {
        let envs = (0..b).map(&mut make).collect::<Result<Vec<_>, _>>()?;
        Self::new(envs, threads)
    }

    /// Number of copies B.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Always false: a batch has at least one copy.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Agents per copy.
    pub fn n_agents(&self) -> usize {
        self.n_agents
    }

    /// Observation row stride (the spec's `obs_stride`).
    pub fn obs_stride(&self) -> usize {
        self.stride
    }

    /// Threads the batch is split over (including the caller's).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The spec shared by every copy.
    pub fn spec(&self) -> &crate::EnvSpec {
        self.envs[0].spec()
    }

    /// The copies, e.g. for [`Env::global_state`] or rendering copy 0.
    pub fn envs(&self) -> &[E] {
        &self.envs
    }

    /// Starts a fresh episode in every copy; see the module docs for the seed streams.
    pub fn reset(&mut self, seed: u64) {
        let mut master = Rng::new(seed);
        let ol = self.n_agents * self.stride;
        for (k, env) in self.envs.iter_mut().enumerate() {
            self.streams[k] = master.split();
            let s = self.streams[k].next_u64();
            env.reset(s, &mut self.obs[k * ol..(k + 1) * ol]);
        }
        self.rewards.fill(0.0);
        self.team_reward.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.running_return.fill(0.0);
        self.running_len.fill(0);
        self.episode_return.fill(0.0);
        self.episode_len.fill(0);
        self.adapt = Adapt::new(self.adapt.enabled);
    }

    /// Steps every copy with `actions` `[B, n]` (copy-major) and resets the copies whose episode
    /// ended. Actions must be valid (use [`VecEnv::try_step`] for untrusted input); an
    /// out-of-range action may panic, as [`Env::step`] does.
    pub fn step(&mut self, actions: &[usize]) {
        assert_eq!(
            actions.len(),
            self.envs.len() * self.n_agents,
            "actions must be [B, n]"
        );
        if self.pool.is_none() {
            self.step_serial(actions);
            return;
        }
        let measure = self.adapt.measuring();
        let parallel = self.adapt.parallel();
        let t0 = measure.then(Instant::now);
        if parallel {
            self.step_parallel(actions);
        } else {
            self.step_serial(actions);
        }
        if let Some(t0) = t0 {
            self.adapt.record(t0.elapsed());
        }
    }

    /// Whether a multi-threaded batch may fall back to the calling thread alone when that is
    /// measured to be faster (default on). Results never depend on it.
    pub fn set_adaptive(&mut self, on: bool) {
        self.adapt = Adapt::new(on);
    }

    /// Fraction of the steps since the last [`VecEnv::reset`] or [`VecEnv::set_adaptive`] that
    /// ran on several threads.
    pub fn parallel_fraction(&self) -> f64 {
        let (p, t) = (self.adapt.parallel_steps, self.adapt.steps);
        if t == 0 {
            0.0
        } else {
            p as f64 / t as f64
        }
    }

    fn step_serial(&mut self, actions: &[usize]) {
        let (n, stride) = (self.n_agents, self.stride);
        {
            let mut shard = Shard {
                envs: &mut self.envs,
                obs: &mut self.obs,
                final_obs: &mut self.final_obs,
                rewards: &mut self.rewards,
                team_reward: &mut self.team_reward,
                terminated: &mut self.terminated,
                truncated: &mut self.truncated,
                running_return: &mut self.running_return,
                running_len: &mut self.running_len,
                episode_return: &mut self.episode_return,
                episode_len: &mut self.episode_len,
                streams: &mut self.streams,
            };
            shard.step(actions, n, stride);
        }
    }

    fn step_parallel(&mut self, actions: &[usize]) {
        let (n, stride) = (self.n_agents, self.stride);
        let ol = n * stride;
        let envs = SyncPtr(self.envs.as_mut_ptr());
        let obs = SyncPtr(self.obs.as_mut_ptr());
        let final_obs = SyncPtr(self.final_obs.as_mut_ptr());
        let rewards = SyncPtr(self.rewards.as_mut_ptr());
        let team_reward = SyncPtr(self.team_reward.as_mut_ptr());
        let terminated = SyncPtr(self.terminated.as_mut_ptr());
        let truncated = SyncPtr(self.truncated.as_mut_ptr());
        let running_return = SyncPtr(self.running_return.as_mut_ptr());
        let running_len = SyncPtr(self.running_len.as_mut_ptr());
        let episode_return = SyncPtr(self.episode_return.as_mut_ptr());
        let episode_len = SyncPtr(self.episode_len.as_mut_ptr());
        let streams = SyncPtr(self.streams.as_mut_ptr());
        let b = self.envs.len();
        let chunk = self.chunk;
        let n_chunks = b.div_ceil(chunk);
        let t = self.threads;
        let claims = &self.claims;
        for c in claims.iter() {
            c.0.store(0, Ordering::Relaxed);
        }
        let step_chunk = |c: usize| {
            let (lo, hi) = (c * chunk, ((c + 1) * chunk).min(b));
            // SAFETY: each chunk index is claimed exactly once, chunks are disjoint ranges of
            // copies inside every buffer (each buffer has B rows of fixed width), `self` is
            // mutably borrowed for the whole dispatch, and `Pool::run` returns only after every
            // thread left the job.
            let mut shard = unsafe {
                Shard {
                    envs: envs.slice(lo, hi),
                    obs: obs.slice(lo * ol, hi * ol),
                    final_obs: final_obs.slice(lo * ol, hi * ol),
                    rewards: rewards.slice(lo * n, hi * n),
                    team_reward: team_reward.slice(lo, hi),
                    terminated: terminated.slice(lo, hi),
                    truncated: truncated.slice(lo, hi),
                    running_return: running_return.slice(lo, hi),
                    running_len: running_len.slice(lo, hi),
                    episode_return: episode_return.slice(lo, hi),
                    episode_len: episode_len.slice(lo, hi),
                    streams: streams.slice(lo, hi),
                }
            };
            shard.step(&actions[lo * n..hi * n], n, stride);
        };
        // Thread `me` first works through its own contiguous segment of chunks, then helps
        // with the others' segments: neighbouring chunks mostly stay on one thread (no cache
        // lines bouncing between threads at every chunk boundary), and a late thread's segment
        // is done by whoever is running.
        let job = |me: usize| {
            for k in 0..t {
                let seg = (me + k) % t;
                let (first, end) = (seg * n_chunks / t, (seg + 1) * n_chunks / t);
                loop {
                    let c = first + claims[seg].0.fetch_add(1, Ordering::Relaxed);
                    if c >= end {
                        break;
                    }
                    step_chunk(c);
                }
            }
        };
        self.pool.as_ref().expect("pool checked above").run(&job);
    }

    /// Validates every copy's actions (count and range) before stepping.
    pub fn try_step(&mut self, actions: &[usize]) -> Result<(), EnvError> {
        let n = self.n_agents;
        if actions.len() != self.envs.len() * n {
            return Err(EnvError::WrongActionCount {
                env: self.spec().name.clone(),
                expected: self.envs.len() * n,
                got: actions.len(),
            });
        }
        let spec = self.spec();
        for row in actions.chunks(n) {
            spec.check_actions(row)?;
        }
        self.step(actions);
        Ok(())
    }

    /// Observations `[B, n, stride]` to act on next.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Copy `b`'s observations `[n, stride]`.
    pub fn obs_of(&self, b: usize) -> &[f32] {
        let ol = self.n_agents * self.stride;
        &self.obs[b * ol..(b + 1) * ol]
    }

    /// Last observations `[B, n, stride]` of the episodes that ended in the latest step (valid
    /// only where `terminated[b] || truncated[b]`).
    pub fn final_obs(&self) -> &[f32] {
        &self.final_obs
    }

    /// Per-agent rewards `[B, n]` of the latest step.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// Team rewards `[B]` of the latest step.
    pub fn team_reward(&self) -> &[f32] {
        &self.team_reward
    }

    /// Whether copy `b`'s episode reached a terminal state in the latest step.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    /// Whether copy `b`'s episode was cut by the step limit in the latest step.
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// Team return `[B]` of the episode that ended in the latest step (valid where done).
    pub fn episode_return(&self) -> &[f32] {
        &self.episode_return
    }

    /// Length `[B]` of the episode that ended in the latest step (valid where done).
    pub fn episode_len(&self) -> &[u32] {
        &self.episode_len
    }
}

/// A job pointer with its lifetime erased; `Pool::run` keeps the real borrow alive until every
/// worker that picked it up has left it.
#[derive(Clone, Copy)]
struct JobPtr(*const (dyn Fn(usize) + Sync));
unsafe impl Send for JobPtr {}

struct PoolState {
    generation: u64,
    job: Option<JobPtr>,
    shutdown: bool,
}

struct PoolShared {
    state: Mutex<PoolState>,
    /// `state.generation`, readable without the lock, for workers spinning before they park.
    published: AtomicU64,
    wake: Condvar,
    /// Workers currently inside the job.
    active: AtomicUsize,
    done_lock: Mutex<()>,
    done: Condvar,
    panicked: AtomicBool,
}

/// Persistent helper threads for a self-scheduling job: `run(job)` publishes `job`, runs
/// `job(0)` on the caller (workers run `job(1..=W)`), then withdraws it, so a worker that wakes late (the machine is busy) simply
/// finds nothing to do and the caller never waits for a thread that has not started. The job
/// claims its chunks of work from an atomic counter, so whoever is running does the work.
/// Threads are started once: stepping spawns nothing and allocates nothing.
struct Pool {
    shared: Arc<PoolShared>,
    handles: Vec<JoinHandle<()>>,
}

/// Iterations the caller spins waiting for workers to leave the job before sleeping.
const SPIN: u32 = 1 << 12;

/// How long a worker that finished a job watches for the next one before parking. Waking a
/// parked thread costs tens of microseconds on a VM, a good part of a step of 1000 copies, and
/// a caller that steps in a loop (e.g. from Python, a few microseconds between steps) publishes
/// the next job well within this.
const WORKER_SPIN: std::time::Duration = std::time::Duration::from_micros(200);

impl Pool {
    fn new(workers: usize) -> Self {
        let shared = Arc::new(PoolShared {
            state: Mutex::new(PoolState {
                generation: 0,
                job: None,
                shutdown: false,
            }),
            published: AtomicU64::new(0),
            wake: Condvar::new(),
            active: AtomicUsize::new(0),
            done_lock: Mutex::new(()),
            done: Condvar::new(),
            panicked: AtomicBool::new(false),
        });
        // Thread start-up allocates (std records the thread's name for its stack-overflow
        // handler); waiting here for every worker to be running keeps that out of `step`.
        let ready = Arc::new(std::sync::Barrier::new(workers + 1));
        let handles = (0..workers)
            .map(|w| {
                let sh = Arc::clone(&shared);
                let ready = Arc::clone(&ready);
                std::thread::Builder::new()
                    .name(format!("chorus-batch-{}", w + 1))
                    .spawn(move || {
                        ready.wait();
                        worker(sh, w + 1)
                    })
                    .expect("spawning a batch worker thread")
            })
            .collect();
        ready.wait();
        Self { shared, handles }
    }

    fn run(&self, job: &(dyn Fn(usize) + Sync)) {
        let sh = &*self.shared;
        {
            let mut st = sh.state.lock().unwrap_or_else(|e| e.into_inner());
            // SAFETY: workers take the pointer under this mutex and count themselves in
            // `active`; below, the pointer is withdrawn under the same mutex and this function
            // returns only once `active == 0`, so no worker touches the job after it ends.
            let erased: &'static (dyn Fn(usize) + Sync) = unsafe { std::mem::transmute(job) };
            st.job = Some(JobPtr(erased));
            st.generation += 1;
            sh.published.store(st.generation, Ordering::Release);
        }
        sh.wake.notify_all();
        let mine = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(0)));
        {
            let mut st = sh.state.lock().unwrap_or_else(|e| e.into_inner());
            st.job = None;
        }
        let mut spins = 0;
        while sh.active.load(Ordering::Acquire) != 0 && spins < SPIN {
            std::hint::spin_loop();
            spins += 1;
        }
        if sh.active.load(Ordering::Acquire) != 0 {
            let mut g = sh.done_lock.lock().unwrap_or_else(|e| e.into_inner());
            while sh.active.load(Ordering::Acquire) != 0 {
                g = sh.done.wait(g).unwrap_or_else(|e| e.into_inner());
            }
        }
        if let Err(p) = mine {
            std::panic::resume_unwind(p);
        }
        if sh.panicked.swap(false, Ordering::AcqRel) {
            panic!("an environment panicked in a batch worker thread");
        }
    }
}

fn worker(sh: Arc<PoolShared>, index: usize) {
    let mut seen = 0u64;
    loop {
        // watch for the next job for a while before parking (see `WORKER_SPIN`); the locked
        // path below takes it either way
        let start = Instant::now();
        while sh.published.load(Ordering::Acquire) == seen && start.elapsed() <= WORKER_SPIN {
            for _ in 0..64 {
                std::hint::spin_loop();
            }
        }
        let job = {
            let mut st = sh.state.lock().unwrap_or_else(|e| e.into_inner());
            while st.generation == seen && !st.shutdown {
                st = sh.wake.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            if st.shutdown {
                return;
            }
            seen = st.generation;
            if st.job.is_some() {
                sh.active.fetch_add(1, Ordering::AcqRel);
            }
            st.job
        };
        if let Some(JobPtr(p)) = job {
            // SAFETY: see `Pool::run`; we are counted in `active` until after the call.
            let f = unsafe { &*p };
            if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(index))).is_err() {
                sh.panicked.store(true, Ordering::Release);
            }
            if sh.active.fetch_sub(1, Ordering::AcqRel) == 1 {
                let _g = sh.done_lock.lock().unwrap_or_else(|e| e.into_inner());
                sh.done.notify_one();
            }
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        {
            let mut st = self.shared.state.lock().unwrap_or_else(|e| e.into_inner());
            st.shutdown = true;
        }
        self.shared.wake.notify_all();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matrix::{MatrixGame, MatrixGameConfig};
    use crate::{EnvSpec, Frame, StepOutcome};

    /// A counter environment with a seed-dependent start and a fixed horizon, so auto-resets,
    /// final observations and seed streams are all visible in the buffers.
    #[derive(Clone)]
    struct Counter {
        spec: EnvSpec,
        start: f32,
        t: usize,
        horizon: usize,
    }

    impl Counter {
        fn new(horizon: usize) -> Self {
            Self {
                spec: EnvSpec::uniform("counter", 2, 2, 4, horizon),
                start: 0.0,
                t: 0,
                horizon,
            }
        }
        fn write(&self, obs: &mut [f32]) {
            for i in 0..2 {
                obs[2 * i] = self.start;
                obs[2 * i + 1] = self.t as f32;
            }
        }
    }

    impl Env for Counter {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, seed: u64, obs: &mut [f32]) {
            self.start = Rng::new(seed).index(1000) as f32;
            self.t = 0;
            self.write(obs);
        }
        fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
            self.t += 1;
            self.write(obs);
            rewards[0] = actions[0] as f32;
            rewards[1] = actions[1] as f32;
            let terminated = actions[0] == 3 && actions[1] == 3;
            StepOutcome {
                team_reward: (rewards[0] + rewards[1]) / 2.0,
                terminated,
                truncated: !terminated && self.t >= self.horizon,
            }
        }
        fn state_json(&self) -> serde_json::Value {
            serde_json::json!({"t": self.t})
        }
        fn reset_to_json(
            &mut self,
            _: &serde_json::Value,
            _: u64,
            _: &mut [f32],
        ) -> Result<(), EnvError> {
            Err(EnvError::Unsupported {
                env: "counter".into(),
                what: "states",
            })
        }
        fn render(&self) -> Frame {
            Frame::new(1, 1, crate::Rgb::WHITE)
        }
    }

    fn actions(rng: &mut Rng, b: usize) -> Vec<usize> {
        (0..b * 2).map(|_| rng.index(4)).collect()
    }

    #[test]
    fn auto_reset_reports_final_obs_and_episode_stats() {
        let mut v = VecEnv::from_fn(2, 1, |_| Ok(Counter::new(3))).unwrap();
        v.reset(5);
        let start0 = v.obs()[0];
        // Copy 0 runs to the horizon; copy 1 terminates at its second step.
        v.step(&[1, 1, 0, 0]);
        assert_eq!(&v.obs_of(0)[..2], &[start0, 1.0]);
        assert_eq!(v.team_reward(), &[1.0, 0.0]);
        v.step(&[2, 2, 3, 3]);
        assert_eq!(v.terminated(), &[false, true]);
        assert_eq!(v.truncated(), &[false, false]);
        // Copy 1 ended at t = 2 and was reset: final_obs holds t = 2, obs holds t = 0.
        assert_eq!(v.final_obs()[4 + 1], 2.0);
        assert_eq!(v.obs_of(1)[1], 0.0);
        assert_eq!(v.episode_return()[1], 3.0);
        assert_eq!(v.episode_len()[1], 2);
        v.step(&[0, 2, 0, 0]);
        assert_eq!(v.truncated(), &[true, false]);
        assert!(!v.terminated()[0]);
        assert_eq!(&v.final_obs()[..4], &[start0, 3.0, start0, 3.0]);
        assert_eq!(v.obs_of(0)[1], 0.0);
        assert_eq!(v.episode_return()[0], 1.0 + 2.0 + 1.0);
        assert_eq!(v.episode_len()[0], 3);
        assert_eq!(v.rewards(), &[0.0, 2.0, 0.0, 0.0]);
    }

    #[test]
    fn reset_seeds_follow_the_documented_streams() {
        let mut v = VecEnv::from_fn(3, 1, |_| Ok(Counter::new(1))).unwrap();
        v.reset(9);
        let mut master = Rng::new(9);
        let mut streams: Vec<Rng> = (0..3).map(|_| master.split()).collect();
        for (b, s) in streams.iter_mut().enumerate() {
            assert_eq!(v.obs_of(b)[0], Rng::new(s.next_u64()).index(1000) as f32);
        }
        v.step(&[0; 6]); // horizon 1: every copy resets from its stream's next seed
        for (b, s) in streams.iter_mut().enumerate() {
            assert_eq!(v.obs_of(b)[0], Rng::new(s.next_u64()).index(1000) as f32);
        }
    }

    fn run(threads: usize, b: usize, steps: usize, adaptive: bool) -> Vec<Vec<u32>> {
        let mut v = VecEnv::from_fn(b, threads, |_| Ok(Counter::new(7))).unwrap();
        v.set_adaptive(adaptive);
        assert_eq!(v.threads(), threads.min(b));
        v.reset(42);
        let mut rng = Rng::new(1);
        let mut trace = Vec::new();
        for _ in 0..steps {
            let a = actions(&mut rng, b);
            v.step(&a);
            let mut row: Vec<u32> = v.obs().iter().map(|x| x.to_bits()).collect();
            row.extend(v.final_obs().iter().map(|x| x.to_bits()));
            row.extend(v.rewards().iter().map(|x| x.to_bits()));
            row.extend(v.terminated().iter().map(|&x| x as u32));
            row.extend(v.truncated().iter().map(|&x| x as u32));
            row.extend(v.episode_len());
            trace.push(row);
        }
        trace
    }

    #[test]
    fn identical_for_any_thread_count() {
        let one = run(1, 37, 60, true);
        for t in [2, 3, 8, 64] {
            assert_eq!(run(t, 37, 60, true), one, "threads = {t}");
            assert_eq!(run(t, 37, 60, false), one, "threads = {t}, fixed");
        }
    }

    #[test]
    fn equals_stepping_single_envs() {
        let b = 5;
        let mut v = VecEnv::from_fn(b, 2, |_| Ok(Counter::new(4))).unwrap();
        v.reset(3);
        let mut master = Rng::new(3);
        let mut streams: Vec<Rng> = (0..b).map(|_| master.split()).collect();
        let mut singles: Vec<Counter> = (0..b).map(|_| Counter::new(4)).collect();
        let mut obs = vec![[0.0f32; 4]; b];
        for k in 0..b {
            singles[k].reset(streams[k].next_u64(), &mut obs[k]);
            assert_eq!(v.obs_of(k), &obs[k]);
        }
        let mut rng = Rng::new(8);
        for _ in 0..40 {
            let a = actions(&mut rng, b);
            v.step(&a);
            for k in 0..b {
                let mut r = [0.0; 2];
                let out = singles[k].step(&a[2 * k..2 * k + 2], &mut obs[k], &mut r);
                assert_eq!(v.team_reward()[k], out.team_reward);
                assert_eq!(&v.rewards()[2 * k..2 * k + 2], &r);
                assert_eq!(v.terminated()[k], out.terminated);
                assert_eq!(v.truncated()[k], out.truncated);
                if out.done() {
                    assert_eq!(&v.final_obs()[4 * k..4 * k + 4], &obs[k]);
                    singles[k].reset(streams[k].next_u64(), &mut obs[k]);
                }
                assert_eq!(v.obs_of(k), &obs[k]);
            }
        }
    }

    #[test]
    fn matrix_game_batch_resets_every_step() {
        let mut v = VecEnv::from_fn(4, 2, |_| {
            Ok(MatrixGame::new(
                "climbing_matrix",
                MatrixGameConfig::default(),
            ))
        })
        .unwrap();
        v.reset(0);
        v.step(&[0, 0, 0, 1, 1, 1, 2, 2]);
        assert_eq!(v.team_reward(), &[10.0, -5.0, 7.0, 7.0]);
        assert!(v.terminated().iter().all(|&d| d));
        assert_eq!(v.episode_len(), &[1, 1, 1, 1]);
        assert!(v.obs().iter().all(|&x| x == 1.0));
    }

    #[test]
    fn adaptive_mode_probes_both_and_fixed_mode_stays_parallel() {
        let mut v = VecEnv::from_fn(64, 2, |_| Ok(Counter::new(5))).unwrap();
        v.reset(0);
        let a = vec![1; 128];
        for _ in 0..100 {
            v.step(&a);
        }
        // The first probe runs ADAPT_PROBE serial steps.
        let f = v.parallel_fraction();
        assert!(f <= 1.0 - ADAPT_PROBE as f64 / 100.0 + 1e-9, "{f}");
        v.set_adaptive(false);
        for _ in 0..50 {
            v.step(&a);
        }
        assert_eq!(v.parallel_fraction(), 1.0);
        let mut one = VecEnv::from_fn(64, 1, |_| Ok(Counter::new(5))).unwrap();
        one.reset(0);
        for _ in 0..150 {
            one.step(&a);
        }
        assert_eq!(one.obs(), v.obs());
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(VecEnv::<Counter>::new(Vec::new(), 1).is_err());
        let mut v = VecEnv::from_fn(2, 2, |_| Ok(Counter::new(4))).unwrap();
        v.reset(0);
        assert!(matches!(
            v.try_step(&[0, 0, 0]),
            Err(EnvError::WrongActionCount { .. })
        ));
        assert!(matches!(
            v.try_step(&[0, 0, 0, 4]),
            Err(EnvError::ActionOutOfRange { agent: 1, .. })
        ));
        assert!(v.try_step(&[0, 0, 0, 3]).is_ok());
    }

    #[test]
    fn worker_panic_propagates_instead_of_hanging() {
        let mut v = VecEnv::from_fn(2, 2, |_| {
            Ok(MatrixGame::new(
                "climbing_matrix",
                MatrixGameConfig::default(),
            ))
        })
        .unwrap();
        v.set_adaptive(false);
        v.reset(0);
        // Action 7 indexes past the payoff matrix in the worker's shard.
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| v.step(&[0, 0, 7, 0])));
        assert!(r.is_err());
        // The pool still works afterwards.
        v.step(&[0, 0, 0, 0]);
        assert_eq!(v.team_reward(), &[10.0, 10.0]);
    }
}
