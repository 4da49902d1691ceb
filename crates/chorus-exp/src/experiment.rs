//! Named experiments (one per thesis figure, `configs/NAME.toml`): every (algorithm, setting,
//! seed) run as a `chorus train` child process, up to `jobs` at once, then `summary.json`,
//! `summary.md` and PNG plots in the thesis' style.
//!
//! An experiment folder can be re-run: finished runs (with `result.json`) are kept, runs that
//! were interrupted are resumed from their checkpoints.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::plot::{self, Curve, Strip};
use crate::run::{RunInfo, RunResult};

/// `[experiment]` of an experiment file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentMeta {
    /// Name (the file stem, e.g. `fig4.5`).
    pub name: String,
    /// The thesis figure or table it reproduces.
    pub figure: String,
    /// Thesis section.
    #[serde(default)]
    pub section: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// The run config every job starts from, relative to the experiment file.
    pub base: String,
    /// Another experiment file (relative to this one) whose `[[algorithm]]` list this one
    /// starts from, so that a variant of an experiment (e.g. `fig4.5-authors`) compares
    /// exactly the same algorithms; this file's own `[[algorithm]]` entries replace those of
    /// the same name and append the others.
    #[serde(default)]
    pub algorithms_from: Option<String>,
    /// Settings `ENV/PRESET` run by default.
    pub settings: Vec<String>,
    /// Seeds per (algorithm, setting) by default.
    #[serde(default = "default_seeds")]
    pub seeds: usize,
    /// Run one job at a time on one thread (speed measurements, Fig. 4.13).
    #[serde(default)]
    pub exclusive: bool,
    /// Statistic of the learning-curve plots: `mean-std` (default) or `median-ci95` (the
    /// median with a 95% bootstrap confidence interval, Chapter 5's figures).
    #[serde(default)]
    pub statistic: Statistic,
}

/// How learning curves aggregate runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Statistic {
    /// Mean ± standard deviation.
    #[default]
    #[serde(rename = "mean-std")]
    MeanStd,
    /// Median with a 95% percentile-bootstrap confidence interval.
    #[serde(rename = "median-ci95")]
    MedianCi95,
}

fn default_seeds() -> usize {
    5
}

/// One algorithm of an experiment: a name and the config keys that make it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlgorithmSpec {
    /// Display name (`qmix`, `qmix+jim`, …).
    pub name: String,
    /// `key.path = value` overrides on top of the base config; `{seed}` and `{budget}` in a
    /// value become the job's seed and the budget's name.
    #[serde(default)]
    pub set: toml::Table,
    /// Overrides for this algorithm in one setting only (e.g. LIM's β on placement), applied
    /// last: `[algorithm.per_setting."coordinated_placement/thesis"]`.
    #[serde(default)]
    pub per_setting: BTreeMap<String, toml::Table>,
    /// Overrides for this algorithm under one budget only (e.g. a Frozen-K's K scaled to the
    /// quick budget), applied after `per_setting`: `[algorithm.per_budget.quick]`.
    #[serde(default)]
    pub per_budget: BTreeMap<String, toml::Table>,
}

/// A whole experiment file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    /// What it is.
    pub experiment: ExperimentMeta,
    /// Overrides for every job (`[set]`, e.g. the authors' action mapping of
    /// `fig4.5-authors` on whatever level `--settings` picks), applied first, so that a
    /// budget, setting or algorithm can still override them.
    #[serde(default)]
    pub set: toml::Table,
    /// Overrides per budget (`quick`, `full`): `"run.frames" = 600000`, …
    #[serde(default)]
    pub budget: BTreeMap<String, toml::Table>,
    /// Overrides per setting (`"climbing_grid/2a-c100" = { "run.frames" = 2000000 }`), applied
    /// after the budget's.
    #[serde(default)]
    pub setting: BTreeMap<String, toml::Table>,
    /// The algorithms compared.
    #[serde(default)]
    pub algorithm: Vec<AlgorithmSpec>,
}

/// Options of [`run_experiment`].
#[derive(Clone, Debug)]
pub struct ExperimentOptions {
    /// Budget name (`quick`, `full`, …).
    pub budget: String,
    /// Seeds per group (default: the file's).
    pub seeds: Option<usize>,
    /// First seed (1).
    pub first_seed: u64,
    /// Parallel processes.
    pub jobs: usize,
    /// Only these settings.
    pub settings: Option<Vec<String>>,
    /// Only these algorithms.
    pub algorithms: Option<Vec<String>>,
    /// `key.path=value` overrides for every run, applied after the file's own (budget,
    /// setting, algorithm) and before the seed: `chorus experiment --set`.
    pub sets: Vec<String>,
    /// Output folder.
    pub out: PathBuf,
    /// Show progress.
    pub progress: bool,
}

