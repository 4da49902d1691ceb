//! Zero-shot teaming (thesis §5.5.3, Table 5.2): teams built from agents of separately trained
//! MAPPO runs of one variant, evaluated on greedy episodes.
//!
//! A composition such as `AABC` has one letter per agent slot; each letter is a different run,
//! drawn at random from the given runs for every team, and the letters are spread over the slots
//! in a random order. Slot `i` is played by agent `i`'s networks of its run (runs train separate
//! networks per agent, so an agent keeps its own role). Every agent speaks with its own run's
//! model — a language agent generates its sentence with its run's language decoder, an
//! Emergent-Continuous agent sends its run's context — and hears the team's actual broadcast
//! (everyone's messages, whoever's model made them) through its own run's encoder. A team's
//! score is its mean return over `episodes` greedy episodes; a composition's result is the mean
//! and standard deviation of the scores of `teams` random teams.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use chorus_env::Env;
use chorus_learn::onpolicy::OnPolicyTrainer;
use chorus_learn::ppo::mappo::{ActOut, Comm, Heard, Hidden};
use chorus_rng::Rng;
use serde::Serialize;

use crate::run::{load_trainer, make_env, RunInfo};
use crate::trainer::AnyTrainer;

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct TeamOptions {
    /// Team compositions, one letter per agent (`AAAA`, `AAAB`, …, `ABCD`).
    pub compositions: Vec<String>,
    /// Random teams per composition (the thesis: 1000).
    pub teams: usize,
    /// Greedy episodes per team (the thesis: 250).
    pub episodes: usize,
    /// Seed of the team draws; team `t`'s episodes start from seeds `seed + t·episodes + j`
    /// (with one team, the seeds `chorus eval --seed` uses).
    pub seed: u64,
}

/// The result of one composition.
#[derive(Clone, Debug, Serialize)]
pub struct CompositionResult {
    /// The composition.
    pub composition: String,
    /// Mean of the team scores.
    pub mean: f64,
    /// Their standard deviation (population).
    pub std: f64,
    /// Every team's score (mean return of its episodes).
    pub scores: Vec<f64>,
}

/// The results of [`team_eval`].
#[derive(Clone, Debug, Serialize)]
pub struct TeamReport {
    /// The runs' algorithm (they all share it).
    pub algorithm: String,
    /// `ENV/PRESET` of the runs.
    pub setting: String,
    /// The run folders.
    pub runs: Vec<PathBuf>,
    /// Teams per composition.
    pub teams: usize,
    /// Episodes per team.
    pub episodes: usize,
    /// One entry per composition.
    pub compositions: Vec<CompositionResult>,
}

