//! Does RND over the joint observation of the climbing game point at the spike? JIM (thesis
//! eq. 4.8) rests on it: "JIM will reward exploration until all combined positions (x, y) are
//! visited several times" (§4.7.1). The joint observation is the two agents' one-hot positions
//! side by side (two-hot, 2·D values), so a predictor that learns each agent's half separately
//! already predicts a combination it never saw. Results: `docs/results/joint-novelty.md`.
//!
//! Three modes (RND at JIM's climbing sizes: embedding 64, hidden 128, 5 linears, Adam 1e-4;
//! LIM's 32 and 64; batches of 32 episodes × 40 steps):
//! - `density`: visits per joint cell of a uniformly random policy (the thesis' actions and the
//!   authors' loop's, seed-code §1.1: no "stay", a drift of +1/3 cell per step away from the
//!   spike) and of ε-greedy policies heading for the plateau, in the spike's 5 × 5 block;
//! - `holes UPDATES SEED RATE`: RND trained on joint cells drawn uniformly but for a hole visited
//!   at `RATE` times the others' rate — the *joint hole* (the spike's 5 × 5 block, while every
//!   `x` and every `y` is visited), the *marginal hole* (every cell whose `x` is within 2 of the
//!   spike's) and a control without a hole — and the novelty inside against the visited cells';
//! - `policy UPDATES SEED EPS`: JIM's and LIM's modules trained on the ε-greedy plateau
//!   policy's visits, and their novelty at the spike; `policy-plateau-start` the same with every
//!   episode starting on the plateau (experiment `climbing-plateau-start`); with `MAPS_DIR`, heat
//!   maps of JIM's final novelty and of the visits go there.
//!
//! ```sh
//! cargo run --release -p chorus-exp --example joint_novelty -- density
//! cargo run --release -p chorus-exp --example joint_novelty -- holes 10000 1 0
//! cargo run --release -p chorus-exp --example joint_novelty -- policy 10000 1 0.1 [MAPS_DIR]
//! ```

use chorus_learn::intrinsic::rnd::Rnd;
use chorus_rng::Rng;

const D: usize = 40;
/// The spike's cell (`p+_i = D / [4, 5]_i = (10, 8)` for two agents, seed-code §1.1) and the
/// hole's half-width.
const SPIKE: (usize, usize) = (10, 8);
const H: usize = 2;
/// The plateau's cells `p− = (30, 32)`, where a QMIX run that misses the spike settles.
const PLATEAU: [usize; 2] = [30, 32];

fn near(p: usize, c: usize) -> bool {
    p.abs_diff(c) <= H
}

/// Whether joint cell `(x, y)` lies in the spike's `(2H+1) × (2H+1)` block.
fn in_block(x: usize, y: usize) -> bool {
    near(x, SPIKE.0) && near(y, SPIKE.1)
}

const ROWS: usize = 32 * 40;

/// Whether joint cell `(x, y)` lies in a hole.
type InHole = fn(usize, usize) -> bool;

fn two_hot(x: usize, y: usize, out: &mut [f32]) {
    out.fill(0.0);
    out[x] = 1.0;
    out[D + y] = 1.0;
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mode = args.get(1).map_or("density", String::as_str);
    let updates: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3000);
    let seed: u64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1);
    let x: f64 = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(0.0);
    // `policy` modes: a folder for the heat maps of the final novelty and of the visits
    let maps = args.get(5).map(std::path::PathBuf::from);
    match mode {
        "density" => random_policy_density(seed),
        "holes" => holes(updates, seed, x),
        "policy" => plateau_policy(updates, seed, x, false, maps.as_deref()),
        "policy-plateau-start" => plateau_policy(updates, seed, x, true, maps.as_deref()),
        _ => {
            eprintln!("usage: joint_novelty density|holes|policy|policy-plateau-start [UPDATES] [SEED] [HOLE_RATE|EPS]")
        }
    }
}

