//! A small reverse-mode automatic differentiation engine on faer GEMM.
//!
//! f32 tensors, a tape of recorded operations (an arena in insertion order, so the
//! backward pass is a reverse walk), persistent parameters and the optimisers that
//! train the 2D3D-MATR network.
//!
//! * [`Tape`]: records ops (methods returning `Result<Var, Error>`); forward kernels are in
//!   [`ops`], every derivative is in one match in `backward.rs`.
//! * [`ParamStore`]: named parameters and accumulated gradients; [`Adam`], [`StepLr`].
//! * [`gradcheck`]: the finite-difference harness every op is tested with.
//!
//! See `API.md` next to this crate's Cargo.toml for the full list.

mod backward;
mod error;
pub mod gradcheck;
pub mod ops;
mod optim;
mod params;
pub mod pool;
pub mod rng;
pub mod simd;
mod tape;
mod tensor;

pub use error::Error;
pub use optim::{Adam, StepLr};
pub use params::{ParamId, ParamStore};
#[doc(hidden)]
pub use tape::recordable_ops;
pub use tape::{Conv2d, Grads, Tape, Var};
pub use tensor::Tensor;