/// One job of an experiment.
#[derive(Clone, Debug)]
pub struct Job {
    /// Algorithm display name.
    pub algorithm: String,
    /// `ENV/PRESET`.
    pub setting: String,
    /// Seed.
    pub seed: u64,
    /// Run folder.
    pub dir: PathBuf,
    /// `--set` arguments.
    pub sets: Vec<String>,
    /// The resolved `run.frames` (to tell a folder of another budget).
    pub frames: u64,
}

/// Refuses an output folder whose runs were trained at another budget than `jobs` plan: they
/// would be kept (finished) or resumed (unfinished) under the wrong label. Returns how many of
/// `jobs` have finished (`result.json`).
pub fn check_existing(jobs: &[Job], budget: &str) -> Result<usize> {
    let mut finished = 0;
    for j in jobs {
        if !j.dir.join("run.json").is_file() {
            continue;
        }
        let info = crate::run::read_info(&j.dir)?;
        if info.config.run.frames != j.frames {
            bail!(
                "{} was trained for {} frames, the `{budget}` budget plans {}: give the --budget (and --set) it ran with, or another --out",
                j.dir.display(),
                info.config.run.frames,
                j.frames
            );
        }
        finished += j.dir.join("result.json").is_file() as usize;
    }
    Ok(finished)
}

/// Finds `configs/NAME.toml` (or takes a path).
pub fn locate(name: &str) -> Result<PathBuf> {
    let p = Path::new(name);
    if p.extension().is_some_and(|e| e == "toml") && p.is_file() {
        return Ok(p.to_path_buf());
    }
    // a path, not a name: nothing to look for under configs/
    if p.is_absolute() || name.contains(['/', std::path::MAIN_SEPARATOR]) {
        if p.is_dir() {
            bail!("{name} is a folder: give an experiment file (`configs/NAME.toml`) or a name");
        }
        bail!("no experiment file {name}");
    }
    let mut tried = Vec::new();
    for base in ["configs", "../configs", "../../configs"] {
        let c = Path::new(base).join(format!("{name}.toml"));
        if c.is_file() {
            return Ok(c);
        }
        tried.push(c.display().to_string());
    }
    let known: Vec<String> = fs::read_dir("configs")
        .map(|rd| {
            rd.flatten()
                .filter_map(|e| {
                    let t = fs::read_to_string(e.path()).ok()?;
                    let stem = e.path().file_stem()?.to_string_lossy().to_string();
                    t.contains("[experiment]").then_some(stem)
                })
                .collect()
        })
        .unwrap_or_default();
    bail!(
        "no experiment `{name}` (looked for {}); known: {}",
        tried.join(", "),
        if known.is_empty() {
            "none found in ./configs".to_string()
        } else {
            known.join(", ")
        }
    )
}

/// Reads and checks an experiment file.
pub fn load(path: &Path) -> Result<ExperimentFile> {
    load_chain(path, &mut Vec::new())
}

/// [`load`], following `algorithms_from`; `seen` holds the files above `path` in the chain.
fn load_chain(path: &Path, seen: &mut Vec<PathBuf>) -> Result<ExperimentFile> {
    let text = fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let located = |e: toml::de::Error| {
        anyhow::anyhow!(
            "{}: {}",
            path.display(),
            crate::config::toml_error_at(&text, &e)
        )
    };
    let table: toml::Table = text.parse().map_err(located)?;
    if !table.contains_key("experiment")
        && (table.contains_key("env") || table.contains_key("algo"))
    {
        bail!(
            "{} is a run config (it has [env] or [algo], no [experiment]): train it with `chorus train {}`",
            path.display(),
            path.display()
        );
    }
    // deserialised from the text, not the table, so that schema errors keep their line
    let mut f: ExperimentFile = toml::from_str(&text).map_err(located)?;
    for (i, a) in f.algorithm.iter().enumerate() {
        if f.algorithm[..i].iter().any(|b| b.name == a.name) {
            bail!("{}: algorithm `{}` defined twice", path.display(), a.name);
        }
        // the name becomes a folder of the run tree
        let ok = !a.name.is_empty()
            && a.name != "."
            && a.name != ".."
            && a.name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "+-_.".contains(c));
        if !ok {
            bail!(
                "{}: algorithm name `{}`: use letters, digits and `+ - _ .` (it names a folder)",
                path.display(),
                a.name
            );
        }
    }
    if let Some(from) = &f.experiment.algorithms_from {
        let other = path.parent().unwrap_or(Path::new(".")).join(from);
        let key = fs::canonicalize(&other).unwrap_or_else(|_| other.clone());
        if seen.contains(&key) {
            bail!(
                "{}: `experiment.algorithms_from` loops back to {}",
                path.display(),
                other.display()
            );
        }
        seen.push(key);
        let g = load_chain(&other, seen).with_context(|| {
            format!(
                "{}: `experiment.algorithms_from = \"{from}\"`",
                path.display()
            )
        })?;
        let own = std::mem::take(&mut f.algorithm);
        f.algorithm = g.algorithm;
        for a in own {
            match f.algorithm.iter_mut().find(|b| b.name == a.name) {
                Some(b) => *b = a,
                None => f.algorithm.push(a),
            }
        }
    }
    if f.algorithm.is_empty() {
        bail!("{}: no [[algorithm]]", path.display());
    }
    Ok(f)
}

