//! A fixed amount of batched `simple_spread` work for instruction counting:
//! `valgrind --tool=callgrind target/release/examples/spread_steps [STEPS] [COPIES]`
//! steps COPIES copies (default 1000) STEPS times (default 300) on one thread under
//! pre-drawn random actions, so instruction counts compare builds without timer noise.

use chorus_env::batch::VecEnv;
use chorus_env::Rng;
use chorus_mpe::{SimpleSpread, SimpleSpreadConfig};

fn main() {
    let mut args = std::env::args().skip(1).map(|a| a.parse::<usize>());
    let steps = args.next().and_then(Result::ok).unwrap_or(300);
    let copies = args.next().and_then(Result::ok).unwrap_or(1000);
    let mut v = VecEnv::from_fn(copies, 1, |_| {
        SimpleSpread::new(SimpleSpreadConfig::default())
    })
    .expect("building the batch");
    v.reset(0);
    let mut rng = Rng::new(9);
    let ring: Vec<Vec<usize>> = (0..64)
        .map(|_| (0..copies * v.n_agents()).map(|_| rng.index(5)).collect())
        .collect();
    let mut sum = 0.0f64;
    for k in 0..steps {
        v.step(&ring[k % ring.len()]);
        sum += v.team_reward().iter().map(|&r| r as f64).sum::<f64>();
    }
    println!("{steps} steps of {copies} copies, team reward sum {sum:.6}");
}
