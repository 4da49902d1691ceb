//! Predator-Prey on a grid: ma-gym's `PredatorPrey` rules (peer-envs §7, seed-code §1.5) with
//! the thesis' observation variant (thesis §5.5.1) and the oracle language of §5.4.1.
//!
//! ## Rules (ma-gym 0.0.14, reproduced exactly)
//! * Grid `H×W`, positions `[row, col]`, row 0 at the top. Actions: `0 = DOWN (row+1)`,
//!   `1 = LEFT (col−1)`, `2 = UP (row−1)`, `3 = RIGHT (col+1)`, `4 = NOOP`.
//! * A step: the step counter increases; the team reward starts at `step_cost` (−0.01).
//!   Predators move **one after another in index order**, each only into an in-grid cell that is
//!   empty at that moment (so predator 1 can take the cell predator 0 just left, but predator 0
//!   cannot take the one predator 1 leaves later, and no two predators swap).
//! * Then each alive prey, in index order: count the orthogonally adjacent predators `k`;
//!   `k == 1` adds `penalty` (−0.5) for everyone (every step it holds, not once), `k ≥ 2` adds
//!   `prey_capture_reward` (+5) and the prey dies, its cell cleared at once (later preys of the
//!   same step see the updated grid). An alive prey draws up to 5 moves from `prey_move_probs`
//!   (0.175 ×4, 0.3 for NOOP) and accepts the first whose *candidate* cell (computed without a
//!   validity check; NOOP = its own cell) has no adjacent predator, else NOOP; the move is executed
//!   only into an in-grid empty cell.
//! * The episode ends when no prey is alive (`terminated`) or when `step ≥ max_steps` (100;
//!   `truncated`, unless terminated in the same step). ma-gym has a single done flag for both.
//! * Reset by rejection sampling over rows `0..H−2` and columns `0..W−2` only (ma-gym's
//!   `randint(0, H−1)` has an exclusive upper bound, so the last row and column are never used at
//!   reset); a predator needs an empty cell, a prey an empty cell with no adjacent predator.
//!   Predators first, then preys, each in index order.
//!
//! Randomness comes from [`chorus_rng::Rng`]: numpy's streams are not reproduced, so the same
//! seed does not give ma-gym's episode; equivalence is checked by replaying recorded prey moves
//! through [`Env::step_scripted`].
//!
//! ## Observations
//! * [`ObsVariant::Magym`] (dim 28): `[row/(H−1), col/(W−1)]`, the 5×5 window centred on the
//!   agent row-major with 1 for a live prey (off-grid cells 0), then `step/max_steps`.
//! * [`ObsVariant::Thesis`] (dim 27, the authors' LANG version): the same without the time
//!   feature; with `see_agents` other predators are marked 2 (an agent is checked before a prey;
//!   a cell never holds both), the agent's own cell stays 0.
//!
//! Normalised values are computed in `f64` and cast to `f32`, as ma-gym's Python floats are.
//! Rewards are accumulated in `f64` in ma-gym's order and cast once.
//!
//! ## Differences from ma-gym (documented choices)
//! * ma-gym's rejection sampling loops forever when no cell is acceptable. We reject, at
//!   construction, any configuration where that could happen: `(H−1)(W−1) ≥ 5·n_agents + n_preys`
//!   (each predator makes at most 5 reset cells unacceptable to a prey), which every preset meets.
//! * Only the 5×5 view is supported: ma-gym hard-codes the ±2 window and the oracle's vocabulary
//!   changes for larger views.
//! * `H, W ≥ 2` (ma-gym divides by `H−1` and `W−1`).

use crate::oracle::PreyOracle;
use chorus_env::error::parse_state;
use chorus_env::{fill_team_reward, Env, EnvError, EnvSpec, Frame, Oracle, Rgb, Rng, StepOutcome};
use serde::{Deserialize, Serialize};

const NAME: &str = "predator_prey";

/// Cell codes in the padded occupancy grid.
const EMPTY: u8 = 0;
const PRED: u8 = 1;
const PREY: u8 = 2;
const WALL: u8 = 3;
/// Width of the off-grid border around the padded grid: candidate cells are at most one cell
/// off the grid and their neighbours two, and the 5×5 window reaches two cells out.
const PAD: usize = 2;
/// The NOOP action.
pub const NOOP: usize = 4;
/// Side of the (only supported) square view window.
pub const VIEW: usize = 5;

