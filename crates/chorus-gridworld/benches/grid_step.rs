//! Single-environment step throughput of the grid worlds (issue target: Predator-Prey 9×9 with
//! 4 predators and 2 preys ≥ 1M steps/s single-threaded). Actions are pre-generated so the
//! benchmark measures the environment; finished episodes are reset inside the loop, as a
//! training loop would.

use chorus_env::{Env, Rng};
use chorus_gridworld::{ClimbingGrid, PredatorPrey};
use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};

fn bench_env<E: Env>(c: &mut Criterion, label: &str, mut env: E) {
    let spec = env.spec().clone();
    let mut obs = vec![0.0; spec.obs_len()];
    let mut rew = vec![0.0; spec.n_agents];
    let mut rng = Rng::new(7);
    let n_sets = 4096;
    let actions: Vec<usize> = (0..n_sets * spec.n_agents)
        .map(|k| rng.index(spec.n_actions[k % spec.n_agents]))
        .collect();
    env.reset(0, &mut obs);
    let mut t = 0usize;
    let mut episodes = 0u64;
    let mut group = c.benchmark_group("grid_step");
    group.throughput(Throughput::Elements(1));
    group.bench_function(label, |b| {
        b.iter(|| {
            let a = &actions[(t % n_sets) * spec.n_agents..(t % n_sets + 1) * spec.n_agents];
            t += 1;
            let out = env.step(a, &mut obs, &mut rew);
            if out.done() {
                episodes += 1;
                env.reset(episodes, &mut obs);
            }
            black_box(out.team_reward)
        })
    });
    group.finish();
}

fn grid_step(c: &mut Criterion) {
    for preset in ["thesis-9x9", "magym-5x5", "magym-7x7", "thesis-15x15"] {
        let env = PredatorPrey::from_preset(preset).expect("preset");
        bench_env(c, &format!("predator_prey/{preset}"), env);
    }
    for preset in ["2a-c30", "4a-c0.9"] {
        let env = ClimbingGrid::from_preset(preset).expect("preset");
        bench_env(c, &format!("climbing_grid/{preset}"), env);
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(2));
    targets = grid_step
}
criterion_main!(benches);
