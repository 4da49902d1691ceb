//! Every Chorus environment by name: the registry the CLI, the experiment configs and the tests
//! use, so that an environment is always spelled the same way and built with the same presets.
//!
//! An environment is named by `name` plus an optional `preset` (the default preset where none
//! is given). Presets are the configurations the thesis and the peer libraries use; any field of
//! a preset's configuration can be overridden with a JSON object (keys the configuration does
//! not have are errors that name the key).
//!
//! ## Reward bounds
//! Each [`EnvInfo`] carries `reward_bounds`: closed bounds on every per-agent reward and on the
//! team reward of any single step, derived from the resolved configuration. The property tests
//! (`tests/properties.rs`) check them under random play.
//!
//! | env | bounds |
//! |---|---|
//! | matrix games | `[min payoff, max payoff]` |
//! | `climbing_grid` | `[max(R+ − 100·N·c+, R− − 100·N·c−), max(R+, R−)]` (every `(x − x±)² ≤ 100`) |
//! | `simple_spread` | `[−(1−lr)·N·D − lr·(N−1), 0]` |
//! | `simple_reference` | `[−D, 0]` |
//! | `simple_speaker_listener` | `[−D², 0]` |
//! | `coordinated_placement` | `[0, 10]` (the reward chain's values 0, 0.5, 1, 2, 10) |
//! | `box_pushing` | `[−step_penalty − collision_pen·(N−1), −step_penalty + reward_done]` |
//! | `predator_prey` | `step_cost + n_preys·[min(0, penalty, capture), max(0, penalty, capture)]` |
//!
//! `D` is a sound but loose bound on MPE distances for episodes started inside `[−1, 1]²`
//! (see `mpe_reach`): the speed of an entity cannot exceed `F·dt/damping` for a force of norm
//! `F`, so in `T` steps it moves at most `T·F·dt²/damping`.
//!
//! ## Static and dynamic dispatch
//! [`make`] returns a `Box<dyn Env>`; [`visit`] hands a typed constructor to an
//! [`EnvVisitor`], so that hot loops (benchmarks, batched learners) can be monomorphised over the
//! concrete environment type.
#![warn(missing_docs)]

use chorus_env::batch::VecEnv;
use chorus_env::matrix::{
    penalty_payoff, MatrixGame, MatrixGameConfig, CLASSIC_CLIMBING, THESIS_CLIMBING,
};
use chorus_env::{Env, EnvError};
use chorus_gridworld::{ClimbingGrid, ClimbingGridConfig, PredatorPrey, PredatorPreyConfig};
use chorus_mpe::{
    BoxPushing, BoxPushingConfig, Placement, PlacementConfig, SimpleReference,
    SimpleReferenceConfig, SimpleSpread, SimpleSpreadConfig, SpeakerListener,
    SpeakerListenerConfig,
};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Closed interval containing every per-agent and team reward of one step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RewardBounds {
    /// Smallest possible reward.
    pub lo: f32,
    /// Largest possible reward.
    pub hi: f32,
}

impl RewardBounds {
    /// Whether `r` lies inside the bounds (with a relative slack of 1e-5 for `f32` rounding).
    pub fn contains(&self, r: f32) -> bool {
        let slack = 1e-5 * (1.0 + self.lo.abs().max(self.hi.abs()));
        r.is_finite() && r >= self.lo - slack && r <= self.hi + slack
    }
}

/// One environment and preset, as `chorus env list` shows it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EnvInfo {
    /// Registry name.
    pub name: &'static str,
    /// Preset name.
    pub preset: &'static str,
    /// Whether this preset is the one used when none is named.
    pub is_default: bool,
    /// Number of learning agents.
    pub n_agents: usize,
    /// Observation size of each agent.
    pub obs_dims: Vec<usize>,
    /// Number of actions of each agent.
    pub n_actions: Vec<usize>,
    /// Size of the global state.
    pub state_dim: usize,
    /// Step limit of an episode.
    pub max_steps: usize,
    /// Whether agents get different rewards.
    pub per_agent_rewards: bool,
    /// Whether the task has a language oracle.
    pub has_oracle: bool,
    /// Whether the task has scripted entities whose moves can be supplied (`step_scripted`).
    pub has_scripted: bool,
    /// Bounds on any single step's rewards.
    pub reward_bounds: RewardBounds,
    /// What the environment is.
    pub description: &'static str,
    /// What the preset is.
    pub preset_description: &'static str,
    /// Where the thesis describes it.
    pub thesis: &'static str,
}