/// Which observation layout the agents receive.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObsVariant {
    /// Upstream ma-gym: position, 5×5 prey mask, time feature (dim 28).
    Magym,
    /// The thesis/LANG version: position, 5×5 window (dim 27), optionally showing agents.
    Thesis,
}

/// Every constant of Predator-Prey. Field names follow ma-gym's constructor arguments.
/// The default is ma-gym's constructor default (5×5, 2 predators, 1 prey, ma-gym observation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredatorPreyConfig {
    /// `[H, W]`: rows and columns, each `2..=1024`.
    pub grid_shape: [usize; 2],
    /// Number of predators (the learning agents).
    pub n_agents: usize,
    /// Number of preys (scripted, random).
    pub n_preys: usize,
    /// Observation layout.
    pub observation: ObsVariant,
    /// Thesis variant only: mark other predators with 2 in the window.
    pub see_agents: bool,
    /// Probabilities of the prey's moves DOWN, LEFT, UP, RIGHT, NOOP.
    pub prey_move_probs: [f64; 5],
    /// Team reward added per step for each live prey with exactly one adjacent predator.
    pub penalty: f64,
    /// Team reward added every step.
    pub step_cost: f64,
    /// Team reward added per captured prey.
    pub prey_capture_reward: f64,
    /// Episode step limit.
    pub max_steps: usize,
    /// View window `[rows, cols]`; only `[5, 5]` is supported.
    pub agent_view_mask: [usize; 2],
}

impl Default for PredatorPreyConfig {
    fn default() -> Self {
        Self {
            grid_shape: [5, 5],
            n_agents: 2,
            n_preys: 1,
            observation: ObsVariant::Magym,
            see_agents: false,
            prey_move_probs: [0.175, 0.175, 0.175, 0.175, 0.3],
            penalty: -0.5,
            step_cost: -0.01,
            prey_capture_reward: 5.0,
            max_steps: 100,
            agent_view_mask: [5, 5],
        }
    }
}

/// Preset names: the thesis' settings (thesis observation with `see_agents`) and ma-gym's two
/// registered configurations (ma-gym observation).
pub const PREDATOR_PREY_PRESETS: &[&str] = &[
    "thesis-9x9",
    "thesis-15x15",
    "thesis-15x15-2a",
    "magym-5x5",
    "magym-7x7",
];

impl PredatorPreyConfig {
    /// The named preset (see [`PREDATOR_PREY_PRESETS`]).
    pub fn preset(name: &str) -> Result<Self, EnvError> {
        let (side, n_agents, n_preys, observation) = match name {
            "thesis-9x9" => (9, 4, 2, ObsVariant::Thesis),
            "thesis-15x15" => (15, 4, 2, ObsVariant::Thesis),
            "thesis-15x15-2a" => (15, 2, 2, ObsVariant::Thesis),
            "magym-5x5" => (5, 2, 1, ObsVariant::Magym),
            "magym-7x7" => (7, 4, 2, ObsVariant::Magym),
            _ => {
                return Err(EnvError::Unknown {
                    kind: "predator_prey preset".into(),
                    name: name.to_string(),
                    known: PREDATOR_PREY_PRESETS.join(", "),
                })
            }
        };
        Ok(Self {
            grid_shape: [side, side],
            n_agents,
            n_preys,
            observation,
            see_agents: observation == ObsVariant::Thesis,
            ..Self::default()
        })
    }