/// Evaluates every composition of `o` on teams drawn from `runs` (see the module doc).
pub fn team_eval(runs: &[PathBuf], o: &TeamOptions) -> Result<TeamReport> {
    if runs.is_empty() {
        bail!("no run folders given");
    }
    if o.teams == 0 || o.episodes == 0 {
        bail!("--teams and --episodes must be at least 1");
    }
    let most = crate::config::MAX_EVAL_EPISODES;
    if o.teams > most || o.episodes > most {
        bail!("--teams and --episodes are at most {most} each");
    }
    let mut infos: Vec<RunInfo> = Vec::new();
    let mut members: Vec<Box<chorus_learn::onpolicy::OnPolicyTrainer>> = Vec::new();
    for dir in runs {
        let (info, t) = load_trainer(dir).with_context(|| format!("loading {}", dir.display()))?;
        let AnyTrainer::On(t) = t else {
            bail!(
                "{}: zero-shot teaming needs MAPPO runs, this one is `{}`",
                dir.display(),
                info.algorithm
            );
        };
        if let Some(first) = infos.first() {
            if info.algorithm != first.algorithm || info.setting != first.setting {
                bail!(
                    "{} is `{}` on {}, {} is `{}` on {}: a team mixes runs of one variant and task",
                    dir.display(),
                    info.algorithm,
                    info.setting,
                    runs[0].display(),
                    first.algorithm,
                    first.setting
                );
            }
        }
        if let (Some(first), Some(m0)) = (infos.first(), members.first()) {
            // same labels can hide different tasks or networks (an `env.config` or a size
            // changed by --set); their agents cannot share an episode
            if info.config.env != first.config.env {
                bail!(
                    "{} and {} train on different environment configurations ({:?} / {:?}): a team plays one task",
                    dir.display(),
                    runs[0].display(),
                    info.config.env,
                    first.config.env
                );
            }
            let shapes = |p: &chorus_nn::Params| {
                p.infos()
                    .iter()
                    .map(|i| (i.name.clone(), i.shape.clone()))
                    .collect::<Vec<_>>()
            };
            if shapes(&t.learner.params) != shapes(&m0.learner.params)
                || info.config.mappo.context_dim != first.config.mappo.context_dim
            {
                bail!(
                    "{} and {} have networks of different sizes (`mappo.hidden`, `mappo.context_dim`, `language.*`): their agents cannot be mixed",
                    dir.display(),
                    runs[0].display()
                );
            }
        }
        members.push(t);
        infos.push(info);
    }
    let n = members[0].spec().n_agents;
    // one environment per episode of a team, reset from each team's seeds
    let mut envs: Vec<Box<dyn Env>> = (0..o.episodes)
        .map(|_| make_env(&infos[0].config))
        .collect::<Result<_>>()?;
    let mut results = Vec::new();
    for comp in &o.compositions {
        let letters = parse_composition(comp, n, runs.len())?;
        let mut rng = Rng::new(o.seed ^ 0x7ea3_5eed);
        let mut scores = Vec::with_capacity(o.teams);
        for team in 0..o.teams {
            let slots = draw_team(&letters, runs.len(), &mut rng);
            let first = o.seed + (team * o.episodes) as u64;
            let seeds: Vec<u64> = (0..o.episodes as u64).map(|j| first + j).collect();
            let returns = play_team(&mut members, &slots, &seeds, &mut envs);
            scores.push(returns.iter().sum::<f64>() / returns.len() as f64);
        }
        let mean = scores.iter().sum::<f64>() / scores.len() as f64;
        let var = scores.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / scores.len() as f64;
        results.push(CompositionResult {
            composition: comp.clone(),
            mean,
            std: var.sqrt(),
            scores,
        });
    }
    Ok(TeamReport {
        algorithm: infos[0].algorithm.clone(),
        setting: infos[0].setting.clone(),
        runs: runs.to_vec(),
        teams: o.teams,
        episodes: o.episodes,
        compositions: results,
    })
}

/// Letter index per slot (`AABC` → `[0, 0, 1, 2]`), checked against the agent and run counts.
fn parse_composition(comp: &str, n: usize, runs: usize) -> Result<Vec<usize>> {
    let chars: Vec<char> = comp.chars().collect();
    if chars.len() != n {
        bail!("--composition {comp}: one letter per agent is needed, and the runs have {n} agents");
    }
    let mut seen: Vec<char> = Vec::new();
    let mut out = Vec::with_capacity(n);
    for c in chars {
        if !c.is_ascii_uppercase() {
            bail!("--composition {comp}: letters A–Z only");
        }
        let k = match seen.iter().position(|&x| x == c) {
            Some(k) => k,
            None => {
                seen.push(c);
                seen.len() - 1
            }
        };
        out.push(k);
    }
    if seen.len() > runs {
        bail!(
            "--composition {comp}: {} different runs needed, {runs} given",
            seen.len()
        );
    }
    Ok(out)
}

/// The run of each slot for one random team: distinct runs for the letters, spread over the
/// slots in a random order.
fn draw_team(letters: &[usize], runs: usize, rng: &mut Rng) -> Vec<usize> {
    let mut pool: Vec<usize> = (0..runs).collect();
    rng.shuffle(&mut pool);
    let mut order: Vec<usize> = letters.to_vec();
    rng.shuffle(&mut order);
    order.iter().map(|&k| pool[k]).collect()
}

