//! On-policy learning (thesis §2.5.2, §3.4.3): generalised advantage estimation, value
//! normalisation and the MAPPO learner with recurrent actors and centralised critics.

pub mod gae;
pub mod mappo;
pub mod value_norm;

pub use mappo::{Mappo, MappoConfig, MappoLayout, MappoStats, Rollout};
