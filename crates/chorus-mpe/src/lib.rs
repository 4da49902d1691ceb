//! Particle worlds (multi-agent particle environments, MPE).
//!
//! [`world`] is the physics core with both integration orders (the original OpenAI MPE order
//! the thesis' tasks use, and `mpe2`/PettingZoo's position-first order), both contact
//! denominators and both wall rules of the authors' code. On top of it:
//!
//! | scenario | module | source of truth |
//! |---|---|---|
//! | `simple_spread` | [`simple_spread`] | `mpe2` `simple_spread_v3` |
//! | `simple_reference` | [`simple_reference`] | `mpe2` `simple_reference_v3` |
//! | `simple_speaker_listener` | [`speaker_listener`] | `mpe2` `simple_speaker_listener_v4` |
//! | `coordinated_placement` | [`placement`] | thesis §4.7.2, authors' code (seed-code §1.3) |
//! | `box_pushing` | [`box_pushing`] | thesis §4.7.3, authors' code (seed-code §1.4) |
//!
//! Every scenario has a serde config struct (unknown fields rejected) whose `Default` is the
//! published setting, and a constructor `Scenario::new(config) -> Result<Scenario, EnvError>`.
//! All of them share one state format for [`chorus_env::Env::state_json`] and
//! [`chorus_env::Env::reset_to_json`]: `{"agents":[{"pos":[x,y],"vel":[x,y]}…],
//! "landmarks":[{"pos":[x,y]}…],"step":k}` (`vel` and `step` optional, default 0), plus
//! `"objects"` (box pushing; the landmark must sit on a corner), `"goal_landmarks"` and optional
//! `"comm"` (simple_reference), `"goal_landmark"` and optional `"comm"` (speaker–listener).
//! Keys a task does not use, wrong counts and non-finite numbers are [`chorus_env::EnvError::BadState`].
#![warn(missing_docs)]

mod common;

pub mod box_pushing;
pub mod placement;
pub mod simple_reference;
pub mod simple_spread;
pub mod speaker_listener;
pub mod world;

pub use box_pushing::{BoxPushing, BoxPushingConfig};
pub use common::FRAME_SIZE;
pub use placement::{Placement, PlacementConfig};
pub use simple_reference::{SimpleReference, SimpleReferenceConfig};
pub use simple_spread::{SimpleSpread, SimpleSpreadConfig};
pub use speaker_listener::{SpeakerListener, SpeakerListenerConfig};
pub use world::{
    ActionConvention, ContactDenominator, Entity, Integration, WallRule, World, WorldParams,
};

/// Registry names of the scenarios in this crate, in the order of the table above.
pub const SCENARIOS: [&str; 5] = [
    "simple_spread",
    "simple_reference",
    "simple_speaker_listener",
    "coordinated_placement",
    "box_pushing",
];

/// Builds scenario `name` (one of [`SCENARIOS`]) from a JSON config; `null` or `{}` gives the
/// default. The single entry point a registry or CLI needs: unknown names are
/// [`chorus_env::EnvError::Unknown`], malformed configs [`chorus_env::EnvError::BadConfig`].
pub fn make(
    name: &str,
    config: &serde_json::Value,
) -> Result<Box<dyn chorus_env::Env>, chorus_env::EnvError> {
    fn cfg<T: serde::de::DeserializeOwned + Default>(
        name: &str,
        v: &serde_json::Value,
    ) -> Result<T, chorus_env::EnvError> {
        if v.is_null() {
            return Ok(T::default());
        }
        T::deserialize(v).map_err(|e| chorus_env::EnvError::bad_config(name, e.to_string()))
    }
    Ok(match name {
        "simple_spread" => Box::new(SimpleSpread::new(cfg(name, config)?)?),
        "simple_reference" => Box::new(SimpleReference::new(cfg(name, config)?)?),
        "simple_speaker_listener" => Box::new(SpeakerListener::new(cfg(name, config)?)?),
        "coordinated_placement" => Box::new(Placement::new(cfg(name, config)?)?),
        "box_pushing" => Box::new(BoxPushing::new(cfg(name, config)?)?),
        _ => {
            return Err(chorus_env::EnvError::Unknown {
                kind: "environment".into(),
                name: name.to_string(),
                known: SCENARIOS.join(", "),
            })
        }
    })
}
