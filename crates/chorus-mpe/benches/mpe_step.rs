//! Single-environment step throughput of the particle worlds (one thread). Each iteration is one
//! joint step with precomputed pseudo-random actions, resetting when an episode ends, so the
//! figure is comparable to `mpe2`'s 2.4k (Parallel API) steps/s for `simple_spread`.
//!
//! Run: `cargo bench -p chorus-mpe --bench mpe_step`.

use chorus_env::Env;
use chorus_mpe::*;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use std::hint::black_box;

fn bench_env(c: &mut Criterion, name: &str, mut env: Box<dyn Env>) {
    let spec = env.spec().clone();
    let mut obs = vec![0.0f32; spec.obs_len()];
    let mut rew = vec![0.0f32; spec.n_agents];
    let mut rng = chorus_env::Rng::new(1);
    let table: Vec<Vec<usize>> = (0..4096)
        .map(|_| spec.n_actions.iter().map(|&n| rng.index(n)).collect())
        .collect();
    env.reset(0, &mut obs);
    let mut t = 0usize;
    let mut seed = 0u64;
    let mut g = c.benchmark_group("mpe_step");
    g.throughput(Throughput::Elements(1));
    g.bench_function(name, |b| {
        b.iter(|| {
            let out = env.step(&table[t & 4095], &mut obs, &mut rew);
            t += 1;
            if out.done() {
                seed += 1;
                env.reset(seed, &mut obs);
            }
            black_box(out.team_reward)
        })
    });
    g.finish();
}

fn benches(c: &mut Criterion) {
    bench_env(
        c,
        "simple_spread",
        Box::new(SimpleSpread::new(Default::default()).unwrap()),
    );
    bench_env(
        c,
        "simple_reference",
        Box::new(SimpleReference::new(Default::default()).unwrap()),
    );
    bench_env(
        c,
        "simple_speaker_listener",
        Box::new(SpeakerListener::new(Default::default()).unwrap()),
    );
    bench_env(
        c,
        "coordinated_placement",
        Box::new(Placement::new(Default::default()).unwrap()),
    );
    bench_env(
        c,
        "box_pushing",
        Box::new(BoxPushing::new(Default::default()).unwrap()),
    );
}

criterion_group! {
    name = group;
    config = Criterion::default()
        .warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(2))
        .sample_size(20);
    targets = benches
}
criterion_main!(group);
