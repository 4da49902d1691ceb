//! Errors of the learners: bad settings and numerical failures, as values.

/// What can go wrong when building or training a learner.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    /// A setting is out of its valid range or incompatible with the environment.
    #[error("invalid setting `{key}`: {why}")]
    Invalid {
        /// The dotted config key.
        key: String,
        /// What is wrong with it.
        why: String,
    },
    /// A loss or gradient norm became NaN or infinite.
    #[error("non-finite {what} ({value}) at update {update}: the run is stopped (try a lower learning rate)")]
    NonFinite {
        /// Which quantity (e.g. "TD loss").
        what: &'static str,
        /// Its value.
        value: f32,
        /// Update counter when it happened.
        update: u64,
    },
    /// A checkpoint does not fit the model built from the config.
    #[error("checkpoint does not match the configured model: {0}")]
    Checkpoint(String),
    /// From the network engine.
    #[error(transparent)]
    Nn(#[from] chorus_nn::NnError),
}

pub(crate) fn invalid(key: &str, why: impl Into<String>) -> LearnError {
    LearnError::Invalid {
        key: key.to_string(),
        why: why.into(),
    }
}