struct Preset {
    name: &'static str,
    description: &'static str,
}

struct Entry {
    name: &'static str,
    description: &'static str,
    thesis: &'static str,
    has_scripted: bool,
    /// The first preset is the default.
    presets: &'static [Preset],
}

const fn p(name: &'static str, description: &'static str) -> Preset {
    Preset { name, description }
}

static ENTRIES: &[Entry] = &[
    Entry {
        name: "climbing_matrix",
        description: "one-step 3x3 cooperative matrix game (relative overgeneralisation)",
        thesis: "§4.2.2, Fig. 4.1",
        has_scripted: false,
        presets: &[
            p("thesis", "thesis Fig. 4.1: (A,A)=10, A vs B/C = -5, B/C block = 7"),
            p("classic", "Claus & Boutilier (1998) climbing game: 11/-30/0, 7/6, 5"),
        ],
    },
    Entry {
        name: "penalty",
        description: "one-step 3x3 penalty game (Claus & Boutilier 1998), miscoordination costs k",
        thesis: "§4.2.2",
        has_scripted: false,
        presets: &[
            p("k-100", "k = -100"),
            p("k-75", "k = -75"),
            p("k-50", "k = -50"),
            p("k-25", "k = -25"),
            p("k0", "k = 0"),
        ],
    },
    Entry {
        name: "climbing_grid",
        description: "N agents on D cells, narrow optimal spike vs wide deceptive plateau",
        thesis: "§4.7.1, §4.7.3, eq. 4.9",
        has_scripted: false,
        presets: &[
            p("2a-c30", "2 agents, D = 40, c+ = 30 (easy)"),
            p("2a-c40", "2 agents, D = 40, c+ = 40 (hard)"),
            p("2a-c50", "2 agents, D = 40, c+ = 50 (very hard)"),
            p("2a-c70", "2 agents, D = 40, c+ = 70 (sweep level; 9 positive cells)"),
            p("2a-c90", "2 agents, D = 40, c+ = 90 (sweep level; 9 positive cells)"),
            p("2a-c100", "2 agents, D = 40, c+ = 100 (sweep level; 5 positive cells)"),
            p("2a-c150", "2 agents, D = 40, c+ = 150 (sweep level; 5 positive cells)"),
            p("2a-c200", "2 agents, D = 40, c+ = 200 (sweep level; 1 positive cell)"),
            p("4a-c0.9", "4 agents, D = 40, c+ = 0.9"),
        ],
    },
    Entry {
        name: "simple_spread",
        description: "MPE: N agents cover N landmarks without colliding (mpe2 simple_spread_v3)",
        thesis: "§3.5.1",
        has_scripted: false,
        presets: &[p("v3", "mpe2 defaults: 3 agents, local_ratio 0.5, 25 steps")],
    },
    Entry {
        name: "simple_reference",
        description: "MPE: two agents talk each other to goal landmarks (mpe2 simple_reference_v3)",
        thesis: "§3.5.1",
        has_scripted: false,
        presets: &[p("v3", "mpe2 defaults: local_ratio 0.5, 25 steps")],
    },
    Entry {
        name: "simple_speaker_listener",
        description: "MPE: a speaker guides a listener to the goal landmark (mpe2 simple_speaker_listener_v4)",
        thesis: "§3.5.1",
        has_scripted: false,
        presets: &[p("v4", "mpe2 defaults: 25 steps")],
    },
    Entry {
        name: "coordinated_placement",
        description: "MPE: two agents on coloured buttons, both oranges pay 10 (deceptive blues/yellows)",
        thesis: "§4.7.2, Fig. 4.6",
        has_scripted: false,
        presets: &[p("thesis", "2 agents, obs range 0.6, 100 steps")],
    },
    Entry {
        name: "box_pushing",
        description: "MPE: agents push an object onto the corner landmark (+100, -1 per step)",
        thesis: "§4.7.3, Fig. 4.11",
        has_scripted: false,
        presets: &[p("thesis", "2 agents, obs range 0.6, 100 steps")],
    },
    Entry {
        name: "predator_prey",
        description: "grid: predators capture random preys (ma-gym rules)",
        thesis: "§5.5.1, §5.4.1",
        has_scripted: true,
        presets: &[
            p("thesis-9x9", "9x9, 4 predators, 2 preys, thesis observation (dim 27)"),
            p("thesis-15x15", "15x15, 4 predators, 2 preys, thesis observation"),
            p("thesis-15x15-2a", "15x15, 2 predators, 2 preys, thesis observation"),
            p("magym-5x5", "ma-gym PredatorPrey5x5: 2 predators, 1 prey, dim 28"),
            p("magym-7x7", "ma-gym PredatorPrey7x7: 4 predators, 2 preys, dim 28"),
        ],
    },
];