    /// The preset names, for listings.
    pub fn preset_names() -> &'static [&'static str] {
        PREDATOR_PREY_PRESETS
    }

    /// Observation size per agent: 28 (ma-gym) or 27 (thesis).
    pub fn obs_dim(&self) -> usize {
        match self.observation {
            ObsVariant::Magym => 2 + VIEW * VIEW + 1,
            ObsVariant::Thesis => 2 + VIEW * VIEW,
        }
    }

    /// Rejects configurations that cannot be played or would make reset loop forever.
    pub fn validate(&self) -> Result<(), EnvError> {
        let bad = |r: String| Err(EnvError::bad_config(NAME, r));
        let [h, w] = self.grid_shape;
        if h < 2 || w < 2 {
            return bad(format!(
                "grid_shape must be at least [2, 2], got [{h}, {w}]"
            ));
        }
        if h > 1024 || w > 1024 {
            return bad(format!(
                "grid_shape [{h}, {w}] is too large (max 1024 per side)"
            ));
        }
        if self.n_agents == 0 {
            return bad("n_agents must be at least 1".into());
        }
        if self.n_preys == 0 {
            return bad("n_preys must be at least 1".into());
        }
        let reset_cells = (h - 1) * (w - 1);
        let need = 5usize
            .saturating_mul(self.n_agents)
            .saturating_add(self.n_preys);
        if reset_cells < need {
            return bad(format!(
                "grid [{h}, {w}] has {reset_cells} start cells (rows 0..{}, cols 0..{}); \
                 {} predators and {} preys need at least 5*n_agents + n_preys = {need} so that \
                 every prey can always be placed away from the predators",
                h - 2,
                w - 2,
                self.n_agents,
                self.n_preys
            ));
        }
        if self.see_agents && self.observation == ObsVariant::Magym {
            return bad("see_agents is only available with the thesis observation".into());
        }
        let mut sum = 0.0;
        for (k, &p) in self.prey_move_probs.iter().enumerate() {
            if !p.is_finite() || p < 0.0 {
                return bad(format!(
                    "prey_move_probs[{k}] = {p} must be finite and non-negative"
                ));
            }
            sum += p;
        }
        if (sum - 1.0).abs() > 1e-8 {
            return bad(format!("prey_move_probs must sum to 1, got {sum}"));
        }
        for (field, v) in [
            ("penalty", self.penalty),
            ("step_cost", self.step_cost),
            ("prey_capture_reward", self.prey_capture_reward),
        ] {
            if !v.is_finite() {
                return bad(format!("{field} must be finite, got {v}"));
            }
        }
        if self.max_steps == 0 {
            return bad("max_steps must be at least 1".into());
        }
        if self.agent_view_mask != [VIEW, VIEW] {
            return bad(format!(
                "agent_view_mask must be [5, 5] (ma-gym hard-codes the 5x5 window), got {:?}",
                self.agent_view_mask
            ));
        }
        Ok(())
    }

    /// Smallest and largest possible team reward of one step, for property checks.
    pub fn reward_bounds(&self) -> (f64, f64) {
        let per_prey = [0.0, self.penalty, self.prey_capture_reward];
        let lo = per_prey.iter().cloned().fold(f64::MAX, f64::min);
        let hi = per_prey.iter().cloned().fold(f64::MIN, f64::max);
        let n = self.n_preys as f64;
        (self.step_cost + n * lo, self.step_cost + n * hi)
    }
}

/// Explicit state of Predator-Prey: the format of the authors' evaluation scenario files,
/// `{"agents": [[row, col], ...], "preys": [[row, col], ...]}`, plus optional `prey_alive`
/// (default all alive) and `step` (default 0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredatorPreyState {
    /// `[row, col]` of each predator.
    pub agents: Vec<[usize; 2]>,
    /// `[row, col]` of each prey (a dead prey keeps its last cell, which is not occupied).
    pub preys: Vec<[usize; 2]>,
    /// Whether each prey is alive.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prey_alive: Option<Vec<bool>>,
    /// Steps already taken.
    #[serde(default)]
    pub step: usize,
}

/// The Predator-Prey environment.
#[derive(Clone, Debug)]
pub struct PredatorPrey {
    cfg: PredatorPreyConfig,
    spec: EnvSpec,
    oracle: PreyOracle,
    h: usize,
    w: usize,
    /// Padded row stride, `W + 2·PAD`.
    pw: usize,
    /// Padded occupancy grid, `(H + 2·PAD) × pw`, border cells [`WALL`].
    cells: Vec<u8>,
    /// Padded index of each predator.
    agents: Vec<usize>,
    /// Padded index of each prey (stale once dead).
    preys: Vec<usize>,
    alive: Vec<bool>,
    n_alive: usize,
    /// Each prey's chosen move in the last step (NOOP for dead preys).
    last_moves: Vec<usize>,
    step: usize,
    /// Signed index offset of each action in the padded grid.
    offsets: [isize; 5],
    /// Cumulative `prey_move_probs`.
    cum_probs: [f64; 5],
    /// Observation value of each cell code.
    obs_value: [f32; 4],
    rng: Rng,
}

