//! `simple_speaker_listener`: `mpe2` 1.1.1's `simple_speaker_listener_v4` (the only version
//! `mpe2` ships; PettingZoo's v4 is the same task).
//!
//! Agent 0, the *speaker*, cannot move (it is never integrated) and sees only the colour of the
//! goal landmark (3 values). Its action `Discrete(3)` sets its communication state `c` to the
//! one-hot of the word after the physics step. Agent 1, the *listener*, cannot speak and moves
//! with `mpe2`'s integer convention (1 = −x, 2 = +x, 3 = −y, 4 = +y, times 5); it observes its
//! velocity, the landmarks' positions relative to itself and the speaker's `c` (11 values).
//! Observation rows are `obs_stride = 11` wide; the speaker's row is zero after its 3 values.
//!
//! Agents have radius 0.075, landmarks 0.04, and nothing collides. Landmark colours are
//! (0.65, 0.15, 0.15), (0.15, 0.65, 0.15), (0.15, 0.15, 0.65); the listener is drawn in the goal's
//! colour plus 0.45. Reward, shared by both: `−‖p_listener − p_goal‖²`. Truncation after
//! `max_cycles` (25) steps. Physics: [`WorldParams::mpe2`]. Global state: the two observations
//! concatenated (14 values), as `mpe2`'s `state()`.
//!
//! Reset: goal uniform in {0, 1, 2}, then both agents and every landmark `uniform(−1, 1)²`.

use crate::common::{self, Extras};
use crate::world::{ActionConvention, Entity, World, WorldParams};
use chorus_env::{fill_team_reward, Env, EnvError, EnvSpec, Frame, Rgb, Rng, StepOutcome};
use serde::{Deserialize, Serialize};
use serde_json::json;

const NAME: &str = "simple_speaker_listener";
const DIM_C: usize = 3;
const N_LANDMARKS: usize = 3;
const SPEAKER_OBS: usize = 3;
const LISTENER_OBS: usize = 11;
/// Landmark colours, in landmark order.
pub const LANDMARK_COLORS: [[f64; 3]; 3] =
    [[0.65, 0.15, 0.15], [0.15, 0.65, 0.15], [0.15, 0.15, 0.65]];

/// Arguments of `simple_speaker_listener_v4` that change the task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpeakerListenerConfig {
    /// Steps per episode before truncation.
    pub max_cycles: usize,
}

impl Default for SpeakerListenerConfig {
    fn default() -> Self {
        Self { max_cycles: 25 }
    }
}

/// A speaker that knows the goal and a listener that must reach it.
#[derive(Clone, Debug)]
pub struct SpeakerListener {
    cfg: SpeakerListenerConfig,
    spec: EnvSpec,
    world: World,
    rng: Rng,
    step: usize,
    goal: usize,
    comm: [f64; DIM_C],
}

