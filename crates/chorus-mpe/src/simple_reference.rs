//! `simple_reference`: `mpe2` 1.1.1's `simple_reference_v3`.
//!
//! Two agents (radius 0.05, no contacts, both speak and move) and three landmarks coloured red
//! (0.75, 0.25, 0.25), green (0.25, 0.75, 0.25) and blue (0.25, 0.25, 0.75). Agent i knows a goal
//! landmark `g_i` that its *partner* must reach, and can only tell it by talking.
//!
//! Action: `Discrete(50)`. `mpe2`'s `_execute_world_step` decomposes index `a` into the move
//! `a % 5` (integer convention: 1 = −x, 2 = +x, 3 = −y, 4 = +y, times 5) and the word `a / 5`
//! (0..10), which sets the agent's communication state `c` to the one-hot of that word after the
//! physics step.
//!
//! Observation of agent i (21): own velocity (2), landmark positions relative to the agent (6),
//! the colour of `g_i` (3), the partner's communication state `c` (10).
//!
//! Reward of agent i: `local_i = −dist(partner, landmark g_i)`, `global = (local_0 + local_1)/2`,
//! `r_i = global·(1 − local_ratio) + local_i·local_ratio`. Team reward = mean of the two.
//! Truncation after `max_cycles` (25) steps; no termination. Physics: [`WorldParams::mpe2`].
//!
//! Reset: `g_0`, `g_1` uniform in {0, 1, 2}, then each agent and each landmark `uniform(−1, 1)²`,
//! velocities and `c` zero.

use crate::common::{self, Extras};
use crate::world::{dist, ActionConvention, Entity, World, WorldParams};
use chorus_env::{Env, EnvError, EnvSpec, Frame, Rgb, Rng, StepOutcome};
use serde::{Deserialize, Serialize};
use serde_json::json;

const NAME: &str = "simple_reference";
const DIM_C: usize = 10;
const N_LANDMARKS: usize = 3;
const SENSITIVITY: f64 = 5.0;
/// Landmark colours, in landmark order.
pub const LANDMARK_COLORS: [[f64; 3]; 3] =
    [[0.75, 0.25, 0.25], [0.25, 0.75, 0.25], [0.25, 0.25, 0.75]];

/// Arguments of `simple_reference_v3` that change the task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimpleReferenceConfig {
    /// Weight of the agent's own distance term; the mean over agents gets `1 − local_ratio`.
    pub local_ratio: f64,
    /// Steps per episode before truncation.
    pub max_cycles: usize,
}

impl Default for SimpleReferenceConfig {
    fn default() -> Self {
        Self {
            local_ratio: 0.5,
            max_cycles: 25,
        }
    }
}

/// Two agents that each guide the other to a landmark only they know.
#[derive(Clone, Debug)]
pub struct SimpleReference {
    cfg: SimpleReferenceConfig,
    spec: EnvSpec,
    world: World,
    rng: Rng,
    step: usize,
    goals: [usize; 2],
    comm: [[f64; DIM_C]; 2],
}

impl SimpleReference {
    /// Builds the task; rejects `local_ratio ∉ [0, 1]` and `max_cycles == 0`.
    pub fn new(cfg: SimpleReferenceConfig) -> Result<Self, EnvError> {
        if !(0.0..=1.0).contains(&cfg.local_ratio) {
            return Err(EnvError::bad_config(
                NAME,
                format!("local_ratio {} is not in [0, 1]", cfg.local_ratio),
            ));
        }
        if cfg.max_cycles == 0 {
            return Err(EnvError::bad_config(NAME, "max_cycles must be positive"));
        }
        let mut entities = Vec::with_capacity(2 + N_LANDMARKS);
        for _ in 0..2 {
            let mut a = Entity::agent(0.05, 1.0);
            a.collide = false;
            entities.push(a);
        }
        for c in LANDMARK_COLORS {
            let mut l = Entity::landmark(0.05);
            l.color = c;
            entities.push(l);
        }
        let mut spec = EnvSpec::uniform(NAME, 2, 21, 5 * DIM_C, cfg.max_cycles);
        spec.per_agent_rewards = true;
        let moves = ["noop", "left", "right", "down", "up"];
        spec.action_names = (0..5 * DIM_C)
            .map(|a| format!("{}+say{}", moves[a % 5], a / 5))
            .collect();
        let mut env = Self {
            world: World::new(WorldParams::mpe2(), entities),
            cfg,
            spec,
            rng: Rng::new(0),
            step: 0,
            goals: [0, 0],
            comm: [[0.0; DIM_C]; 2],
        };
        env.set_colors();
        Ok(env)
    }

    /// The configuration.
    pub fn config(&self) -> &SimpleReferenceConfig {
        &self.cfg
    }

    /// The physics world (agents, then landmarks).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// `goals()[i]`: the landmark agent i wants its partner to reach (`mpe2`'s `goal_b`).
    pub fn goals(&self) -> [usize; 2] {
        self.goals
    }

    /// The agents' communication states `c`.
    pub fn comm(&self) -> &[[f64; DIM_C]; 2] {
        &self.comm
    }

