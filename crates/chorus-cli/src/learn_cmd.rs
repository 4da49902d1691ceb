//! `train`, `eval`, `render` and `experiment`: thin commands over `chorus-exp`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use chorus_env::Env;
use chorus_exp::config::Config;
use chorus_exp::experiment::{self, ExperimentOptions};
use chorus_exp::run::{self, TrainOptions};
use clap::Args;

/// `chorus train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Run config (TOML, see `configs/`). Not needed with `--resume`.
    #[arg(required_unless_present = "resume")]
    pub config: Option<PathBuf>,
    /// Override a config key, e.g. `--set algo.name=vdn --set value.lr=5e-4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Run folder (default: `runs/<config stem>-<algorithm>-seed<seed>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "sets", "out"])]
    pub resume: Option<PathBuf>,
    /// No progress bar and only warnings on stderr (experiment children).
    #[arg(long)]
    pub quiet: bool,
}

/// `chorus eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Run folder.
    pub dir: PathBuf,
    /// Greedy episodes.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Seed of the first episode's start state.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// `chorus team`.
#[derive(Args, Debug)]
pub struct TeamArgs {
    /// Run folders of one MAPPO variant and task (the thesis: the four best runs).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Team compositions, one letter per agent, each letter a different run
    /// (the thesis' Table 5.2: AAAA,AAAB,AABB,AABC,ABCD).
    #[arg(long, value_delimiter = ',', required = true)]
    pub composition: Vec<String>,
    /// Random teams per composition (the thesis: 1000).
    #[arg(long, default_value_t = 100)]
    pub teams: usize,
    /// Greedy episodes per team (the thesis: 250).
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Seed of the team draws; team t's episodes start from seeds SEED + t·EPISODES + j.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the report (every team's score) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `chorus team RUN…`.
pub fn team(a: &TeamArgs) -> Result<()> {
    let o = chorus_exp::team::TeamOptions {
        compositions: a.composition.clone(),
        teams: a.teams,
        episodes: a.episodes,
        seed: a.seed,
    };
    let r = chorus_exp::team::team_eval(&a.runs, &o)?;
    out!(
        "{} on {}: {} runs, {} teams × {} greedy episodes per composition",
        r.algorithm,
        r.setting,
        r.runs.len(),
        r.teams,
        r.episodes
    );
    for c in &r.compositions {
        out!("{} {:.3} ± {:.3}", c.composition, c.mean, c.std);
    }
    if let Some(p) = &a.json {
        run::write_json(p, &r)?;
    }
    Ok(())
}

/// `chorus interact`.
#[derive(Args, Debug)]
pub struct InteractArgs {
    /// Run folder of language agents on Predator-Prey (the thesis: 2 agents on 15×15).
    pub dir: PathBuf,
    /// The message, in the task's words (e.g. "Prey North West").
    #[arg(long)]
    pub message: String,
    /// Steps after the message (the thesis: 5).
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Episodes per condition.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// Seed of the episodes and of the sampled actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `chorus interact DIR --message …`.
pub fn interact(a: &InteractArgs) -> Result<()> {
    let o = chorus_exp::interact::InteractOptions {
        message: a.message.clone(),
        steps: a.steps,
        episodes: a.episodes,
        seed: a.seed,
    };
    let r = chorus_exp::interact::interact(&a.dir, &o)?;
    out!(
        "{} on {}: message \"{}\", {} episodes × {} steps per condition; mean action probabilities",
        r.algorithm,
        r.setting,
        r.message,
        a.episodes,
        a.steps
    );
    out!("{:<10} {}", "condition", r.actions.join(" "));
    for c in &r.conditions {
        let f: Vec<String> = c.probabilities.iter().map(|x| format!("{x:.4}")).collect();
        out!("{:<10} {}", c.condition, f.join(" "));
    }
    if let Some(p) = &a.json {
        run::write_json(p, &r)?;
    }
    Ok(())
}

/// `chorus render`.
#[derive(Args, Debug)]
pub struct RenderRunArgs {
    /// Run folder.
    pub dir: PathBuf,
    /// Output GIF.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Seed of the episode's start state.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frame delay in milliseconds.
    #[arg(long, default_value_t = 150)]
    pub delay_ms: u32,
}

/// `chorus experiment`.
#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// Experiment name (`configs/NAME.toml`, e.g. `fig4.5`) or path.
    pub name: String,
    /// Budget: `quick` or `full` (or any the file defines).
    #[arg(long, default_value = "quick")]
    pub budget: String,
    /// Seeds per (algorithm, setting) (default: the file's).
    #[arg(long)]
    pub seeds: Option<usize>,
    /// First seed.
    #[arg(long, default_value_t = 1)]
    pub first_seed: u64,
    /// Parallel training processes.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Only these settings, `ENV/PRESET,...`.
    #[arg(long, value_delimiter = ',')]
    pub settings: Option<Vec<String>>,
    /// Only these algorithms, `qmix,qmix+jim,...`.
    #[arg(long, value_delimiter = ',')]
    pub algorithms: Option<Vec<String>>,
    /// `key.path=value` override for every run (repeatable), applied after the file's own
    /// and before the seed, e.g. `--set value.episode_copies=2`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Output folder (default: `out/<NAME>-<budget>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only rebuild summary and plots from the runs already in the output folder.
    #[arg(long)]
    pub summary_only: bool,
}

