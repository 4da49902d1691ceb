//! Communication of the language-augmented agents (thesis Chapter 5): the shared language
//! learner and the ε-oracle schedule.

pub mod eps;
pub mod language;
