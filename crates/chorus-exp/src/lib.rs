//! The experiment layer of Chorus: configs, run folders, metrics, the experiment registry,
//! statistics and plots. It turns learners (`chorus-learn`) into reproducible runs on disk.
#![warn(missing_docs)]

pub mod config;
pub mod experiment;
pub mod interact;
pub mod marl_eval;
pub mod plot;
pub mod run;
pub mod stats;
pub mod team;
pub mod trainer;
