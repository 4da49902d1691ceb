//! `simple_spread`: `mpe2` 1.1.1's `simple_spread_v3` (peer-envs §6), with its default arguments.
//!
//! N agents (radius 0.15, mass 1, silent) must cover N landmarks (radius 0.05, no contacts).
//! Physics: [`WorldParams::mpe2`] (position-first integration, damping 0.25, contact 100 /
//! 1e-3), actions in `mpe2`'s integer convention (1 = −x, 2 = +x, 3 = −y, 4 = +y) times 5.
//!
//! Observation of agent i (6N values, 18 for N = 3): own velocity, own position, landmark
//! positions relative to the agent (landmark order), other agents' relative positions (agent
//! order, skipping i), then the other agents' communication state, 2 zeros each (silent agents).
//!
//! Reward of agent i: `global·(1 − local_ratio) + local_i·local_ratio` with
//! `global = −Σ_landmarks min_agents dist` and `local_i = −#{j ≠ i : dist(i, j) < 0.3}` (strict).
//! The team reward is the mean of the per-agent rewards. Episodes are truncated after
//! `max_cycles` steps and never terminate. The global state is the joint observation (`state()`).
//!
//! Reset: each agent, then each landmark, gets `uniform(−1, 1)²`. The generator is Chorus' own,
//! so a seed gives a different (equally distributed) start than numpy's PCG64 would; exact
//! episodes from `mpe2` replay through [`Env::reset_to_json`].

use crate::common::{self, Extras};
use crate::world::{closer_than, dist_sq, ActionConvention, Entity, World, WorldParams};
use chorus_env::{Env, EnvError, EnvSpec, Frame, Rgb, Rng, StepOutcome};
use serde::{Deserialize, Serialize};
use serde_json::json;

const NAME: &str = "simple_spread";
const AGENT_SIZE: f64 = 0.15;
const LANDMARK_SIZE: f64 = 0.05;
const SENSITIVITY: f64 = 5.0;
const DIM_C: usize = 2;

/// Arguments of `simple_spread_v3` that change the task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimpleSpreadConfig {
    /// Number of agents and of landmarks (`N`).
    pub n_agents: usize,
    /// Weight of the local (collision) reward; the global coverage reward gets `1 − local_ratio`.
    pub local_ratio: f64,
    /// Steps per episode before truncation.
    pub max_cycles: usize,
}

impl Default for SimpleSpreadConfig {
    fn default() -> Self {
        Self {
            n_agents: 3,
            local_ratio: 0.5,
            max_cycles: 25,
        }
    }
}

/// The cooperative navigation task of Lowe et al. (2017) as `mpe2` defines it.
#[derive(Clone, Debug)]
pub struct SimpleSpread {
    cfg: SimpleSpreadConfig,
    spec: EnvSpec,
    world: World,
    rng: Rng,
    step: usize,
}