/// The names of every registered environment, in listing order.
pub fn names() -> Vec<&'static str> {
    ENTRIES.iter().map(|e| e.name).collect()
}

fn entry(name: &str) -> Result<&'static Entry, EnvError> {
    ENTRIES
        .iter()
        .find(|e| e.name == name)
        .ok_or_else(|| EnvError::Unknown {
            kind: "environment".into(),
            name: name.to_string(),
            known: names().join(", "),
        })
}

fn preset_of(e: &'static Entry, preset: Option<&str>) -> Result<&'static Preset, EnvError> {
    match preset {
        None => Ok(&e.presets[0]),
        Some(p) => e
            .presets
            .iter()
            .find(|q| q.name == p)
            .ok_or_else(|| EnvError::Unknown {
                kind: format!("{} preset", e.name),
                name: p.to_string(),
                known: e
                    .presets
                    .iter()
                    .map(|q| q.name)
                    .collect::<Vec<_>>()
                    .join(", "),
            }),
    }
}

/// The preset names of environment `name`, default first.
pub fn presets(name: &str) -> Result<Vec<&'static str>, EnvError> {
    Ok(entry(name)?.presets.iter().map(|p| p.name).collect())
}

/// Receives a typed constructor for the requested environment (see [`visit`]).
pub trait EnvVisitor {
    /// What the visitor produces.
    type Output;
    /// Called once with a constructor that builds a fresh copy of the environment each call.
    fn visit<E: Env + 'static>(
        self,
        make: &dyn Fn() -> Result<E, EnvError>,
    ) -> Result<Self::Output, EnvError>;
}