impl PredatorPrey {
    /// Builds the environment; fails on an invalid configuration.
    pub fn new(cfg: PredatorPreyConfig) -> Result<Self, EnvError> {
        cfg.validate()?;
        let [h, w] = cfg.grid_shape;
        let pw = w + 2 * PAD;
        let ph = h + 2 * PAD;
        let mut cells = vec![WALL; ph * pw];
        for r in 0..h {
            let base = (r + PAD) * pw + PAD;
            cells[base..base + w].fill(EMPTY);
        }
        let obs_dim = cfg.obs_dim();
        let mut spec = EnvSpec::uniform(NAME, cfg.n_agents, obs_dim, 5, cfg.max_steps);
        spec.action_names = ["DOWN", "LEFT", "UP", "RIGHT", "NOOP"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let pwi = pw as isize;
        let mut cum_probs = [0.0; 5];
        let mut acc = 0.0;
        for (c, &p) in cum_probs.iter_mut().zip(&cfg.prey_move_probs) {
            acc += p;
            *c = acc;
        }
        let obs_value = [0.0, if cfg.see_agents { 2.0 } else { 0.0 }, 1.0, 0.0];
        let mut env = Self {
            oracle: PreyOracle::new(h, w, cfg.n_preys),
            spec,
            h,
            w,
            pw,
            cells,
            agents: vec![0; cfg.n_agents],
            preys: vec![0; cfg.n_preys],
            alive: vec![true; cfg.n_preys],
            last_moves: vec![NOOP; cfg.n_preys],
            n_alive: cfg.n_preys,
            step: 0,
            offsets: [pwi, -1, -pwi, 1, 0],
            cum_probs,
            obs_value,
            rng: Rng::new(0),
            cfg,
        };
        // A valid initial state so that render/state_json work before the first reset.
        let mut scratch = vec![0.0; env.spec.obs_len()];
        env.reset(0, &mut scratch);
        Ok(env)
    }

    /// Builds a named preset (see [`PREDATOR_PREY_PRESETS`]).
    pub fn from_preset(name: &str) -> Result<Self, EnvError> {
        Self::new(PredatorPreyConfig::preset(name)?)
    }

    /// The configuration.
    pub fn config(&self) -> &PredatorPreyConfig {
        &self.cfg
    }

    /// The oracle as its concrete type (also available as `Env::oracle`).
    pub fn prey_oracle(&self) -> &PreyOracle {
        &self.oracle
    }

    /// `[row, col]` of predator `i`.
    pub fn agent_pos(&self, i: usize) -> [usize; 2] {
        self.rc(self.agents[i])
    }

    /// `[row, col]` of prey `j` (its last cell if dead).
    pub fn prey_pos(&self, j: usize) -> [usize; 2] {
        self.rc(self.preys[j])
    }

    /// Whether each prey is alive.
    pub fn prey_alive(&self) -> &[bool] {
        &self.alive
    }

    /// Steps taken in the current episode.
    pub fn step_count(&self) -> usize {
        self.step
    }

    /// Each prey's move in the last step, in the agents' action numbering: the accepted (or
    /// supplied) move, whether or not it could be executed; NOOP for preys dead after the step.
    /// Recording these makes a sampled episode replayable with [`Env::step_scripted`].
    pub fn last_prey_moves(&self) -> &[usize] {
        &self.last_moves
    }

    /// The current state in typed form.
    pub fn state(&self) -> PredatorPreyState {
        PredatorPreyState {
            agents: (0..self.cfg.n_agents).map(|i| self.agent_pos(i)).collect(),
            preys: (0..self.cfg.n_preys).map(|j| self.prey_pos(j)).collect(),
            prey_alive: Some(self.alive.clone()),
            step: self.step,
        }
    }

    /// Resets to an explicit typed state (validated: counts, cells inside the grid, no two
    /// entities on one cell among predators and alive preys) and writes the observations.
    pub fn reset_to_state(
        &mut self,
        state: &PredatorPreyState,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        let bad = |r: String| Err(EnvError::bad_state(NAME, r));
        if state.agents.len() != self.cfg.n_agents {
            return bad(format!(
                "expected {} agents, got {}",
                self.cfg.n_agents,
                state.agents.len()
            ));
        }
        if state.preys.len() != self.cfg.n_preys {
            return bad(format!(
                "expected {} preys, got {}",
                self.cfg.n_preys,
                state.preys.len()
            ));
        }
        let alive: Vec<bool> = match &state.prey_alive {
            Some(a) if a.len() != self.cfg.n_preys => {
                return bad(format!(
                    "prey_alive has {} entries, expected {} (one per prey)",
                    a.len(),
                    self.cfg.n_preys
                ))
            }
            Some(a) => a.clone(),
            None => vec![true; self.cfg.n_preys],
        };
        if state.step > self.cfg.max_steps {
            return bad(format!(
                "step {} is past max_steps {}",
                state.step, self.cfg.max_steps
            ));
        }
        let (h, w) = (self.h, self.w);
        let entities = state
            .agents
            .iter()
            .enumerate()
            .map(|(i, p)| ("agent", i, *p, true))
            .chain(
                state
                    .preys
                    .iter()
                    .enumerate()
                    .map(|(j, p)| ("prey", j, *p, alive[j])),
            );
        let mut seen: Vec<Option<(&str, usize)>> = vec![None; h * w];
        for (kind, i, [r, c], occupies) in entities {
            if r >= h || c >= w {
                return bad(format!(
                    "{kind} {i} at [{r}, {c}] is outside the {h}x{w} grid"
                ));
            }
            if !occupies {
                continue;
            }
            if let Some((k2, i2)) = seen[r * w + c] {
                return bad(format!(
                    "{kind} {i} and {k2} {i2} are both on cell [{r}, {c}]"
                ));
            }
            seen[r * w + c] = Some((kind, i));
        }
        if obs.len() != self.spec.obs_len() {
            return Err(EnvError::WrongBuffer {
                env: NAME.to_string(),
                buffer: "observation",
                expected: self.spec.obs_len(),
                got: obs.len(),
            });
        }
        // Valid: apply.
        self.rng = Rng::new(seed);
        self.clear_grid();
        for (i, &[r, c]) in state.agents.iter().enumerate() {
            let p = self.idx(r, c);
            self.agents[i] = p;
            self.cells[p] = PRED;
        }
        for (j, &[r, c]) in state.preys.iter().enumerate() {
            let p = self.idx(r, c);
            self.preys[j] = p;
            if alive[j] {
                self.cells[p] = PREY;
            }
        }
        self.n_alive = alive.iter().filter(|&&a| a).count();
        self.alive.copy_from_slice(&alive);
        self.last_moves.fill(NOOP);
        self.step = state.step;
        self.write_obs(obs);
        Ok(())
    }

    #[inline]
    fn idx(&self, r: usize, c: usize) -> usize {
        (r + PAD) * self.pw + c + PAD
    }

    #[inline]
    fn rc(&self, p: usize) -> [usize; 2] {
        [p / self.pw - PAD, p % self.pw - PAD]
    }

    #[inline]
    fn shifted(&self, p: usize, action: usize) -> usize {
        (p as isize + self.offsets[action]) as usize
    }

    /// Predators orthogonally adjacent to padded cell `p` (which may be one cell off the grid).
    #[inline]
    fn adjacent_predators(&self, p: usize) -> usize {
        let c = &self.cells;
        (c[p + 1] == PRED) as usize
            + (c[p - 1] == PRED) as usize
            + (c[p + self.pw] == PRED) as usize
            + (c[p - self.pw] == PRED) as usize
    }

    fn clear_grid(&mut self) {
        for r in 0..self.h {
            let base = (r + PAD) * self.pw + PAD;
            self.cells[base..base + self.w].fill(EMPTY);
        }
    }

    /// ma-gym's prey move choice: up to 5 draws, the first whose candidate cell has no adjacent
    /// predator, else NOOP.
    #[inline]
    fn sample_prey_move(&mut self, p: usize) -> usize {
        for _ in 0..5 {
            let u = self.rng.f64();
            let mut m = NOOP;
            for (k, &c) in self.cum_probs.iter().enumerate() {
                if u < c {
                    m = k;
                    break;
                }
            }
            // Rounding can leave u past the last cumulative value: take the last move with
            // positive probability, as inverse-CDF sampling does.
            if u >= self.cum_probs[4] {
                m = (0..5)
                    .rev()
                    .find(|&k| self.cfg.prey_move_probs[k] > 0.0)
                    .unwrap_or(NOOP);
            }
            if self.adjacent_predators(self.shifted(p, m)) == 0 {
                return m;
            }
        }
        NOOP
    }

    /// One step of the rules; `scripted` replaces the preys' sampled moves.
    fn advance(&mut self, actions: &[usize], scripted: Option<&[usize]>) -> f64 {
        self.step += 1;
        let mut reward = self.cfg.step_cost;
        let n = self.agents.len();
        for (i, &a) in actions[..n].iter().enumerate() {
            if a == NOOP {
                continue;
            }
            let from = self.agents[i];
            let to = self.shifted(from, a);
            if self.cells[to] == EMPTY {
                self.cells[from] = EMPTY;
                self.cells[to] = PRED;
                self.agents[i] = to;
            }
        }
        for j in 0..self.preys.len() {
            self.last_moves[j] = NOOP;
            if !self.alive[j] {
                continue;
            }
            let p = self.preys[j];
            let k = self.adjacent_predators(p);
            if k >= 1 {
                reward += if k == 1 {
                    self.cfg.penalty
                } else {
                    self.cfg.prey_capture_reward
                };
                if k >= 2 {
                    self.alive[j] = false;
                    self.n_alive -= 1;
                    self.cells[p] = EMPTY;
                    continue;
                }
            }
            let m = match scripted {
                Some(s) => s[j],
                None => self.sample_prey_move(p),
            };
            self.last_moves[j] = m;
            if m != NOOP {
                let to = self.shifted(p, m);
                if self.cells[to] == EMPTY {
                    self.cells[p] = EMPTY;
                    self.cells[to] = PREY;
                    self.preys[j] = to;
                }
            }
        }
        reward
    }

    fn outcome(&self, reward: f64, rewards: &mut [f32]) -> StepOutcome {
        let terminated = self.n_alive == 0;
        StepOutcome {
            team_reward: fill_team_reward(rewards, reward as f32),
            terminated,
            truncated: !terminated && self.step >= self.cfg.max_steps,
        }
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let dim = self.spec.obs_stride;
        let hm1 = (self.h - 1) as f64;
        let wm1 = (self.w - 1) as f64;
        for (i, &p) in self.agents.iter().enumerate() {
            let row = &mut obs[i * dim..(i + 1) * dim];
            let [r, c] = self.rc(p);
            row[0] = (r as f64 / hm1) as f32;
            row[1] = (c as f64 / wm1) as f32;
            let base = p - PAD * self.pw - PAD;
            for wr in 0..VIEW {
                let src = &self.cells[base + wr * self.pw..base + wr * self.pw + VIEW];
                let dst = &mut row[2 + wr * VIEW..2 + (wr + 1) * VIEW];
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d = self.obs_value[s as usize];
                }
            }
            // The agent's own cell.
            row[2 + 2 * VIEW + 2] = 0.0;
            if self.cfg.observation == ObsVariant::Magym {
                row[2 + VIEW * VIEW] = (self.step as f64 / self.cfg.max_steps as f64) as f32;
            }
        }
    }

