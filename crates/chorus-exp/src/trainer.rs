//! One face for the two training loops, so that run folders, checkpoints, evaluation and
//! rendering work the same for value-based learners (one episode per chunk) and MAPPO (one
//! rollout of many environments per chunk).

use anyhow::{Context, Result};
use chorus_env::Env;
use chorus_learn::offpolicy::TrainerStateRef;
use chorus_learn::onpolicy::{OnPolicyState, OnPolicyTrainer};
use chorus_learn::{EpisodeStats, LearnError, OffPolicyTrainer, TrainerState};
use chorus_nn::Params;
use serde::{Deserialize, Serialize};

use crate::config::{Config, LearnerName};

/// A run's training loop.
pub enum AnyTrainer {
    /// IQL, VDN, QMIX (with or without intrinsic rewards).
    Off(Box<OffPolicyTrainer>),
    /// MAPPO.
    On(Box<OnPolicyTrainer>),
}

/// Borrowed checkpoint state of either loop.
#[derive(Serialize)]
pub enum AnyStateRef<'a> {
    /// Off-policy.
    Off(TrainerStateRef<'a>),
    /// On-policy.
    On(Box<OnPolicyState>),
}

/// Owned checkpoint state, read back.
#[derive(Deserialize)]
pub enum AnyState {
    /// Off-policy.
    Off(Box<TrainerState>),
    /// On-policy.
    On(Box<OnPolicyState>),
}

impl AnyTrainer {
    /// Builds the config's loop and environment(s).
    pub fn new(cfg: &Config) -> Result<AnyTrainer> {
        Ok(match cfg.algo.name {
            LearnerName::Mappo => {
                let c = cfg.clone();
                let make = move || {
                    crate::run::make_env(&c).map_err(|e| LearnError::Invalid {
                        key: "env".into(),
                        why: format!("{e:#}"),
                    })
                };
                AnyTrainer::On(Box::new(OnPolicyTrainer::new(
                    make,
                    &cfg.on_policy_setup(),
                )?))
            }
            _ => {
                let env = crate::run::make_env(cfg)?;
                AnyTrainer::Off(Box::new(OffPolicyTrainer::new(env, &cfg.setup())?))
            }
        })
    }

    /// Frames done.
    pub fn frames(&self) -> u64 {
        match self {
            AnyTrainer::Off(t) => t.frames(),
            AnyTrainer::On(t) => t.frames(),
        }
    }

    /// One chunk of training: one episode (off-policy) or one rollout and its update
    /// (on-policy); finished training episodes are appended to `done`.
    pub fn train_chunk(&mut self, done: &mut Vec<EpisodeStats>) -> Result<(), LearnError> {
        match self {
            AnyTrainer::Off(t) => {
                done.push(t.train_episode()?);
                Ok(())
            }
            AnyTrainer::On(t) => t.train_rollout(done).map(|_| ()),
        }
    }

    /// One greedy episode on `env` from `seed`.
    pub fn evaluate(&mut self, env: &mut dyn Env, seed: u64) -> EpisodeStats {
        match self {
            AnyTrainer::Off(t) => t.evaluate(env, seed),
            AnyTrainer::On(t) => t.evaluate(env, seed),
        }
    }

    /// Starts a greedy episode of [`AnyTrainer::act_greedy`].
    pub fn begin_episode(&mut self) {
        match self {
            AnyTrainer::Off(t) => t.learner.begin_episode(),
            AnyTrainer::On(t) => t.begin_episode(),
        }
    }

    /// Greedy actions for one environment's observations (`obs`: `[N, stride]`).
    pub fn act_greedy(&mut self, obs: &[f32], stride: usize, actions: &mut [usize]) {
        match self {
            AnyTrainer::Off(t) => {
                let mut unused = chorus_rng::Rng::new(0);
                t.learner.act(obs, stride, 0.0, &mut unused, actions)
            }
            AnyTrainer::On(t) => t.act_greedy(obs, actions, None),
        }
    }

    /// [`AnyTrainer::act_greedy`], returning each agent's sent message as words (language
    /// agents; empty otherwise).
    pub fn act_greedy_messages(
        &mut self,
        obs: &[f32],
        stride: usize,
        actions: &mut [usize],
    ) -> Vec<String> {
        match self {
            AnyTrainer::On(t) if t.msg_len() > 0 && t.learner.comm().token_messages() => {
                let (n, l) = (actions.len(), t.msg_len());
                let mut sent = vec![0u32; n * l];
                t.act_greedy(obs, actions, Some(&mut sent));
                (0..n)
                    .map(|i| t.decode(&sent[i * l..(i + 1) * l]))
                    .collect()
            }
            _ => {
                self.act_greedy(obs, stride, actions);
                Vec::new()
            }
        }
    }