/// Merges `overrides` (a JSON object) into `base` key by key, recursing into nested objects.
fn merge(base: &mut Value, overrides: &Value) {
    match (base, overrides) {
        (Value::Object(b), Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(k) {
                    Some(slot) if slot.is_object() && v.is_object() => merge(slot, v),
                    _ => {
                        b.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        (b, o) => *b = o.clone(),
    }
}

/// A preset configuration with `overrides` applied; unknown or ill-typed keys are
/// [`EnvError::BadConfig`] naming the key.
pub fn configure<C: Serialize + DeserializeOwned>(
    env: &str,
    preset: C,
    overrides: Option<&Value>,
) -> Result<C, EnvError> {
    let Some(o) = overrides else {
        return Ok(preset);
    };
    if !o.is_object() {
        return Err(EnvError::bad_config(
            env,
            format!("overrides must be a JSON object, got {o}"),
        ));
    }
    let mut v =
        serde_json::to_value(&preset).map_err(|e| EnvError::bad_config(env, e.to_string()))?;
    merge(&mut v, o);
    C::deserialize(v).map_err(|e| EnvError::bad_config(env, e.to_string()))
}

/// Configuration of the penalty game: the miscoordination payoff `k <= 0`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PenaltyConfig {
    /// Payoff of the joint actions (A, C) and (C, A).
    pub k: f32,
}

fn payoff_bounds(payoff: &[[f32; 3]; 3]) -> RewardBounds {
    let (lo, hi) = payoff
        .iter()
        .flatten()
        .fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    RewardBounds { lo, hi }
}

fn check_payoff(env: &str, payoff: &[[f32; 3]; 3]) -> Result<(), EnvError> {
    if payoff.iter().flatten().any(|v| !v.is_finite()) {
        return Err(EnvError::bad_config(env, "payoffs must be finite"));
    }
    Ok(())
}

/// Climbing grid: `R = max(spike, plateau)` with each branch `R± − c±·Σ_i (x_i − x±_i)²` and
/// `x, x± ∈ [0, 10]`, so every squared distance is at most 100: `R ≥ max(R+ − 100·N·c+,
/// R− − 100·N·c−)` and `R ≤ max(R+, R−)`.
fn climbing_bounds(c: &ClimbingGridConfig) -> RewardBounds {
    let n = c.n_agents as f64;
    RewardBounds {
        lo: (c.r_plus - 100.0 * n * c.c_plus).max(c.r_minus - 100.0 * n * c.c_minus) as f32,
        hi: c.r_plus.max(c.r_minus) as f32,
    }
}

/// Force of a discrete MPE move (`u` of length 1 on one axis, times the default sensitivity 5).
const MPE_SENSITIVITY: f64 = 5.0;

/// Largest distance between two MPE entities after `steps` steps, for starts inside
/// `[-1, 1]²` and fixed landmarks: with damping 0.25, `dt = 0.1`, mass 1 and a force of norm at
/// most `F = move + contact`, the speed never exceeds `F·dt/0.25` (the fixed point of
/// `v ← 0.75 v + F·dt`), so a moving entity travels at most `steps·F·dt²/0.25`; two of them
/// at most twice that, plus the start square's diagonal `2√2`. A loose but sound bound.
fn mpe_reach(move_force: f64, contact_force: f64, steps: usize) -> f64 {
    let vmax = (move_force + contact_force) * 0.1 / 0.25;
    2.0 * 2f64.sqrt() + 2.0 * steps as f64 * vmax * 0.1
}

/// simple_spread: `r_i = (1 − lr)·global + lr·local_i` with `global = −Σ_l min_a dist ∈
/// [−N·D, 0]` and `local_i = −#collisions ∈ [−(N−1), 0]`. `D` from [`mpe_reach`] with the
/// contact force of `N − 1` fully overlapping agents (`100 · 0.3` each: softplus penetration is
/// at most the radius sum 0.3 plus `ln 2 · 1e-3`).
fn spread_bounds(c: &SimpleSpreadConfig) -> RewardBounds {
    let n = c.n_agents as f64;
    let contact = (n - 1.0).max(0.0) * 100.0 * (0.3 + 1e-3);
    let d = mpe_reach(MPE_SENSITIVITY, contact, c.max_cycles);
    let lr = c.local_ratio;
    let lo = -(1.0 - lr).abs() * n * d - lr.abs() * (n - 1.0).max(0.0);
    RewardBounds {
        lo: lo as f32,
        hi: 0.0,
    }
}

/// Box pushing: `r_i = −step_penalty + reward_done·[success] − collision_pen·#touching others`.
fn box_bounds(c: &BoxPushingConfig) -> RewardBounds {
    let others = c.n_agents.saturating_sub(1) as f64;
    let lo = -c.step_penalty - c.collision_pen.max(0.0) * others + c.reward_done.min(0.0);
    let hi = -c.step_penalty + c.reward_done.max(0.0) - c.collision_pen.min(0.0) * others;
    RewardBounds {
        lo: lo as f32,
        hi: hi as f32,
    }
}

/// Resolves `name`/`preset`/`overrides` and hands the typed constructor to `v`; also returns the
/// reward bounds of the resolved configuration.
pub fn visit<V: EnvVisitor>(
    name: &str,
    preset: Option<&str>,
    overrides: Option<&Value>,
    v: V,
) -> Result<(V::Output, RewardBounds), EnvError> {
    let e = entry(name)?;
    let p = preset_of(e, preset)?;
    match e.name {
        "climbing_matrix" => {
            let base = MatrixGameConfig {
                payoff: if p.name == "classic" {
                    CLASSIC_CLIMBING
                } else {
                    THESIS_CLIMBING
                },
            };
            let cfg = configure(e.name, base, overrides)?;
            check_payoff(e.name, &cfg.payoff)?;
            let b = payoff_bounds(&cfg.payoff);
            Ok((v.visit(&|| Ok(MatrixGame::new(e.name, cfg.clone())))?, b))
        }
        "penalty" => {
            let k: f32 = p.name[1..].parse().expect("preset names are k<number>");
            let cfg = configure(e.name, PenaltyConfig { k }, overrides)?;
            if !cfg.k.is_finite() || cfg.k > 0.0 {
                return Err(EnvError::bad_config(
                    e.name,
                    format!("k must be finite and <= 0, got {}", cfg.k),
                ));
            }
            let game = MatrixGameConfig {
                payoff: penalty_payoff(cfg.k),
            };
            let b = payoff_bounds(&game.payoff);
            Ok((v.visit(&|| Ok(MatrixGame::new(e.name, game.clone())))?, b))
        }
        "climbing_grid" => {
            let cfg = configure(e.name, ClimbingGridConfig::preset(p.name)?, overrides)?;
            cfg.validate()?;
            let b = climbing_bounds(&cfg);
            Ok((v.visit(&|| ClimbingGrid::new(cfg.clone()))?, b))
        }
        "simple_spread" => {
            let cfg = configure(e.name, SimpleSpreadConfig::default(), overrides)?;
            let b = spread_bounds(&cfg);
            Ok((v.visit(&|| SimpleSpread::new(cfg.clone()))?, b))
        }
        "simple_reference" => {
            let cfg = configure(e.name, SimpleReferenceConfig::default(), overrides)?;
            let d = mpe_reach(MPE_SENSITIVITY, 0.0, cfg.max_cycles);
            let b = RewardBounds {
                lo: -d as f32,
                hi: 0.0,
            };
            Ok((v.visit(&|| SimpleReference::new(cfg.clone()))?, b))
        }
        "simple_speaker_listener" => {
            let cfg = configure(e.name, SpeakerListenerConfig::default(), overrides)?;
            let d = mpe_reach(MPE_SENSITIVITY, 0.0, cfg.max_cycles);
            let b = RewardBounds {
                lo: -(d * d) as f32,
                hi: 0.0,
            };
            Ok((v.visit(&|| SpeakerListener::new(cfg.clone()))?, b))
        }
        "coordinated_placement" => {
            let cfg = configure(e.name, PlacementConfig::default(), overrides)?;
            let b = RewardBounds { lo: 0.0, hi: 10.0 };
            Ok((v.visit(&|| Placement::new(cfg.clone()))?, b))
        }
        "box_pushing" => {
            let cfg = configure(e.name, BoxPushingConfig::default(), overrides)?;
            let b = box_bounds(&cfg);
            Ok((v.visit(&|| BoxPushing::new(cfg.clone()))?, b))
        }
        "predator_prey" => {
            let cfg = configure(e.name, PredatorPreyConfig::preset(p.name)?, overrides)?;
            cfg.validate()?;
            let (lo, hi) = cfg.reward_bounds();
            let b = RewardBounds {
                lo: lo as f32,
                hi: hi as f32,
            };
            Ok((v.visit(&|| PredatorPrey::new(cfg.clone()))?, b))
        }
        other => unreachable!("registry entry {other} has no builder"),
    }
}

struct Boxed;

impl EnvVisitor for Boxed {
    type Output = Box<dyn Env>;
    fn visit<E: Env + 'static>(
        self,
        make: &dyn Fn() -> Result<E, EnvError>,
    ) -> Result<Box<dyn Env>, EnvError> {
        Ok(Box::new(make()?))
    }
}

/// Builds environment `name` with `preset` (the default preset if `None`).
pub fn make(name: &str, preset: Option<&str>) -> Result<Box<dyn Env>, EnvError> {
    make_with(name, preset, None)
}

/// Like [`make`], with configuration `overrides` (a JSON object merged into the preset's
/// configuration).
pub fn make_with(
    name: &str,
    preset: Option<&str>,
    overrides: Option<&Value>,
) -> Result<Box<dyn Env>, EnvError> {
    Ok(visit(name, preset, overrides, Boxed)?.0)
}

/// The reward bounds of `name`/`preset` with `overrides`.
pub fn reward_bounds(
    name: &str,
    preset: Option<&str>,
    overrides: Option<&Value>,
) -> Result<RewardBounds, EnvError> {
    struct Nothing;
    impl EnvVisitor for Nothing {
        type Output = ();
        fn visit<E: Env + 'static>(
            self,
            _: &dyn Fn() -> Result<E, EnvError>,
        ) -> Result<(), EnvError> {
            Ok(())
        }
    }
    Ok(visit(name, preset, overrides, Nothing)?.1)
}