fn to_sets(t: &toml::Table) -> Vec<String> {
    t.iter().map(|(k, v)| format!("{k}={v}")).collect()
}

/// The jobs of an experiment (checks each resolved config).
pub fn plan(path: &Path, f: &ExperimentFile, o: &ExperimentOptions) -> Result<(PathBuf, Vec<Job>)> {
    let base = path
        .parent()
        .unwrap_or(Path::new("."))
        .join(&f.experiment.base);
    let budget = f.budget.get(&o.budget).with_context(|| {
        format!(
            "{}: no budget `{}` (has: {})",
            path.display(),
            o.budget,
            f.budget.keys().cloned().collect::<Vec<_>>().join(", ")
        )
    })?;
    let settings = match &o.settings {
        Some(s) => s.clone(),
        None => f.experiment.settings.clone(),
    };
    if settings.is_empty() {
        bail!(
            "{}: no settings to run (`experiment.settings` is empty)",
            path.display()
        );
    }
    for (i, s) in settings.iter().enumerate() {
        if settings[..i].contains(s) {
            bail!("setting `{s}` is named twice");
        }
    }
    if let Some(names) = &o.algorithms {
        for (i, n) in names.iter().enumerate() {
            if names[..i].contains(n) {
                bail!("algorithm `{n}` is named twice");
            }
        }
    }
    // a per-setting table under a misspelt setting would silently never apply
    let keyed = f.setting.keys().map(|s| ("[setting]", s)).chain(
        f.algorithm
            .iter()
            .flat_map(|a| a.per_setting.keys().map(|s| ("per_setting", s))),
    );
    for (table, s) in keyed {
        let exists = s.split_once('/').is_some_and(|(env, preset)| {
            chorus_zoo::presets(env).is_ok_and(|p| p.contains(&preset))
        });
        if !exists {
            bail!(
                "{}: {table} `{s}` is not an ENV/PRESET setting (`chorus env list` lists them)",
                path.display()
            );
        }
    }
    let algos: Vec<&AlgorithmSpec> = match &o.algorithms {
        Some(names) => {
            let mut v = Vec::new();
            for n in names {
                v.push(f.algorithm.iter().find(|a| &a.name == n).with_context(|| {
                    format!(
                        "{}: no algorithm `{n}` (has: {})",
                        path.display(),
                        f.algorithm
                            .iter()
                            .map(|a| a.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                })?);
            }
            v
        }
        None => f.algorithm.iter().collect(),
    };
    let seeds = o.seeds.unwrap_or(f.experiment.seeds);
    if seeds == 0 {
        match o.seeds {
            Some(_) => bail!("--seeds must be at least 1"),
            None => bail!("{}: `experiment.seeds` must be at least 1", path.display()),
        }
    }
    // seeds go into TOML, whose integers are i64
    if o.first_seed.saturating_add(seeds as u64) > i64::MAX as u64 {
        bail!(
            "--first-seed {} with {seeds} seeds: seeds must stay below {}",
            o.first_seed,
            i64::MAX
        );
    }
    let mut jobs = Vec::new();
    let mut envs_checked = std::collections::HashSet::new();
    for setting in &settings {
        let (env, preset) = setting
            .split_once('/')
            .with_context(|| format!("setting `{setting}` is not ENV/PRESET"))?;
        chorus_zoo::presets(env)
            .ok()
            .filter(|p| p.contains(&preset))
            .with_context(|| format!("setting `{setting}`: no such environment preset"))?;
        // seed-major, so a cut-short experiment has every algorithm at its first seeds
        for k in 0..seeds {
            for a in &algos {
                let seed = o.first_seed + k as u64;
                let mut sets = vec![
                    format!("env.name=\"{env}\""),
                    format!("env.preset=\"{preset}\""),
                ];
                sets.extend(to_sets(&f.set));
                sets.extend(to_sets(budget));
                if let Some(t) = f.setting.get(setting) {
                    sets.extend(to_sets(t));
                }
                sets.extend(to_sets(&a.set));
                if let Some(t) = a.per_setting.get(setting) {
                    sets.extend(to_sets(t));
                }
                if let Some(t) = a.per_budget.get(&o.budget) {
                    sets.extend(to_sets(t));
                }
                sets.extend(o.sets.iter().cloned());
                sets.push(format!("run.seed={seed}"));
                // `{seed}` and `{budget}` in a value (e.g. `run.init_from` of a fine-tuning
                // experiment, which starts each seed from the same seed's earlier run)
                for x in &mut sets {
                    *x = x
                        .replace("{seed}", &seed.to_string())
                        .replace("{budget}", &o.budget);
                }
                // resolve each job's config and build its environment now (once per distinct
                // environment), so a bad one fails before any run starts
                let cfg = Config::load(&base, &sets)
                    .with_context(|| format!("algorithm `{}`, setting `{setting}`", a.name))?;
                let env_key = format!(
                    "{} {:?} {:?}",
                    cfg.env.name,
                    cfg.env.preset,
                    cfg.env_overrides()
                );
                if envs_checked.insert(env_key) {
                    crate::run::make_env(&cfg)
                        .with_context(|| format!("algorithm `{}`, setting `{setting}`", a.name))?;
                }
                let dir = o
                    .out
                    .join("runs")
                    .join(&a.name)
                    .join(setting.replace('/', "_"))
                    .join(format!("seed{seed}"));
                jobs.push(Job {
                    algorithm: a.name.clone(),
                    setting: setting.clone(),
                    seed,
                    dir,
                    sets,
                    frames: cfg.run.frames,
                });
            }
        }
    }
    Ok((base, jobs))
}

/// Runs every job (skipping finished ones), then writes the summary and plots.
pub fn run_experiment(name: &str, o: &ExperimentOptions) -> Result<Summary> {
    if o.jobs == 0 {
        bail!("--jobs must be at least 1");
    }
    let path = locate(name)?;
    let f = load(&path)?;
    let (base, jobs) = plan(&path, &f, o)?;
    check_existing(&jobs, &o.budget)?;
    fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let exe = std::env::current_exe().context("locating the chorus binary")?;
    let jobs_n = if f.experiment.exclusive { 1 } else { o.jobs };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let one_thread = f.experiment.exclusive || jobs_n >= cores;
    let todo: Vec<&Job> = jobs
        .iter()
        .filter(|j| !j.dir.join("result.json").is_file())
        .collect();
    tracing::info!(
        experiment = %f.experiment.name,
        runs = jobs.len(),
        to_run = todo.len(),
        jobs = jobs_n,
        "experiment"
    );
    let bar = if o.progress {
        let b = indicatif::ProgressBar::new(jobs.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} runs {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        b.set_position((jobs.len() - todo.len()) as u64);
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut running: Vec<(Child, &Job)> = Vec::new();
    let mut queue = todo.into_iter();
    let mut failures = Vec::new();
    loop {
        while running.len() < jobs_n {
            let Some(job) = queue.next() else { break };
            fs::create_dir_all(&job.dir)?;
            let log = fs::File::create(job.dir.join("train.log"))?;
            let mut cmd = Command::new(&exe);
            cmd.arg("train");
            if job.dir.join("run.json").is_file() {
                cmd.arg("--resume").arg(&job.dir);
            } else {
                cmd.arg(&base);
                for s in &job.sets {
                    cmd.arg("--set").arg(s);
                }
                cmd.arg("--out").arg(&job.dir);
            }
            cmd.arg("--quiet");
            if one_thread {
                cmd.env("CHORUS_NN_THREADS", "1");
            }
            cmd.stdin(Stdio::null())
                .stdout(log.try_clone()?)
                .stderr(log);
            let child = cmd
                .spawn()
                .with_context(|| format!("starting {}", exe.display()))?;
            bar.set_message(format!(
                "{} {} seed {}",
                job.algorithm, job.setting, job.seed
            ));
            running.push((child, job));
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
        let mut k = 0;
        while k < running.len() {
            if let Some(status) = running[k].0.try_wait()? {
                let (_, job) = running.swap_remove(k);
                bar.inc(1);
                if !status.success() {
                    let log = job.dir.join("train.log");
                    let tail = fs::read_to_string(&log).unwrap_or_default();
                    let last = tail.lines().last().unwrap_or("").to_string();
                    failures.push(format!(
                        "{} {} seed {}: {last} (log: {})",
                        job.algorithm,
                        job.setting,
                        job.seed,
                        log.display()
                    ));
                }
            } else {
                k += 1;
            }
        }
    }
    bar.finish_and_clear();
    let summary = summarise(&f, &o.budget, &jobs, &o.out)?;
    if !failures.is_empty() {
        bail!("{} run(s) failed:\n{}", failures.len(), failures.join("\n"));
    }
    Ok(summary)
}

/// `summary.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    /// Experiment name.
    pub experiment: String,
    /// Budget name.
    pub budget: String,
    /// One group per (algorithm, setting).
    pub groups: Vec<Group>,
}

/// One (algorithm, setting) group.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Group {
    /// Algorithm display name.
    pub algorithm: String,
    /// `ENV/PRESET`.
    pub setting: String,
    /// Finished runs.
    pub n_runs: usize,
    /// Runs whose last greedy evaluation reached the optimum (success rate ≥ 0.5).
    pub n_optimal: usize,
    /// Mean frames per second over the runs.
    pub steps_per_s: f64,
    /// Per run.
    pub runs: Vec<RunSummary>,
}

/// One run in a group.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunSummary {
    /// Seed.
    pub seed: u64,
    /// Mean greedy return of the last evaluation.
    pub final_return: f64,
    /// Whether the last evaluation reached the optimum.
    pub optimal: bool,
    /// Language agents: the exact-match ratio of their generated messages in the last
    /// evaluation (absent for agents without a language).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message_accuracy: Option<f64>,
    /// Mean extrinsic return of the training episodes (`episodes.csv`: sampled actions,
    /// exploration on) that ended in the last 10% of the run's frames. Over hundreds of
    /// episodes it is a far steadier measure than a 20-episode greedy evaluation; absent when
    /// no episode ended there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_return: Option<f64>,
    /// Language agents: the mean exact-match ratio of the messages generated in the training
    /// rollouts of the updates in the last 10% of the run's frames (`updates.csv`'s
    /// `message_exact`), thousands of messages per update against a 20-episode evaluation's
    /// few hundred; absent for agents without a language.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_message_exact: Option<f64>,
}

/// Share of a run's frames, at its end, whose training episodes make
/// [`RunSummary::train_return`].
pub const TRAIN_TAIL: f64 = 0.1;

/// From a run's `episodes.csv` text: the mean extrinsic return of the episodes that ended in
/// each window `(grid[k−1], grid[k]]` (the first from 0; `(step, mean)` only for windows with
/// episodes) and over the last [`TRAIN_TAIL`] of its frames (the last episode's end step).
pub fn train_returns(episodes_csv: &str, grid: &[f64]) -> (Vec<(f64, f64)>, Option<f64>) {
    let mut pts: Vec<(f64, f64)> = episodes_csv
        .lines()
        .skip(1)
        .filter_map(|l| {
            let mut it = l.split(',');
            let s: f64 = it.next()?.parse().ok()?;
            let r: f64 = it.nth(1)?.parse().ok()?;
            (s.is_finite() && r.is_finite()).then_some((s, r))
        })
        .collect();
    // episodes are written in step order; sorting (stable) only guards the windows below
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    let tail = tail_mean(&pts);
    let (steps, rets): (Vec<f64>, Vec<f64>) = pts.into_iter().unzip();
    let after = |x: f64| steps.partition_point(|&s| s <= x);
    let mean_of = |lo: usize, hi: usize| (hi > lo).then(|| crate::stats::mean(&rets[lo..hi]));
    let mut curve = Vec::new();
    let mut lo = 0.0;
    for &g in grid {
        if let Some(m) = mean_of(after(lo), after(g)) {
            curve.push((g, m));
        }
        lo = g;
    }
    (curve, tail)
}

/// The last evaluation's `message_accuracy` column of an `eval.csv` text, if it has one.
fn final_message_accuracy(text: &str) -> Option<f64> {
    let mut lines = text.lines();
    let col = lines
        .next()?
        .split(',')
        .position(|h| h == "message_accuracy")?;
    let last = lines.rfind(|l| !l.trim().is_empty())?;
    let v: f64 = last.split(',').nth(col)?.parse().ok()?;
    v.is_finite().then_some(v)
}

/// `(step, message_exact)` of every update of a language run (`updates.csv`).
fn read_message_curve(dir: &Path) -> Vec<(f64, f64)> {
    let Ok(text) = fs::read_to_string(dir.join("updates.csv")) else {
        return Vec::new();
    };
    message_curve(&text)
}

/// Mean of a step-ordered curve's values over the points in the last [`TRAIN_TAIL`] of its
/// steps (the last point's step): [`RunSummary::train_return`] over the training episodes and
/// [`RunSummary::train_message_exact`] over the updates.
pub fn tail_mean(curve: &[(f64, f64)]) -> Option<f64> {
    let end = curve.last()?.0;
    let tail: Vec<f64> = curve
        .iter()
        .filter(|p| p.0 > end * (1.0 - TRAIN_TAIL))
        .map(|p| p.1)
        .collect();
    (!tail.is_empty()).then(|| crate::stats::mean(&tail))
}

/// `(step, message_exact)` rows of an `updates.csv` text (none without that column).
pub fn message_curve(text: &str) -> Vec<(f64, f64)> {
    let mut lines = text.lines();
    let Some(col) = lines
        .next()
        .and_then(|h| h.split(',').position(|c| c == "message_exact"))
    else {
        return Vec::new();
    };
    lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let s: f64 = f.first()?.parse().ok()?;
            let m: f64 = f.get(col)?.parse().ok()?;
            m.is_finite().then_some((s, m))
        })
        .collect()
}

