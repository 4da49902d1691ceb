//! `env list` and `env rollout`, plus the episode driver `render` shares: building the
//! environment from the command line, reading state and action files, and stepping with
//! validated input.

use crate::{EnvSelect, EpisodeArgs};
use anyhow::{bail, Context, Result};
use chorus_env::{Env, Rng, StepOutcome};
use serde::Serialize;
use serde_json::Value;
use std::path::Path;

/// Builds the selected environment.
pub fn build(select: &EnvSelect) -> Result<Box<dyn Env>> {
    let overrides = match &select.config {
        None => None,
        Some(s) => Some(
            serde_json::from_str::<Value>(s)
                .with_context(|| format!("--config is not valid JSON ({s})"))?,
        ),
    };
    Ok(chorus_zoo::make_with(
        &select.env,
        select.preset.as_deref(),
        overrides.as_ref(),
    )?)
}

/// Reads a whole file, naming it in the error.
pub fn read_text(path: &Path, what: &str) -> Result<String> {
    std::fs::read_to_string(path)
        .with_context(|| format!("cannot read {what} file '{}'", path.display()))
}

/// Reads and parses a JSON file, naming it in the error.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<T> {
    let text = read_text(path, what)?;
    serde_json::from_str(&text)
        .with_context(|| format!("{what} file '{}' is not valid", path.display()))
}

/// What one step of an [`Episode`] did.
pub struct Taken {
    pub outcome: StepOutcome,
    pub actions: Vec<usize>,
    pub scripted: Option<Vec<usize>>,
}

/// A running episode: the environment, its buffers and the plan of moves.
pub struct Episode {
    pub env: Box<dyn Env>,
    pub obs: Vec<f32>,
    pub rewards: Vec<f32>,
    actions: Option<Vec<Vec<usize>>>,
    scripted: Option<Vec<Vec<usize>>>,
    rng: Rng,
    /// Steps to take (the episode may end earlier).
    pub steps: usize,
    /// Steps taken so far.
    pub t: usize,
    /// Whether the episode has ended.
    pub done: bool,
    row: Vec<usize>,
}

impl Episode {
    /// Builds and resets the environment and loads the action files. `default_steps` is used
    /// when neither `--steps` nor an actions file fixes the length (`None`: the episode limit).
    pub fn start(
        select: &EnvSelect,
        args: &EpisodeArgs,
        scripted: Option<&Path>,
        default_steps: Option<usize>,
    ) -> Result<Self> {
        let mut env = build(select)?;
        let spec = env.spec().clone();
        let mut obs = vec![0.0; spec.obs_len()];
        match &args.state {
            None => env.reset(args.seed, &mut obs),
            Some(p) => {
                let state: Value = read_json(p, "state")?;
                env.reset_to_json(&state, args.seed, &mut obs)
                    .with_context(|| format!("state file '{}'", p.display()))?;
            }
        }
        let actions: Option<Vec<Vec<usize>>> = match &args.actions {
            None => None,
            Some(p) => Some(read_json(p, "actions")?),
        };
        let scripted: Option<Vec<Vec<usize>>> = match scripted {
            None => None,
            Some(p) => Some(read_json(p, "prey actions")?),
        };
        let steps = match (args.steps, &actions) {
            (Some(s), Some(a)) if s > a.len() => bail!(
                "--steps {s} asks for more steps than the actions file has ({})",
                a.len()
            ),
            (Some(s), _) => s,
            (None, Some(a)) => a.len(),
            (None, None) => default_steps.unwrap_or(spec.max_steps),
        };
        if let Some(s) = &scripted {
            if s.len() < steps {
                bail!(
                    "the prey actions file has {} steps, the episode asks for {steps}",
                    s.len()
                );
            }
        }
        let mut master = Rng::new(args.seed);
        Ok(Self {
            rewards: vec![0.0; spec.n_agents],
            row: vec![0; spec.n_agents],
            env,
            obs,
            actions,
            scripted,
            rng: master.split(),
            steps,
            t: 0,
            done: false,
        })
    }

    /// Takes the next step; `None` once `steps` are taken or the episode ended.
    pub fn next(&mut self) -> Result<Option<Taken>> {
        if self.done || self.t >= self.steps {
            return Ok(None);
        }
        let spec = self.env.spec().clone();
        match &self.actions {
            Some(a) => self.row.clone_from(&a[self.t]),
            None => {
                self.row.clear();
                for &n in &spec.n_actions {
                    self.row.push(self.rng.index(n));
                }
            }
        }
        let t = self.t + 1;
        spec.check_actions(&self.row)
            .with_context(|| format!("step {t} of the actions file"))?;
        let scripted = self.scripted.as_ref().map(|s| s[self.t].clone());
        let out = match &scripted {
            None => self
                .env
                .try_step(&self.row, &mut self.obs, &mut self.rewards)?,
            Some(s) => self
                .env
                .step_scripted(&self.row, s, &mut self.obs, &mut self.rewards)
                .with_context(|| format!("step {t} of the prey actions file"))?,
        };
        self.t = t;
        self.done = out.done();
        Ok(Some(Taken {
            outcome: out,
            actions: self.row.clone(),
            scripted,
        }))
    }

    /// Each agent's observation row, without the stride padding.
    pub fn obs_rows(&self) -> Vec<Vec<f32>> {
        let s = self.env.spec();
        (0..s.n_agents)
            .map(|i| self.obs[i * s.obs_stride..i * s.obs_stride + s.obs_dims[i]].to_vec())
            .collect()
    }