/// `b` copies of `name`/`preset` stepped on `threads` threads (dynamic dispatch; use [`visit`]
/// with [`VecEnv::from_fn`] for a monomorphised batch).
pub fn make_batch(
    name: &str,
    preset: Option<&str>,
    overrides: Option<&Value>,
    b: usize,
    threads: usize,
) -> Result<VecEnv<Box<dyn Env>>, EnvError> {
    struct Batch(usize, usize);
    impl EnvVisitor for Batch {
        type Output = VecEnv<Box<dyn Env>>;
        fn visit<E: Env + 'static>(
            self,
            make: &dyn Fn() -> Result<E, EnvError>,
        ) -> Result<Self::Output, EnvError> {
            VecEnv::from_fn(self.0, self.1, |_| Ok(Box::new(make()?) as Box<dyn Env>))
        }
    }
    Ok(visit(name, preset, overrides, Batch(b, threads))?.0)
}

/// Every environment and preset with its sizes, bounds and descriptions.
pub fn list() -> Vec<EnvInfo> {
    let mut out = Vec::new();
    for e in ENTRIES {
        for (k, p) in e.presets.iter().enumerate() {
            let (env, bounds) = visit(e.name, Some(p.name), None, Boxed).unwrap_or_else(|err| {
                panic!("registered preset {}/{} fails: {err}", e.name, p.name)
            });
            let s = env.spec();
            out.push(EnvInfo {
                name: e.name,
                preset: p.name,
                is_default: k == 0,
                n_agents: s.n_agents,
                obs_dims: s.obs_dims.clone(),
                n_actions: s.n_actions.clone(),
                state_dim: s.state_dim,
                max_steps: s.max_steps,
                per_agent_rewards: s.per_agent_rewards,
                has_oracle: env.oracle().is_some(),
                has_scripted: e.has_scripted,
                reward_bounds: bounds,
                description: e.description,
                preset_description: p.description,
                thesis: e.thesis,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn unknown_names_list_the_known_ones() {
        let err = make("nope", None).err().unwrap();
        let msg = err.to_string();
        assert!(msg.contains("nope") && msg.contains("climbing_matrix") && msg.contains("penalty"));
        let err = make("penalty", Some("k-7")).err().unwrap().to_string();
        assert!(err.contains("k-7") && err.contains("k-100"), "{err}");
    }

    #[test]
    fn default_preset_is_first_and_listed() {
        let l = list();
        let d: Vec<_> = l
            .iter()
            .filter(|i| i.is_default)
            .map(|i| (i.name, i.preset))
            .collect();
        assert!(d.contains(&("climbing_matrix", "thesis")));
        assert!(d.contains(&("penalty", "k-100")));
        for name in names() {
            assert_eq!(
                l.iter().filter(|i| i.name == name && i.is_default).count(),
                1
            );
        }
    }

    #[test]
    fn penalty_presets_and_overrides() {
        let mut obs = [0.0; 2];
        let mut r = [0.0; 2];
        let mut g = make("penalty", Some("k-50")).unwrap();
        g.reset(0, &mut obs);
        assert_eq!(g.step(&[0, 2], &mut obs, &mut r).team_reward, -50.0);
        let mut g = make_with("penalty", None, Some(&json!({"k": -3.5}))).unwrap();
        g.reset(0, &mut obs);
        assert_eq!(g.step(&[2, 0], &mut obs, &mut r).team_reward, -3.5);
        assert_eq!(
            reward_bounds("penalty", Some("k-25"), None).unwrap(),
            RewardBounds {
                lo: -25.0,
                hi: 10.0
            }
        );
        let e = make_with("penalty", None, Some(&json!({"kk": 1})))
            .err()
            .unwrap();
        assert!(e.to_string().contains("kk"), "{e}");
        assert!(make_with("penalty", None, Some(&json!({"k": 5}))).is_err());
        assert!(make_with("penalty", None, Some(&json!(3))).is_err());
    }

    #[test]
    fn climbing_matrix_classic_preset() {
        let mut obs = [0.0; 2];
        let mut r = [0.0; 2];
        let mut g = make("climbing_matrix", Some("classic")).unwrap();
        g.reset(0, &mut obs);
        assert_eq!(g.step(&[0, 1], &mut obs, &mut r).team_reward, -30.0);
        assert_eq!(
            reward_bounds("climbing_matrix", None, None).unwrap(),
            RewardBounds { lo: -5.0, hi: 10.0 }
        );
    }

    #[test]
    fn merge_recurses_into_objects() {
        let mut a = json!({"x": 1, "o": {"p": 1, "q": 2}});
        merge(&mut a, &json!({"o": {"q": 3}, "y": 4}));
        assert_eq!(a, json!({"x": 1, "o": {"p": 1, "q": 3}, "y": 4}));
    }

    #[test]
    fn batch_from_registry() {
        let mut v = make_batch("climbing_matrix", None, None, 3, 2).unwrap();
        v.reset(0);
        v.step(&[0, 0, 1, 1, 0, 1]);
        assert_eq!(v.team_reward(), &[10.0, 7.0, -5.0]);
    }
}
