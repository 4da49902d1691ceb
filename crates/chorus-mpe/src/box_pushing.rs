//! Cooperative box pushing (thesis §4.7.3, Fig. 4.11), as the authors' `coop_push_corners.py`
//! implements it (seed-code §1.4).
//!
//! Entities in order: agents (radius 0.04, mass 0.4, no accel so sensitivity 5, colliding), one
//! object (radius 0.15, mass 1, movable, colliding; it moves only through contacts), one landmark
//! (radius 0.5, no contacts) sitting on a corner `c ∈ {0:(−1,−1), 1:(1,−1), 2:(1,1), 3:(−1,1)}`.
//! Physics: [`WorldParams::thesis`] with [`WallRule::Clamp`] (damping 0.8, contact 100 / 5e-3,
//! `Δ/(dist + 1e-6)`, original order; each axis is clamped to `[−1 + size, 1 − size]` whenever the
//! tentative position would cross, zeroing that velocity component). Actions use the authors'
//! one-hot convention (1 = +x, 2 = −x, 3 = +y, 4 = −y) times 5.
//!
//! Reward of agent i: −1 every step; +100 when the object is within 0.5 of the landmark
//! (`dist ≤ 0.5`), which also terminates the episode; −2 for each other agent with
//! `dist(i, j) ≤ r_i + r_j` (0.08). Agents can thus receive different rewards; the team reward is
//! their mean (what QMIX optimises). Truncation after 100 steps (a success on the last step
//! counts as termination, not truncation).
//! The thesis mentions only the +100 and the −1; the collision penalty is the authors' code
//! (`collision_pen = 2`), kept because the issue asks for it; set `collision_pen: 0` to drop it.
//!
//! Observation of agent i (16 for 2 agents): own position and velocity (4); per other agent
//! `[1, Δ/0.6, v]` if `dist ≤ 0.6` else `[0, 1, 1, 0, 0]`; the object likewise; the landmark
//! `[1, c + 1]` if `dist(agent, corner) ≤ 0.6 + 0.5` else `[0, 0]`.
//!
//! Reset: agents uniform in `[−1 + 0.04, 1 − 0.04]²` (no overlap check); then repeat {corner
//! uniform in 0..4, object uniform in `[−0.85, 0.85]²`} until `1 < dist(object, corner) < 2`.
//! The code gives the object (and landmark) a random colour; we paint them the green of the
//! thesis' Fig. 4.11 so the generator's stream depends on positions only.

use crate::common::{self, Extras};
use crate::world::{dist, ActionConvention, Entity, WallRule, World, WorldParams};
use chorus_env::{Env, EnvError, EnvSpec, Frame, Rgb, Rng, StepOutcome};
use serde::{Deserialize, Serialize};
use serde_json::json;

const NAME: &str = "box_pushing";
const AGENT_RADIUS: f64 = 0.04;
const AGENT_MASS: f64 = 0.4;
const SENSITIVITY: f64 = 5.0;
const OBJECT_RADIUS: f64 = 0.15;
const OBJECT_MASS: f64 = 1.0;
const LANDMARK_RADIUS: f64 = 0.5;
const OBJECT_COLOR: [f64; 3] = [0.3, 0.75, 0.3];
/// The four corners, indexed as the landmark observation reports them (minus one).
pub const CORNERS: [[f64; 2]; 4] = [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]];

/// Settings of the box-pushing task (the authors' defaults with the thesis' `obs_range`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BoxPushingConfig {
    /// Number of agents.
    pub n_agents: usize,
    /// Observation radius.
    pub obs_range: f64,
    /// Penalty per touching pair, charged to each agent of the pair.
    pub collision_pen: f64,
    /// Bonus when the object reaches the landmark.
    pub reward_done: f64,
    /// Cost of every step.
    pub step_penalty: f64,
    /// Steps per episode before truncation.
    pub max_steps: usize,
}

impl Default for BoxPushingConfig {
    fn default() -> Self {
        Self {
            n_agents: 2,
            obs_range: 0.6,
            collision_pen: 2.0,
            reward_done: 100.0,
            step_penalty: 1.0,
            max_steps: 100,
        }
    }
}

