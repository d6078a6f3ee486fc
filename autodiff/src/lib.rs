//! A small reverse-mode automatic differentiation engine on faer GEMM.
//!
//! f32 tensors, a tape of recorded operations (an arena in insertion order, so the
//! backward pass is a reverse walk), persistent parameters and the optimisers that
//! train the 2D3D-MATR network.
