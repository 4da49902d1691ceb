//! One learner update (QMIX, QMIX+LIM, QMIX+JIM) at the 2-agent climbing game's sizes (T = 40,
//! B = 32, the authors' network sizes), after filling replay with 40 episodes.
//! `cargo bench -p chorus-learn --bench update` (set `CHORUS_NN_THREADS=1` for one thread).

use chorus_learn::intrinsic::jim::{IntrinsicAlgo, IntrinsicMode};
use chorus_learn::intrinsic::NoveltyConfig;
use chorus_learn::value::{Mixing, QmixConfig, ValueConfig};
use chorus_learn::{OffPolicySetup, OffPolicyTrainer};
use criterion::{criterion_group, criterion_main, Criterion};

fn trainer(
    intrinsic: IntrinsicAlgo,
    mode: IntrinsicMode,
    embed: usize,
    hidden: usize,
) -> OffPolicyTrainer {
    let env = chorus_zoo::make("climbing_grid", Some("2a-c30")).unwrap();
    let setup = OffPolicySetup {
        mixing: Mixing::Qmix,
        value: ValueConfig::default(),
        qmix: QmixConfig::default(),
        intrinsic,
        intrinsic_mode: mode,
        novelty: NoveltyConfig {
            embed,
            hidden,
            ..NoveltyConfig::default()
        },
        beta: 1.0,
        frames: 1_000_000,
        seed: 1,
    };
    let mut t = OffPolicyTrainer::new(env, &setup).unwrap();
    while t.replay_len() < 40 {
        t.train_episode().unwrap();
    }
    t
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("update_climbing");
    g.sample_size(20);
    for (name, algo, mode, embed, hidden) in [
        ("qmix", IntrinsicAlgo::None, IntrinsicMode::Joint, 16, 128),
        (
            "qmix+lim",
            IntrinsicAlgo::E2sNoveld,
            IntrinsicMode::Local,
            32,
            64,
        ),
        (
            "qmix+jim",
            IntrinsicAlgo::E2sNoveld,
            IntrinsicMode::Joint,
            64,
            128,
        ),
    ] {
        let mut t = trainer(algo, mode, embed, hidden);
        g.bench_function(name, |b| b.iter(|| t.update().unwrap()));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
