//! Native perspective-n-point: P3P (Lambda Twist), EPnP, Levenberg–Marquardt refinement and
//! RANSAC, all in f64 with nalgebra and without OpenCV.
//!
//! Conventions (docs/conventions.md): 3D points are in the fragment frame; pixels are given as
//! (row, col) and converted here to x = col, y = row; intrinsics are `[fx, fy, cx, cy]`; the
//! estimated [`Rigid`] (the project's one transform type) maps fragment points into the camera
//! frame, x_cam = R·x + t.
//!
//! The solvers ([`p3p`], [`epnp`], [`refine_lm`]) work in *normalised* image coordinates
//! ((x − cx)/fx, (y − cy)/fy); [`solve_pnp_ransac`] is the entry point that takes pixels.

// `!(x > 0.0)` is used on purpose throughout: it is also true for NaN, which must fail the test.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod epnp;
mod p3p;
mod ransac;
mod refine;

pub use epnp::epnp;
pub use p3p::{p3p, P3pSolutions};
pub use ransac::{solve_pnp_ransac, NoPoseReason, PnpOutcome, RansacMode, RansacParams};
pub use refine::{refine_lm, Loss};

use nalgebra::{Vector2, Vector3};
use std::fmt;

pub use crate::geometry::Intrinsics;
use crate::geometry::Rigid;

/// Squared reprojection error in pixels of world point `p` under `pose` against the normalised
/// observation `xn`, or +∞ when the point is not strictly in front of the camera.
pub fn sq_error_in_front(
    pose: &Rigid,
    p: &Vector3<f64>,
    xn: &Vector2<f64>,
    fx: f64,
    fy: f64,
) -> f64 {
    let c = pose.apply_vector(p);
    if c.z <= 0.0 {
        return f64::INFINITY;
    }
    let ex = fx * (c.x / c.z - xn.x);
    let ey = fy * (c.y / c.z - xn.y);
    ex * ex + ey * ey
}

/// Invalid input to a PnP routine. Geometric failures on valid input (too few or degenerate
/// correspondences, no consensus) are not errors of [`solve_pnp_ransac`]: it reports them as
/// [`PnpOutcome::NoPose`] with a [`NoPoseReason`]. (Intrinsics cannot be invalid: see
/// [`Intrinsics::new`].)
#[derive(Clone, Debug, PartialEq)]
pub enum PnpError {
    /// The 3D and 2D slices have different lengths.
    LengthMismatch { points: usize, pixels: usize },
    /// Correspondence `index` holds NaN or ±∞.
    NonFinite { index: usize },
    /// A RANSAC parameter is out of range (name and value).
    BadParameter { name: &'static str, value: f64 },
    /// A direct solver got fewer points than it needs.
    TooFewPoints { needed: usize, got: usize },
    /// The 3D points are coincident or collinear, so the pose is not determined.
    DegeneratePoints,
}

impl fmt::Display for PnpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PnpError::LengthMismatch { points, pixels } => {
                write!(f, "{points} 3D points but {pixels} pixels")
            }
            PnpError::NonFinite { index } => {
                write!(f, "correspondence {index} holds a NaN or infinite value")
            }
            PnpError::BadParameter { name, value } => {
                write!(f, "parameter {name} = {value} is out of range")
            }
            PnpError::TooFewPoints { needed, got } => {
                write!(f, "need at least {needed} correspondences, got {got}")
            }
            PnpError::DegeneratePoints => {
                write!(f, "the 3D points are coincident or collinear")
            }
        }
    }
}

impl std::error::Error for PnpError {}
