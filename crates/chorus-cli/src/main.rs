//! `chorus`: the command-line front end. Thin commands over the crates; every error reaches
//! `main` as an `anyhow::Error` and is printed as one line on stderr with a non-zero exit.

/// Prints a line to stdout; a closed pipe (`chorus env list | head -1`) ends the program
/// quietly instead of panicking, other write errors are returned.
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        if let Err(e) = writeln!(std::io::stdout(), $($t)*) {
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                std::process::exit(0);
            }
            return Err(anyhow::Error::from(e).context("writing to stdout"));
        }
    }};
}

/// `eprintln!` that ignores a closed or failing stderr (`chorus … 2>&1 | head` must not panic
/// once the reader has gone; the message has nowhere to go).
macro_rules! err_out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($t)*);
    }};
}

mod bench;
mod episode;
mod image;
mod learn_cmd;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

/// Chorus: cooperative multi-agent reinforcement learning.
#[derive(Parser, Debug)]
#[command(name = "chorus", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Environments: list, roll out, render and benchmark them.
    #[command(subcommand)]
    Env(EnvCommand),
    /// The newcomer's first run: renders a Predator-Prey episode (thesis §5.5.1) as a GIF with
    /// the oracle's sentences, then benchmarks a batch of 1000 simple_spread copies.
    Demo(DemoArgs),
    /// Benchmarks of the learning stack.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Trains one run from a TOML config into a run folder (or resumes one).
    Train(learn_cmd::TrainArgs),
    /// Greedy evaluation of a run folder's last checkpoint.
    Eval(learn_cmd::EvalArgs),
    /// Draws a greedy episode of a run folder's last checkpoint as a GIF.
    Render(learn_cmd::RenderRunArgs),
    /// Runs a named experiment (configs/NAME.toml): every algorithm, setting and seed, then
    /// summary.json, summary.md and plots.
    Experiment(learn_cmd::ExperimentArgs),
    /// Zero-shot teaming (thesis §5.5.3, Table 5.2): teams mixing the agents of several MAPPO
    /// runs of one variant, evaluated on greedy episodes.
    Team(learn_cmd::TeamArgs),
    /// Interaction (thesis §5.5.4, Fig. 5.8): a human message sent to a trained team of
    /// language agents in an empty Predator-Prey map, and the actions they take.
    Interact(learn_cmd::InteractArgs),
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Times the network-engine workloads of the networks issue, one line `NAME MEDIAN_MS` each:
    /// `qmix` (a full QMIX update), `ppo` (a PPO minibatch update), `act4` and `act1000` (one
    /// GRU acting step at batch 4 and 1000).
    Nn(BenchNnArgs),
}

#[derive(Args, Debug)]
struct BenchNnArgs {
    /// Workloads to run (default: all four).
    #[arg(value_parser = ["qmix", "ppo", "act4", "act1000"])]
    workloads: Vec<String>,
    /// Timed repetitions per workload after warm-up (at least 7).
    #[arg(long, default_value_t = 15)]
    reps: usize,
}

