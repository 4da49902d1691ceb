//! Interaction (thesis §5.5.4, Fig. 5.8): a trained team of language agents is put in an empty
//! Predator-Prey map (every prey gone), spawned side by side in the middle, and a human message
//! is sent into the communication channel; the actions the agents then take over a few steps show
//! whether the message steers them.
//!
//! Three conditions, as in the thesis: `none` (the channel carries nothing), `constant` (the
//! message at every step) and `one-step` (the message at the first step only, which tests the
//! agents' memory). The message takes the place of the whole broadcast (the agents' own
//! sentences are not heard); actions are sampled from the agents' policies, and both their
//! frequencies (what the thesis plots) and the mean action probabilities are reported.

use std::path::Path;

use anyhow::{bail, Context, Result};
use chorus_env::Env;
use chorus_gridworld::PredatorPreyConfig;
use chorus_learn::ppo::mappo::{ActOut, Heard, Hidden};
use chorus_rng::Rng;
use serde::Serialize;

use crate::run::{load_trainer, make_env};
use crate::trainer::AnyTrainer;

/// What to run.
#[derive(Clone, Debug)]
pub struct InteractOptions {
    /// The message, words of the task's language (`Prey North West`).
    pub message: String,
    /// Steps per episode after the message (the thesis: 5).
    pub steps: usize,
    /// Episodes per condition.
    pub episodes: usize,
    /// Seed of the episodes and of the sampled actions.
    pub seed: u64,
}

/// One condition's result.
#[derive(Clone, Debug, Serialize)]
pub struct Condition {
    /// `none`, `constant` or `one-step`.
    pub condition: String,
    /// The agents' mean action probabilities over every agent, step and episode.
    pub probabilities: Vec<f64>,
    /// Frequency of each action over every agent, step and episode (sums to 1).
    pub frequencies: Vec<f64>,
}

/// What [`interact`] measured.
#[derive(Clone, Debug, Serialize)]
pub struct InteractReport {
    /// The run's algorithm.
    pub algorithm: String,
    /// `ENV/PRESET`.
    pub setting: String,
    /// The message as sent (words, then EOS).
    pub message: String,
    /// Its token ids (with EOS and padding).
    pub tokens: Vec<u32>,
    /// Action names, in index order.
    pub actions: Vec<String>,
    /// One entry per condition.
    pub conditions: Vec<Condition>,
}