    /// `mpe2` paints each agent in the colour of the landmark its partner wants it to reach.
    fn set_colors(&mut self) {
        self.world.entities[1].color = LANDMARK_COLORS[self.goals[0]];
        self.world.entities[0].color = LANDMARK_COLORS[self.goals[1]];
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let es = &self.world.entities;
        for i in 0..2 {
            let row = &mut obs[i * 21..(i + 1) * 21];
            let me = &es[i];
            let mut k = common::put(row, 0, me.vel[0]);
            k = common::put(row, k, me.vel[1]);
            for l in &es[2..] {
                k = common::put(row, k, l.pos[0] - me.pos[0]);
                k = common::put(row, k, l.pos[1] - me.pos[1]);
            }
            for c in LANDMARK_COLORS[self.goals[i]] {
                k = common::put(row, k, c);
            }
            for &c in &self.comm[1 - i] {
                k = common::put(row, k, c);
            }
        }
    }

    fn local(&self, i: usize) -> f64 {
        let es = &self.world.entities;
        -dist(es[1 - i].pos, es[2 + self.goals[i]].pos)
    }
}

impl Env for SimpleReference {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rng = Rng::new(seed);
        self.goals = [self.rng.index(N_LANDMARKS), self.rng.index(N_LANDMARKS)];
        for e in self.world.entities.iter_mut() {
            e.pos = [self.rng.uniform(-1.0, 1.0), self.rng.uniform(-1.0, 1.0)];
            e.vel = [0.0; 2];
        }
        self.comm = [[0.0; DIM_C]; 2];
        self.step = 0;
        self.set_colors();
        self.write_obs(obs);
    }

    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        for (i, &a) in actions.iter().enumerate().take(2) {
            let f = ActionConvention::Mpe2.force(a % 5, SENSITIVITY);
            self.world.set_action_force(i, f);
        }
        self.world.step();
        for (i, &a) in actions.iter().enumerate().take(2) {
            self.comm[i] = [0.0; DIM_C];
            self.comm[i][(a / 5).min(DIM_C - 1)] = 1.0;
        }
        self.step += 1;
        self.write_obs(obs);
        let (l0, l1) = (self.local(0), self.local(1));
        let global = (l0 + l1) / 2.0;
        let lr = self.cfg.local_ratio;
        let r0 = global * (1.0 - lr) + l0 * lr;
        let r1 = global * (1.0 - lr) + l1 * lr;
        rewards[0] = r0 as f32;
        rewards[1] = r1 as f32;
        StepOutcome {
            team_reward: ((r0 + r1) / 2.0) as f32,
            terminated: false,
            truncated: self.step >= self.cfg.max_cycles,
        }
    }

    fn state_json(&self) -> serde_json::Value {
        let es = &self.world.entities;
        json!({
            "agents": common::bodies_json(&es[..2]),
            "landmarks": common::positions_json(&es[2..]),
            "goal_landmarks": self.goals,
            "comm": [self.comm[0].to_vec(), self.comm[1].to_vec()],
            "step": self.step,
        })
    }

    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        let extras = Extras {
            goal_landmarks: true,
            comm: true,
            ..Extras::default()
        };
        let s = common::parse_state(NAME, state, 2, N_LANDMARKS, self.cfg.max_cycles, extras)?;
        let goals = s
            .goal_landmarks
            .ok_or_else(|| EnvError::bad_state(NAME, "missing key 'goal_landmarks'"))?;
        if goals.len() != 2 || goals.iter().any(|&g| g >= N_LANDMARKS) {
            return Err(EnvError::bad_state(
                NAME,
                format!(
                    "goal_landmarks must be 2 landmark indices below {N_LANDMARKS}, got {goals:?}"
                ),
            ));
        }
        let mut comm = [[0.0; DIM_C]; 2];
        if let Some(c) = &s.comm {
            common::check_comm(NAME, c, 2, DIM_C)?;
            for (dst, src) in comm.iter_mut().zip(c) {
                dst.copy_from_slice(src);
            }
        }
        self.rng = Rng::new(seed);
        common::apply_bodies(&mut self.world, 0, &s.agents, true);
        common::apply_bodies(&mut self.world, 2, &s.landmarks, false);
        self.goals = [goals[0], goals[1]];
        self.comm = comm;
        self.step = s.step;
        self.set_colors();
        self.write_obs(obs);
        Ok(())
    }

    fn render(&self) -> Frame {
        let v = common::dynamic_view(&self.world);
        let mut f = Frame::new(v.size, v.size, Rgb::WHITE);
        for e in &self.world.entities[2..] {
            common::draw_entity(&mut f, &v, e, 1.0);
        }
        for (i, e) in self.world.entities[..2].iter().enumerate() {
            common::draw_entity(&mut f, &v, e, 0.8);
            // A small dark mark per spoken word index, so a frame shows who said what.
            if let Some(w) = self.comm[i].iter().position(|&c| c > 0.5) {
                let (cx, cy) = v.to_px(e.pos[0] as f32, e.pos[1] as f32);
                let r = v.len_px(e.size as f32);
                for k in 0..=w {
                    f.fill_circle(cx - r + 3.0 * k as f32, cy - r - 4.0, 1.2, Rgb::BLACK);
                }
            }
        }
        f
    }
}