impl SpeakerListener {
    /// Builds the task; rejects `max_cycles == 0`.
    pub fn new(cfg: SpeakerListenerConfig) -> Result<Self, EnvError> {
        if cfg.max_cycles == 0 {
            return Err(EnvError::bad_config(NAME, "max_cycles must be positive"));
        }
        let mut speaker = Entity::agent(0.075, 1.0);
        speaker.movable = false;
        speaker.collide = false;
        let mut listener = Entity::agent(0.075, 1.0);
        listener.collide = false;
        let mut entities = vec![speaker, listener];
        for c in LANDMARK_COLORS {
            let mut l = Entity::landmark(0.04);
            l.color = c;
            entities.push(l);
        }
        let spec = EnvSpec {
            name: NAME.to_string(),
            n_agents: 2,
            obs_dims: vec![SPEAKER_OBS, LISTENER_OBS],
            obs_stride: LISTENER_OBS,
            n_actions: vec![DIM_C, 5],
            state_dim: SPEAKER_OBS + LISTENER_OBS,
            max_steps: cfg.max_cycles,
            per_agent_rewards: false,
            action_names: ["say_0", "say_1", "say_2"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
        };
        let mut env = Self {
            world: World::new(WorldParams::mpe2(), entities),
            cfg,
            spec,
            rng: Rng::new(0),
            step: 0,
            goal: 0,
            comm: [0.0; DIM_C],
        };
        env.set_colors();
        Ok(env)
    }

    /// The configuration.
    pub fn config(&self) -> &SpeakerListenerConfig {
        &self.cfg
    }

    /// The physics world (speaker, listener, then landmarks).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The listener's goal landmark.
    pub fn goal(&self) -> usize {
        self.goal
    }

    /// The speaker's communication state `c`.
    pub fn comm(&self) -> [f64; DIM_C] {
        self.comm
    }

    fn set_colors(&mut self) {
        let g = LANDMARK_COLORS[self.goal];
        self.world.entities[0].color = [0.25; 3];
        self.world.entities[1].color = [g[0] + 0.45, g[1] + 0.45, g[2] + 0.45];
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let es = &self.world.entities;
        let (speaker, listener) = obs.split_at_mut(LISTENER_OBS);
        let mut k = 0;
        for c in LANDMARK_COLORS[self.goal] {
            k = common::put(speaker, k, c);
        }
        speaker[k..].fill(0.0);
        let me = &es[1];
        let mut k = common::put(listener, 0, me.vel[0]);
        k = common::put(listener, k, me.vel[1]);
        for l in &es[2..] {
            k = common::put(listener, k, l.pos[0] - me.pos[0]);
            k = common::put(listener, k, l.pos[1] - me.pos[1]);
        }
        for &c in &self.comm {
            k = common::put(listener, k, c);
        }
    }

    fn reward(&self) -> f64 {
        let es = &self.world.entities;
        let g = &es[2 + self.goal];
        let dx = es[1].pos[0] - g.pos[0];
        let dy = es[1].pos[1] - g.pos[1];
        -(dx * dx + dy * dy)
    }
}

impl Env for SpeakerListener {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rng = Rng::new(seed);
        self.goal = self.rng.index(N_LANDMARKS);
        for e in self.world.entities.iter_mut() {
            e.pos = [self.rng.uniform(-1.0, 1.0), self.rng.uniform(-1.0, 1.0)];
            e.vel = [0.0; 2];
        }
        self.comm = [0.0; DIM_C];
        self.step = 0;
        self.set_colors();
        self.write_obs(obs);
    }

    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        let f = ActionConvention::Mpe2.force(actions[1], 5.0);
        self.world.set_action_force(1, f);
        self.world.step();
        self.comm = [0.0; DIM_C];
        self.comm[actions[0].min(DIM_C - 1)] = 1.0;
        self.step += 1;
        self.write_obs(obs);
        let r = self.reward() as f32;
        StepOutcome {
            team_reward: fill_team_reward(rewards, r),
            terminated: false,
            truncated: self.step >= self.cfg.max_cycles,
        }
    }

    fn state_json(&self) -> serde_json::Value {
        let es = &self.world.entities;
        json!({
            "agents": common::bodies_json(&es[..2]),
            "landmarks": common::positions_json(&es[2..]),
            "goal_landmark": self.goal,
            "comm": self.comm.to_vec(),
            "step": self.step,
        })
    }

    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        // `comm` here is the speaker's state alone: one row. Accept both `[c0, c1, c2]` and
        // `[[c0, c1, c2]]` by normalising the flat form first.
        let mut state = state.clone();
        if let Some(c) = state.get_mut("comm") {
            if c.as_array()
                .is_some_and(|a| a.iter().all(|v| v.is_number()) && !a.is_empty())
            {
                *c = serde_json::Value::Array(vec![c.clone()]);
            }
        }
        let extras = Extras {
            goal_landmark: true,
            comm: true,
            ..Extras::default()
        };
        let s = common::parse_state(NAME, &state, 2, N_LANDMARKS, self.cfg.max_cycles, extras)?;
        let goal = s
            .goal_landmark
            .ok_or_else(|| EnvError::bad_state(NAME, "missing key 'goal_landmark'"))?;
        if goal >= N_LANDMARKS {
            return Err(EnvError::bad_state(
                NAME,
                format!("goal_landmark {goal} is not below {N_LANDMARKS}"),
            ));
        }
        let mut comm = [0.0; DIM_C];
        if let Some(c) = &s.comm {
            common::check_comm(NAME, c, 1, DIM_C)?;
            comm.copy_from_slice(&c[0]);
        }
        self.rng = Rng::new(seed);
        common::apply_bodies(&mut self.world, 0, &s.agents, true);
        common::apply_bodies(&mut self.world, 2, &s.landmarks, false);
        self.goal = goal;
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
        for e in &self.world.entities[..2] {
            common::draw_entity(&mut f, &v, e, 0.8);
        }
        let g = &self.world.entities[2 + self.goal];
        let (cx, cy) = v.to_px(g.pos[0] as f32, g.pos[1] as f32);
        f.stroke_circle(cx, cy, v.len_px(g.size as f32) + 4.0, 1.5, Rgb::BLACK);
        f
    }
}
