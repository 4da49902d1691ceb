//! Errors an environment reports to its caller. Every message names what was wrong and with which
//! value, so a one-line CLI error is enough to fix the input.

use thiserror::Error;

/// What can go wrong when driving an environment from untrusted input.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum EnvError {
    /// The number of actions does not match the number of agents.
    #[error("{env}: expected {expected} actions (one per agent), got {got}")]
    WrongActionCount {
        /// The environment's name.
        env: String,
        /// The count or length required.
        expected: usize,
        /// The count or length given.
        got: usize,
    },
    /// An action index is outside the agent's action space.
    #[error(
        "{env}: action {action} of agent {agent} is out of range (agent has {n_actions} actions)"
    )]
    ActionOutOfRange {
        /// The environment's name.
        env: String,
        /// The agent index.
        agent: usize,
        /// The action given.
        action: usize,
        /// The agent's number of actions.
        n_actions: usize,
    },
    /// A caller buffer has the wrong length.
    #[error("{env}: {buffer} buffer has length {got}, expected {expected}")]
    WrongBuffer {
        /// The environment's name.
        env: String,
        /// Which buffer.
        buffer: &'static str,
        /// The count or length required.
        expected: usize,
        /// The count or length given.
        got: usize,
    },
    /// Moves supplied for scripted entities (Predator-Prey's preys) are malformed.
    #[error("{env}: invalid scripted moves: {reason}")]
    BadScriptedMoves {
        /// The environment's name.
        env: String,
        /// What is wrong with it.
        reason: String,
    },
    /// An explicit state could not be used.
    #[error("{env}: invalid state: {reason}")]
    BadState {
        /// The environment's name.
        env: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The environment does not support the request.
    #[error("{env} does not support {what}")]
    Unsupported {
        /// The environment's name.
        env: String,
        /// The request.
        what: &'static str,
    },
    /// A configuration value is invalid.
    #[error("{env}: invalid configuration: {reason}")]
    BadConfig {
        /// The environment's name.
        env: String,
        /// What is wrong with it.
        reason: String,
    },
    /// No environment or preset of that name.
    #[error("unknown {kind} '{name}'; known: {known}")]
    Unknown {
        /// What was looked up (environment, preset).
        kind: String,
        /// The name given.
        name: String,
        /// The names that exist.
        known: String,
    },
}

impl EnvError {
    /// Shorthand for [`EnvError::BadState`].
    pub fn bad_state(env: &str, reason: impl Into<String>) -> Self {
        EnvError::BadState {
            env: env.to_string(),
            reason: reason.into(),
        }
    }

    /// Shorthand for [`EnvError::BadConfig`].
    pub fn bad_config(env: &str, reason: impl Into<String>) -> Self {
        EnvError::BadConfig {
            env: env.to_string(),
            reason: reason.into(),
        }
    }
}

/// Deserialises a JSON state into its typed form, turning serde's message into
/// [`EnvError::BadState`] (serde names the missing or unknown field and the expected type).
pub fn parse_state<T: serde::de::DeserializeOwned>(
    env: &str,
    state: &serde_json::Value,
) -> Result<T, EnvError> {
    T::deserialize(state).map_err(|e| EnvError::bad_state(env, e.to_string()))
}
