//! matr: detection-free registration of a camera image against a 3D point cloud
//! (2D3D-MATR, ICCV 2023) in pure Rust.
//!
//! Architecture, one folder per layer:
//! - `autodiff/` (separate crate): tensors, the reverse-mode tape, operations, optimisers;
//! - [`geometry`]: point clouds, cameras, SE(3), grid subsampling, spatial search, the KPConv graph pyramid;
//! - [`pnp`]: native P3P / EPnP / refinement and RANSAC;
//! - [`data`]: dataset readers, the benchmark builder (`matr prepare`) and the sample loader;
//! - [`eval`]: the paper's metrics and the evaluation of one pair (`matr eval`, validation);
//! - [`synth`]: the procedural indoor scene generator (`matr synth`);
//! - [`map`]: maps of whole places and relocalisation in them (`matr map`, `matr localize`);
//! - [`viz`]: the picture of a registration (`matr register --viz`, `matr demo`);
//! - [`cli`]: the `matr` command line.

pub mod cli;
pub mod data;
pub mod eval;
pub mod geometry;
pub mod map;
pub mod model;
pub mod pnp;
pub mod progress;
pub mod synth;
pub mod train;
pub mod viz;

/// The one seeded PRNG, shared with the engine.
pub use autodiff::rng;
