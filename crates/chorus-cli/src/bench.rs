//! `env bench`: environment steps per second under uniformly random actions.
//!
//! Actions are drawn before timing into a ring of pre-generated batches, so the loop measures
//! the environment, not the random number generator. The environment is monomorphised (no
//! virtual call per step) through [`chorus_zoo::visit`]. With `--batch 1 --threads 1` a single
//! environment is stepped directly (reset on episode end); otherwise a
//! [`chorus_env::batch::VecEnv`] with automatic resets (and, unless `--fixed-threads`, its
//! adaptive fallback to one thread when the machine is too busy for threads to pay). The number
//! reported is joint environment steps per second summed over the batch.

use crate::episode::build;
use crate::EnvSelect;
use anyhow::{bail, Context, Result};
use chorus_env::batch::VecEnv;
use chorus_env::{Env, EnvError, Rng};
use chorus_zoo::EnvVisitor;
use serde_json::Value;
use std::time::Instant;

/// Total environment steps timed by default.
const DEFAULT_ENV_STEPS: usize = 2_000_000;

/// Most environment copies `env bench` builds (each is a whole environment; far above any
/// machine's useful batch, low enough that the step counts cannot overflow).
const MAX_BATCH: usize = 1 << 20;

/// Bytes of pre-generated actions at most (the ring is shorter when a batch is large).
const RING_BYTES: usize = 8 << 20;

struct Run {
    batch: usize,
    threads: usize,
    steps: usize,
    seed: u64,
    adaptive: bool,
}

/// Seconds and environment steps of the timed part.
struct Timing {
    secs: f64,
    env_steps: usize,
    /// Share of batch steps that ran on several threads.
    parallel: f64,
}

fn action_ring(n_actions: &[usize], batch: usize, steps: usize, seed: u64) -> Vec<Vec<usize>> {
    let per = batch * n_actions.len();
    let len = (RING_BYTES / (8 * per)).clamp(1, 4096).min(steps.max(1));
    let mut rng = Rng::new(seed ^ 0xA5A5_5A5A);
    (0..len)
        .map(|_| {
            (0..per)
                .map(|k| rng.index(n_actions[k % n_actions.len()]))
                .collect()
        })
        .collect()
}

impl EnvVisitor for Run {
    type Output = Timing;
    fn visit<E: Env + 'static>(
        self,
        make: &dyn Fn() -> Result<E, EnvError>,
    ) -> Result<Timing, EnvError> {
        let first = make()?;
        let n_actions = first.spec().n_actions.clone();
        let ring = action_ring(&n_actions, self.batch, self.steps, self.seed);
        let warm = (self.steps / 10).clamp(1, 10_000);
        if self.batch == 1 && self.threads == 1 {
            let mut env = first;
            let spec = env.spec().clone();
            let mut obs = vec![0.0f32; spec.obs_len()];
            let mut rew = vec![0.0f32; spec.n_agents];
            let mut seeds = Rng::new(self.seed);
            env.reset(seeds.next_u64(), &mut obs);
            let mut go = |k: usize, env: &mut E| {
                let out = env.step(&ring[k % ring.len()], &mut obs, &mut rew);
                if out.done() {
                    env.reset(seeds.next_u64(), &mut obs);
                }
            };
            for k in 0..warm {
                go(k, &mut env);
            }
            let t0 = Instant::now();
            for k in 0..self.steps {
                go(k, &mut env);
            }
            std::hint::black_box(&obs);
            return Ok(Timing {
                secs: t0.elapsed().as_secs_f64(),
                env_steps: self.steps,
                parallel: 0.0,
            });
        }
        let mut envs = vec![first];
        for _ in 1..self.batch {
            envs.push(make()?);
        }
        let mut v = VecEnv::new(envs, self.threads)?;
        v.set_adaptive(self.adaptive);
        v.reset(self.seed);
        for k in 0..warm {
            v.step(&ring[k % ring.len()]);
        }
        v.set_adaptive(self.adaptive); // restart the statistics after the warm-up
        let t0 = Instant::now();
        for k in 0..self.steps {
            v.step(&ring[k % ring.len()]);
        }
        std::hint::black_box(v.obs());
        Ok(Timing {
            secs: t0.elapsed().as_secs_f64(),
            env_steps: self.steps * self.batch,
            parallel: if self.threads > 1 {
                v.parallel_fraction()
            } else {
                0.0
            },
        })
    }
}

/// `chorus env bench`.
pub fn bench(
    select: &EnvSelect,
    batch: usize,
    threads: usize,
    steps: Option<usize>,
    seed: u64,
    adaptive: bool,
) -> Result<()> {
    if batch == 0 {
        bail!("--batch must be at least 1");
    }
    if batch > MAX_BATCH {
        bail!("--batch {batch}: at most {MAX_BATCH} environment copies");
    }
    if threads == 0 {
        bail!("--threads must be at least 1");
    }
    // Validate the selection (and its overrides) with the same path as the other commands.
    let spec = build(select)?.spec().clone();
    let overrides = match &select.config {
        None => None,
        Some(s) => Some(serde_json::from_str::<Value>(s).context("--config is not valid JSON")?),
    };
    let steps = steps.unwrap_or((DEFAULT_ENV_STEPS / batch).max(10));
    let threads = threads.min(batch);
    let (t, _) = chorus_zoo::visit(
        &select.env,
        select.preset.as_deref(),
        overrides.as_ref(),
        Run {
            batch,
            threads,
            steps,
            seed,
            adaptive,
        },
    )?;
    let sps = t.env_steps as f64 / t.secs.max(1e-9);
    out!(
        "env {} preset {} agents {} batch {batch} threads {threads} adaptive {adaptive} \
         parallel_fraction {:.3} batch_steps {steps} env_steps {} seconds {:.3}",
        spec.name,
        select.preset.as_deref().unwrap_or("default"),
        spec.n_agents,
        t.parallel,
        t.env_steps,
        t.secs
    );
    out!("steps_per_s {}", sps.round() as u64);
    Ok(())
}
