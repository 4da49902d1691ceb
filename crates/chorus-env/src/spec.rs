//! Static description of an environment and the per-step outcome.

use crate::EnvError;
use serde::Serialize;

/// Sizes and metadata of an environment, fixed for its life.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EnvSpec {
    /// Registry name, e.g. `"predator_prey"`.
    pub name: String,
    /// Number of learning agents.
    pub n_agents: usize,
    /// Observation size of each agent.
    pub obs_dims: Vec<usize>,
    /// Row stride of observation buffers: the largest entry of `obs_dims`.
    pub obs_stride: usize,
    /// Number of discrete actions of each agent.
    pub n_actions: Vec<usize>,
    /// Size of [`crate::Env::global_state`].
    pub state_dim: usize,
    /// Steps after which an episode is truncated.
    pub max_steps: usize,
    /// Whether agents receive different rewards (box pushing, MPE); otherwise every entry of the
    /// reward buffer equals the team reward.
    pub per_agent_rewards: bool,
    /// Human-readable action names for agent 0 (all agents where they share an action space).
    pub action_names: Vec<String>,
}

impl EnvSpec {
    /// A spec where every agent has the same observation size and action count, and the global
    /// state is the joint observation.
    pub fn uniform(
        name: &str,
        n_agents: usize,
        obs_dim: usize,
        n_actions: usize,
        max_steps: usize,
    ) -> Self {
        Self {
            name: name.to_string(),
            n_agents,
            obs_dims: vec![obs_dim; n_agents],
            obs_stride: obs_dim,
            n_actions: vec![n_actions; n_agents],
            state_dim: obs_dim * n_agents,
            max_steps,
            per_agent_rewards: false,
            action_names: Vec::new(),
        }
    }

    /// Length of an observation buffer: `n_agents * obs_stride`.
    pub fn obs_len(&self) -> usize {
        self.n_agents * self.obs_stride
    }

    /// Checks the number of actions and each action's range.
    pub fn check_actions(&self, actions: &[usize]) -> Result<(), EnvError> {
        if actions.len() != self.n_agents {
            return Err(EnvError::WrongActionCount {
                env: self.name.clone(),
                expected: self.n_agents,
                got: actions.len(),
            });
        }
        for (agent, (&a, &n)) in actions.iter().zip(&self.n_actions).enumerate() {
            if a >= n {
                return Err(EnvError::ActionOutOfRange {
                    env: self.name.clone(),
                    agent,
                    action: a,
                    n_actions: n,
                });
            }
        }
        Ok(())
    }

    /// Checks the lengths of the observation and reward buffers.
    pub fn check_buffers(&self, obs: &[f32], rewards: &[f32]) -> Result<(), EnvError> {
        if obs.len() != self.obs_len() {
            return Err(EnvError::WrongBuffer {
                env: self.name.clone(),
                buffer: "observation",
                expected: self.obs_len(),
                got: obs.len(),
            });
        }
        if rewards.len() != self.n_agents {
            return Err(EnvError::WrongBuffer {
                env: self.name.clone(),
                buffer: "reward",
                expected: self.n_agents,
                got: rewards.len(),
            });
        }
        Ok(())
    }
}

/// What one step produced, besides the observations and per-agent rewards written into the
/// caller's buffers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StepOutcome {
    /// The team reward: the shared reward where the task has one, else the mean of the
    /// per-agent rewards (what QMIX optimises, seed-code §1.4).
    pub team_reward: f32,
    /// The episode reached a terminal state of the task (success, all preys caught).
    pub terminated: bool,
    /// The episode was cut by the step limit without reaching a terminal state.
    pub truncated: bool,
}

impl StepOutcome {
    /// Whether the episode is over for either reason.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}