#[derive(Args, Debug)]
struct DemoArgs {
    /// Folder the GIF is written to.
    #[arg(long, default_value = "out")]
    out: PathBuf,
    /// Seed of the episode.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Subcommand, Debug)]
enum EnvCommand {
    /// Lists every environment and preset with its sizes.
    List(ListArgs),
    /// Plays one episode and writes its JSON trajectory.
    Rollout(RolloutArgs),
    /// Draws a state as PNG, or an episode as an animated GIF.
    Render(RenderArgs),
    /// Measures environment steps per second under uniformly random actions.
    Bench(BenchArgs),
}

#[derive(Args, Debug)]
struct ListArgs {
    /// Print the registry as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// Which environment to build.
#[derive(Args, Debug, Clone)]
pub struct EnvSelect {
    /// Environment name (see `chorus env list`).
    pub env: String,
    /// Preset of the environment (default: the first one listed).
    #[arg(long, short)]
    pub preset: Option<String>,
    /// Configuration overrides as a JSON object, e.g. '{"k": -10}'.
    #[arg(long, value_name = "JSON")]
    pub config: Option<String>,
}

/// Where an episode starts and which actions it takes.
#[derive(Args, Debug, Clone)]
pub struct EpisodeArgs {
    /// Seed of the start state and of the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Start from this explicit state (JSON, the environment's state format).
    #[arg(long, value_name = "FILE")]
    pub state: Option<PathBuf>,
    /// Per-step actions: a JSON list with one list of per-agent action indices per step.
    /// Without it the agents act uniformly at random from the seed.
    #[arg(long, value_name = "FILE")]
    pub actions: Option<PathBuf>,
    /// Number of steps (default: the actions file's length, else the episode limit). The
    /// episode stops early when it terminates or is truncated.
    #[arg(long)]
    pub steps: Option<usize>,
}

#[derive(Args, Debug)]
struct RolloutArgs {
    #[command(flatten)]
    select: EnvSelect,
    #[command(flatten)]
    episode: EpisodeArgs,
    /// Moves of the scripted entities (Predator-Prey's preys), one list per step in the agents'
    /// action numbering.
    #[arg(long, value_name = "FILE")]
    prey_actions: Option<PathBuf>,
    /// Output JSON file.
    #[arg(long, short)]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct RenderArgs {
    #[command(flatten)]
    select: EnvSelect,
    #[command(flatten)]
    episode: EpisodeArgs,
    /// Moves of the scripted entities (Predator-Prey's preys), as for `rollout`.
    #[arg(long, value_name = "FILE")]
    prey_actions: Option<PathBuf>,
    /// Output image: `.png` draws the state after `--steps` steps (default 0), `.gif` animates
    /// the episode.
    #[arg(long, short)]
    out: PathBuf,
    /// GIF frame delay in milliseconds.
    #[arg(long, default_value_t = 150)]
    delay_ms: u32,
    /// Leave out the caption (step, reward, return, oracle sentences) under each frame.
    #[arg(long)]
    no_caption: bool,
}

#[derive(Args, Debug)]
struct BenchArgs {
    #[command(flatten)]
    select: EnvSelect,
    /// Number of environment copies stepped together.
    #[arg(long, short, default_value_t = 1)]
    batch: usize,
    /// Threads the batch is split over.
    #[arg(long, short, default_value_t = 1)]
    threads: usize,
    /// Batch steps to time (each advances all copies); default: about 2M environment steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of the environments and of the pre-generated random actions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Always step on all threads (no adaptive fallback to one thread when that is faster).
    #[arg(long)]
    fixed_threads: bool,
}

/// `chorus demo`: one real episode drawn to a GIF, then one benchmark line.
fn demo(a: &DemoArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out)
        .map_err(|e| anyhow::anyhow!("creating {}: {e}", a.out.display()))?;
    let gif = a.out.join("predator_prey.gif");
    let select = EnvSelect {
        env: "predator_prey".into(),
        preset: Some("thesis-9x9".into()),
        config: None,
    };
    let episode = EpisodeArgs {
        seed: a.seed,
        state: None,
        actions: None,
        steps: None,
    };
    image::render(&select, &episode, None, &gif, 150, true)?;
    let spread = EnvSelect {
        env: "simple_spread".into(),
        preset: None,
        config: None,
    };
    out!("simple_spread, 1000 copies on 2 threads, uniformly random actions:");
    bench::bench(&spread, 1000, 2, Some(2_000), a.seed, true)
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo(a) => demo(&a),
        Command::Train(a) => learn_cmd::train(&a),
        Command::Eval(a) => learn_cmd::eval(&a),
        Command::Team(a) => learn_cmd::team(&a),
        Command::Interact(a) => learn_cmd::interact(&a),
        Command::Render(a) => learn_cmd::render(&a),
        Command::Experiment(a) => learn_cmd::experiment(&a),
        Command::Bench(BenchCommand::Nn(a)) => {
            let all = ["qmix", "ppo", "act4", "act1000"]
                .map(String::from)
                .to_vec();
            let names = if a.workloads.is_empty() {
                all
            } else {
                a.workloads
            };
            for name in names {
                let ms = chorus_nn::workloads::run_median_ms(&name, a.reps)?;
                out!("{name} {ms:.4}");
            }
            Ok(())
        }
        Command::Env(cmd) => match cmd {
            EnvCommand::List(a) => episode::list(a.json),
            EnvCommand::Rollout(a) => {
                episode::rollout(&a.select, &a.episode, a.prey_actions.as_deref(), &a.out)
            }
            EnvCommand::Render(a) => image::render(
                &a.select,
                &a.episode,
                a.prey_actions.as_deref(),
                &a.out,
                a.delay_ms,
                !a.no_caption,
            ),
            EnvCommand::Bench(a) => bench::bench(
                &a.select,
                a.batch,
                a.threads,
                a.steps,
                a.seed,
                !a.fixed_threads,
            ),
        },
    }
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        err_out!("error: {}", one_line(&e));
        std::process::exit(1);
    }
}

/// The error and its causes on one line, joined by ": ", leaving out a cause whose text the
/// message before it already ends with (our error types name their I/O cause in their own
/// message, which anyhow's `{:#}` would print a second time).
fn one_line(e: &anyhow::Error) -> String {
    let mut msg = String::new();
    for cause in e.chain() {
        let text = cause.to_string().replace('\n', " ");
        if msg.ends_with(&text) {
            continue;
        }
        if !msg.is_empty() {
            msg.push_str(": ");
        }
        msg.push_str(&text);
    }
    msg
}