/// Standard error that drops what it cannot write: tracing-subscriber reports a failed write
/// with `eprintln!`, which panics when stderr is closed (`chorus train … 2>&1 | head -1`); a
/// training run must finish and write its results whether or not anyone reads its log.
struct LossyStderr;

impl std::io::Write for LossyStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let _ = std::io::stderr().write_all(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        let _ = std::io::stderr().flush();
        Ok(())
    }
}

/// Sets up logging to stderr.
pub fn init_logging(quiet: bool) {
    let level = if quiet {
        tracing::Level::WARN
    } else {
        tracing::Level::INFO
    };
    let _ = tracing_subscriber::fmt()
        .with_writer(|| LossyStderr)
        .with_max_level(level)
        .with_target(false)
        .try_init();
}

/// `chorus train`.
pub fn train(a: &TrainArgs) -> Result<()> {
    init_logging(a.quiet);
    let opts = TrainOptions {
        progress: !a.quiet,
        stop_after: std::env::var("CHORUS_STOP_AFTER_FRAMES")
            .ok()
            .and_then(|v| v.parse().ok()),
    };
    let result = if let Some(dir) = &a.resume {
        run::train(None, dir, true, &opts)?
    } else {
        let path = a.config.as_ref().context("a config file is needed")?;
        let cfg = Config::load(path, &a.sets)?;
        let dir = match &a.out {
            Some(d) => d.clone(),
            None => {
                let stem = path.file_stem().unwrap_or_default().to_string_lossy();
                PathBuf::from("runs").join(format!(
                    "{stem}-{}-seed{}",
                    cfg.algorithm_name(),
                    cfg.run.seed
                ))
            }
        };
        let r = run::train(Some(cfg), &dir, false, &opts)?;
        out!("run folder: {}", dir.display());
        r
    };
    out!(
        "final greedy return {:.3}, success rate {:.2}; updates {:.1} GFLOP/s",
        result.final_return,
        result.final_success_rate,
        result.update_gflops
    );
    out!("steps_per_s {:.0}", result.steps_per_s);
    Ok(())
}

/// `chorus eval`.
pub fn eval(a: &EvalArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if a.episodes > chorus_exp::config::MAX_EVAL_EPISODES {
        bail!(
            "--episodes {}: at most {}",
            a.episodes,
            chorus_exp::config::MAX_EVAL_EPISODES
        );
    }
    let (info, mut trainer) = run::load_trainer(&a.dir)?;
    let success = info
        .config
        .success_rule()
        .map_err(|m| anyhow::anyhow!("run.success: {m}"))?;
    let mut env = run::make_env(&info.config)?;
    let mut rets = Vec::with_capacity(a.episodes);
    let mut wins = 0;
    for k in 0..a.episodes {
        let st = trainer.evaluate(env.as_mut(), a.seed + k as u64);
        rets.push(st.return_ext);
        wins += success.judge(&st) as usize;
    }
    let (m, s) = chorus_exp::stats::mean_std(&rets);
    out!(
        "{} on {} (seed {}, {} frames): {} greedy episodes, return {m:.3} ± {s:.3}, success rate {:.3}",
        info.algorithm,
        info.setting,
        info.seed,
        trainer.frames(),
        a.episodes,
        wins as f64 / a.episodes as f64
    );
    Ok(())
}

