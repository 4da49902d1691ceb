//! Batched stepping throughput: 1000 `simple_spread` copies on 1 and 2 threads, plus a single
//! environment, under pre-generated uniformly random actions. `_fixed` disables the adaptive
//! fallback to one thread. Criterion reports elements/s =
//! environment steps per second (issue target: ≥ 3M/s for the batch on 2 threads).

use chorus_env::batch::VecEnv;
use chorus_env::{Env, Rng};
use chorus_mpe::{SimpleSpread, SimpleSpreadConfig};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn ring(n_actions: usize, per: usize) -> Vec<Vec<usize>> {
    let mut rng = Rng::new(9);
    (0..64)
        .map(|_| (0..per).map(|_| rng.index(n_actions)).collect())
        .collect()
}

fn batch(c: &mut Criterion) {
    let mut g = c.benchmark_group("simple_spread");
    let b = 1000;
    for (threads, adaptive) in [(1, true), (2, true), (2, false)] {
        let mut v = VecEnv::from_fn(b, threads, |_| {
            SimpleSpread::new(SimpleSpreadConfig::default())
        })
        .unwrap();
        v.set_adaptive(adaptive);
        v.reset(0);
        let acts = ring(5, b * v.n_agents());
        let mut k = 0;
        g.throughput(Throughput::Elements(b as u64));
        let label = if threads > 1 && !adaptive {
            "_fixed"
        } else {
            ""
        };
        g.bench_function(format!("batch1000_threads{threads}{label}"), |bench| {
            bench.iter(|| {
                v.step(&acts[k % acts.len()]);
                k += 1;
            })
        });
    }
    let mut env = SimpleSpread::new(SimpleSpreadConfig::default()).unwrap();
    let mut obs = vec![0.0f32; env.spec().obs_len()];
    let mut rew = vec![0.0f32; env.spec().n_agents];
    env.reset(0, &mut obs);
    let acts = ring(5, 3);
    let mut k = 0;
    g.throughput(Throughput::Elements(1));
    g.bench_function("single", |bench| {
        bench.iter(|| {
            if env.step(&acts[k % acts.len()], &mut obs, &mut rew).done() {
                env.reset(k as u64, &mut obs);
            }
            k += 1;
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(2))
        .sample_size(20);
    targets = batch
}
criterion_main!(benches);
