//! Coordinated placement (thesis §4.7.2, Fig. 4.6), as the authors' `coordinated_placement.py`
//! implements it (seed-code §1.3).
//!
//! Two agents (radius 0.045, mass 0.4, accel 4, colliding) move in the walled `[-1, 1]²` arena
//! ([`WorldParams::thesis`] with [`WallRule::Blocking`]: damping 0.8, contact 100 / 5e-3,
//! `Δ/(dist + 1e-6)`, original integration order). Actions use the authors' one-hot convention
//! (1 = +x, 2 = −x, 3 = +y, 4 = −y) times the accel 4, so a held push gives `v ← 0.2v + 1`.
//!
//! Six buttons (radius 0.1, no contacts) in a fixed layout: bottom row y = −0.5 at x = −0.5, 0,
//! 0.5 coloured orange, blue, yellow; top row y = +0.5 coloured yellow, orange, blue. (The code
//! calls the colours "red", "green", "blue"; their RGB values are the thesis' orange
//! (0.835, 0.369, 0), blue (0.337, 0.706, 0.91) and yellow (0.925, 0.878, 0.196).)
//!
//! A button is pushed when some agent is strictly within 0.1 of its centre; the count per colour
//! is of distinct pushed buttons, so two agents on one button count once. Reward, the same for
//! every agent, is the first matching branch of: both oranges pushed +10; both blues +2; both
//! yellows +1; one blue +0.5; one yellow +0.5; else 0 (one orange alone gives 0). No termination;
//! truncation after 100 steps.
//!
//! Observation of agent i: own position and velocity (4); per other agent `[1, Δ/0.6, v]` when
//! `dist ≤ 0.6` else `[0, 1, 1, 0, 0]` (5 each); per button `[1, Δ/0.6, R, G, B]` when
//! `dist ≤ 0.6` else `[0, 1, 1, 0, 0, 0]` (6 each), with `Δ = other − self`.
//!
//! **43 versus 45.** The thesis says the observation has 43 values, but its own list of features
//! (4 + 5 + 6·6) and the authors' code give 45. We follow the code and the itemised list: 45.
//! The thesis also calls the colour features "one-hot"; the code observes the RGB values, and so
//! do we.
//!
//! Reset: agent 0 at `(U(−1 + 0.045, −0.045), 0)`, agent 1 at `(U(0.045, 1 − 0.045), 0)`, a third
//! agent (the code's only other supported count) at `(0.2, 0)`; all velocities zero.

use crate::common::{self, Extras};
use crate::world::{dist, ActionConvention, Entity, WallRule, World, WorldParams};
use chorus_env::{fill_team_reward, Env, EnvError, EnvSpec, Frame, Rgb, Rng, StepOutcome};
use serde::{Deserialize, Serialize};
use serde_json::json;

const NAME: &str = "coordinated_placement";
const AGENT_RADIUS: f64 = 0.045;
const AGENT_MASS: f64 = 0.4;
const ACCEL: f64 = 4.0;
const BUTTON_RADIUS: f64 = 0.1;
/// Number of buttons.
pub const N_BUTTONS: usize = 6;

/// The three button colours, in the thesis' names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ButtonColor {
    /// The +10 colour (the code's "red").
    Orange = 0,
    /// The +2 colour (the code's "green").
    Blue = 1,
    /// The +1 colour (the code's "blue").
    Yellow = 2,
}

impl ButtonColor {
    /// The RGB value the agents observe and the renderer paints.
    pub fn rgb(self) -> [f64; 3] {
        match self {
            ButtonColor::Orange => [0.835, 0.369, 0.0],
            ButtonColor::Blue => [0.337, 0.706, 0.91],
            ButtonColor::Yellow => [0.925, 0.878, 0.196],
        }
    }
}

/// Fixed button layout: position and colour of each button, in observation order.
pub const BUTTONS: [([f64; 2], ButtonColor); N_BUTTONS] = [
    ([-0.5, -0.5], ButtonColor::Orange),
    ([0.0, -0.5], ButtonColor::Blue),
    ([0.5, -0.5], ButtonColor::Yellow),
    ([-0.5, 0.5], ButtonColor::Yellow),
    ([0.0, 0.5], ButtonColor::Orange),
    ([0.5, 0.5], ButtonColor::Blue),
];

/// Settings of the placement task (the authors' `configs/2a_pol.json` and defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlacementConfig {
    /// Number of agents: 2 (the thesis) or 3 (the third starts at (0.2, 0), as in the code).
    pub n_agents: usize,
    /// Observation radius.
    pub obs_range: f64,
    /// Steps per episode before truncation.
    pub max_steps: usize,
}

impl Default for PlacementConfig {
    fn default() -> Self {
        Self {
            n_agents: 2,
            obs_range: 0.6,
            max_steps: 100,
        }
    }
}

/// The coordinated placement task.
#[derive(Clone, Debug)]
pub struct Placement {
    cfg: PlacementConfig,
    spec: EnvSpec,
    world: World,
    rng: Rng,
    step: usize,
    pushed: [u8; 3],
}