/// The cooperative box-pushing task.
#[derive(Clone, Debug)]
pub struct BoxPushing {
    cfg: BoxPushingConfig,
    spec: EnvSpec,
    world: World,
    rng: Rng,
    step: usize,
    corner: usize,
}

impl BoxPushing {
    /// Builds the task; rejects `n_agents == 0`, non-finite rewards, a non-positive or
    /// non-finite `obs_range` and `max_steps == 0`.
    pub fn new(cfg: BoxPushingConfig) -> Result<Self, EnvError> {
        if cfg.n_agents == 0 {
            return Err(EnvError::bad_config(NAME, "n_agents must be at least 1"));
        }
        if !(cfg.obs_range.is_finite() && cfg.obs_range > 0.0) {
            return Err(EnvError::bad_config(
                NAME,
                format!("obs_range must be positive, got {}", cfg.obs_range),
            ));
        }
        if ![cfg.collision_pen, cfg.reward_done, cfg.step_penalty]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(EnvError::bad_config(NAME, "rewards must be finite"));
        }
        if cfg.max_steps == 0 {
            return Err(EnvError::bad_config(NAME, "max_steps must be positive"));
        }
        let n = cfg.n_agents;
        let mut entities = Vec::with_capacity(n + 2);
        for i in 0..n {
            let mut a = Entity::agent(AGENT_RADIUS, AGENT_MASS);
            a.color = [0.0; 3];
            a.color[i % 3] = 1.0;
            entities.push(a);
        }
        let mut object = Entity::agent(OBJECT_RADIUS, OBJECT_MASS);
        object.color = OBJECT_COLOR;
        entities.push(object);
        let mut landmark = Entity::landmark(LANDMARK_RADIUS);
        landmark.color = OBJECT_COLOR;
        entities.push(landmark);
        let obs_dim = 4 + 5 * (n - 1) + 5 + 2;
        let mut spec = EnvSpec::uniform(NAME, n, obs_dim, 5, cfg.max_steps);
        spec.per_agent_rewards = true;
        spec.action_names = ["noop", "+x", "-x", "+y", "-y"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        Ok(Self {
            world: World::new(WorldParams::thesis(WallRule::Clamp), entities),
            cfg,
            spec,
            rng: Rng::new(0),
            step: 0,
            corner: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &BoxPushingConfig {
        &self.cfg
    }

    /// The physics world (agents, the object, the landmark).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Index of the landmark's corner in [`CORNERS`].
    pub fn corner(&self) -> usize {
        self.corner
    }

    fn landmark_index(&self) -> usize {
        self.cfg.n_agents + 1
    }

    /// The per-agent rewards of the current state (what a step ending here pays), written into
    /// `rewards`; returns the team reward (their mean) and whether the object is on its
    /// landmark (success).
    pub fn current_rewards(&self, rewards: &mut [f32]) -> (f32, bool) {
        let n = self.cfg.n_agents;
        let es = &self.world.entities;
        let done = dist(es[n].pos, es[self.landmark_index()].pos) <= LANDMARK_RADIUS;
        let mut sum = 0.0f64;
        for i in 0..n {
            let mut r = -self.cfg.step_penalty;
            if done {
                r += self.cfg.reward_done;
            }
            for j in 0..n {
                if j != i && dist(es[i].pos, es[j].pos) <= es[i].size + es[j].size {
                    r -= self.cfg.collision_pen;
                }
            }
            rewards[i] = r as f32;
            sum += r;
        }
        ((sum / n as f64) as f32, done)
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let n = self.cfg.n_agents;
        let stride = self.spec.obs_stride;
        let r = self.cfg.obs_range;
        let es = &self.world.entities;
        let lm = &es[self.landmark_index()];
        for i in 0..n {
            let row = &mut obs[i * stride..(i + 1) * stride];
            let me = &es[i];
            let mut k = 0;
            for v in me.pos.iter().chain(&me.vel) {
                k = common::put(row, k, *v);
            }
            for (j, o) in es[..n + 1].iter().enumerate() {
                if j == i {
                    continue;
                }
                k = common::put_relative_body(row, k, me, o, r);
            }
            if dist(me.pos, lm.pos) <= r + LANDMARK_RADIUS {
                row[k] = 1.0;
                row[k + 1] = (self.corner + 1) as f32;
            } else {
                row[k] = 0.0;
                row[k + 1] = 0.0;
            }
        }
    }
}

impl Env for BoxPushing {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rng = Rng::new(seed);
        let n = self.cfg.n_agents;
        for e in self.world.entities[..n].iter_mut() {
            let lo = -1.0 + e.size;
            let hi = 1.0 - e.size;
            e.pos = [self.rng.uniform(lo, hi), self.rng.uniform(lo, hi)];
            e.vel = [0.0; 2];
        }
        let (lo, hi) = (-1.0 + OBJECT_RADIUS, 1.0 - OBJECT_RADIUS);
        loop {
            let c = self.rng.index(4);
            let p = [self.rng.uniform(lo, hi), self.rng.uniform(lo, hi)];
            let d = dist(p, CORNERS[c]);
            if d > 1.0 && d < 2.0 {
                self.corner = c;
                self.world.entities[n].pos = p;
                break;
            }
        }
        self.world.entities[n].vel = [0.0; 2];
        let li = self.landmark_index();
        self.world.entities[li].pos = CORNERS[self.corner];
        self.world.entities[li].vel = [0.0; 2];
        self.step = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        let n = self.cfg.n_agents;
        for (i, &a) in actions.iter().enumerate().take(n) {
            let f = ActionConvention::OneHot.force(a, SENSITIVITY);
            self.world.set_action_force(i, f);
        }
        self.world.step();
        self.step += 1;
        self.write_obs(obs);
        let (team, done) = self.current_rewards(rewards);
        StepOutcome {
            team_reward: team,
            terminated: done,
            truncated: !done && self.step >= self.cfg.max_steps,
        }
    }

    fn state_json(&self) -> serde_json::Value {
        let n = self.cfg.n_agents;
        let es = &self.world.entities;
        json!({
            "agents": common::bodies_json(&es[..n]),
            "objects": common::bodies_json(&es[n..n + 1]),
            "landmarks": common::positions_json(&es[n + 1..]),
            "step": self.step,
        })
    }

    /// Requires `objects` (one body) and a landmark exactly on a corner `(±1, ±1)`, from which
    /// the corner index is derived.
    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        let n = self.cfg.n_agents;
        let extras = Extras {
            objects: true,
            ..Extras::default()
        };
        let s = common::parse_state(NAME, state, n, 1, self.cfg.max_steps, extras)?;
        let objects = s
            .objects
            .as_ref()
            .ok_or_else(|| EnvError::bad_state(NAME, "missing key 'objects'"))?;
        if objects.len() != 1 {
            return Err(EnvError::bad_state(
                NAME,
                format!("expected 1 object, got {}", objects.len()),
            ));
        }
        let lp = s.landmarks[0].pos;
        let corner = CORNERS.iter().position(|&c| c == lp).ok_or_else(|| {
            EnvError::bad_state(
                NAME,
                format!("landmark position {lp:?} is not a corner (±1, ±1)"),
            )
        })?;
        self.rng = Rng::new(seed);
        common::apply_bodies(&mut self.world, 0, &s.agents, true);
        common::apply_bodies(&mut self.world, n, objects, true);
        common::apply_bodies(&mut self.world, n + 1, &s.landmarks, false);
        self.corner = corner;
        self.step = s.step;
        self.write_obs(obs);
        Ok(())
    }

    fn render(&self) -> Frame {
        let v = common::arena_view();
        let mut f = Frame::new(v.size, v.size, Rgb::WHITE);
        let n = self.cfg.n_agents;
        let es = &self.world.entities;
        common::draw_entity(&mut f, &v, &es[n + 1], 0.35);
        common::draw_walls(&mut f, &v);
        common::draw_entity(&mut f, &v, &es[n], 1.0);
        for e in &es[..n] {
            let mut grey = e.clone();
            grey.color = [0.55, 0.55, 0.55];
            common::draw_entity(&mut f, &v, &grey, 1.0);
        }
        f
    }
}