/// `(step, return_mean)` of every evaluation in an `eval.csv` text.
fn eval_curve(text: &str) -> Vec<(f64, f64)> {
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let mut it = l.split(',');
            let s: f64 = it.next()?.parse().ok()?;
            let r: f64 = it.next()?.parse().ok()?;
            Some((s, r))
        })
        .collect()
}

/// Fraction of joint positions with a positive reward in a 2-agent climbing setting, and its
/// reward grid (for the heat map).
pub fn climbing_landscape(setting: &str) -> Option<(f64, usize, Vec<f64>)> {
    let preset = setting.strip_prefix("climbing_grid/")?;
    let cfg = chorus_gridworld::climbing::ClimbingGridConfig::preset(preset).ok()?;
    if cfg.n_agents != 2 {
        return None;
    }
    let d = cfg.d;
    let env = chorus_gridworld::climbing::ClimbingGrid::new(cfg).ok()?;
    let mut grid = Vec::with_capacity(d * d);
    // rows = agent 1's position (y), columns = agent 0's (x), as Fig. 4.4
    for y in 0..d {
        for x in 0..d {
            grid.push(env.reward_at(&[x, y]) as f64);
        }
    }
    let pos = grid.iter().filter(|&&r| r > 0.0).count() as f64 / (d * d) as f64;
    Some((pos, d, grid))
}