/// Every joint cell's two-hot observation, row `x·D + y`.
fn all_cells() -> Vec<f32> {
    let inp = 2 * D;
    let mut all = vec![0.0f32; D * D * inp];
    for x in 0..D {
        for y in 0..D {
            two_hot(x, y, &mut all[(x * D + y) * inp..(x * D + y + 1) * inp]);
        }
    }
    all
}

/// RND trained on uniform joint cells but for a hole visited at `rate` times the others' rate.
fn holes(updates: usize, seed: u64, rate: f64) {
    let inp = 2 * D;
    let all = all_cells();
    // (name, cells left out of training, cells whose novelty is measured)
    let holes: [(&str, InHole, InHole); 3] = [
        ("joint hole", in_block, in_block),
        (
            "marginal hole",
            |x, _| near(x, SPIKE.0),
            |x, _| near(x, SPIKE.0),
        ),
        (
            "no hole (control: the joint hole's cells)",
            |_, _| false,
            in_block,
        ),
    ];
    let checkpoints = [0usize, 100, 300, 1000, 3000, 5000, 10000];
    println!("D = {D}, holes of half-width {H} around the spike {SPIKE:?}, hole visit rate {rate}, {ROWS} rows per update, seed {seed}");
    println!("hole | updates | mean RND visited | mean RND in hole (or corner) | ratio | hole cells above the visited cells' 90th percentile");
    for (name, hole, in_hole) in holes {
        let mut rng = Rng::new(seed);
        let mut rnd = Rnd::new(inp, 64, 128, 3, 1e-4, &mut rng).expect("valid RND sizes");
        let mut batch = vec![0.0f32; ROWS * inp];
        let mask = vec![1.0f32; ROWS];
        let mut nov = vec![0.0f32; D * D];
        for u in 0..=updates {
            if checkpoints.contains(&u) || u == updates {
                rnd.novelty_rows(&all, D * D, &mut nov);
                let (mut vis, mut hol) = (Vec::new(), Vec::new());
                for x in 0..D {
                    for y in 0..D {
                        if in_hole(x, y) {
                            hol.push(nov[x * D + y]);
                        } else {
                            vis.push(nov[x * D + y]);
                        }
                    }
                }
                let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
                let mut sorted = vis.clone();
                sorted.sort_by(|a, b| a.total_cmp(b));
                let p90 = sorted[sorted.len() * 9 / 10];
                let above = hol.iter().filter(|&&v| v > p90).count();
                println!(
                    "{name} | {u} | {:.4} | {:.4} | {:.2} | {above}/{}",
                    mean(&vis),
                    mean(&hol),
                    mean(&hol) / mean(&vis),
                    hol.len()
                );
            }
            if u == updates {
                break;
            }
            for r in 0..ROWS {
                let (x, y) = loop {
                    let (x, y) = (rng.index(D), rng.index(D));
                    if !hole(x, y) || rng.bernoulli(rate) {
                        break (x, y);
                    }
                };
                two_hot(x, y, &mut batch[r * inp..(r + 1) * inp]);
            }
            rnd.train(&batch, &mask).expect("finite RND loss");
        }
    }
}

/// One step of agent `i` at `p` under the ε-greedy policy that heads for the plateau.
fn plateau_step(i: usize, p: &mut usize, eps: f64, rng: &mut Rng) {
    let goal = PLATEAU[i];
    let a = if rng.bernoulli(eps) {
        rng.index(3)
    } else if *p < goal {
        0
    } else if *p > goal {
        1
    } else {
        2
    };
    match a {
        0 => *p = (*p + 1).min(D - 1),
        1 => *p = p.saturating_sub(1),
        _ => {}
    }
}

