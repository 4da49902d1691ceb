//! One-step cooperative matrix games for two agents (thesis §4.2.2, Fig. 4.1).
//!
//! Both agents pick one of three actions at once and share the payoff of the joint action; the
//! episode then terminates. These games isolate relative overgeneralisation: in the thesis'
//! climbing matrix the optimal joint action (A, A) pays 10, but A averages worse than B or C
//! against a uniformly random partner, so independent learners drift to the suboptimal block.
//!
//! Observation: one constant feature `1.0` per agent (the game is stateless).
//! State format: `{"step": 0}` (the game has no other state; `step` is 0 or 1).

use crate::{fill_team_reward, Env, EnvError, EnvSpec, Frame, Rgb, StepOutcome};
use serde::{Deserialize, Serialize};

/// Payoff of the thesis' climbing matrix game (Fig. 4.1), rows = agent 0's action A, B, C.
pub const THESIS_CLIMBING: [[f32; 3]; 3] = [[10.0, -5.0, -5.0], [-5.0, 7.0, 7.0], [-5.0, 7.0, 7.0]];

/// The classic climbing game of Claus & Boutilier (1998).
pub const CLASSIC_CLIMBING: [[f32; 3]; 3] =
    [[11.0, -30.0, 0.0], [-30.0, 7.0, 6.0], [0.0, 0.0, 5.0]];

/// The penalty game of Claus & Boutilier (1998) with miscoordination penalty `k <= 0`: two
/// optimal joint actions paying 10 flanked by `k`, and a safe suboptimal one paying 2.
pub fn penalty_payoff(k: f32) -> [[f32; 3]; 3] {
    [[10.0, 0.0, k], [0.0, 2.0, 0.0], [k, 0.0, 10.0]]
}

/// Configuration of a two-agent, three-action matrix game.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MatrixGameConfig {
    /// `payoff[a0][a1]`: the team reward of the joint action.
    pub payoff: [[f32; 3]; 3],
}

impl Default for MatrixGameConfig {
    fn default() -> Self {
        Self {
            payoff: THESIS_CLIMBING,
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MatrixState {
    #[serde(default)]
    step: usize,
}

/// A repeated-once two-player cooperative matrix game.
#[derive(Clone, Debug)]
pub struct MatrixGame {
    cfg: MatrixGameConfig,
    spec: EnvSpec,
    step: usize,
    last: Option<[usize; 2]>,
}

impl MatrixGame {
    /// A game with the given payoff; `name` is the registry name it reports.
    pub fn new(name: &str, cfg: MatrixGameConfig) -> Self {
        let mut spec = EnvSpec::uniform(name, 2, 1, 3, 1);
        spec.action_names = ["A", "B", "C"].iter().map(|s| s.to_string()).collect();
        Self {
            cfg,
            spec,
            step: 0,
            last: None,
        }
    }

    /// The payoff matrix.
    pub fn payoff(&self) -> &[[f32; 3]; 3] {
        &self.cfg.payoff
    }
}

impl Env for MatrixGame {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, _seed: u64, obs: &mut [f32]) {
        self.step = 0;
        self.last = None;
        obs.fill(1.0);
    }

    fn step(&mut self, actions: &[usize], obs: &mut [f32], rewards: &mut [f32]) -> StepOutcome {
        let r = self.cfg.payoff[actions[0]][actions[1]];
        self.step += 1;
        self.last = Some([actions[0], actions[1]]);
        obs.fill(1.0);
        StepOutcome {
            team_reward: fill_team_reward(rewards, r),
            terminated: true,
            truncated: false,
        }
    }

    fn state_json(&self) -> serde_json::Value {
        serde_json::to_value(MatrixState { step: self.step }).expect("plain struct")
    }

    fn reset_to_json(
        &mut self,
        state: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        let s: MatrixState = crate::error::parse_state(&self.spec.name, state)?;
        if s.step > 1 {
            return Err(EnvError::bad_state(
                &self.spec.name,
                format!("step {} is past the one-step episode", s.step),
            ));
        }
        self.reset(seed, obs);
        self.step = s.step;
        Ok(())
    }

    fn render(&self) -> Frame {
        let cell = 80i64;
        let mut f = Frame::new(3 * cell as u32, 3 * cell as u32, Rgb::WHITE);
        let (lo, hi) = self
            .cfg
            .payoff
            .iter()
            .flatten()
            .fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        for (i, row) in self.cfg.payoff.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                let t = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
                let c = Rgb(40, 40, 120).mix(Rgb(250, 220, 60), t);
                f.fill_rect(j as i64 * cell, i as i64 * cell, cell, cell, c);
            }
        }
        if let Some([a, b]) = self.last {
            f.stroke_rect(
                b as i64 * cell,
                a as i64 * cell,
                cell,
                cell,
                5,
                Rgb(220, 30, 30),
            );
        }
        f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thesis_climbing_payoffs_and_termination() {
        let mut g = MatrixGame::new("climbing_matrix", MatrixGameConfig::default());
        let mut obs = [0.0; 2];
        let mut rew = [0.0; 2];
        for (a, b, want) in [
            (0, 0, 10.0),
            (0, 1, -5.0),
            (1, 0, -5.0),
            (1, 2, 7.0),
            (2, 2, 7.0),
        ] {
            g.reset(0, &mut obs);
            assert_eq!(obs, [1.0, 1.0]);
            let out = g.step(&[a, b], &mut obs, &mut rew);
            assert_eq!(out.team_reward, want);
            assert_eq!(rew, [want, want]);
            assert!(out.terminated && !out.truncated);
        }
    }

    #[test]
    fn penalty_game_layout() {
        let p = penalty_payoff(-100.0);
        assert_eq!(p[0][0], 10.0);
        assert_eq!(p[2][2], 10.0);
        assert_eq!(p[0][2], -100.0);
        assert_eq!(p[1][1], 2.0);
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut g = MatrixGame::new("climbing_matrix", MatrixGameConfig::default());
        let mut obs = [0.0; 2];
        let mut rew = [0.0; 2];
        assert!(g.try_step(&[0], &mut obs, &mut rew).is_err());
        assert!(g.try_step(&[0, 3], &mut obs, &mut rew).is_err());
        assert!(g
            .reset_to_json(&serde_json::json!({"stp": 0}), 0, &mut obs)
            .is_err());
    }
}