impl SimpleSpread {
    /// Builds the task; rejects `n_agents == 0`, `local_ratio ∉ [0, 1]` and `max_cycles == 0`.
    pub fn new(cfg: SimpleSpreadConfig) -> Result<Self, EnvError> {
        let n = cfg.n_agents;
        if n == 0 {
            return Err(EnvError::bad_config(NAME, "n_agents must be at least 1"));
        }
        if !(0.0..=1.0).contains(&cfg.local_ratio) {
            return Err(EnvError::bad_config(
                NAME,
                format!("local_ratio {} is not in [0, 1]", cfg.local_ratio),
            ));
        }
        if cfg.max_cycles == 0 {
            return Err(EnvError::bad_config(NAME, "max_cycles must be positive"));
        }
        let mut entities = Vec::with_capacity(2 * n);
        for _ in 0..n {
            let mut a = Entity::agent(AGENT_SIZE, 1.0);
            a.color = [0.35, 0.35, 0.85];
            entities.push(a);
        }
        for _ in 0..n {
            entities.push(Entity::landmark(LANDMARK_SIZE));
        }
        let mut spec = EnvSpec::uniform(NAME, n, obs_dim(n), 5, cfg.max_cycles);
        spec.per_agent_rewards = true;
        spec.action_names = ["noop", "left", "right", "down", "up"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        Ok(Self {
            world: World::new(WorldParams::mpe2(), entities),
            cfg,
            spec,
            rng: Rng::new(0),
            step: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SimpleSpreadConfig {
        &self.cfg
    }

    /// The physics world (agents, then landmarks), for inspection and tests.
    pub fn world(&self) -> &World {
        &self.world
    }

    fn write_obs(&self, obs: &mut [f32]) {
        // the default N = 3 with the sizes known, so the row loops unroll
        match self.cfg.n_agents {
            3 => self.write_obs_n(obs, 3),
            n => self.write_obs_n(obs, n),
        }
    }

    #[inline(always)]
    fn write_obs_n(&self, obs: &mut [f32], n: usize) {
        // the spec's stride from n, so that with n known every row bound is too
        let stride = obs_dim(n);
        debug_assert_eq!(stride, self.spec.obs_stride);
        let (agents, rest) = self.world.entities.split_at(n);
        let landmarks = &rest[..n];
        // [vel, pos, landmarks − pos, other agents − pos, zero comm], sliced once per row
        for (i, row) in obs[..n * stride].chunks_exact_mut(stride).enumerate() {
            let me = &agents[i];
            let [px, py] = me.pos;
            let (own, row) = row.split_at_mut(4);
            own.copy_from_slice(&[me.vel[0] as f32, me.vel[1] as f32, px as f32, py as f32]);
            let (marks, row) = row.split_at_mut(2 * n);
            for (c, l) in marks.chunks_exact_mut(2).zip(landmarks) {
                c.copy_from_slice(&relative(l.pos, me.pos));
            }
            let (others, row) = row.split_at_mut(2 * (n - 1));
            let seen = agents[..i].iter().chain(&agents[i + 1..]);
            for (c, o) in others.chunks_exact_mut(2).zip(seen) {
                c.copy_from_slice(&relative(o.pos, me.pos));
            }
            row[..DIM_C * (n - 1)].fill(0.0);
        }
    }

    /// [`Env::step`] for `n` agents, inlined into a copy with `n = 3` known.
    #[inline(always)]
    fn step_n(
        &mut self,
        actions: &[usize],
        obs: &mut [f32],
        rewards: &mut [f32],
        n: usize,
    ) -> StepOutcome {
        for (i, &a) in actions.iter().enumerate().take(n) {
            let f = ActionConvention::Mpe2.force(a, SENSITIVITY);
            self.world.set_action_force(i, f);
        }
        self.world.step();
        self.step += 1;
        self.write_obs_n(obs, n);
        let team = self.rewards_n(rewards, n);
        StepOutcome {
            team_reward: team,
            terminated: false,
            truncated: self.step >= self.cfg.max_cycles,
        }
    }

    #[inline(always)]
    fn rewards_n(&self, rewards: &mut [f32], n: usize) -> f32 {
        let es = &self.world.entities;
        // −Σ_l min_a dist: the square root of the least squared distance is the least
        // distance, bit for bit (sqrt is correctly rounded, hence monotone)
        let mut global = 0.0f64;
        for l in &es[n..2 * n] {
            let mut m = f64::INFINITY;
            for a in &es[..n] {
                let d2 = dist_sq(a.pos, l.pos);
                if d2 < m {
                    m = d2;
                }
            }
            global -= m.sqrt();
        }
        // collision counts, once per pair (the distance is symmetric), kept in `rewards`
        let rewards = &mut rewards[..n];
        rewards.fill(0.0);
        for i in 0..n {
            for j in i + 1..n {
                if closer_than(dist_sq(es[j].pos, es[i].pos), es[j].size + es[i].size) {
                    rewards[i] -= 1.0;
                    rewards[j] -= 1.0;
                }
            }
        }
        let lr = self.cfg.local_ratio;
        let mut sum = 0.0f64;
        for r in rewards.iter_mut() {
            let local = *r as f64;
            let v = global * (1.0 - lr) + local * lr;
            *r = v as f32;
            sum += v;
        }
        (sum / n as f64) as f32
    }
}

/// Observation length of one agent among `n`: velocity, position, `n` landmarks, `n − 1` other
/// agents and their `n − 1` two-value communication states.
#[inline(always)]
fn obs_dim(n: usize) -> usize {
    6 * n
}

/// `b − a` cast to `f32`, both coordinates in one expression so that they vectorise together.
#[inline(always)]
fn relative(b: [f64; 2], a: [f64; 2]) -> [f32; 2] {
    [(b[0] - a[0]) as f32, (b[1] - a[1]) as f32]
}

impl Env for SimpleSpread {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rng = Rng::new(seed);
        for e in self.world.entities.iter_mut() {
            e.pos = [self.rng.uniform(-1.0, 1.0), self.rng.uniform(-1.0, 1.0)];
            e.vel = [0.0; 2];
        }
        self.step = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        match self.cfg.n_agents {
            3 => self.step_n(actions, obs, rewards, 3),
            n => self.step_n(actions, obs, rewards, n),
        }
    }

    fn state_json(&self) -> serde_json::Value {
        let n = self.cfg.n_agents;
        let es = &self.world.entities;
        json!({
            "agents": common::bodies_json(&es[..n]),
            "landmarks": common::positions_json(&es[n..]),
            "step": self.step,
        })
    }

    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        let n = self.cfg.n_agents;
        let s = common::parse_state(NAME, state, n, n, self.cfg.max_cycles, Extras::default())?;
        self.rng = Rng::new(seed);
        common::apply_bodies(&mut self.world, 0, &s.agents, true);
        common::apply_bodies(&mut self.world, n, &s.landmarks, false);
        self.step = s.step;
        self.write_obs(obs);
        Ok(())
    }

    fn render(&self) -> Frame {
        let v = common::dynamic_view(&self.world);
        let mut f = Frame::new(v.size, v.size, Rgb::WHITE);
        let n = self.cfg.n_agents;
        for e in &self.world.entities[n..] {
            common::draw_entity(&mut f, &v, e, 1.0);
        }
        for e in &self.world.entities[..n] {
            common::draw_entity(&mut f, &v, e, 0.8);
        }
        f
    }
}
