//! Prints `NAME MEDIAN_MS` for the issue-3 workloads (all, or those named on the command line),
//! plus the achieved GEMM GFLOP/s of the two updates.
//! Run: `cargo run --release -p chorus-nn --example nn_workloads [qmix ppo act4 act1000]`.

use chorus_nn::workloads::{run_median_ms, PpoUpdate, QmixUpdate};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let names: Vec<&str> = if args.is_empty() {
        vec!["qmix", "ppo", "act4", "act1000"]
    } else {
        args.iter().map(|s| s.as_str()).collect()
    };
    for name in names {
        match run_median_ms(name, 9) {
            Ok(ms) => {
                let flops = match name {
                    "qmix" => Some(QmixUpdate::gemm_flops()),
                    "ppo" => Some(PpoUpdate::gemm_flops()),
                    _ => None,
                };
                match flops {
                    Some(f) => println!(
                        "{name} {ms:.3}   ({:.1} GFLOP/s of GEMM work)",
                        f / ms / 1e6
                    ),
                    None => println!("{name} {ms:.4}"),
                }
            }
            Err(e) => {
                eprintln!("{e}");
                std::process::exit(2);
            }
        }
    }
}