/// JIM's module (two-hot joint input, 64/128) and LIM's (agent 0's one-hot, 32/64) trained on
/// the visits of the ε-greedy plateau policy (32 fresh episodes per update, uniform starts or,
/// with `plateau_start`, every episode from the plateau): how much more novel each finds the
/// spike's cells than the cells it sees on average.
fn plateau_policy(
    updates: usize,
    seed: u64,
    eps: f64,
    plateau_start: bool,
    maps: Option<&std::path::Path>,
) {
    let mut rng = Rng::new(seed);
    let mut jim = Rnd::new(2 * D, 64, 128, 3, 1e-4, &mut rng).expect("valid RND sizes");
    let mut lim = Rnd::new(D, 32, 64, 3, 1e-4, &mut rng).expect("valid RND sizes");
    let all = all_cells();
    let mut local = vec![0.0f32; D * D];
    for x in 0..D {
        local[x * D + x] = 1.0;
    }
    let (mut jb, mut lb) = (vec![0.0f32; ROWS * 2 * D], vec![0.0f32; ROWS * D]);
    let mask = vec![1.0f32; ROWS];
    let mut visits = vec![0u64; D * D];
    let (mut jn, mut ln) = (vec![0.0f32; D * D], vec![0.0f32; D]);
    let checkpoints = [0usize, 100, 300, 1000, 3000, 5000, 10000];
    let starts = if plateau_start {
        "plateau starts"
    } else {
        "uniform starts"
    };
    println!("plateau policy, eps {eps}, {starts}, seed {seed}: novelty at the spike relative to the visit-weighted mean novelty");
    println!("updates | JIM: spike's 5x5 block | JIM: the spike cell | LIM (agent 0): its cells within 2 of 10 | LIM: cell 10 | JIM: block / mean over all 1600 cells | JIM: cells more novel than the block's mean (of 1600)");
    for u in 0..=updates {
        if checkpoints.contains(&u) || u == updates {
            jim.novelty_rows(&all, D * D, &mut jn);
            lim.novelty_rows(&local, D, &mut ln);
            let tot = visits.iter().sum::<u64>().max(1) as f64;
            // Visit-weighted means (uniform before the first update).
            let wj = |c: usize| {
                if u == 0 {
                    1.0 / (D * D) as f64
                } else {
                    visits[c] as f64 / tot
                }
            };
            let jmean: f64 = (0..D * D).map(|c| wj(c) * jn[c] as f64).sum();
            let lmean: f64 = (0..D * D).map(|c| wj(c) * ln[c / D] as f64).sum();
            let block: Vec<usize> = (0..D * D).filter(|&c| in_block(c / D, c % D)).collect();
            let jblock = block.iter().map(|&c| jn[c] as f64).sum::<f64>() / block.len() as f64;
            let lrow = (0..D)
                .filter(|&x| near(x, SPIKE.0))
                .map(|x| ln[x] as f64)
                .sum::<f64>()
                / (2 * H + 1) as f64;
            // Is the spike's block special among the cells the policy rarely visits?
            let uniform = jn.iter().map(|&v| v as f64).sum::<f64>() / (D * D) as f64;
            let above = jn.iter().filter(|&&v| v as f64 > jblock).count();
            println!(
                "{u} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {above}",
                jblock / jmean,
                jn[SPIKE.0 * D + SPIKE.1] as f64 / jmean,
                lrow / lmean,
                ln[SPIKE.0] as f64 / lmean,
                jblock / uniform
            );
        }
        if u == updates {
            if let Some(dir) = maps {
                write_maps(dir, &jn, &visits, eps, starts, updates);
            }
            break;
        }
        let mut r = 0;
        while r < ROWS {
            let mut pos = if plateau_start {
                PLATEAU
            } else {
                [rng.index(D), rng.index(D)]
            };
            for _ in 0..D {
                for (i, p) in pos.iter_mut().enumerate() {
                    plateau_step(i, p, eps, &mut rng);
                }
                visits[pos[0] * D + pos[1]] += 1;
                two_hot(pos[0], pos[1], &mut jb[r * 2 * D..(r + 1) * 2 * D]);
                lb[r * D..(r + 1) * D].fill(0.0);
                lb[r * D + pos[0]] = 1.0;
                r += 1;
            }
        }
        jim.train(&jb, &mask).expect("finite RND loss");
        lim.train(&lb, &mask).expect("finite RND loss");
    }
}