/// Greedy episodes from `seeds` on `envs` (one each, reset here), stepped side by side, with
/// slot `i` played by run `slots[i]`; returns each episode's team return.
fn play_team(
    members: &mut [Box<OnPolicyTrainer>],
    slots: &[usize],
    seeds: &[u64],
    envs: &mut [Box<dyn Env>],
) -> Vec<f64> {
    let e = seeds.len();
    let spec = members[slots[0]].spec().clone();
    let (n, stride) = (spec.n_agents, spec.obs_stride);
    let row = n * stride;
    let mut obs = vec![0.0f32; e * row];
    for (b, env) in envs.iter_mut().enumerate() {
        env.reset(seeds[b], &mut obs[b * row..(b + 1) * row]);
    }
    let used: Vec<usize> = {
        let mut u = slots.to_vec();
        u.sort_unstable();
        u.dedup();
        u
    };
    // each used run's recurrent states, `hidden[j]` for run `used[j]`
    let mut hidden: Vec<Hidden> = used
        .iter()
        .map(|&k| Hidden::zeros(n, e, members[k].learner.config().hidden))
        .collect();
    let first = &members[slots[0]];
    let (comm, l) = (first.learner.comm(), first.msg_len());
    let ctx_w = n * first.learner.config().context_dim;
    let mut oracle = vec![0u32; e * n * l];
    let mut heard_tokens = vec![0u32; e * n * l];
    let mut heard_ctx = vec![0.0f32; e * ctx_w];
    let mut sent = vec![0u32; e * n * l];
    let mut ctx = vec![0.0f32; e * ctx_w];
    let mut actions = vec![0u32; e * n];
    let mut team_actions = vec![0usize; e * n];
    let (mut logp, mut values) = (vec![0.0f32; e * n], vec![0.0f32; e * n]);
    let mut cont = vec![0.0f32; e];
    let mut returns = vec![0.0f64; e];
    let mut done = vec![false; e];
    let mut rewards = vec![0.0f32; n];
    let mut next = vec![0.0f32; row];
    let mut unused = Rng::new(0);
    let mixes = used.len() > 1
        && (comm == Comm::EmergentContinuous || comm.token_messages())
        && comm != Comm::Oracle
        && comm != Comm::OracleNoLanguage;
    for _step in 0..spec.max_steps.max(1) {
        OnPolicyTrainer::describe(envs, &spec, &obs, l, &mut oracle);
        if mixes {
            // what each slot says, made by its own run (recurrent states untouched)
            for (j, &k) in used.iter().enumerate() {
                let mut h = hidden[j].clone();
                members[k].learner.act(
                    &obs,
                    &cont,
                    e,
                    &mut h,
                    true,
                    &mut unused,
                    &oracle,
                    0.0,
                    ActOut {
                        sent: (l > 0).then_some(&mut sent[..]),
                        contexts: (comm == Comm::EmergentContinuous).then_some(&mut ctx[..]),
                        ..ActOut::new(&mut actions, &mut logp, &mut values)
                    },
                );
                for (i, _) in slots.iter().enumerate().filter(|(_, &s)| s == k) {
                    for b in 0..e {
                        let o = (b * n + i) * l;
                        heard_tokens[o..o + l].copy_from_slice(&sent[o..o + l]);
                        let w = ctx_w / n;
                        let c = b * ctx_w + i * w;
                        heard_ctx[c..c + w].copy_from_slice(&ctx[c..c + w]);
                    }
                }
            }
        }
        for (j, &k) in used.iter().enumerate() {
            let heard = match (mixes, comm) {
                (false, _) => None,
                (true, Comm::EmergentContinuous) => Some(Heard::Contexts(&heard_ctx)),
                (true, _) => Some(Heard::Tokens(&heard_tokens)),
            };
            members[k].learner.act(
                &obs,
                &cont,
                e,
                &mut hidden[j],
                true,
                &mut unused,
                &oracle,
                0.0,
                ActOut {
                    heard,
                    ..ActOut::new(&mut actions, &mut logp, &mut values)
                },
            );
            for (i, _) in slots.iter().enumerate().filter(|(_, &s)| s == k) {
                for b in 0..e {
                    team_actions[b * n + i] = actions[b * n + i] as usize;
                }
            }
        }
        for b in 0..e {
            if done[b] {
                continue;
            }
            let out = envs[b].step(&team_actions[b * n..(b + 1) * n], &mut next, &mut rewards);
            returns[b] += out.team_reward as f64;
            obs[b * row..(b + 1) * row].copy_from_slice(&next);
            done[b] = out.terminated || out.truncated;
        }
        cont.fill(1.0);
        if done.iter().all(|&d| d) {
            break;
        }
    }
    returns
}
