//! Grid worlds of the thesis: the climbing grid game (thesis §4.7.1, §4.7.3) and Predator-Prey
//! (thesis §5.5.1, ma-gym's rules) with its oracle language (thesis §5.4.1).
//!
//! Every environment implements [`chorus_env::Env`]; constructors validate their configuration
//! and return [`chorus_env::EnvError`] instead of panicking, and `step` never allocates (the
//! occupancy grids and position arrays are allocated once in the constructor).
//!
//! * [`ClimbingGrid`] — N agents on D cells each, a narrow optimal spike and a wide deceptive
//!   plateau (relative overgeneralisation). Presets [`CLIMBING_PRESETS`].
//! * [`PredatorPrey`] — predators catch random preys on an H×W grid; ma-gym's and the thesis'
//!   observations; presets [`PREDATOR_PREY_PRESETS`]; oracle [`PreyOracle`].

#![warn(missing_docs)]

pub mod climbing;
pub mod oracle;
pub mod predator_prey;

pub use climbing::{ClimbingGrid, ClimbingGridConfig, ClimbingGridState, CLIMBING_PRESETS};
pub use oracle::{PreyOracle, PREY_VOCAB};
pub use predator_prey::{
    ObsVariant, PredatorPrey, PredatorPreyConfig, PredatorPreyState, PREDATOR_PREY_PRESETS,
};
