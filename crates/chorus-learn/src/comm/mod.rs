//! Communication of the language-augmented agents (thesis Chapter 5): the shared language
//! learner, the ε-oracle schedule and the
//! language dataset.

pub mod dataset;
pub mod eps;
pub mod language;
