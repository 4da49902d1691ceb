//! Criterion benches of the issue-3 workloads, exactly as `chorus_nn::workloads` defines them:
//! (a) `qmix` update, (b) `ppo` update, (c) acting with batch 4 and 1000.
//! Run: `cargo bench -p chorus-nn --bench nn` (add a name filter, e.g. `-- qmix`).
//! After the criterion output, the achieved GEMM GFLOP/s of (a) and (b) are printed.

use criterion::{criterion_group, criterion_main, Criterion};
use std::time::Duration;

use chorus_nn::workloads::{ActStep, PpoUpdate, QmixUpdate};

fn benches(c: &mut Criterion) {
    let mut g = c.benchmark_group("nn");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    let mut q = QmixUpdate::new(1).expect("qmix workload");
    g.bench_function("qmix", |b| b.iter(|| q.step()));
    let mut p = PpoUpdate::new(2).expect("ppo workload");
    g.bench_function("ppo", |b| b.iter(|| p.step()));
    let mut a4 = ActStep::new(4, 3);
    g.bench_function("act4", |b| b.iter(|| a4.step()));
    let mut a1000 = ActStep::new(1000, 3);
    g.bench_function("act1000", |b| b.iter(|| a1000.step()));
    g.finish();
    println!(
        "GEMM work per update: qmix {:.2} GFLOP, ppo {:.2} GFLOP (divide by the times above)",
        QmixUpdate::gemm_flops() / 1e9,
        PpoUpdate::gemm_flops() / 1e9
    );
}

criterion_group!(nn, benches);
criterion_main!(nn);