/// `chorus render DIR`.
pub fn render(a: &RenderRunArgs) -> Result<()> {
    if a.out.extension().is_none_or(|e| e != "gif") {
        bail!("{}: the output must be a .gif", a.out.display());
    }
    let (info, mut trainer) = run::load_trainer(&a.dir)?;
    let mut env = run::make_env(&info.config)?;
    let spec = env.spec().clone();
    let mut obs = vec![0.0; spec.obs_len()];
    let mut rewards = vec![0.0; spec.n_agents];
    let mut actions = vec![0; spec.n_agents];
    env.reset(a.seed, &mut obs);
    trainer.begin_episode();
    let mut frames = Vec::new();
    let caption = |env: &dyn Env, t: usize, r: f32, ret: f64, msgs: &[String]| {
        let f = env.render();
        let scale = if f.width >= 360 { 2 } else { 1 };
        let mut lines = vec![
            format!("{} {}", info.algorithm, info.setting),
            format!("T {t}  R {r:.2}  RET {ret:.2}"),
        ];
        // each agent's message, as words (language agents)
        lines.extend(msgs.iter().enumerate().map(|(i, m)| {
            let m = if m.is_empty() { "-" } else { m.as_str() };
            format!("A{i}: {}", m.to_uppercase())
        }));
        f.with_caption(&lines, scale)
    };
    // each frame shows a state with the messages the agents send in it
    let (mut ret, mut r) = (0.0, 0.0);
    let mut msgs = Vec::new();
    for t in 0..spec.max_steps {
        msgs = trainer.act_greedy_messages(&obs, spec.obs_stride, &mut actions);
        frames.push(caption(env.as_ref(), t, r, ret, &msgs));
        let o = env.step(&actions, &mut obs, &mut rewards);
        r = o.team_reward;
        ret += r as f64;
        if o.terminated || o.truncated {
            break;
        }
    }
    let blank = vec![String::new(); msgs.len()];
    frames.push(caption(env.as_ref(), frames.len(), r, ret, &blank));
    crate::image::write_gif(&frames, &a.out, a.delay_ms)?;
    out!(
        "wrote {} ({} frames, greedy return {ret:.3})",
        a.out.display(),
        frames.len()
    );
    Ok(())
}

/// `chorus experiment`.
pub fn experiment(a: &ExperimentArgs) -> Result<()> {
    init_logging(false);
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| Path::new("out").join(format!("{}-{}", a.name, a.budget)));
    let opts = ExperimentOptions {
        budget: a.budget.clone(),
        seeds: a.seeds,
        first_seed: a.first_seed,
        jobs: a.jobs,
        settings: a.settings.clone(),
        algorithms: a.algorithms.clone(),
        sets: a.sets.clone(),
        out: out.clone(),
        progress: true,
    };
    let summary = if a.summary_only {
        if !out.is_dir() {
            bail!(
                "{}: no experiment output here (run the experiment without --summary-only first)",
                out.display()
            );
        }
        let path = experiment::locate(&a.name)?;
        let f = experiment::load(&path)?;
        let (_, jobs) = experiment::plan(&path, &f, &opts)?;
        if experiment::check_existing(&jobs, &a.budget)? == 0 {
            bail!(
                "{}: none of the {} planned runs has finished (check --budget, --settings, --algorithms, --seeds); summary.md is left as it was",
                out.display(),
                jobs.len()
            );
        }
        experiment::summarise(&f, &a.budget, &jobs, &out)?
    } else {
        experiment::run_experiment(&a.name, &opts)?
    };
    for g in &summary.groups {
        out!(
            "{:<16} {:<26} optimal {}/{}  final returns [{}]  {:.0} frames/s",
            g.algorithm,
            g.setting,
            g.n_optimal,
            g.n_runs,
            g.runs
                .iter()
                .map(|r| format!("{:.1}", r.final_return))
                .collect::<Vec<_>>()
                .join(", "),
            g.steps_per_s
        );
    }
    out!(
        "summary: {} and {}",
        out.join("summary.md").display(),
        out.join("plots").display()
    );
    Ok(())
}
