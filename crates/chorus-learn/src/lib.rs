//! Learners of Chorus (thesis Chapter 4): episode replay with prioritised sampling, the
//! value-based learners IQL, VDN and QMIX with recurrent agents, the intrinsic rewards RND,
//! NovelD, E3B and the double-timescale reward of JIM/LIM, and the off-policy training loop.
//!
//! This crate depends on the environment API and the network engine only; it knows nothing of
//! files, configs on disk or the command line (that is `chorus-exp`).
#![warn(missing_docs)]

pub mod comm;
pub mod error;
pub mod intrinsic;
pub mod offpolicy;
pub mod onpolicy;
pub mod ppo;
pub mod replay;
pub mod schedule;
pub mod value;

pub use error::LearnError;
pub use offpolicy::{EpisodeStats, OffPolicySetup, OffPolicyTrainer, TrainerState};

/// Widest layer a config may ask for (`value.hidden`, `qmix.embed`, the intrinsic modules'
/// `embed` and `hidden`, `mappo.hidden`, `mappo.context_dim`, `language.embed_dim` and
/// `language.hidden`): 64× the thesis' widest (256), narrow enough that a weight matrix and its
/// optimiser state still fit a machine's memory.
pub const MAX_WIDTH: usize = 16_384;
