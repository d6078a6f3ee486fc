//! The non-learned geometry between the backbones and the matchers: back-projection
//! (docs/method/06-patches.md §6.1), projection (§6.2), image patches of the three pyramid levels
//! (§6.3), point patches (§6.4, [`partition_points`](crate::geometry::partition_points)) and the
//! bilateral patch-pair overlap (§6.5).
//!
//! Submodules by concept: [`camera`] (back-projection and projection), [`image`] (the image
//! patches of the three levels), [`overlap`] (the patch-pair overlaps, the coarse ground truth).
//!
//! Conventions:
//! - float32 throughout, as the reference's forward pass; every distance is written out in one
//!   fixed operation order ([`sq_norm`], [`dot`], [`pair_d2`], [`d2`]) so that
//!   `fixtures/reference/gen_matching.py` reproduces each bit with NumPy float32 element-wise ops;
//! - pixels are (row, col), flat index row·W + col; intrinsics are `[fx, fy, cx, cy]` and the
//!   cloud → camera transform a row-major 4×4, both plain f32 arrays (this is the model's own
//!   float32 boundary, independent of the f64 [`geometry::Intrinsics`](crate::geometry::Intrinsics));
//! - image nodes are numbered level by level, finest first (offsets 0, gh·gw, gh·gw + gh·gw/4),
//!   row-major within a level (docs/method/05-patch-pyramid.md);
//! - point-patch padding (index N₀) sits at [`SENTINEL`] in 3D and in the image.
//!
//! Where docs/method/ leaves the arithmetic open, or where this port differs from the reference:
//! - patch radii use direct differences, the centre test and the nearest-member search the
//!   expanded ‖a‖² − 2⟨a, b⟩ + ‖b‖² (clamped at 0) that §15 names for the candidate test; the
//!   pixel test uses direct differences;
//! - point patches come from [`partition_points`](crate::geometry::partition_points), whose
//!   nearest-node rule uses exact distances (f64) instead of the reference's float32 expanded
//!   formula (§15): only near-ties between two nodes can differ, and one exact rule shared with
//!   the data side is worth more than copying a rounding artefact;
//! - overlaps are computed only for pairs that can have any (see [`patch_overlaps`]), with the
//!   same result as the reference's search over all pairs.
//!
//! Image patches carry no validity of their own: member validity is the depth's, read through
//! [`ImagePatches::node_validity`]; without a depth map there are no 3D pixels, so only the
//! overlaps are impossible and every image node counts as valid for coarse matching.

mod camera;
mod image;
mod overlap;

pub use camera::{back_project, project_points, CameraPoints};
pub use image::{ImagePatches, PatchLevel};
pub use overlap::{patch_overlaps, OverlapRadii, PatchOverlap};

use std::fmt;

/// Depth map values are millimetres; the model divides by this.
pub const DEPTH_SCALE: f32 = 1000.0;
/// Depths beyond this many metres become 0 (invalid), §6.1.
pub const MAX_DEPTH: f32 = 6.0;
/// Projection divides by max(Z, this), §6.2.
pub const MIN_PROJECTION_DEPTH: f32 = 1e-8;
/// Coordinates (3D and pixel) of point-patch padding, §6.4.
pub const SENTINEL: f32 = 1e10;
/// Patch centres are sum / (count + this) over valid members (docs/method/13-differences.md §15).
pub const CENTRE_EPS: f32 = 1e-6;
/// The image pyramid has three levels, each halving the grid (§6.3).
pub const NUM_LEVELS: usize = 3;

#[derive(Debug, Clone, PartialEq)]
pub enum PatchError {
    /// The depth map does not hold height × width values.
    DepthSize {
        len: usize,
        height: usize,
        width: usize,
    },
    /// A depth value is negative or not finite (index into the row-major map).
    BadDepth { index: usize, value: f32 },
    /// Focal lengths must be finite and > 0, centres finite.
    BadIntrinsics([f32; 4]),
    /// Not a finite 4×4 with last row 0 0 0 1.
    BadTransform([f32; 16]),
    /// A point has a NaN or infinite coordinate.
    NonFinitePoint { index: usize },
    /// The image cannot be cut into the three levels of patches.
    BadGrid {
        height: usize,
        width: usize,
        grid: [usize; 2],
        problem: &'static str,
    },
    /// Two inputs that must agree in size do not (`what` names them).
    Mismatch {
        what: &'static str,
        expected: usize,
        found: usize,
    },
}

impl fmt::Display for PatchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PatchError::DepthSize { len, height, width } => write!(
                f,
                "depth map has {len} values, expected {height}×{width} = {}",
                height * width
            ),
            PatchError::BadDepth { index, value } => write!(
                f,
                "depth value {value} at pixel {index} is negative or not finite"
            ),
            PatchError::BadIntrinsics(k) => write!(
                f,
                "invalid intrinsics {k:?}: [fx, fy, cx, cy] must be finite with fx, fy > 0"
            ),
            PatchError::BadTransform(t) => write!(
                f,
                "invalid transform {t:?}: expected a finite row-major 4×4 with last row 0 0 0 1"
            ),
            PatchError::NonFinitePoint { index } => {
                write!(f, "point {index} has a NaN or infinite coordinate")
            }
            PatchError::BadGrid {
                height,
                width,
                grid,
                problem,
            } => write!(
                f,
                "image {height}×{width} with coarse grid {}×{}: {problem}",
                grid[0], grid[1]
            ),
            PatchError::Mismatch {
                what,
                expected,
                found,
            } => write!(f, "{what}: expected {expected}, found {found}"),
        }
    }
}

impl std::error::Error for PatchError {}

/// (x·x + y·y) + z·z, in this order.
#[inline]
pub fn sq_norm(a: &[f32; 3]) -> f32 {
    a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
}

/// (a₀b₀ + a₁b₁) + a₂b₂, in this order.
#[inline]
pub fn dot(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The reference's pairwise squared distance from precomputed squared norms:
/// max((‖a‖² − 2⟨a, b⟩) + ‖b‖², 0) (§15: near-ties may resolve unlike exact distances).
#[inline]
pub fn pair_d2(sq_a: f32, a: &[f32; 3], sq_b: f32, b: &[f32; 3]) -> f32 {
    (sq_a - 2.0 * dot(a, b) + sq_b).max(0.0)
}

/// Direct squared distance (Δx² + Δy²) + Δz², for the patch radii.
#[inline]
pub fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    sq_norm(&d)
}
