//! The climbing grid game (thesis §4.7.1, eq. 4.9; N-agent form §4.7.3).
//!
//! Each of N agents walks on its own axis of `D` cells. The shared reward depends on the joint
//! position and combines a narrow spike (`R+ = 12`) with a wide, deceptive plateau (`R- = 0`) in
//! the opposite corner, so that independent learners are drawn to the plateau (relative
//! overgeneralisation) while the optimum needs a coordinated search of the joint space.
//!
//! ## The code's form, not the thesis' constants
//! The thesis writes the coefficients as `δ/D` and `1/(8D)` on cell positions. The authors' code
//! (seed-code §1.1, `RelOvergenEnv`) instead maps cell `p` to `x = p·10/D ∈ [0, 10)` and uses
//!
//! `R = max(R+ − c+·Σ_i (x_i − x+_i)², R− − c−·Σ_i (x_i − x−_i)²)`
//!
//! with `c+ = 30, 40, 50` (2 agents, the three difficulty levels of the authors' script; the thesis
//! gives no value), `c+ = 0.9` (4 agents)
//! and `c− = 0.08`. The issue asks for the code's form, so that is what [`ClimbingGrid`] computes
//! (in `f64`, as numpy does, cast to `f32` at the end).
//!
//! Spike cells: `p+_i = ⌊D / k_i⌋` with `k = [4, 5, 6, 5, 4]` for agents 0..5 (the code's list),
//! i.e. `x+_i = p+_i · 10/D`; plateau `x−_i = 10 − x+_i` (cell `D − p+_i`). The code's list ends at
//! five agents; for more we continue the same triangle wave with period 4, `k_i = [4, 5, 6, 5][i
//! mod 4]`, which reproduces the code's five entries exactly and keeps neighbouring agents' spike
//! cells distinct.
//!
//! ## Three real actions
//! `0 = +1`, `1 = −1`, `2 = stay`, clamped to `[0, D−1]`, as the thesis describes ("move in one
//! direction or the other, or stay in position"). The authors' training loop passed one-hot
//! vectors and read only their first element, so as trained index 0 meant −1 and indices 1 and 2
//! both meant +1: "stay" was lost to a bug (seed-code §1.1, §5.1). We implement the intended game;
//! `authors_actions = true` plays the game as their loop did (for comparisons with their runs).
//!
//! ## Episode, observations, state
//! Starts are uniform and independent per agent (agents may share a cell). Each episode lasts
//! exactly `D` steps and ends truncated, never terminated. Agent `i` observes a one-hot vector of
//! its own cell (dim `D`); the global state is the joint observation (dim `N·D`).
//! State JSON: `{"agents": [p0, p1, ...], "step": k}` (`step` optional, default 0).
//!
//! ## Rendering
//! Two agents: the reward heat map over (agent 0 → horizontal, agent 1 → vertical, origin top-left,
//! as thesis Fig. 4.4 with the spike top-left and the plateau bottom-right) with the joint position
//! ringed. More agents: one horizontal bar per agent showing the 1-D slice of the reward through
//! the current joint position (agent `i`'s cell varied, the others fixed), with agent `i`'s cell
//! ringed; a spike marker (black tick) and plateau marker (white tick) show `p+_i` and `p−_i`.

use chorus_env::error::parse_state;
use chorus_env::{fill_team_reward, Env, EnvError, EnvSpec, Frame, Rgb, Rng, StepOutcome};
use serde::{Deserialize, Serialize};

const NAME: &str = "climbing_grid";