impl Placement {
    /// Builds the task; rejects agent counts other than 2 or 3, a non-positive or non-finite
    /// `obs_range` and `max_steps == 0`.
    pub fn new(cfg: PlacementConfig) -> Result<Self, EnvError> {
        if !(2..=3).contains(&cfg.n_agents) {
            return Err(EnvError::bad_config(
                NAME,
                format!("n_agents must be 2 or 3, got {}", cfg.n_agents),
            ));
        }
        if !(cfg.obs_range.is_finite() && cfg.obs_range > 0.0) {
            return Err(EnvError::bad_config(
                NAME,
                format!("obs_range must be positive, got {}", cfg.obs_range),
            ));
        }
        if cfg.max_steps == 0 {
            return Err(EnvError::bad_config(NAME, "max_steps must be positive"));
        }
        let n = cfg.n_agents;
        let mut entities = Vec::with_capacity(n + N_BUTTONS);
        for i in 0..n {
            let mut a = Entity::agent(AGENT_RADIUS, AGENT_MASS);
            let g = i as f64 / n as f64;
            a.color = [g, g, g];
            entities.push(a);
        }
        for (pos, color) in BUTTONS {
            let mut b = Entity::landmark(BUTTON_RADIUS);
            b.pos = pos;
            b.color = color.rgb();
            entities.push(b);
        }
        let obs_dim = 4 + 5 * (n - 1) + 6 * N_BUTTONS;
        let mut spec = EnvSpec::uniform(NAME, n, obs_dim, 5, cfg.max_steps);
        spec.action_names = ["noop", "+x", "-x", "+y", "-y"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        Ok(Self {
            world: World::new(WorldParams::thesis(WallRule::Blocking), entities),
            cfg,
            spec,
            rng: Rng::new(0),
            step: 0,
            pushed: [0; 3],
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PlacementConfig {
        &self.cfg
    }

    /// The physics world (agents, then the six buttons).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Distinct pushed buttons per colour (orange, blue, yellow) in the current state.
    pub fn pushed(&self) -> [u8; 3] {
        self.pushed
    }

    /// The reward of a pushed-button count (the authors' elif chain).
    pub fn reward_of(pushed: [u8; 3]) -> f32 {
        let [orange, blue, yellow] = pushed;
        if orange == 2 {
            10.0
        } else if blue == 2 {
            2.0
        } else if yellow == 2 {
            1.0
        } else if blue == 1 || yellow == 1 {
            0.5
        } else {
            0.0
        }
    }

    fn count_pushed(&mut self) {
        let n = self.cfg.n_agents;
        let es = &self.world.entities;
        let mut pushed = [0u8; 3];
        for (b, &(_, color)) in es[n..].iter().zip(&BUTTONS) {
            if es[..n].iter().any(|a| dist(a.pos, b.pos) < BUTTON_RADIUS) {
                pushed[color as usize] += 1;
            }
        }
        self.pushed = pushed;
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let n = self.cfg.n_agents;
        let stride = self.spec.obs_stride;
        let r = self.cfg.obs_range;
        let es = &self.world.entities;
        for i in 0..n {
            let row = &mut obs[i * stride..(i + 1) * stride];
            let me = &es[i];
            let mut k = 0;
            for v in me.pos.iter().chain(&me.vel) {
                k = common::put(row, k, *v);
            }
            for (j, o) in es[..n].iter().enumerate() {
                if j == i {
                    continue;
                }
                k = common::put_relative_body(row, k, me, o, r);
            }
            for b in &es[n..] {
                if dist(me.pos, b.pos) <= r {
                    for v in [
                        1.0,
                        (b.pos[0] - me.pos[0]) / r,
                        (b.pos[1] - me.pos[1]) / r,
                        b.color[0],
                        b.color[1],
                        b.color[2],
                    ] {
                        k = common::put(row, k, v);
                    }
                } else {
                    row[k..k + 6].copy_from_slice(&[0.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
                    k += 6;
                }
            }
        }
    }
}

impl Env for Placement {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rng = Rng::new(seed);
        let starts = [
            [self.rng.uniform(-1.0 + AGENT_RADIUS, -AGENT_RADIUS), 0.0],
            [self.rng.uniform(AGENT_RADIUS, 1.0 - AGENT_RADIUS), 0.0],
            [0.2, 0.0],
        ];
        let n = self.cfg.n_agents;
        for (e, p) in self.world.entities[..n].iter_mut().zip(starts) {
            e.pos = p;
            e.vel = [0.0; 2];
        }
        for (e, (p, _)) in self.world.entities[n..].iter_mut().zip(BUTTONS) {
            e.pos = p;
            e.vel = [0.0; 2];
        }
        self.step = 0;
        self.count_pushed();
        self.write_obs(obs);
    }

    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        for (i, &a) in actions.iter().enumerate().take(self.cfg.n_agents) {
            let f = ActionConvention::OneHot.force(a, ACCEL);
            self.world.set_action_force(i, f);
        }
        self.world.step();
        self.count_pushed();
        self.step += 1;
        self.write_obs(obs);
        let r = Self::reward_of(self.pushed);
        StepOutcome {
            team_reward: fill_team_reward(rewards, r),
            terminated: false,
            truncated: self.step >= self.cfg.max_steps,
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

    /// The buttons' colours are fixed by index; their positions come from the state (the
    /// layout above unless the state moves them).
    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        let n = self.cfg.n_agents;
        let s = common::parse_state(
            NAME,
            state,
            n,
            N_BUTTONS,
            self.cfg.max_steps,
            Extras::default(),
        )?;
        self.rng = Rng::new(seed);
        common::apply_bodies(&mut self.world, 0, &s.agents, true);
        common::apply_bodies(&mut self.world, n, &s.landmarks, false);
        self.step = s.step;
        self.count_pushed();
        self.write_obs(obs);
        Ok(())
    }

    fn render(&self) -> Frame {
        let v = common::arena_view();
        let mut f = Frame::new(v.size, v.size, Rgb::WHITE);
        common::draw_walls(&mut f, &v);
        let n = self.cfg.n_agents;
        for e in &self.world.entities[n..] {
            common::draw_entity(&mut f, &v, e, 1.0);
        }
        for e in &self.world.entities[..n] {
            let mut grey = e.clone();
            grey.color = [0.55, 0.55, 0.55];
            common::draw_entity(&mut f, &v, &grey, 1.0);
        }
        f
    }
}
