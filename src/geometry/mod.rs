//! Point clouds, cameras, SE(3), grid subsampling, spatial search and the KPConv graph pyramid.
//!
//! Conventions: a point is `[f32; 3]` in metres (the network's precision); transforms and camera
//! maths are f64. Pixels are (row, col). Indices into point arrays are `u32`; padded tables use
//! the number of support points as sentinel. Every function returns a typed error on bad input.
//!
//! - [`se3`]: [`Rigid`] (R, t) from/to row-major 4×4, validated; compose (`*`), inverse, apply.
//! - [`camera`]: [`Intrinsics`] (`camera-intrinsics.txt`), depth back-projection
//!   (docs/method/06-patches.md §6.1) and projection (docs/method/06-patches.md §6.2).
//! - [`depth`]: 16-bit millimetre depth PNGs ([`DepthImage`]).
//! - [`cloud_io`]: PLY / `.npy` / ascii PCD readers ([`read_cloud`]), PLY and `.npy` writers.
//! - [`correspondences`]: the ground-truth pixel–point pairs of a posed RGB-D pair (§6.6).
//! - [`grid`]: voxel barycentres ([`grid_subsample`]) in a deterministic voxel order.
//! - [`search`]: [`PointIndex`], exact nearest / kNN / radius search (ties by index) on kiddo.
//! - [`pyramid`]: the KPFCNN pyramid (docs/method/03-point-backbone.md §3.1), neighbour-limit
//!   calibration and the point-to-node partition (docs/method/06-patches.md §6.4).

pub mod camera;
pub mod cloud_io;
pub mod correspondences;
pub mod depth;
pub mod grid;
pub mod pyramid;
pub mod se3;
pub mod search;

pub use camera::{BackProjection, CameraError, Intrinsics};
pub use cloud_io::{read_cloud, CloudError};
pub use correspondences::{ground_truth_correspondences, GtCorrespondences};
pub use depth::{DepthError, DepthImage};
pub use grid::{grid_subsample, GridError};
pub use pyramid::{
    build_encoder_pyramid, build_pyramid, calibrate_neighbor_limits, partition_points,
    PointPatches, Pyramid, PyramidConfig, PyramidError,
};
pub use se3::{Rigid, Se3Error};
pub use search::{Neighbor, NeighborTable, PointIndex, SearchError};

use std::io::Write;
use std::path::Path;

/// Eigenvalues of the covariance of `points`, largest first (zeros for no point).
pub fn covariance_eigenvalues(points: &[nalgebra::Vector3<f64>]) -> [f64; 3] {
    if points.is_empty() {
        return [0.0; 3];
    }
    let n = points.len() as f64;
    let mean = points.iter().sum::<nalgebra::Vector3<f64>>() / n;
    let cov = points
        .iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum::<nalgebra::Matrix3<f64>>()
        / n;
    let mut e: Vec<f64> = cov
        .symmetric_eigenvalues()
        .iter()
        .map(|v| v.max(0.0))
        .collect();
    e.sort_by(|a, b| b.total_cmp(a));
    [e[0], e[1], e[2]]
}

/// Writes `bytes` to a sibling temporary file, then renames it onto `path`, so readers never see
/// a half-written file.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::other("path has no file name"))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".tmp{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