/// Configuration of the climbing grid game. Defaults are the code's 2-agent "easy" setting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClimbingGridConfig {
    /// Number of agents (at least 2: the game is about coordination).
    pub n_agents: usize,
    /// Cells per axis, `D` (also the episode length); `2..=1000`.
    pub d: usize,
    /// Width coefficient of the optimal spike, `c+` (higher = narrower = harder).
    pub c_plus: f64,
    /// Width coefficient of the suboptimal plateau, `c−`.
    pub c_minus: f64,
    /// Height of the spike, `R+`.
    pub r_plus: f64,
    /// Height of the plateau, `R−`.
    pub r_minus: f64,
    /// The game as the authors' training loop played it (seed-code §1.1): index 0 moves −1,
    /// indices 1 and 2 both move +1, so there is no "stay" and uniformly random actions drift
    /// by +1/3 cell per step, away from the spike (low cells) towards the plateau. Off by
    /// default: the thesis' game has the three actions it describes.
    pub authors_actions: bool,
    /// Cell of each agent at every reset; empty (the default) draws starts uniformly and
    /// independently, as the thesis and the authors' code do. Not a thesis setting: fixed
    /// starts (e.g. on the plateau, `[30, 32]`) make the spike a place the agents have to
    /// travel to, a test of exploration that uniform starts, which put the pair next to the
    /// spike in some episodes, do not pose.
    pub start_cells: Vec<usize>,
}

impl Default for ClimbingGridConfig {
    fn default() -> Self {
        Self {
            n_agents: 2,
            d: 40,
            c_plus: 30.0,
            c_minus: 0.08,
            r_plus: 12.0,
            r_minus: 0.0,
            authors_actions: false,
            start_cells: Vec::new(),
        }
    }
}

/// Preset names: the three 2-agent difficulty levels of Fig. 4.5 (named by `c+`, the authors'), harder levels
/// for the Fig. 4.5 sweep (in the code's form `c+` = 50 … 95 share 9 positive cells, 96 … 191
/// have 5 and from 192 on 1 is left), and the 4-agent game.
pub const CLIMBING_PRESETS: &[&str] = &[
    "2a-c30", "2a-c40", "2a-c50", "2a-c70", "2a-c90", "2a-c100", "2a-c150", "2a-c200", "4a-c0.9",
];

impl ClimbingGridConfig {
    /// The named preset (see [`CLIMBING_PRESETS`]); all use `D = 40`, `c− = 0.08`.
    pub fn preset(name: &str) -> Result<Self, EnvError> {
        let base = Self::default();
        let (n_agents, c_plus) = match name {
            "2a-c30" => (2, 30.0),
            "2a-c40" => (2, 40.0),
            "2a-c50" => (2, 50.0),
            "2a-c70" => (2, 70.0),
            "2a-c90" => (2, 90.0),
            "2a-c100" => (2, 100.0),
            "2a-c150" => (2, 150.0),
            "2a-c200" => (2, 200.0),
            "4a-c0.9" => (4, 0.9),
            _ => {
                return Err(EnvError::Unknown {
                    kind: "climbing_grid preset".into(),
                    name: name.to_string(),
                    known: CLIMBING_PRESETS.join(", "),
                })
            }
        };
        Ok(Self {
            n_agents,
            c_plus,
            ..base
        })
    }