/// Heat maps (agent 0's cell along x, agent 1's along y, as Fig. 4.4) of JIM's final novelty
/// and of log10(1 + visits), into `dir`.
fn write_maps(
    dir: &std::path::Path,
    novelty: &[f32],
    visits: &[u64],
    eps: f64,
    starts: &str,
    updates: usize,
) {
    std::fs::create_dir_all(dir).expect("creating the heat maps' folder");
    let flip = |f: &dyn Fn(usize) -> f64| -> Vec<f64> {
        (0..D * D).map(|k| f((k % D) * D + k / D)).collect()
    };
    let tag = format!("eps{eps}-{}", starts.replace(' ', "-"));
    let nov = flip(&|c| novelty[c] as f64);
    let vis = flip(&|c| (1.0 + visits[c] as f64).log10());
    for (name, title, values) in [
        (
            "novelty",
            format!("JIM novelty, {updates} updates, {starts}"),
            nov,
        ),
        ("visits", format!("log10(1 + visits), {starts}"), vis),
    ] {
        let path = dir.join(format!("joint-{name}-{tag}.png"));
        chorus_exp::plot::heatmap_png(
            &path,
            &title,
            "agent 0's cell",
            "agent 1's cell",
            D,
            D,
            &values,
        )
        .expect("writing a heat map");
        println!("wrote {}", path.display());
    }
}

/// Visits per joint cell (uniform independent starts, `D` steps) relative to the mean cell's,
/// inside the spike's block and at the spike: of a uniformly random policy, with the thesis'
/// actions and with the authors' loop's, and of an ε-greedy policy that heads for the plateau
/// (`p− = (30, 32)`, thesis' actions), where a QMIX run that has not found the spike settles.
fn random_policy_density(seed: u64) {
    let mut rng = Rng::new(seed ^ 0x5eed);
    let policies: [(&str, bool, f64); 5] = [
        ("uniformly random, thesis' actions", false, 1.0),
        ("uniformly random, authors' loop's actions", true, 1.0),
        ("to the plateau, eps 0.3", false, 0.3),
        ("to the plateau, eps 0.1", false, 0.1),
        ("to the plateau, eps 0.01", false, 0.01),
    ];
    for (name, authors, eps) in policies {
        let mut visits = vec![0u64; D * D];
        for _ in 0..200_000 {
            let mut pos = [rng.index(D), rng.index(D)];
            for _ in 0..D {
                for (i, p) in pos.iter_mut().enumerate() {
                    if authors {
                        // index 0 moved −1, indices 1 and 2 both +1 (seed-code §1.1)
                        *p = if rng.index(3) == 0 {
                            p.saturating_sub(1)
                        } else {
                            (*p + 1).min(D - 1)
                        };
                    } else {
                        plateau_step(i, p, eps, &mut rng);
                    }
                }
                visits[pos[0] * D + pos[1]] += 1;
            }
        }
        let mean = visits.iter().sum::<u64>() as f64 / (D * D) as f64;
        let block: Vec<u64> = (0..D * D)
            .filter(|&c| in_block(c / D, c % D))
            .map(|c| visits[c])
            .collect();
        let block_mean = block.iter().sum::<u64>() as f64 / block.len() as f64;
        // The same block's rows and columns apart: is the hole joint or marginal?
        let row: f64 = (0..D * D)
            .filter(|&c| near(c / D, SPIKE.0))
            .map(|c| visits[c] as f64)
            .sum::<f64>()
            / ((2 * H + 1) * D) as f64;
        let col: f64 = (0..D * D)
            .filter(|&c| near(c % D, SPIKE.1))
            .map(|c| visits[c] as f64)
            .sum::<f64>()
            / ((2 * H + 1) * D) as f64;
        let (b, r, c) = (block_mean / mean, row / mean, col / mean);
        println!(
            "{name}: visits in the spike's 5x5 block {b:.3}x the mean cell's (at the spike {:.3}x); agent 0 within 2 of its spike cell {r:.3}x, agent 1 {c:.3}x; block / (product of the two) {:.2}",
            visits[SPIKE.0 * D + SPIKE.1] as f64 / mean,
            b / (r * c)
        );
    }
}
