//! Prioritised replay samples in proportion to `p^α` and its weights normalise as Schaul et
//! al.'s; the FIFO keeps the newest episodes; QMIX's `Q_tot` is monotonic in every `Q_i`.

use chorus_learn::replay::{EpisodeBuf, EpisodeLayout, EpisodeReplay, Sample, Sampling};
use chorus_learn::value::{Mixing, QLearner, QmixConfig, ValueConfig};
use chorus_rng::Rng;
use proptest::prelude::*;

fn layout() -> EpisodeLayout {
    EpisodeLayout {
        n_agents: 1,
        obs_dims: vec![1],
        n_actions: vec![2],
        max_len: 2,
    }
}

fn episode(tag: f32, len: usize) -> EpisodeBuf {
    let mut e = EpisodeBuf::new(&layout());
    e.obs.extend((0..=len).map(|_| tag));
    e.actions.extend((0..len).map(|_| 0));
    e.r_ext.extend((0..len).map(|_| tag));
    e.r_int.extend((0..len).map(|_| 0.0));
    e.terminal.extend((0..len).map(|_| 0.0));
    e
}

#[test]
fn prioritised_sampling_is_proportional() {
    let (alpha, nu) = (0.6, 0.9);
    let mut rep = EpisodeReplay::new(
        layout(),
        8,
        Sampling::Prioritised {
            alpha,
            nu,
            eps: 1e-6,
        },
    );
    for k in 0..5 {
        rep.push(&episode(k as f32, 2));
    }
    // |δ| per (t, episode), time-major [T = 2, B = 5]; priority ν·max + (1−ν)·mean + ε
    let td = [0.1, 1.0, 2.0, 0.0, 4.0, 0.3, 1.0, 0.0, 0.5, 4.0];
    let mask = [1.0; 10];
    let slots = [0, 1, 2, 3, 4];
    rep.update_priorities(&slots, &td, &mask);
    let pri: Vec<f64> = (0..5)
        .map(|k| {
            let (a, b) = (td[k] as f64, td[5 + k] as f64);
            nu * a.max(b) + (1.0 - nu) * (a + b) / 2.0 + 1e-6
        })
        .collect();
    let total: f64 = pri.iter().map(|p| p.powf(alpha)).sum();
    let expect: Vec<f64> = pri.iter().map(|p| p.powf(alpha) / total).collect();
    for (k, e) in expect.iter().enumerate() {
        assert!((rep.probability(k) - e).abs() < 1e-9);
    }
    let mut rng = Rng::new(99);
    let mut s = Sample::default();
    let draws = 200_000;
    let mut counts = [0usize; 5];
    let mut weights = [0f32; 5];
    let beta = 0.4;
    for _ in 0..draws / 50 {
        rep.sample(50, beta, &mut rng, &mut s);
        for (&slot, &w) in s.slots.iter().zip(&s.weights) {
            counts[slot] += 1;
            weights[slot] = w;
        }
    }
    // chi-square with 4 degrees of freedom: 18.47 is its 0.999 quantile
    let chi2: f64 = (0..5)
        .map(|k| {
            let e = expect[k] * draws as f64;
            (counts[k] as f64 - e).powi(2) / e
        })
        .sum();
    assert!(
        chi2 < 18.47,
        "chi2 {chi2}, counts {counts:?}, expected {expect:?}"
    );
    // weights (P·n)^−β / max: the least likely episode (0) gets weight 1
    let pmin = expect.iter().cloned().fold(f64::INFINITY, f64::min);
    for k in 0..5 {
        let w = ((expect[k] * 5.0).powf(-beta) / (pmin * 5.0).powf(-beta)) as f32;
        assert!(
            (weights[k] - w).abs() < 1e-5,
            "weight {k}: {} vs {w}",
            weights[k]
        );
    }
    assert!((weights[0] - 1.0).abs() < 1e-6);
    assert!(weights.iter().all(|&w| w <= 1.0 + 1e-6));
    // a new episode gets the largest priority seen so far
    let slot = rep.push(&episode(9.0, 1));
    let pmax = pri.iter().cloned().fold(0.0, f64::max).max(1.0);
    let total2 = total + pmax.powf(alpha);
    assert!((rep.probability(slot) - pmax.powf(alpha) / total2).abs() < 1e-9);
}

#[test]
fn uniform_fifo_keeps_the_newest_episodes() {
    let mut rep = EpisodeReplay::new(layout(), 3, Sampling::Uniform);
    for k in 0..5 {
        rep.push(&episode(k as f32, 1 + k % 2));
    }
    assert_eq!(rep.len(), 3);
    let mut rng = Rng::new(1);
    let mut s = Sample::default();
    rep.sample(3000, 1.0, &mut rng, &mut s);
    let mut batch = chorus_learn::replay::Batch::default();
    rep.fill(&s, &mut batch);
    let tags: std::collections::BTreeSet<i32> = (0..3000).map(|b| batch.joint[b] as i32).collect();
    assert_eq!(tags.into_iter().collect::<Vec<_>>(), vec![2, 3, 4]);
}

fn qmix() -> QLearner {
    let l = EpisodeLayout {
        n_agents: 3,
        obs_dims: vec![4, 4, 4],
        n_actions: vec![2, 2, 2],
        max_len: 2,
    };
    let mut rng = Rng::new(17);
    QLearner::new(
        Mixing::Qmix,
        &ValueConfig::default(),
        &QmixConfig::default(),
        &l,
        &mut rng,
    )
    .unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn qmix_q_tot_is_monotonic_in_every_agent(
        q in prop::collection::vec(-20.0f32..20.0, 3),
        s in prop::collection::vec(-3.0f32..3.0, 12),
        agent in 0usize..3,
        bump in 0.01f32..5.0,
    ) {
        let mut l = qmix();
        let base = l.q_tot(&q, &s)[0];
        let mut up = q.clone();
        up[agent] += bump;
        let higher = l.q_tot(&up, &s)[0];
        prop_assert!(higher >= base - 1e-5 * (1.0 + base.abs()), "{} < {}", higher, base);
    }
}