/// Runs the three conditions of the interaction experiment on the run in `dir`.
pub fn interact(dir: &Path, o: &InteractOptions) -> Result<InteractReport> {
    if o.steps == 0 || o.episodes == 0 {
        bail!("--steps and --episodes must be at least 1");
    }
    let (info, t) = load_trainer(dir)?;
    let AnyTrainer::On(mut t) = t else {
        bail!(
            "{}: the interaction experiment needs a MAPPO run",
            dir.display()
        );
    };
    let comm = t.learner.comm();
    if !comm.token_messages() {
        bail!(
            "{}: `{}` agents hear no word messages (use a language, oracle, oracle+no-language or emergent-discrete run: agents with a word channel)",
            dir.display(),
            info.algorithm
        );
    }
    let env_cfg = &info.config.env;
    if env_cfg.name != "predator_prey" {
        bail!(
            "the interaction experiment is defined on predator_prey, not {}",
            env_cfg.name
        );
    }
    let preset = match &env_cfg.preset {
        Some(p) => p.clone(),
        None => chorus_zoo::presets("predator_prey")?[0].to_string(),
    };
    let pp = chorus_zoo::configure(
        "predator_prey",
        PredatorPreyConfig::preset(&preset)?,
        info.config.env_overrides().as_ref(),
    )?;
    let [hh, ww] = pp.grid_shape;
    let spec = t.spec().clone();
    let (n, stride, l) = (spec.n_agents, spec.obs_stride, t.msg_len());
    let probe = make_env(&info.config)?;
    let oracle = probe.oracle().context("the task has no language")?;
    let vocab = oracle.vocab();
    let mut tokens = vec![0u32; l];
    let words: Vec<&str> = o.message.split_whitespace().collect();
    if words.is_empty() || words.len() + 1 > l {
        bail!(
            "--message: 1 to {} words, got {}",
            l.saturating_sub(1),
            words.len()
        );
    }
    for (k, w) in words.iter().enumerate() {
        let id = vocab
            .iter()
            .enumerate()
            .skip(2)
            .find(|(_, v)| v.eq_ignore_ascii_case(w))
            .map(|(i, _)| i as u32)
            .with_context(|| {
                format!(
                    "--message: `{w}` is not a word of the task's language ({})",
                    vocab[2..].join(", ")
                )
            })?;
        tokens[k] = id;
    }
    tokens[words.len()] = chorus_gridworld::oracle::token::EOS;
    let mut silent = vec![0u32; l];
    silent[0] = chorus_gridworld::oracle::token::EOS;
    let e = o.episodes;
    // agents side by side on the middle row, every prey dead
    if n > ww {
        bail!(
            "{}: {n} agents do not fit side by side on the {ww}-cell middle row the interaction experiment places them on",
            dir.display()
        );
    }
    let agents: Vec<[usize; 2]> = (0..n)
        .map(|i| [hh / 2, (ww / 2 + i).saturating_sub(n / 2).min(ww - 1)])
        .collect();
    let preys: Vec<[usize; 2]> = (0..pp.n_preys).map(|j| [0, j.min(ww - 1)]).collect();
    let state = serde_json::json!({
        "agents": agents,
        "preys": preys,
        "prey_alive": vec![false; pp.n_preys],
        "step": 0,
    });
    let mut conditions = Vec::new();
    for cond in ["none", "constant", "one-step"] {
        let mut rng = Rng::new(o.seed);
        let mut envs: Vec<Box<dyn Env>> = (0..e)
            .map(|_| make_env(&info.config))
            .collect::<Result<_>>()?;
        let row = n * stride;
        let mut obs = vec![0.0f32; e * row];
        for (b, env) in envs.iter_mut().enumerate() {
            env.reset_to_json(&state, o.seed + b as u64, &mut obs[b * row..(b + 1) * row])
                .context("placing the agents")?;
        }
        let h = t.learner.config().hidden;
        let mut hidden = Hidden::zeros(n, e, h);
        let mut cont = vec![0.0f32; e];
        let own = vec![0u32; e * n * l];
        let mut heard = vec![0u32; e * n * l];
        let (mut actions, mut logp, mut values) =
            (vec![0u32; e * n], vec![0.0f32; e * n], vec![0.0f32; e * n]);
        let a_n = spec.n_actions[0];
        let mut counts = vec![0u64; a_n];
        let mut policy = vec![0.0f32; e * n * a_n];
        let mut prob_sum = vec![0.0f64; a_n];
        let mut acts = vec![0usize; n];
        let (mut rewards, mut next) = (vec![0.0f32; n], vec![0.0f32; row]);
        for step in 0..o.steps {
            let say = match cond {
                "constant" => true,
                "one-step" => step == 0,
                _ => false,
            };
            for b in 0..e {
                for i in 0..n {
                    let k = (b * n + i) * l;
                    let m = if say && i == 0 { &tokens } else { &silent };
                    heard[k..k + l].copy_from_slice(m);
                }
            }
            t.learner.act(
                &obs,
                &cont,
                e,
                &mut hidden,
                false,
                &mut rng,
                &own,
                0.0,
                ActOut {
                    policy: Some(&mut policy),
                    heard: Some(Heard::Tokens(&heard)),
                    ..ActOut::new(&mut actions, &mut logp, &mut values)
                },
            );
            for (k, &p) in policy.iter().enumerate() {
                prob_sum[k % a_n] += p as f64;
            }
            for (b, env) in envs.iter_mut().enumerate() {
                for i in 0..n {
                    acts[i] = actions[b * n + i] as usize;
                    if let Some(c) = counts.get_mut(acts[i]) {
                        *c += 1;
                    }
                }
                env.step(&acts, &mut next, &mut rewards);
                obs[b * row..(b + 1) * row].copy_from_slice(&next);
            }
            cont.fill(1.0);
        }
        let total = counts.iter().sum::<u64>().max(1) as f64;
        let rows = (e * n * o.steps) as f64;
        conditions.push(Condition {
            condition: cond.to_string(),
            probabilities: prob_sum.iter().map(|&p| p / rows).collect(),
            frequencies: counts.iter().map(|&c| c as f64 / total).collect(),
        });
    }
    let actions = if spec.action_names.len() == spec.n_actions[0] {
        spec.action_names.clone()
    } else {
        (0..spec.n_actions[0]).map(|a| a.to_string()).collect()
    };
    Ok(InteractReport {
        algorithm: info.algorithm,
        setting: info.setting,
        message: oracle.decode(&tokens),
        tokens,
        actions,
        conditions,
    })
}
