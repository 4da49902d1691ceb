//! Time of the layer-norm row kernels at the MAPPO update's shapes (minibatch 25 000 rows;
//! the actor's input width 27, the critic's 108, hidden 64), one thread. Run with
//! `cargo run --release -p chorus-nn --example ln_shapes`; compare interleaved runs on a
//! shared VM.
use chorus_nn::math::{layer_norm_rows, layer_norm_rows_backward};
use std::time::Instant;
fn main() {
    let rows = 25_000;
    for c in [27usize, 64, 108] {
        let x: Vec<f32> = (0..rows * c)
            .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
            .collect();
        let gy: Vec<f32> = (0..rows * c)
            .map(|i| ((i * 104729) % 997) as f32 * 1e-3 - 0.5)
            .collect();
        let w: Vec<f32> = (0..c).map(|i| 1.0 + i as f32 * 0.01).collect();
        let b: Vec<f32> = (0..c).map(|i| i as f32 * 0.01).collect();
        let mut y = vec![0.0f32; rows * c];
        let mut st = vec![0.0f32; 2 * rows];
        let mut gx = vec![0.0f32; rows * c];
        let (mut gw, mut gb) = (vec![0.0f32; c], vec![0.0f32; c]);
        let reps = 30;
        let mut best_f = f64::MAX;
        let mut best_b = f64::MAX;
        for _ in 0..reps {
            let t = Instant::now();
            layer_norm_rows(&x, &w, &b, 1e-5, &mut y, &mut st);
            best_f = best_f.min(t.elapsed().as_secs_f64());
            let t = Instant::now();
            layer_norm_rows_backward(&x, &gy, &w, &st, Some(&mut gx), false, &mut gw, &mut gb);
            best_b = best_b.min(t.elapsed().as_secs_f64());
        }
        let mb = (rows * c * 4) as f64 / 1e6;
        println!(
            "c {c:4}: forward {:.3} ms ({:.1} GB/s r+w), backward {:.3} ms ({:.1} GB/s, x gy gx r+w)  [{}]",
            best_f * 1e3,
            2.0 * mb / best_f / 1e3,
            best_b * 1e3,
            4.0 * mb / best_b / 1e3,
            gx[rows * c / 2] + gw[0] + y[5]
        );
    }
}
