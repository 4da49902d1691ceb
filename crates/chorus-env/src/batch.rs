//! Batched environments (being written).