/// Aggregates the run folders of `jobs` into `summary.json`, `summary.md` and plots.
pub fn summarise(f: &ExperimentFile, budget: &str, jobs: &[Job], out: &Path) -> Result<Summary> {
    let mut groups: Vec<Group> = Vec::new();
    let mut curves: BTreeMap<String, Vec<Curve>> = BTreeMap::new();
    let mut msg_curves: BTreeMap<String, Vec<Curve>> = BTreeMap::new();
    let mut train_curves: BTreeMap<String, Vec<Curve>> = BTreeMap::new();
    let median = f.experiment.statistic == Statistic::MedianCi95;
    let mut marl = crate::marl_eval::MarlEval::default();
    let mut order: Vec<(String, String)> = Vec::new();
    for j in jobs {
        let key = (j.algorithm.clone(), j.setting.clone());
        if !order.contains(&key) {
            order.push(key);
        }
    }
    for (alg, setting) in &order {
        let mut runs = Vec::new();
        let mut speeds = Vec::new();
        let mut series = Vec::new();
        let mut train_series = Vec::new();
        let mut msg_series: Vec<Vec<(f64, f64)>> = Vec::new();
        for j in jobs
            .iter()
            .filter(|j| &j.algorithm == alg && &j.setting == setting)
        {
            let Ok(text) = fs::read_to_string(j.dir.join("result.json")) else {
                continue;
            };
            let Ok(r) = serde_json::from_str::<RunResult>(&text) else {
                tracing::warn!(run = %j.dir.display(), "result.json unreadable: run left out of the summary");
                continue;
            };
            // read once: the curve, the message accuracy and marl_eval.json's run
            let eval_text = fs::read_to_string(j.dir.join("eval.csv")).unwrap_or_default();
            let eval = eval_curve(&eval_text);
            crate::marl_eval::add_run(&mut marl, setting, alg, j.seed, &eval_text);
            let grid: Vec<f64> = eval.iter().map(|p| p.0).collect();
            let (train_curve, train_return) = fs::read_to_string(j.dir.join("episodes.csv"))
                .map_or((Vec::new(), None), |t| train_returns(&t, &grid));
            let mc = read_message_curve(&j.dir);
            runs.push(RunSummary {
                seed: j.seed,
                final_return: r.final_return,
                optimal: r.final_success_rate >= 0.5,
                message_accuracy: final_message_accuracy(&eval_text),
                train_return,
                train_message_exact: tail_mean(&mc),
            });
            speeds.push(r.steps_per_s);
            series.push(eval);
            train_series.push(train_curve);
            if !mc.is_empty() {
                msg_series.push(mc);
            }
        }
        let curve_of = |series: &[Vec<(f64, f64)>]| {
            let grid: Vec<f64> = series
                .iter()
                .max_by_key(|s| s.len())
                .map(|s| s.iter().map(|p| p.0).collect())
                .unwrap_or_default();
            let aligned = crate::stats::align_last(series, &grid);
            if median {
                let (m, band) = crate::stats::median_band(&aligned);
                Curve {
                    label: alg.clone(),
                    x: grid,
                    mean: m,
                    std: Vec::new(),
                    band,
                }
            } else {
                let (mean, std) = crate::stats::band(&aligned);
                Curve {
                    label: alg.clone(),
                    x: grid,
                    mean,
                    std,
                    band: Vec::new(),
                }
            }
        };
        if !msg_series.is_empty() {
            msg_curves
                .entry(setting.clone())
                .or_default()
                .push(curve_of(&msg_series));
        }
        curves
            .entry(setting.clone())
            .or_default()
            .push(curve_of(&series));
        train_curves
            .entry(setting.clone())
            .or_default()
            .push(curve_of(&train_series));
        groups.push(Group {
            algorithm: alg.clone(),
            setting: setting.clone(),
            n_runs: runs.len(),
            n_optimal: runs.iter().filter(|r| r.optimal).count(),
            steps_per_s: crate::stats::mean(&speeds),
            runs,
        });
    }
    let summary = Summary {
        experiment: f.experiment.name.clone(),
        budget: budget.to_string(),
        groups,
    };
    fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    fs::write(
        out.join("marl_eval.json"),
        serde_json::to_string_pretty(&marl)?,
    )?;
    let plots = out.join("plots");
    fs::create_dir_all(&plots)?;
    let mut md = format!(
        "# {} — {} ({})\n\n{}\n\nBudget `{budget}`. A run is *optimal* when its last greedy evaluation succeeds in at least half of its episodes. *Training return*: the mean return of the training episodes (sampled actions) that ended in the last {:.0}% of a run's frames.\n",
        f.experiment.name, f.experiment.figure, f.experiment.section, f.experiment.description,
        100.0 * TRAIN_TAIL
    );
    for (setting, cs) in &curves {
        let stem = setting.replace('/', "_");
        md.push_str(&format!("\n## {setting}\n\n"));
        if let Some((frac, d, grid)) = climbing_landscape(setting) {
            md.push_str(&format!(
                "Joint positions with positive reward: {:.2}% ({} of {}).\n\n",
                100.0 * frac,
                (frac * (d * d) as f64).round(),
                d * d
            ));
            plot::heatmap_png(
                &plots.join(format!("{stem}_reward.png")),
                &format!("Reward, {setting}"),
                "agent 0 position",
                "agent 1 position",
                d,
                d,
                &grid,
            )?;
        }
        if median {
            md.push_str("| algorithm | runs | optimal | final return (median [95% CI]) | training return (median [95% CI]) | message accuracy (median) | training exact match (median) | frames/s |\n|---|---|---|---|---|---|---|---|\n");
        } else {
            md.push_str("| algorithm | runs | optimal | final return (mean ± std) | training return (mean ± std) | frames/s |\n|---|---|---|---|---|---|\n");
        }
        let mut strips = Vec::new();
        for g in summary.groups.iter().filter(|g| &g.setting == setting) {
            let finals: Vec<f64> = g.runs.iter().map(|r| r.final_return).collect();
            let trains: Vec<f64> = g.runs.iter().filter_map(|r| r.train_return).collect();
            if median {
                let (m, lo, hi) = crate::stats::median_ci95(&finals, 1000, 0x5eed);
                let train = if trains.is_empty() {
                    "—".to_string()
                } else {
                    let (m, lo, hi) = crate::stats::median_ci95(&trains, 1000, 0x5eed);
                    format!("{m:.2} [{lo:.2}, {hi:.2}]")
                };
                let median_of = |v: Vec<f64>| {
                    if v.is_empty() {
                        "—".to_string()
                    } else {
                        format!("{:.3}", crate::stats::median(&v))
                    }
                };
                let acc = median_of(g.runs.iter().filter_map(|r| r.message_accuracy).collect());
                let texact = median_of(
                    g.runs
                        .iter()
                        .filter_map(|r| r.train_message_exact)
                        .collect(),
                );
                md.push_str(&format!(
                    "| {} | {} | {} | {m:.2} [{lo:.2}, {hi:.2}] | {train} | {acc} | {texact} | {:.0} |\n",
                    g.algorithm, g.n_runs, g.n_optimal, g.steps_per_s
                ));
            } else {
                let (m, s) = crate::stats::mean_std(&finals);
                let train = if trains.is_empty() {
                    "—".to_string()
                } else {
                    let (m, s) = crate::stats::mean_std(&trains);
                    format!("{m:.2} ± {s:.2}")
                };
                md.push_str(&format!(
                    "| {} | {} | {} | {m:.2} ± {s:.2} | {train} | {:.0} |\n",
                    g.algorithm, g.n_runs, g.n_optimal, g.steps_per_s
                ));
            }
            strips.push(Strip {
                label: g.algorithm.clone(),
                values: finals,
            });
        }
        md.push_str(&format!(
            "\n![curves](plots/{stem}_eval.png) ![final](plots/{stem}_final.png) ![training](plots/{stem}_train.png)\n"
        ));
        if let Some(tc) = train_curves.get(setting) {
            plot::curves_png(
                &plots.join(format!("{stem}_train.png")),
                &format!("{} — {setting}, training episodes", f.experiment.figure),
                "frames",
                if median {
                    "training return per evaluation interval (median, 95% CI)"
                } else {
                    "training return per evaluation interval (mean ± std)"
                },
                tc,
            )?;
        }
        plot::curves_png(
            &plots.join(format!("{stem}_eval.png")),
            &format!("{} — {setting}", f.experiment.figure),
            "frames",
            if median {
                "greedy return (median, 95% CI)"
            } else {
                "greedy return (mean ± std)"
            },
            cs,
        )?;
        if let Some(mc) = msg_curves.get(setting) {
            md.push_str(&format!(
                "\n![message accuracy](plots/{stem}_messages.png)\n"
            ));
            plot::curves_png(
                &plots.join(format!("{stem}_messages.png")),
                &format!("Generated messages equal to the oracle's — {setting}"),
                "frames",
                "exact-match ratio (training rollouts)",
                mc,
            )?;
        }
        plot::strip_png(
            &plots.join(format!("{stem}_final.png")),
            &format!("Final performance — {setting}"),
            "greedy return (last evaluation)",
            &strips,
        )?;
    }
    fs::write(out.join("summary.md"), md)?;
    Ok(summary)
}

