//! Chorus' own network engine: dense `f32` tensors, reverse-mode differentiation over coarse
//! fused ops, the layers of the thesis' agents (MLP, GRU with BPTT, layer norm, embeddings,
//! hypernetworks), PyTorch-exact optimisers, and safetensors parameter files.
//!
//! All parameters of a model live in one [`Params`] store: one contiguous value buffer and one
//! contiguous gradient buffer, so optimisers, gradient clipping, target-network copies and
//! checkpoints are single passes over flat slices.

pub mod error;
pub mod init;
pub mod io;
pub mod optim;
pub mod params;

pub use error::NnError;
pub use params::{ParamId, ParamInfo, Params};
