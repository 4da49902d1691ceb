//! Run folders: `chorus train` writes the resolved config, seed, commit and machine
//! (`run.json`), one CSV row per training episode (`episodes.csv`) and per evaluation
//! (`eval.csv`), atomic checkpoints (`checkpoint.bin`, `model.safetensors`) and, at the end,
//! `result.json`. A run killed at any moment resumes from its last checkpoint and ends with the
//! same CSVs as an uninterrupted run: the CSVs are truncated back to their length at that
//! checkpoint, and everything random continues from the checkpointed generators.

use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use chorus_env::Env;
use chorus_learn::{EpisodeStats, LearnError};
use serde::{Deserialize, Serialize};

use crate::config::{Config, Success};
use crate::trainer::{AnyState, AnyStateRef, AnyTrainer};

/// Header of `episodes.csv`.
pub const EPISODES_HEADER: &str = "step,episode,return_ext,return_int,length,success";
/// Header of `eval.csv`.
pub const EVAL_HEADER: &str = "step,return_mean,return_std,success_rate";
/// Header of `eval.csv` for language agents: the exact-match ratio of their generated
/// messages against the oracle's is added.
pub const EVAL_HEADER_LANG: &str = "step,return_mean,return_std,success_rate,message_accuracy";
/// Header of `updates.csv` (MAPPO runs: one row per update).
pub const UPDATES_HEADER: &str = "step,update,episodes,return_mean,length_mean,success_rate,captures_mean,return_int_mean,message_exact,message_token_accuracy,eps,actor_loss,value_loss,entropy,clip_loss,capt_loss,w_actor,w_value,w_clip,w_capt,grad_norm,clip_frac,lr_scale,int_rnd_loss,int_e3b_loss,sample_message";
/// Per-agent return columns of `updates.csv`, before `sample_message`: `return_agent_0`, ….
pub const UPDATES_AGENT_COLUMN: &str = "return_agent_";

/// Bookkeeping stored with each checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Meta {
    version: u32,
    episodes_csv_len: u64,
    eval_csv_len: u64,
    updates_csv_len: u64,
    next_eval: u64,
    next_checkpoint: u64,
    evals_done: u64,
}

#[derive(Serialize)]
struct CheckpointOut<'a> {
    meta: &'a Meta,
    trainer: AnyStateRef<'a>,
}

#[derive(Deserialize)]
struct CheckpointIn {
    meta: Meta,
    trainer: AnyState,
}

/// 2: the trainer state is tagged by learner family (MAPPO added); 3: the language dataset and
/// per-agent returns; 4: MAPPO's intrinsic modules and each copy's episodic state.
const CHECKPOINT_VERSION: u32 = 4;

/// What `run.json` records.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunInfo {
    /// The resolved config (defaults filled in).
    pub config: Config,
    /// Display name of the algorithm (`qmix+jim`, …).
    pub algorithm: String,
    /// `ENV/PRESET`.
    pub setting: String,
    /// Run seed.
    pub seed: u64,
    /// Git commit Chorus was built from.
    pub commit: String,
    /// CPU model, cores and OS of the machine.
    pub machine: String,
    /// Chorus version.
    pub version: String,
}

/// What `result.json` records at the end of a run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunResult {
    /// Frames trained.
    pub frames: u64,
    /// Frames per second of the whole loop in the last process (start-up excluded).
    pub steps_per_s: f64,
    /// Seconds of that process' loop.
    pub wall_s: f64,
    /// Updates done by that process.
    pub updates: u64,
    /// Seconds spent in updates by that process.
    pub update_s: f64,
    /// GEMM GFLOP/s of the updates (analytic flop count / update time).
    pub update_gflops: f64,
    /// The last evaluation.
    pub final_return: f64,
    /// Success rate of the last evaluation.
    pub final_success_rate: f64,
}

/// Options of [`train`].
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Show a progress bar (stderr).
    pub progress: bool,
    /// Stop after this many frames of this process (tests of resume), then return.
    pub stop_after: Option<u64>,
}

/// The machine, as one line.
pub fn machine() -> String {
    let cpu = fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{cpu}, {cores} cores, {}", std::env::consts::OS)
}

/// The git commit this binary was built from.
pub fn commit() -> &'static str {
    option_env!("CHORUS_COMMIT").unwrap_or("unknown")
}

/// The `ENV/PRESET` name of a config.
pub fn setting_of(cfg: &Config) -> Result<String> {
    let preset = match &cfg.env.preset {
        Some(p) => p.clone(),
        None => chorus_zoo::presets(&cfg.env.name)?
            .first()
            .map(|p| p.to_string())
            .unwrap_or_default(),
    };
    Ok(format!("{}/{}", cfg.env.name, preset))
}

