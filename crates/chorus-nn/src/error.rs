//! Errors of the network engine. Shape and name mismatches say which tensor and which sizes.

use thiserror::Error;

/// What can go wrong building, loading or saving networks.
#[derive(Debug, Error)]
pub enum NnError {
    /// Two shapes that must agree do not.
    #[error("shape mismatch in {context}: expected {expected:?}, got {got:?}")]
    Shape {
        /// Where the shapes met.
        context: String,
        /// The shape required.
        expected: Vec<usize>,
        /// The shape found.
        got: Vec<usize>,
    },
    /// A parameter file lacks a tensor the model has, or has one the model lacks.
    #[error("parameter '{name}': {reason}")]
    Param {
        /// The parameter's name.
        name: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// A file is not valid safetensors (or not the expected dtype).
    #[error("{path}: invalid parameter file: {reason}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A loss or gradient became NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(String),
}