    fn check_step_input(
        &self,
        actions: &[usize],
        scripted: &[usize],
        obs: &[f32],
        rewards: &[f32],
    ) -> Result<(), EnvError> {
        self.spec.check_actions(actions)?;
        self.spec.check_buffers(obs, rewards)?;
        if scripted.len() != self.cfg.n_preys {
            return Err(EnvError::BadScriptedMoves {
                env: NAME.to_string(),
                reason: format!(
                    "expected {} prey moves (one per prey), got {}",
                    self.cfg.n_preys,
                    scripted.len()
                ),
            });
        }
        for (j, &m) in scripted.iter().enumerate() {
            if m > NOOP && self.alive[j] {
                return Err(EnvError::BadScriptedMoves {
                    env: NAME.to_string(),
                    reason: format!("move {m} of prey {j} is out of range (moves are 0..=4)"),
                });
            }
        }
        Ok(())
    }
}

impl Env for PredatorPrey {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rng = Rng::new(seed);
        self.clear_grid();
        let (rows, cols) = (self.h - 1, self.w - 1);
        for i in 0..self.agents.len() {
            loop {
                let r = self.rng.index(rows);
                let c = self.rng.index(cols);
                let p = self.idx(r, c);
                if self.cells[p] == EMPTY {
                    self.cells[p] = PRED;
                    self.agents[i] = p;
                    break;
                }
            }
        }
        for j in 0..self.preys.len() {
            loop {
                let r = self.rng.index(rows);
                let c = self.rng.index(cols);
                let p = self.idx(r, c);
                if self.cells[p] == EMPTY && self.adjacent_predators(p) == 0 {
                    self.cells[p] = PREY;
                    self.preys[j] = p;
                    break;
                }
            }
        }
        self.alive.fill(true);
        self.last_moves.fill(NOOP);
        self.n_alive = self.preys.len();
        self.step = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        let r = self.advance(actions, None);
        self.write_obs(obs);
        self.outcome(r, rewards)
    }

    fn step_scripted(
        &mut self,
        actions: &[usize],
        scripted: &[usize],
        obs: &mut [f32],
        rewards: &mut [f32],
    ) -> Result<StepOutcome, EnvError> {
        self.check_step_input(actions, scripted, obs, rewards)?;
        let r = self.advance(actions, Some(scripted));
        self.write_obs(obs);
        Ok(self.outcome(r, rewards))
    }

    fn state_json(&self) -> serde_json::Value {
        serde_json::to_value(self.state()).expect("plain struct")
    }

    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        let s: PredatorPreyState = parse_state(NAME, state)?;
        self.reset_to_state(&s, seed, obs)
    }

    fn oracle(&self) -> Option<&dyn Oracle> {
        Some(&self.oracle)
    }

    fn captures(&self) -> Option<usize> {
        Some(self.alive.len() - self.n_alive)
    }

    fn render(&self) -> Frame {
        let (h, w) = (self.h as i64, self.w as i64);
        let cell = (560 / h.max(w)).clamp(2, 48);
        let mut f = Frame::new((w * cell + 1) as u32, (h * cell + 1) as u32, Rgb::WHITE);
        let view_colour = Rgb(30, 60, 160);
        let half = (VIEW / 2) as i64;
        for i in 0..self.agents.len() {
            let [r, c] = self.agent_pos(i);
            let (r, c) = (r as i64, c as i64);
            let (r0, r1) = ((r - half).max(0), (r + half).min(h - 1));
            let (c0, c1) = ((c - half).max(0), (c + half).min(w - 1));
            f.blend_rect(
                c0 * cell,
                r0 * cell,
                (c1 - c0 + 1) * cell,
                (r1 - r0 + 1) * cell,
                view_colour,
                0.18,
            );
        }
        for k in 0..=h {
            f.fill_rect(0, k * cell, w * cell + 1, 1, Rgb::GREY);
        }
        for k in 0..=w {
            f.fill_rect(k * cell, 0, 1, h * cell + 1, Rgb::GREY);
        }
        let centre = |[r, c]: [usize; 2]| {
            (
                (c as f32 + 0.5) * cell as f32 + 0.5,
                (r as f32 + 0.5) * cell as f32 + 0.5,
            )
        };
        let rad = cell as f32 * 0.36;
        for i in 0..self.agents.len() {
            let (x, y) = centre(self.agent_pos(i));
            f.fill_circle(x, y, rad, Rgb(30, 90, 220));
        }
        for j in 0..self.preys.len() {
            if self.alive[j] {
                let (x, y) = centre(self.prey_pos(j));
                f.fill_circle(x, y, rad, Rgb(220, 40, 40));
            }
        }
        f
    }
}
