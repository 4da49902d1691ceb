//! The Chorus environment API: decentralised partially observable Markov decision processes
//! (Dec-POMDPs, thesis §3.2.1) with per-agent `f32` observations, discrete actions, a team reward
//! and an explicit, serialisable state.
//!
//! This crate defines the contract ([`Env`], [`EnvSpec`], [`StepOutcome`], [`Oracle`]), the
//! software [`render`] canvas every environment draws on, and the one-step matrix games of thesis
//! §4.2.2 as the smallest complete implementation. The particle worlds live in `chorus-mpe`, the
//! grid worlds in `chorus-gridworld`, and `chorus-zoo` names them all.
//!
//! ## Buffer layout
//! Observations are written into caller-owned slices of length `n_agents * obs_stride`, agent `i`
//! at `obs[i * obs_stride .. i * obs_stride + obs_dims[i]]`. Where agents have different
//! observation sizes (speaker–listener) the tail of the shorter rows is zero. Rewards are written
//! per agent into a slice of length `n_agents`. Nothing here allocates per step.
#![warn(missing_docs)]

pub mod batch;
pub mod error;
pub mod matrix;
pub mod render;
pub mod spec;

pub use chorus_rng::Rng;
pub use error::EnvError;
pub use render::{Canvas, Frame, Rgb};
pub use spec::{EnvSpec, StepOutcome};

/// A cooperative multi-agent environment.
///
/// The trait is object safe so that tools (the CLI, the experiment runner) can hold any
/// environment as `Box<dyn Env>`; learners may be generic over `E: Env` for static dispatch.
///
/// Randomness: an environment owns its generator, which [`Env::reset`] re-seeds. The same seed
/// and the same actions therefore give the same episode bit for bit.
pub trait Env: Send {
    /// Sizes and metadata. Constant over the environment's life.
    fn spec(&self) -> &EnvSpec;

    /// Starts a new episode from `seed` and writes the first observations.
    fn reset(&mut self, seed: u64, obs: &mut [f32]);

    /// Advances one step. `actions[i]` is agent `i`'s action index.
    ///
    /// Callers must pass exactly `n_agents` actions, each below that agent's action count
    /// ([`Env::try_step`] checks this and is the entry point for untrusted input); an
    /// out-of-range action may panic. After `terminated || truncated` the caller resets.
    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome;

    /// The environment's full dynamic state (positions, velocities, step counter, ...) as JSON,
    /// in the documented per-environment format. Not a hot path: allocates.
    fn state_json(&self) -> serde_json::Value;

    /// Resets to an explicit state (see [`Env::state_json`]) and writes its observations. Fields
    /// the format marks optional take their episode-start values (e.g. zero velocity, step 0).
    /// The generator is re-seeded from `seed` for whatever randomness the episode still uses.
    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError>;

    /// The global state for centralised training, `spec().state_dim` values. The default is
    /// the joint observation in agent order (what QMIX's mixer and MAPPO's critic consume).
    fn global_state(&self, obs: &[f32], out: &mut [f32]) {
        let spec = self.spec();
        let mut k = 0;
        for i in 0..spec.n_agents {
            let row = &obs[i * spec.obs_stride..i * spec.obs_stride + spec.obs_dims[i]];
            out[k..k + row.len()].copy_from_slice(row);
            k += row.len();
        }
    }

    /// The task's language oracle (thesis §5.4.1), if the task has a language.
    fn oracle(&self) -> Option<&dyn Oracle> {
        None
    }

    /// Targets caught so far in the current episode, for tasks that count captures
    /// (Predator-Prey's preys); `None` for the others.
    fn captures(&self) -> Option<usize> {
        None
    }

    /// Steps with externally supplied moves for the environment's scripted, non-learning
    /// entities (Predator-Prey's preys), so that an episode recorded elsewhere replays exactly.
    /// `scripted[j]` is entity `j`'s move in the agents' action numbering. Environments without
    /// scripted entities return [`EnvError::Unsupported`].
    fn step_scripted(
        &mut self,
        actions: &[usize],
        scripted: &[usize],
        obs: &mut [f32],
        rewards: &mut [f32],
    ) -> Result<StepOutcome, EnvError> {
        let _ = (actions, scripted, obs, rewards);
        Err(EnvError::Unsupported {
            env: self.spec().name.clone(),
            what: "scripted moves",
        })
    }

    /// Draws the current state.
    fn render(&self) -> Frame;

    /// Checks `actions` against the spec, then steps. Use this for any input that did not come
    /// from a policy over the right action space.
    fn try_step(
        &mut self,
        actions: &[usize],
        obs: &mut [f32],
        rewards: &mut [f32],
    ) -> Result<StepOutcome, EnvError> {
        self.spec().check_actions(actions)?;
        self.spec().check_buffers(obs, rewards)?;
        Ok(self.step(actions, obs, rewards))
    }
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        (**self).reset(seed, obs)
    }
    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        (**self).step(actions, obs, rewards)
    }
    fn state_json(&self) -> serde_json::Value {
        (**self).state_json()
    }
    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        (**self).reset_to_json(state, seed, obs)
    }
    fn global_state(&self, obs: &[f32], out: &mut [f32]) {
        (**self).global_state(obs, out)
    }
    fn oracle(&self) -> Option<&dyn Oracle> {
        (**self).oracle()
    }
    fn captures(&self) -> Option<usize> {
        (**self).captures()
    }
    fn step_scripted(
        &mut self,
        actions: &[usize],
        scripted: &[usize],
        obs: &mut [f32],
        rewards: &mut [f32],
    ) -> Result<StepOutcome, EnvError> {
        (**self).step_scripted(actions, scripted, obs, rewards)
    }
    fn render(&self) -> Frame {
        (**self).render()
    }
}

/// A rule-based describer of observations in a task's pre-defined language (thesis §5.4.1).
///
/// Token ids follow the authors' vocabulary layout: `0 = <SOS>` (also the padding id), `1 = <EOS>`,
/// then the task's words. A description is written as word ids followed by one EOS and zero
/// padding up to [`Oracle::max_len`] + 1 slots.
pub trait Oracle: Send + Sync {
    /// Every token, indexed by id, including `<SOS>` and `<EOS>`.
    fn vocab(&self) -> &[&'static str];
    /// The most word tokens a description has (EOS excluded).
    fn max_len(&self) -> usize;
    /// Describes one agent's observation `agent_obs` (its `obs_dims[i]` values) into `out`
    /// (length at least `max_len() + 1`): word ids, EOS, then zeros. Returns the number of word
    /// tokens written (EOS excluded).
    fn describe(&self, agent_obs: &[f32], out: &mut [u32]) -> usize;
    /// Turns token ids back into text: words joined by spaces, stopping at EOS, skipping SOS.
    fn decode(&self, tokens: &[u32]) -> String {
        let vocab = self.vocab();
        let mut words = Vec::new();
        for &t in tokens {
            match t {
                0 => continue,
                1 => break,
                t => words.push(vocab.get(t as usize).copied().unwrap_or("<UNK>")),
            }
        }
        words.join(" ")
    }
}

/// Writes per-agent rewards all equal to `team` and returns it: the common case of a shared
/// team reward.
#[inline]
pub fn fill_team_reward(rewards: &mut [f32], team: f32) -> f32 {
    rewards.fill(team);
    team
}