/// Builds the config's environment.
pub fn make_env(cfg: &Config) -> Result<Box<dyn Env>> {
    let overrides = cfg.env_overrides();
    chorus_zoo::make_with(&cfg.env.name, cfg.env.preset.as_deref(), overrides.as_ref())
        .with_context(|| {
            format!(
                "building environment `{}` from `[env]` (env.name, env.preset, env.config)",
                cfg.env.name
            )
        })
}

/// Seed of evaluation episode `k` of evaluation number `index` (independent of training).
pub fn eval_seed(run_seed: u64, index: u64, k: usize) -> u64 {
    let mut s = run_seed ^ 0xe7a1_5eed_0000_0000 ^ (index << 20) ^ k as u64;
    chorus_rng::splitmix64(&mut s)
}

/// Greedy evaluation: `(mean, std, success rate, mean message accuracy)` of `episodes`
/// episodes (the accuracy is NaN for agents without a language).
pub fn evaluate(
    trainer: &mut AnyTrainer,
    env: &mut dyn Env,
    run_seed: u64,
    index: u64,
    episodes: usize,
    success: Success,
) -> (f64, f64, f64, f64) {
    let stats: Vec<EpisodeStats> = (0..episodes)
        .map(|k| trainer.evaluate(env, eval_seed(run_seed, index, k)))
        .collect();
    let rets: Vec<f64> = stats.iter().map(|s| s.return_ext).collect();
    let (m, sd) = crate::stats::mean_std(&rets);
    let sr = stats.iter().filter(|s| success.judge(s)).count() as f64 / episodes as f64;
    let acc = stats.iter().map(|s| s.message_accuracy).sum::<f64>() / episodes as f64;
    (m, sd, sr, acc)
}

struct Csv {
    w: BufWriter<File>,
}

impl Csv {
    fn open(path: &Path, header: &str, truncate_to: Option<u64>) -> Result<Csv> {
        let f = match truncate_to {
            None => {
                let mut f =
                    File::create(path).with_context(|| format!("creating {}", path.display()))?;
                writeln!(f, "{header}")?;
                f
            }
            Some(len) => {
                let f = OpenOptions::new()
                    .read(true)
                    .write(true)
                    .open(path)
                    .with_context(|| format!("opening {}", path.display()))?;
                let have = f.metadata()?.len();
                if have < len {
                    bail!(
                        "{} holds {have} bytes where the checkpoint recorded {len}: the file was cut after the checkpoint, so the run cannot be continued exactly",
                        path.display()
                    );
                }
                f.set_len(len)?;
                let mut f = f;
                use std::io::Seek;
                f.seek(std::io::SeekFrom::End(0))?;
                f
            }
        };
        Ok(Csv {
            w: BufWriter::new(f),
        })
    }

    fn len(&mut self) -> Result<u64> {
        self.w.flush()?;
        self.w.get_ref().sync_data()?;
        Ok(self.w.get_ref().metadata()?.len())
    }
}

/// Writes `value` as pretty JSON to `path`, atomically (a reader sees the old file or the
/// whole new one).
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    chorus_nn::io::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Reads a run folder's `run.json`.
pub fn read_info(dir: &Path) -> Result<RunInfo> {
    let p = dir.join("run.json");
    let text = fs::read_to_string(&p).with_context(|| {
        format!(
            "{} is not a run folder (no readable run.json)",
            dir.display()
        )
    })?;
    let info: RunInfo =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
    // a hand-edited run.json gets the checks `chorus train` gives a config file
    info.config.validate(&format!("{} (config)", p.display()))?;
    Ok(info)
}

/// Restores the trainer of a run folder from its checkpoint (for `eval`/`render`).
pub fn load_trainer(dir: &Path) -> Result<(RunInfo, AnyTrainer)> {
    let info = read_info(dir)?;
    let mut trainer = crate::trainer::build(&info.config)?;
    let ck = read_checkpoint(dir)?;
    trainer
        .restore(ck.trainer)
        .with_context(|| format!("{}", dir.join("checkpoint.bin").display()))?;
    Ok((info, trainer))
}

/// `run.init_from`: the networks of the run in `src` start `trainer`.
fn init_from(trainer: &mut AnyTrainer, src: &Path) -> Result<()> {
    let ctx = || format!("run.init_from = {:?}", src.display().to_string());
    let (_, from) = load_trainer(src).with_context(ctx)?;
    trainer.init_from(&from).with_context(ctx)?;
    tracing::info!(from = %src.display(), "networks initialised from a trained run");
    Ok(())
}