    /// The preset names, for listings.
    pub fn preset_names() -> &'static [&'static str] {
        CLIMBING_PRESETS
    }

    /// Rejects configurations the game cannot be played with.
    pub fn validate(&self) -> Result<(), EnvError> {
        if self.n_agents < 2 {
            return Err(EnvError::bad_config(
                NAME,
                format!("n_agents must be at least 2, got {}", self.n_agents),
            ));
        }
        if self.d < 2 {
            return Err(EnvError::bad_config(
                NAME,
                format!("d must be at least 2, got {}", self.d),
            ));
        }
        if self.d > 1000 {
            // The 2-agent heat map holds D² cells; the thesis uses D = 40.
            return Err(EnvError::bad_config(
                NAME,
                format!("d = {} is too large (max 1000)", self.d),
            ));
        }
        for (field, v) in [("c_plus", self.c_plus), ("c_minus", self.c_minus)] {
            if !v.is_finite() || v < 0.0 {
                return Err(EnvError::bad_config(
                    NAME,
                    format!("{field} must be finite and non-negative, got {v}"),
                ));
            }
        }
        if !self.start_cells.is_empty() {
            if self.start_cells.len() != self.n_agents {
                return Err(EnvError::bad_config(
                    NAME,
                    format!(
                        "start_cells has {} cells for {} agents",
                        self.start_cells.len(),
                        self.n_agents
                    ),
                ));
            }
            if let Some(&p) = self.start_cells.iter().find(|&&p| p >= self.d) {
                return Err(EnvError::bad_config(
                    NAME,
                    format!("start_cells: cell {p} is outside 0..{}", self.d),
                ));
            }
        }
        for (field, v) in [("r_plus", self.r_plus), ("r_minus", self.r_minus)] {
            if !v.is_finite() {
                return Err(EnvError::bad_config(
                    NAME,
                    format!("{field} must be finite, got {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// Explicit state of the climbing grid game (the JSON format of [`Env::state_json`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClimbingGridState {
    /// Cell of each agent, `0..D`.
    pub agents: Vec<usize>,
    /// Steps already taken in the episode (`0..=D`).
    #[serde(default)]
    pub step: usize,
}

/// Divisor of agent `i`'s spike cell: the code's `[4, 5, 6, 5, 4]`, continued as a period-4
/// triangle wave beyond five agents.
fn spike_divisor(i: usize) -> usize {
    [4, 5, 6, 5][i % 4]
}

/// The climbing grid game environment.
#[derive(Clone, Debug)]
pub struct ClimbingGrid {
    cfg: ClimbingGridConfig,
    spec: EnvSpec,
    unit: f64,
    spike: Vec<usize>,
    spike_x: Vec<f64>,
    plateau_x: Vec<f64>,
    pos: Vec<usize>,
    step: usize,
    rng: Rng,
}

impl ClimbingGrid {
    /// Builds the game; fails on an invalid configuration.
    pub fn new(cfg: ClimbingGridConfig) -> Result<Self, EnvError> {
        cfg.validate()?;
        let n = cfg.n_agents;
        let d = cfg.d;
        let unit = 10.0 / d as f64;
        let spike: Vec<usize> = (0..n).map(|i| d / spike_divisor(i)).collect();
        let spike_x: Vec<f64> = spike.iter().map(|&p| p as f64 * unit).collect();
        let plateau_x: Vec<f64> = spike_x.iter().map(|&x| 10.0 - x).collect();
        let mut spec = EnvSpec::uniform(NAME, n, d, 3, d);
        let names = if cfg.authors_actions {
            ["-1", "+1", "+1"]
        } else {
            ["+1", "-1", "stay"]
        };
        spec.action_names = names.iter().map(|s| s.to_string()).collect();
        Ok(Self {
            cfg,
            spec,
            unit,
            spike,
            spike_x,
            plateau_x,
            pos: vec![0; n],
            step: 0,
            rng: Rng::new(0),
        })
    }

    /// Builds a named preset (see [`CLIMBING_PRESETS`]).
    pub fn from_preset(name: &str) -> Result<Self, EnvError> {
        Self::new(ClimbingGridConfig::preset(name)?)
    }

    /// The configuration.
    pub fn config(&self) -> &ClimbingGridConfig {
        &self.cfg
    }

    /// The spike cells `p+_i`, one per agent.
    pub fn spike_cells(&self) -> &[usize] {
        &self.spike
    }

    /// The plateau cells `p−_i = D − p+_i` (where `x−_i = 10 − x+_i` falls), one per agent.
    pub fn plateau_cells(&self) -> Vec<usize> {
        self.spike.iter().map(|&p| self.cfg.d - p).collect()
    }

    /// Current cell of every agent.
    pub fn positions(&self) -> &[usize] {
        &self.pos
    }

    /// Steps taken in the current episode.
    pub fn step_count(&self) -> usize {
        self.step
    }

    /// The shared reward of a joint position (one cell per agent), for heat maps and analysis.
    ///
    /// # Panics
    /// If `positions.len() != n_agents` (a programming error, not user input).
    pub fn reward_at(&self, positions: &[usize]) -> f32 {
        assert_eq!(
            positions.len(),
            self.cfg.n_agents,
            "reward_at needs one position per agent"
        );
        let mut d_plus = 0.0f64;
        let mut d_minus = 0.0f64;
        for (i, &p) in positions.iter().enumerate() {
            let x = p as f64 * self.unit;
            d_plus += (x - self.spike_x[i]).powi(2);
            d_minus += (x - self.plateau_x[i]).powi(2);
        }
        let opt = self.cfg.r_plus - self.cfg.c_plus * d_plus;
        let sub = self.cfg.r_minus - self.cfg.c_minus * d_minus;
        opt.max(sub) as f32
    }

    /// Resets to an explicit typed state and writes the observations.
    pub fn reset_to_state(
        &mut self,
        state: &ClimbingGridState,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        if state.agents.len() != self.cfg.n_agents {
            return Err(EnvError::bad_state(
                NAME,
                format!(
                    "expected {} agents, got {}",
                    self.cfg.n_agents,
                    state.agents.len()
                ),
            ));
        }
        if let Some((i, &p)) = state
            .agents
            .iter()
            .enumerate()
            .find(|(_, &p)| p >= self.cfg.d)
        {
            return Err(EnvError::bad_state(
                NAME,
                format!("agent {i} at cell {p} is outside 0..{}", self.cfg.d),
            ));
        }
        if state.step > self.cfg.d {
            return Err(EnvError::bad_state(
                NAME,
                format!(
                    "step {} is past the episode length {}",
                    state.step, self.cfg.d
                ),
            ));
        }
        self.check_obs_len(obs)?;
        self.rng = Rng::new(seed);
        self.pos.copy_from_slice(&state.agents);
        self.step = state.step;
        self.write_obs(obs);
        Ok(())
    }

    /// The current state in typed form.
    pub fn state(&self) -> ClimbingGridState {
        ClimbingGridState {
            agents: self.pos.clone(),
            step: self.step,
        }
    }

    fn check_obs_len(&self, obs: &[f32]) -> Result<(), EnvError> {
        if obs.len() != self.spec.obs_len() {
            return Err(EnvError::WrongBuffer {
                env: NAME.to_string(),
                buffer: "observation",
                expected: self.spec.obs_len(),
                got: obs.len(),
            });
        }
        Ok(())
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let d = self.cfg.d;
        obs.fill(0.0);
        for (i, &p) in self.pos.iter().enumerate() {
            obs[i * d + p] = 1.0;
        }
    }
}

/// Heat-map colours (a viridis-like ramp: dark purple → blue → green → yellow), `t ∈ [0, 1]`.
pub(crate) fn heat_colour(t: f32) -> Rgb {
    const STOPS: [Rgb; 5] = [
        Rgb(68, 1, 84),
        Rgb(59, 82, 139),
        Rgb(33, 145, 140),
        Rgb(94, 201, 98),
        Rgb(253, 231, 37),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let s = t * (STOPS.len() - 1) as f32;
    let k = (s.floor() as usize).min(STOPS.len() - 2);
    STOPS[k].mix(STOPS[k + 1], s - k as f32)
}

impl Env for ClimbingGrid {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rng = Rng::new(seed);
        let d = self.cfg.d;
        if self.cfg.start_cells.is_empty() {
            for p in self.pos.iter_mut() {
                *p = self.rng.index(d);
            }
        } else {
            self.pos.copy_from_slice(&self.cfg.start_cells);
        }
        self.step = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        let last = self.cfg.d - 1;
        let authors = self.cfg.authors_actions;
        for (p, &a) in self.pos.iter_mut().zip(actions) {
            // the authors' loop read the first element of the one-hot action as the index
            let a = if authors { (a == 0) as usize } else { a };
            match a {
                0 => *p = (*p + 1).min(last),
                1 => *p = p.saturating_sub(1),
                2 => {}
                _ => panic!("climbing_grid: action {a} out of range (3 actions)"),
            }
        }
        self.step += 1;
        self.write_obs(obs);
        let r = self.reward_at(&self.pos);
        StepOutcome {
            team_reward: fill_team_reward(rewards, r),
            terminated: false,
            truncated: self.step >= self.cfg.d,
        }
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
        let s: ClimbingGridState = parse_state(NAME, state)?;
        self.reset_to_state(&s, seed, obs)
    }

    fn render(&self) -> Frame {
        let d = self.cfg.d;
        let n = self.cfg.n_agents;
        // Reward range over the whole joint space is needed for a faithful colour scale; for 2
        // agents we scan it, for more we scan the slices we draw.
        let mut probe = self.pos.clone();
        if n == 2 {
            let cell = (480 / d).max(1) as i64;
            let side = (cell * d as i64) as u32;
            let mut f = Frame::new(side, side, Rgb::WHITE);
            let mut vals = vec![0.0f32; d * d];
            for y in 0..d {
                for x in 0..d {
                    probe[0] = x;
                    probe[1] = y;
                    vals[y * d + x] = self.reward_at(&probe);
                }
            }
            let (lo, hi) = min_max(&vals);
            for y in 0..d {
                for x in 0..d {
                    let t = if hi > lo {
                        (vals[y * d + x] - lo) / (hi - lo)
                    } else {
                        0.5
                    };
                    f.fill_rect(x as i64 * cell, y as i64 * cell, cell, cell, heat_colour(t));
                }
            }
            let c = cell as f32;
            let (cx, cy) = (
                (self.pos[0] as f32 + 0.5) * c,
                (self.pos[1] as f32 + 0.5) * c,
            );
            let r = (1.5 * c).max(4.0);
            f.stroke_circle(cx, cy, r, (c / 3.0).max(2.0), Rgb(230, 30, 30));
            f.fill_circle(cx, cy, (c / 3.0).max(1.5), Rgb(230, 30, 30));
            f
        } else {
            let cell = (640 / d).max(1) as i64;
            let bar_h = 28i64;
            let gap = 10i64;
            let width = (cell * d as i64) as u32;
            let height = (n as i64 * (bar_h + gap) + gap) as u32;
            let mut f = Frame::new(width, height, Rgb::WHITE);
            let mut vals = vec![0.0f32; n * d];
            for i in 0..n {
                probe.copy_from_slice(&self.pos);
                for p in 0..d {
                    probe[i] = p;
                    vals[i * d + p] = self.reward_at(&probe);
                }
            }
            let (lo, hi) = min_max(&vals);
            for i in 0..n {
                let y0 = gap + i as i64 * (bar_h + gap);
                for p in 0..d {
                    let t = if hi > lo {
                        (vals[i * d + p] - lo) / (hi - lo)
                    } else {
                        0.5
                    };
                    f.fill_rect(p as i64 * cell, y0, cell, bar_h, heat_colour(t));
                }
                let tick = |f: &mut Frame, p: usize, c: Rgb| {
                    f.fill_rect(p as i64 * cell, y0 - 4, cell.max(2), 4, c);
                };
                tick(&mut f, self.spike[i], Rgb::BLACK);
                tick(&mut f, d - self.spike[i], Rgb::GREY);
                let c = cell as f32;
                let cx = (self.pos[i] as f32 + 0.5) * c;
                let cy = y0 as f32 + bar_h as f32 / 2.0;
                f.stroke_circle(cx, cy, bar_h as f32 / 2.0 - 2.0, 3.0, Rgb(230, 30, 30));
            }
            f
        }
    }
}

fn min_max(v: &[f32]) -> (f32, f32) {
    v.iter()
        .fold((f32::MAX, f32::MIN), |(lo, hi), &x| (lo.min(x), hi.max(x)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn game(n: usize, c_plus: f64) -> ClimbingGrid {
        ClimbingGrid::new(ClimbingGridConfig {
            n_agents: n,
            c_plus,
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn spike_and_plateau_cells_match_seed_code() {
        let g = game(4, 0.9);
        assert_eq!(g.spike_cells(), &[10, 8, 6, 8]);
        assert_eq!(g.plateau_cells(), vec![30, 32, 34, 32]);
        let g6 = game(6, 1.0);
        // Code's five entries, then the period-4 triangle wave continues with ⌊40/5⌋.
        assert_eq!(g6.spike_cells(), &[10, 8, 6, 8, 10, 8]);
    }

    #[test]
    fn rewards_at_spike_plateau_and_mixed_positions() {
        let g = game(2, 30.0);
        // Spike: opt = 12, sub = -0.08 * (25 + 36) = -4.88.
        assert_eq!(g.reward_at(&[10, 8]), 12.0);
        // Plateau: opt = 12 - 30 * 61 = -1818, sub = 0.
        assert_eq!(g.reward_at(&[30, 32]), 0.0);
        // Mixed (spike for agent 0, plateau for agent 1): opt = 12 - 30*36, sub = -0.08*25 = -2.
        assert!((g.reward_at(&[10, 32]) - (-2.0)).abs() < 1e-6);
        // One cell off the spike: x0 = 2.75, opt = 12 - 30 * 0.0625 = 10.125.
        assert!((g.reward_at(&[11, 8]) - 10.125).abs() < 1e-6);
        // Corner (0, 0): opt = 12 - 30 * (6.25 + 4) = -295.5, sub = -0.08*(56.25+64) = -9.62.
        assert!((g.reward_at(&[0, 0]) - (-9.62)).abs() < 1e-5);
        // Harder spike: one cell off with c+ = 50 gives 12 - 50*0.0625 = 8.875.
        assert!((game(2, 50.0).reward_at(&[11, 8]) - 8.875).abs() < 1e-6);
        // Four agents, c+ = 0.9.
        let g4 = game(4, 0.9);
        assert_eq!(g4.reward_at(&[10, 8, 6, 8]), 12.0);
        assert_eq!(g4.reward_at(&[30, 32, 34, 32]), 0.0);
        // Agent 0 one cell off: 12 - 0.9 * 0.0625 = 11.94375.
        assert!((g4.reward_at(&[11, 8, 6, 8]) - 11.94375).abs() < 1e-5);
    }

    #[test]
    fn start_cells_fix_every_reset_and_bad_ones_are_errors() {
        let cfg = ClimbingGridConfig {
            start_cells: vec![30, 32],
            ..ClimbingGridConfig::default()
        };
        let mut g = ClimbingGrid::new(cfg.clone()).unwrap();
        let mut obs = vec![0.0; 80];
        for seed in 0..20 {
            g.reset(seed, &mut obs);
            assert_eq!(g.positions(), &[30, 32]);
            assert_eq!((obs[30], obs[40 + 32]), (1.0, 1.0));
            assert_eq!(obs.iter().sum::<f32>(), 2.0);
        }
        // the default still draws uniform starts
        let mut u = ClimbingGrid::new(ClimbingGridConfig::default()).unwrap();
        let starts: std::collections::HashSet<Vec<usize>> = (0..50)
            .map(|seed| {
                u.reset(seed, &mut obs);
                u.positions().to_vec()
            })
            .collect();
        assert!(starts.len() > 40, "{} distinct starts", starts.len());
        for (cells, what) in [(vec![30], "2 agents"), (vec![30, 40], "outside 0..40")] {
            let e = ClimbingGrid::new(ClimbingGridConfig {
                start_cells: cells,
                ..ClimbingGridConfig::default()
            })
            .err()
            .unwrap()
            .to_string();
            assert!(e.contains("start_cells") && e.contains(what), "{e}");
        }
    }

    #[test]
    fn authors_actions_move_as_their_training_loop_did() {
        let mut g = ClimbingGrid::new(ClimbingGridConfig {
            authors_actions: true,
            ..ClimbingGridConfig::default()
        })
        .unwrap();
        let mut obs = vec![0.0; 80];
        let mut rew = [0.0; 2];
        g.reset_to_json(&serde_json::json!({"agents": [5, 5]}), 0, &mut obs)
            .unwrap();
        g.step(&[0, 1], &mut obs, &mut rew);
        assert_eq!(g.positions(), &[4, 6]);
        g.step(&[2, 0], &mut obs, &mut rew);
        assert_eq!(g.positions(), &[5, 5]);
        assert_eq!(g.spec().action_names, ["-1", "+1", "+1"]);
        g.reset_to_json(&serde_json::json!({"agents": [0, 39]}), 0, &mut obs)
            .unwrap();
        g.step(&[0, 2], &mut obs, &mut rew);
        assert_eq!(g.positions(), &[0, 39]);
    }

    /// The highest reward per step a pair can hold for ever: every cycle of joint positions
    /// averages its edges' `(r(A) + r(B)) / 2`, and every edge is a 2-cycle (moves are
    /// reversible, a wall's clamp is a self-loop), so the best edge is the best cycle.
    fn best_held_reward(preset: &str, authors_actions: bool) -> f32 {
        let mut cfg = ClimbingGridConfig::preset(preset).unwrap();
        cfg.authors_actions = authors_actions;
        let mut g = ClimbingGrid::new(cfg).unwrap();
        let d = g.config().d;
        let mut obs = vec![0.0; 2 * d];
        let mut rew = [0.0; 2];
        let mut best = f32::MIN;
        for p0 in 0..d {
            for p1 in 0..d {
                let here = g.reward_at(&[p0, p1]);
                for a0 in 0..3 {
                    for a1 in 0..3 {
                        g.reset_to_json(&serde_json::json!({"agents": [p0, p1]}), 0, &mut obs)
                            .unwrap();
                        g.step(&[a0, a1], &mut obs, &mut rew);
                        assert_eq!(rew[0], g.reward_at(g.positions()));
                        best = best.max((here + rew[0]) / 2.0);
                    }
                }
            }
        }
        best
    }

    /// Why the authors' game is harder at high c+: with no "stay" a pair cannot sit on the
    /// spike; the best it can hold is a 2-cycle through the spike or its neighbours (8.875 at
    /// c+ = 50 and 5.75 at c+ = 100, i.e. 12 − c+/16, one cell off in the code's units; 3.775 at
    /// c+ = 200), where the thesis' game holds 12 at every level.
    #[test]
    fn without_stay_the_spike_cannot_be_held() {
        for preset in ["2a-c50", "2a-c100", "2a-c200"] {
            assert_eq!(best_held_reward(preset, false), 12.0, "{preset}");
        }
        for (preset, best) in [("2a-c50", 8.875), ("2a-c100", 5.75), ("2a-c200", 3.775)] {
            let got = best_held_reward(preset, true);
            assert!((got - best).abs() < 1e-5, "{preset}: {got}");
        }
    }

    #[test]
    fn moves_stay_and_clamp() {
        let mut g = game(2, 30.0);
        let mut obs = vec![0.0; 80];
        let mut rew = [0.0; 2];
        g.reset_to_json(&serde_json::json!({"agents": [0, 39]}), 0, &mut obs)
            .unwrap();
        assert_eq!(obs[0], 1.0);
        assert_eq!(obs[40 + 39], 1.0);
        // Agent 0: -1 at the left edge stays at 0; agent 1: +1 at the right edge stays at 39.
        g.step(&[1, 0], &mut obs, &mut rew);
        assert_eq!(g.positions(), &[0, 39]);
        g.step(&[0, 1], &mut obs, &mut rew);
        assert_eq!(g.positions(), &[1, 38]);
        g.step(&[2, 2], &mut obs, &mut rew);
        assert_eq!(g.positions(), &[1, 38]);
        assert_eq!(obs.iter().sum::<f32>(), 2.0);
        assert_eq!(obs[1], 1.0);
        assert_eq!(obs[40 + 38], 1.0);
        assert_eq!(rew[0], g.reward_at(&[1, 38]));
        assert_eq!(rew[0], rew[1]);
    }

    #[test]
    fn episode_lasts_d_steps_truncated_never_terminated() {
        let mut g = ClimbingGrid::new(ClimbingGridConfig {
            d: 7,
            ..Default::default()
        })
        .unwrap();
        let mut obs = vec![0.0; 14];
        let mut rew = [0.0; 2];
        g.reset(3, &mut obs);
        for t in 1..=7 {
            let out = g.step(&[0, 1], &mut obs, &mut rew);
            assert!(!out.terminated);
            assert_eq!(out.truncated, t == 7, "step {t}");
        }
    }

    #[test]
    fn reset_is_uniform_and_seeded() {
        let mut g = game(2, 30.0);
        let mut obs = vec![0.0; 80];
        let mut counts = [0usize; 40];
        for seed in 0..4000 {
            g.reset(seed, &mut obs);
            counts[g.positions()[0]] += 1;
            assert_eq!(obs.iter().sum::<f32>(), 2.0);
        }
        assert!(counts.iter().all(|&c| c > 50 && c < 150), "{counts:?}");
        g.reset(9, &mut obs);
        let a = g.positions().to_vec();
        g.reset(9, &mut obs);
        assert_eq!(a, g.positions());
    }

    #[test]
    fn bad_configs_and_states_are_errors() {
        for cfg in [
            ClimbingGridConfig {
                n_agents: 1,
                ..Default::default()
            },
            ClimbingGridConfig {
                d: 1,
                ..Default::default()
            },
            ClimbingGridConfig {
                c_plus: f64::NAN,
                ..Default::default()
            },
            ClimbingGridConfig {
                c_minus: -1.0,
                ..Default::default()
            },
        ] {
            assert!(matches!(
                ClimbingGrid::new(cfg),
                Err(EnvError::BadConfig { .. })
            ));
        }
        assert!(ClimbingGridConfig::preset("nope").is_err());
        let mut g = game(2, 30.0);
        let mut obs = vec![0.0; 80];
        for bad in [
            serde_json::json!({"agents": [1]}),
            serde_json::json!({"agents": [1, 40]}),
            serde_json::json!({"agents": [1, -1]}),
            serde_json::json!({"agents": [1, 2], "step": 41}),
            serde_json::json!({"agents": [1, 2], "extra": 0}),
        ] {
            assert!(matches!(
                g.reset_to_json(&bad, 0, &mut obs),
                Err(EnvError::BadState { .. })
            ));
        }
        let cfg: ClimbingGridConfig =
            serde_json::from_value(serde_json::json!({"n_agents": 4, "c_plus": 0.9})).unwrap();
        assert_eq!(cfg, ClimbingGridConfig::preset("4a-c0.9").unwrap());
    }

    #[test]
    fn state_round_trip_and_render() {
        let mut g = game(2, 40.0);
        let mut obs = vec![0.0; 80];
        g.reset(5, &mut obs);
        let s = g.state_json();
        let mut h = game(2, 40.0);
        let mut obs2 = vec![0.0; 80];
        h.reset_to_json(&s, 0, &mut obs2).unwrap();
        assert_eq!(obs, obs2);
        g.reset_to_json(&serde_json::json!({"agents": [10, 8]}), 0, &mut obs)
            .unwrap();
        let f = g.render();
        assert_eq!((f.width, f.height), (480, 480));
        // The spike cell (x=10, y=8) is the brightest, plateau region is mid, corners darkest.
        let far = f.pixel(12 * 39 + 6, 6).unwrap();
        assert_ne!(far, f.pixel(12 * 30 + 6, 12 * 32 + 6).unwrap());
        // Joint position is marked in red.
        assert_eq!(f.pixel(12 * 10 + 6, 12 * 8 + 6), Some(Rgb(230, 30, 30)));
        let g4 = game(4, 0.9);
        let f4 = g4.render();
        assert_eq!(f4.height, 4 * 38 + 10);
    }
}
