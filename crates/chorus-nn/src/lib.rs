//! Chorus' own network engine: dense `f32` tensors, reverse-mode differentiation over coarse
//! fused ops, the layers of the thesis' agents (MLP, GRU with BPTT, layer norm, embeddings,
//! hypernetworks), optimisers that follow PyTorch's update rules (within 1e-6 relative of torch's
//! float32 runs in `tests/optim_fixtures.rs`), and safetensors parameter files.
//!
//! All parameters of a model live in one [`Params`] store: one contiguous value buffer and one
//! contiguous gradient buffer, so optimisers, gradient clipping, target-network copies and
//! checkpoints are single passes over flat slices.
#![warn(missing_docs)]
// Numeric kernels index several equal-length slices in lock-step; index loops say that best.
#![allow(clippy::needless_range_loop)]

pub mod blas;
pub mod error;
pub mod gradcheck;
pub mod infer;
pub mod init;
pub mod io;
pub mod layers;
pub mod math;
pub mod optim;
pub mod params;
pub mod pool;
pub mod tape;
pub mod workloads;

pub use error::NnError;
pub use math::Act;
pub use params::{ParamId, ParamInfo, Params};
pub use tape::{Ids, Mark, Shape, Tape, Var};