fn read_checkpoint(dir: &Path) -> Result<CheckpointIn> {
    let p = dir.join("checkpoint.bin");
    let bytes = fs::read(&p).with_context(|| format!("reading checkpoint {}", p.display()))?;
    // the version leads (`Meta.version`, a little-endian u32), so an older layout is named as
    // such instead of failing somewhere inside the trainer state
    if let Some(v) = bytes.get(..4) {
        let v = u32::from_le_bytes([v[0], v[1], v[2], v[3]]);
        if v != CHECKPOINT_VERSION {
            bail!(
                "{}: checkpoint version {v} (this build reads {CHECKPOINT_VERSION}; the run was written by another Chorus version)",
                p.display()
            );
        }
    }
    bincode::deserialize(&bytes)
        .with_context(|| format!("{} is not a Chorus checkpoint", p.display()))
}

/// Trains `cfg` into `dir` (a new folder, or an existing run when `resume`).
pub fn train(
    cfg: Option<Config>,
    dir: &Path,
    resume: bool,
    opts: &TrainOptions,
) -> Result<RunResult> {
    let (cfg, info) = if resume {
        let info = read_info(dir)?;
        (info.config.clone(), None)
    } else {
        let cfg = cfg.context("a config is needed for a new run")?;
        if dir.join("run.json").exists() {
            bail!(
                "{} already holds a run: continue it with `chorus train --resume {}` or choose another --out",
                dir.display(),
                dir.display()
            );
        }
        let info = RunInfo {
            algorithm: cfg.algorithm_name(),
            setting: setting_of(&cfg)?,
            seed: cfg.run.seed,
            commit: commit().to_string(),
            machine: machine(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            config: cfg.clone(),
        };
        (cfg, Some(info))
    };
    let success = cfg
        .success_rule()
        .map_err(|m| anyhow::anyhow!("run.success: {m}"))?;
    // Everything is built before a new run's folder is created, so a bad setting leaves
    // nothing behind.
    let mut eval_env = make_env(&cfg)?;
    let mut trainer = crate::trainer::build(&cfg)?;
    let from_checkpoint = resume && dir.join("checkpoint.bin").exists();
    if !from_checkpoint && !cfg.run.init_from.is_empty() {
        // a new run, or one killed before its first checkpoint (which starts from scratch)
        init_from(&mut trainer, Path::new(&cfg.run.init_from))?;
    }
    let info = match info {
        Some(info) => {
            fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            write_json(&dir.join("run.json"), &info)?;
            info
        }
        None => read_info(dir)?,
    };
    let ckpt_every = if cfg.run.checkpoint_every == 0 {
        u64::MAX
    } else {
        cfg.run.checkpoint_every
    };
    let lang = matches!(trainer, AnyTrainer::On(_)) && cfg.algo.comm.has_language();
    let eval_header = if lang { EVAL_HEADER_LANG } else { EVAL_HEADER };
    let on_policy = matches!(trainer, AnyTrainer::On(_));
    let (mut episodes_csv, mut eval_csv, mut meta) = if from_checkpoint {
        let ck = read_checkpoint(dir)?;
        trainer
            .restore(ck.trainer)
            .with_context(|| format!("{}", dir.join("checkpoint.bin").display()))?;
        let m = ck.meta;
        (
            Csv::open(
                &dir.join("episodes.csv"),
                EPISODES_HEADER,
                Some(m.episodes_csv_len),
            )?,
            Csv::open(&dir.join("eval.csv"), eval_header, Some(m.eval_csv_len))?,
            m,
        )
    } else {
        // a new run, or one killed before its first checkpoint: start from scratch
        let meta = Meta {
            version: CHECKPOINT_VERSION,
            episodes_csv_len: 0,
            eval_csv_len: 0,
            updates_csv_len: 0,
            next_eval: cfg.run.eval_every,
            next_checkpoint: ckpt_every,
            evals_done: 0,
        };
        (
            Csv::open(&dir.join("episodes.csv"), EPISODES_HEADER, None)?,
            Csv::open(&dir.join("eval.csv"), eval_header, None)?,
            meta,
        )
    };
    tracing::info!(
        dir = %dir.display(),
        algorithm = %info.algorithm,
        setting = %info.setting,
        seed = cfg.run.seed,
        frames = cfg.run.frames,
        from = trainer.frames(),
        "training"
    );
    let total = cfg.run.frames;
    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(total);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} frames {per_sec} {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        b.set_position(trainer.frames());
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut last_eval = (f64::NAN, 0.0, 0.0, f64::NAN);
    if from_checkpoint && trainer.frames() >= total {
        if dir.join("result.json").is_file() {
            bar.finish_and_clear();
            bail!(
                "{} is complete ({} of {total} frames): `chorus eval {}` evaluates it; to train it longer, raise `run.frames` in its run.json",
                dir.display(),
                trainer.frames(),
                dir.display()
            );
        }
        // killed between the final checkpoint and result.json: the final evaluation is the
        // last row of eval.csv
        last_eval = last_eval_row(&dir.join("eval.csv"))?;
    }
    let start_frames = trainer.frames();
    let started = Instant::now();
    let mut recent: std::collections::VecDeque<f64> = std::collections::VecDeque::new();
    let mut updates_csv = if on_policy {
        let keep = (meta.updates_csv_len > 0).then_some(meta.updates_csv_len);
        Some(Csv::open(
            &dir.join("updates.csv"),
            &updates_header(match &trainer {
                AnyTrainer::On(t) => t.spec().n_agents,
                AnyTrainer::Off(_) => 0,
            }),
            keep,
        )?)
    } else {
        None
    };
    let mut done: Vec<EpisodeStats> = Vec::new();
    let mut shown = 20;
    let checkpoint = |trainer: &AnyTrainer,
                      meta: &mut Meta,
                      episodes_csv: &mut Csv,
                      eval_csv: &mut Csv,
                      updates_csv: &mut Option<Csv>|
     -> Result<()> {
        meta.episodes_csv_len = episodes_csv.len()?;
        meta.eval_csv_len = eval_csv.len()?;
        if let Some(u) = updates_csv {
            meta.updates_csv_len = u.len()?;
        }
        let bytes = bincode::serialize(&CheckpointOut {
            meta,
            trainer: trainer.state(),
        })?;
        chorus_nn::io::write_atomic(&dir.join("checkpoint.bin"), &bytes)?;
        chorus_nn::io::save(trainer.params(), dir.join("model.safetensors"))?;
        tracing::info!(frames = trainer.frames(), "checkpoint");
        Ok(())
    };
    while trainer.frames() < total {
        if let Some(stop) = opts.stop_after {
            if trainer.frames() - start_frames >= stop {
                bar.finish_and_clear();
                bail!("stopped after {stop} frames (stop_after)");
            }
        }
        done.clear();
        match trainer.train_chunk(&mut done) {
            Ok(()) => {}
            Err(e @ LearnError::NonFinite { .. }) => {
                bar.finish_and_clear();
                if dir.join("checkpoint.bin").exists() {
                    bail!(
                        "{e}; the last good checkpoint is kept in {} (resume with `chorus train --resume`)",
                        dir.display()
                    );
                }
                bail!(
                    "{e}, before the first checkpoint of {}: change the settings (a smaller learning rate or intrinsic weight, a larger optimiser epsilon) and start again",
                    dir.display()
                );
            }
            Err(e) => return Err(e.into()),
        };
        for st in &done {
            writeln!(
                episodes_csv.w,
                "{},{},{},{},{},{}",
                st.step,
                st.episode,
                st.return_ext,
                st.return_int,
                st.length,
                success.judge(st) as u8
            )?;
            recent.push_back(st.return_ext);
            if recent.len() > 100 {
                recent.pop_front();
            }
            shown += 1;
        }
        if let (Some(u), AnyTrainer::On(t)) = (&mut updates_csv, &trainer) {
            write_update_row(&mut u.w, t, &done, success)?;
        }
        bar.set_position(trainer.frames());
        if shown >= 20 && !recent.is_empty() {
            shown = 0;
            let m = recent.iter().sum::<f64>() / recent.len() as f64;
            bar.set_message(format!("return(100 ep) {m:.2} {}", trainer.status()));
        }
        let finished = trainer.frames() >= total;
        if trainer.frames() >= meta.next_eval || finished {
            last_eval = evaluate(
                &mut trainer,
                eval_env.as_mut(),
                cfg.run.seed,
                meta.evals_done,
                cfg.run.eval_episodes,
                success,
            );
            write!(
                eval_csv.w,
                "{},{},{},{}",
                trainer.frames(),
                last_eval.0,
                last_eval.1,
                last_eval.2
            )?;
            if lang {
                write!(eval_csv.w, ",{}", last_eval.3)?;
            }
            writeln!(eval_csv.w)?;
            eval_csv.w.flush()?;
            meta.evals_done += 1;
            while meta.next_eval <= trainer.frames() {
                meta.next_eval += cfg.run.eval_every;
            }
        }
        if trainer.frames() >= meta.next_checkpoint || finished {
            while meta.next_checkpoint <= trainer.frames() {
                meta.next_checkpoint = meta.next_checkpoint.saturating_add(ckpt_every);
            }
            checkpoint(
                &trainer,
                &mut meta,
                &mut episodes_csv,
                &mut eval_csv,
                &mut updates_csv,
            )?;
        }
    }
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();
    let done_here = trainer.frames() - start_frames;
    let (updates_here, update_seconds, flops_per) = trainer.update_work(&cfg);
    let flops = flops_per * updates_here as f64;
    let result = RunResult {
        frames: trainer.frames(),
        steps_per_s: if wall > 0.0 {
            done_here as f64 / wall
        } else {
            0.0
        },
        wall_s: wall,
        updates: updates_here,
        update_s: update_seconds,
        update_gflops: if update_seconds > 0.0 {
            flops / update_seconds / 1e9
        } else {
            0.0
        },
        final_return: last_eval.0,
        final_success_rate: last_eval.2,
    };
    if done_here > 0 || !dir.join("result.json").exists() {
        write_json(&dir.join("result.json"), &result)?;
    }
    Ok(result)
}

/// `(mean, std, success rate, message accuracy)` of the last row of an `eval.csv`.
fn last_eval_row(path: &Path) -> Result<(f64, f64, f64, f64)> {
    let text = fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let row = text
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .last()
        .with_context(|| format!("{} has no evaluation", path.display()))?;
    let v: Vec<f64> = row
        .split(',')
        .map(|x| x.trim().parse().unwrap_or(f64::NAN))
        .collect();
    let at = |i: usize| v.get(i).copied().unwrap_or(f64::NAN);
    Ok((at(1), at(2), at(3), at(4)))
}

/// The header of `updates.csv` for `n` agents: [`UPDATES_HEADER`] with one
/// `return_agent_i` column per agent inserted before `sample_message`.
pub fn updates_header(n: usize) -> String {
    let base = UPDATES_HEADER.trim_end_matches(",sample_message");
    let mut h = base.to_string();
    for i in 0..n {
        h.push_str(&format!(",{UPDATES_AGENT_COLUMN}{i}"));
    }
    h.push_str(",sample_message");
    h
}

/// One `updates.csv` row: the rollout's finished episodes, message accuracy, ε, every loss
/// and its dynamic weight, and a sample of the messages as text.
fn write_update_row(
    w: &mut impl Write,
    t: &chorus_learn::onpolicy::OnPolicyTrainer,
    done: &[EpisodeStats],
    success: Success,
) -> Result<()> {
    let Some(u) = t.last_update else {
        return Ok(());
    };
    let k = done.len().max(1) as f64;
    let ret = done.iter().map(|e| e.return_ext).sum::<f64>() / k;
    let len = done.iter().map(|e| e.length as f64).sum::<f64>() / k;
    let sr = done.iter().filter(|e| success.judge(e)).count() as f64 / k;
    let ret_int = if t.intrinsic.is_some() {
        done.iter().map(|e| e.return_int).sum::<f64>() / k
    } else {
        f64::NAN
    };
    let (rnd, e3b) = match t.last_intrinsic_loss {
        Some(l) => (l.rnd, l.e3b),
        None => (f32::NAN, f32::NAN),
    };
    let acc = t.last_accuracy;
    let (ex, tok) = if acc.messages > 0 {
        (acc.exact_ratio(), acc.token_accuracy())
    } else {
        (f64::NAN, f64::NAN)
    };
    writeln!(
        w,
        "{},{},{},{ret},{len},{sr},{},{ret_int},{ex},{tok},{},{},{},{},{},{},{},{},{},{},{},{},{},{rnd},{e3b},{},\"{}\"",
        t.frames(),
        t.learner.updates(),
        done.len(),
        t.captures,
        t.eps,
        u.actor_loss,
        u.value_loss,
        u.entropy,
        u.clip_loss,
        u.capt_loss,
        u.weights[0],
        u.weights[1],
        u.weights[2],
        u.weights[3],
        u.grad_norm,
        u.clip_frac,
        u.lr_scale,
        t.agent_returns
            .iter()
            .map(|r| r.to_string())
            .collect::<Vec<_>>()
            .join(","),
        t.sample_messages().replace('"', "'")
    )?;
    Ok(())
}

/// The run folders below `dir` (any depth), sorted.
pub fn find_runs(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        if d.join("run.json").is_file() {
            out.push(d);
            continue;
        }
        if let Ok(rd) = fs::read_dir(&d) {
            for e in rd.flatten() {
                if e.path().is_dir() {
                    stack.push(e.path());
                }
            }
        }
    }
    out.sort();
    out
}