/// Reads the `run.json` of each run of an experiment folder (for reports).
pub fn run_infos(out: &Path) -> Vec<(PathBuf, RunInfo)> {
    crate::run::find_runs(&out.join("runs"))
        .into_iter()
        .filter_map(|d| crate::run::read_info(&d).ok().map(|i| (d, i)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn train_returns_average_windows_and_the_tail() {
        let csv = "step,episode,return_ext,return_int,length,success\n\
                   10,1,1.0,0,10,0\n20,2,3.0,0,10,0\n35,3,-2.0,0,15,0\n\
                   91,4,4.0,0,56,1\n100,5,8.0,0,9,1\n";
        let (curve, tail) = train_returns(csv, &[20.0, 50.0, 80.0, 100.0]);
        // (0, 20]: 1 and 3; (20, 50]: −2; (50, 80]: none; (80, 100]: 4 and 8
        assert_eq!(curve, vec![(20.0, 2.0), (50.0, -2.0), (100.0, 6.0)]);
        // the last 10% of 100 frames: steps above 90
        assert_eq!(tail, Some(6.0));
        let (c, t) = train_returns("step,episode,return_ext\n", &[10.0]);
        assert!(c.is_empty() && t.is_none());
    }

    /// The training exact match is the mean over the updates of the last 10% of the steps,
    /// read by column name; runs whose column is NaN (no language) have none.
    #[test]
    fn training_exact_match_is_the_tail_mean_of_its_column() {
        let csv = "step,update,message_exact,sample_message\n\
                   40,1,0.5,a\n80,2,0.6,b\n91,3,0.8,c\n100,4,0.9,d\n";
        let curve = message_curve(csv);
        assert_eq!(curve.len(), 4);
        // steps above 90: 0.8 and 0.9
        let m = tail_mean(&curve).unwrap();
        assert!((m - 0.85).abs() < 1e-12, "{m}");
        let none = message_curve("step,update,message_exact\n10,1,NaN\n20,2,NaN\n");
        assert!(tail_mean(&none).is_none());
        assert!(message_curve("step,update\n10,1\n").is_empty());
    }
}
