//! Like `nn_workloads`, but reports the median *on-CPU* time of the calling thread per run
//! (from `/proc/thread-self/schedstat`), which stays meaningful on a machine shared with other
//! jobs. Run it with `MATMUL_NUM_THREADS=1` so that all the work happens on this thread.

use chorus_nn::workloads::{ActStep, PpoUpdate, QmixUpdate};

fn cpu_ns() -> u64 {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").unwrap_or_default();
    s.split_whitespace()
        .next()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn median_cpu_ms(mut f: impl FnMut() -> f32, inner: usize) -> f64 {
    for _ in 0..3 * inner {
        std::hint::black_box(f());
    }
    let mut v: Vec<f64> = (0..9)
        .map(|_| {
            let c0 = cpu_ns();
            for _ in 0..inner {
                std::hint::black_box(f());
            }
            (cpu_ns() - c0) as f64 / 1e6 / inner as f64
        })
        .collect();
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let want = |n: &str| args.is_empty() || args.iter().any(|a| a == n);
    if want("qmix") {
        let mut w = QmixUpdate::new(1).unwrap();
        let ms = median_cpu_ms(|| w.step(), 1);
        println!(
            "qmix cpu {ms:.3} ms ({:.1} GFLOP/s)",
            QmixUpdate::gemm_flops() / ms / 1e6
        );
    }
    if want("ppo") {
        let mut w = PpoUpdate::new(2).unwrap();
        let ms = median_cpu_ms(|| w.step(), 1);
        println!(
            "ppo cpu {ms:.3} ms ({:.1} GFLOP/s)",
            PpoUpdate::gemm_flops() / ms / 1e6
        );
    }
    for (name, b) in [("act4", 4), ("act1000", 1000)] {
        if want(name) {
            let mut w = ActStep::new(b, 3);
            let ms = median_cpu_ms(|| w.step(), if b == 4 { 2000 } else { 50 });
            println!("{name} cpu {:.2} us", ms * 1e3);
        }
    }
}
