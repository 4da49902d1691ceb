//! Errors of the network engine. Shape and name mismatches say which tensor and which sizes.

use thiserror::Error;

/// What can go wrong building, loading or saving networks.
#[derive(Debug, Error)]
pub enum NnError {
    /// Two shapes that must agree do not.
    #[error("shape mismatch in {context}: expected {expected:?}, got {got:?}")]
    Shape {
        context: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    /// A parameter file lacks a tensor the model has, or has one the model lacks.
    #[error("parameter '{name}': {reason}")]
    Param { name: String, reason: String },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A file is not valid safetensors (or not the expected dtype).
    #[error("{path}: invalid parameter file: {reason}")]
    Format { path: String, reason: String },
    /// A loss or gradient became NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(String),
}