    /// Copies every network parameter of `src` (a trained run of the same learner family and
    /// sizes) into this trainer, matched by tensor name and shape (see `run.init_from`).
    pub fn init_from(&mut self, src: &AnyTrainer) -> Result<()> {
        match (self, src) {
            (AnyTrainer::Off(d), AnyTrainer::Off(s)) => {
                copy_params(&mut d.learner.params, &s.learner.params)?;
                copy_params(&mut d.learner.target, &s.learner.target)?;
            }
            (AnyTrainer::On(d), AnyTrainer::On(s)) => {
                copy_params(&mut d.learner.params, &s.learner.params)?;
                if d.learner.value_norms().len() != s.learner.value_norms().len() {
                    anyhow::bail!("the source run has another number of agents");
                }
                d.learner.set_value_norms(s.learner.value_norms());
            }
            _ => anyhow::bail!(
                "the source run is of the other learner family (value-based vs MAPPO)"
            ),
        }
        Ok(())
    }

    /// The learner's parameters (for `model.safetensors`).
    pub fn params(&self) -> &Params {
        match self {
            AnyTrainer::Off(t) => &t.learner.params,
            AnyTrainer::On(t) => &t.learner.params,
        }
    }

    /// The state to checkpoint.
    pub fn state(&self) -> AnyStateRef<'_> {
        match self {
            AnyTrainer::Off(t) => AnyStateRef::Off(t.state()),
            AnyTrainer::On(t) => AnyStateRef::On(Box::new(t.state())),
        }
    }

    /// Restores a checkpointed state.
    pub fn restore(&mut self, s: AnyState) -> Result<()> {
        match (self, s) {
            (AnyTrainer::Off(t), AnyState::Off(s)) => t.restore(*s)?,
            (AnyTrainer::On(t), AnyState::On(s)) => t.restore(*s)?,
            _ => anyhow::bail!("the checkpoint is of another learner family than the config"),
        }
        Ok(())
    }

    /// A short status for the progress bar (ε of the value-based learners; MAPPO's latest
    /// rollout and update times and entropy).
    pub fn status(&self) -> String {
        match self {
            AnyTrainer::Off(t) => format!("eps {:.3}", t.epsilon()),
            AnyTrainer::On(t) => {
                let mut s = t
                    .last_update
                    .map(|u| {
                        format!(
                            "rollout {:.2}s update {:.2}s entropy {:.3} lr×{}",
                            t.last_times.0, t.last_times.1, u.entropy, u.lr_scale
                        )
                    })
                    .unwrap_or_default();
                if t.last_accuracy.messages > 0 {
                    s += &format!(
                        " msg exact {:.3} eps {:.3}",
                        t.last_accuracy.exact_ratio(),
                        t.eps
                    );
                }
                s
            }
        }
    }

    /// `(updates, seconds in updates, GEMM flops of one update)` of this process.
    pub fn update_work(&self, cfg: &Config) -> (u64, f64, f64) {
        match self {
            AnyTrainer::Off(t) => (
                t.updates_here,
                t.update_seconds,
                t.update_flops(cfg.novelty()),
            ),
            AnyTrainer::On(t) => (t.updates_here, t.update_seconds, t.update_flops()),
        }
    }
}

/// Builds a run's trainer from its `run.json` config (for `eval` and `render`).
pub fn build(cfg: &Config) -> Result<AnyTrainer> {
    AnyTrainer::new(cfg).context("building the learner")
}

/// `dst ← src` tensor by tensor, matched by name; every tensor of `dst` must exist in `src`
/// with the same shape, and `src` must have no other tensors.
fn copy_params(dst: &mut Params, src: &Params) -> Result<()> {
    if dst.infos().len() != src.infos().len() {
        let missing = src
            .infos()
            .iter()
            .find(|i| dst.find(&i.name).is_none())
            .or_else(|| dst.infos().iter().find(|i| src.find(&i.name).is_none()))
            .map_or_else(String::new, |i| format!(" (e.g. `{}`)", i.name));
        anyhow::bail!(
            "the source run has {} parameter tensors, this config {}{missing}",
            src.infos().len(),
            dst.infos().len()
        );
    }
    let infos = dst.infos().to_vec();
    for i in infos {
        let Some(j) = src.find(&i.name) else {
            anyhow::bail!("the source run has no tensor `{}`", i.name);
        };
        let sj = src.info(j);
        if sj.shape != i.shape {
            anyhow::bail!(
                "tensor `{}` is {:?} in the source run, {:?} in this config",
                i.name,
                sj.shape,
                i.shape
            );
        }
        dst.data[i.offset..i.offset + i.len].copy_from_slice(src.get(j));
    }
    Ok(())
}