    /// The oracle's sentence for each agent, where the task has a language.
    pub fn messages(&self) -> Option<Vec<String>> {
        let oracle = self.env.oracle()?;
        let s = self.env.spec();
        let mut buf = vec![0u32; oracle.max_len() + 1];
        Some(
            (0..s.n_agents)
                .map(|i| {
                    buf.fill(0);
                    let row = &self.obs[i * s.obs_stride..i * s.obs_stride + s.obs_dims[i]];
                    oracle.describe(row, &mut buf);
                    oracle.decode(&buf)
                })
                .collect(),
        )
    }
}

fn dims(v: &[usize]) -> String {
    if v.iter().all(|&x| x == v[0]) {
        v[0].to_string()
    } else {
        v.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// `chorus env list`.
pub fn list(as_json: bool) -> Result<()> {
    let l = chorus_zoo::list();
    if as_json {
        out!("{}", serde_json::to_string_pretty(&l)?);
        return Ok(());
    }
    let round = |x: f32| ((x as f64) * 1000.0).round() / 1000.0;
    out!(
        "{:<24} {:<16} {:>6} {:>5} {:>7} {:>5} {:>5} {:>18} {:>6}  {:<24} description",
        "env",
        "preset",
        "agents",
        "obs",
        "actions",
        "state",
        "steps",
        "reward bounds",
        "oracle",
        "thesis"
    );
    for i in &l {
        let star = if i.is_default { "*" } else { "" };
        out!(
            "{:<24} {:<16} {:>6} {:>5} {:>7} {:>5} {:>5} {:>18} {:>6}  {:<24} {} ({})",
            i.name,
            format!("{}{star}", i.preset),
            i.n_agents,
            dims(&i.obs_dims),
            dims(&i.n_actions),
            i.state_dim,
            i.max_steps,
            format!(
                "[{}, {}]",
                round(i.reward_bounds.lo),
                round(i.reward_bounds.hi)
            ),
            if i.has_oracle { "yes" } else { "no" },
            i.thesis,
            i.description,
            i.preset_description,
        );
    }
    out!("(* = default preset)");
    Ok(())
}

/// The observations (and oracle sentences) of one moment of a trajectory.
#[derive(Serialize)]
struct Initial {
    obs: Vec<Vec<f32>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    messages: Option<Vec<String>>,
    state: Value,
}

/// One step of a trajectory, in the order a reader expects.
#[derive(Serialize)]
struct StepRecord {
    t: usize,
    actions: Vec<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    prey_actions: Option<Vec<usize>>,
    obs: Vec<Vec<f32>>,
    rewards: Vec<f32>,
    team_reward: f32,
    terminated: bool,
    truncated: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    messages: Option<Vec<String>>,
}

/// Writes the trajectory as JSON with one line per top-level field and per step, so that a
/// long episode stays readable (and diffable) instead of one number per line.
fn trajectory_json(fields: &[(&str, String)], steps: &[StepRecord]) -> Result<String> {
    let mut out = String::from("{\n");
    for (k, v) in fields {
        out += &format!("  \"{k}\": {v},\n");
    }
    out += "  \"steps\": [";
    for (i, s) in steps.iter().enumerate() {
        out += if i == 0 { "\n    " } else { ",\n    " };
        out += &serde_json::to_string(s)?;
    }
    out += if steps.is_empty() {
        "]\n}\n"
    } else {
        "\n  ]\n}\n"
    };
    Ok(out)
}

/// `chorus env rollout`.
pub fn rollout(
    select: &EnvSelect,
    args: &EpisodeArgs,
    scripted: Option<&Path>,
    out: &Path,
) -> Result<()> {
    let mut ep = Episode::start(select, args, scripted, None)?;
    let spec = ep.env.spec().clone();
    let initial = Initial {
        obs: ep.obs_rows(),
        messages: ep.messages(),
        state: ep.env.state_json(),
    };
    let mut steps = Vec::new();
    let mut ret = 0.0f64;
    while let Some(Taken {
        outcome: o,
        actions,
        scripted: prey_actions,
    }) = ep.next()?
    {
        ret += o.team_reward as f64;
        steps.push(StepRecord {
            t: ep.t,
            actions,
            prey_actions,
            obs: ep.obs_rows(),
            rewards: ep.rewards.clone(),
            team_reward: o.team_reward,
            terminated: o.terminated,
            truncated: o.truncated,
            messages: ep.messages(),
        });
    }
    let n = steps.len();
    let j = |v: &dyn erased::Json| v.json();
    let fields: Vec<(&str, String)> = vec![
        ("env", j(&spec.name)?),
        ("preset", j(&select.preset)?),
        ("seed", j(&args.seed)?),
        ("n_agents", j(&spec.n_agents)?),
        ("obs_dims", j(&spec.obs_dims)?),
        ("n_actions", j(&spec.n_actions)?),
        ("action_names", j(&spec.action_names)?),
        ("initial", j(&initial)?),
        ("return", j(&ret)?),
        ("final_state", j(&ep.env.state_json())?),
    ];
    let text = trajectory_json(&fields, &steps)?;
    std::fs::write(out, text).with_context(|| format!("cannot write '{}'", out.display()))?;
    err_out!(
        "{}: {n} steps, return {ret}, written to {}",
        spec.name,
        out.display()
    );
    Ok(())
}

/// Serialising heterogeneous fields through one closure.
mod erased {
    pub trait Json {
        fn json(&self) -> anyhow::Result<String>;
    }
    impl<T: serde::Serialize> Json for T {
        fn json(&self) -> anyhow::Result<String> {
            Ok(serde_json::to_string(self)?)
        }
    }
}
