//! Grid (voxel) subsampling: the barycentre of every occupied voxel (SPEC §3.1, CONTRACTS.md).

use std::fmt;

use rayon::prelude::*;

/// Bits per axis of the packed voxel key; 2²¹ voxels per axis (52 km at 2.5 cm) is plenty indoors.
const KEY_BITS: u32 = 21;

#[derive(Debug, Clone, PartialEq)]
pub enum GridError {
    /// The voxel size must be finite and > 0.
    BadVoxelSize(f32),
    /// Point `index` has a NaN or infinite coordinate.
    NonFinitePoint { index: usize },
    /// The cloud spans more than 2²¹ voxels along some axis.
    ExtentTooLarge { voxels: f64 },
}

impl fmt::Display for GridError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GridError::BadVoxelSize(v) => write!(f, "voxel size {v} must be finite and positive"),
            GridError::NonFinitePoint { index } => {
                write!(f, "point {index} has a NaN or infinite coordinate")
            }
            GridError::ExtentTooLarge { voxels } => write!(
                f,
                "cloud spans {voxels:.0} voxels along an axis (at most {} supported)",
                1u64 << KEY_BITS
            ),
        }
    }
}

impl std::error::Error for GridError {}

/// Replaces the points of every occupied voxel of size `voxel` by their barycentre.
///
/// Voxel origin o = floor(min corner / v)·v per axis; a point's voxel is floor((p − o)/v), both in
/// f32 like the reference C++ (so boundary points fall on the same side). Barycentres are summed
/// in f64 in input order.
///
/// **Output order** (the reference leaves it to a hash map): voxels sorted lexicographically by
/// integer coordinates (x, then y, then z), so the result is deterministic and independent of
/// the thread count. An empty input gives an empty output.
pub fn grid_subsample(points: &[[f32; 3]], voxel: f32) -> Result<Vec<[f32; 3]>, GridError> {
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(GridError::BadVoxelSize(voxel));
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(GridError::NonFinitePoint { index });
    }
    if points.is_empty() {
        return Ok(Vec::new());
    }
    let mut min = [f32::INFINITY; 3];
    for p in points {
        for a in 0..3 {
            min[a] = min[a].min(p[a]);
        }
    }
    let origin = min.map(|m| (m / voxel).floor() * voxel);
    let voxel_coord = |p: &[f32; 3], a: usize| ((p[a] - origin[a]) / voxel).floor();

    let limit = (1u64 << KEY_BITS) as f32;
    let mut keyed: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let mut key = 0u64;
            for a in 0..3 {
                // min ≥ origin, so coordinates are ≥ 0 up to rounding; clamp the rounding away.
                let c = voxel_coord(p, a).max(0.0);
                if c >= limit {
                    return Err(GridError::ExtentTooLarge { voxels: c as f64 });
                }
                key = (key << KEY_BITS) | c as u64;
            }
            Ok((key, i as u32))
        })
        .collect::<Result<_, _>>()?;
    keyed.par_sort_unstable();

    let mut out = Vec::new();
    let mut start = 0;
    while start < keyed.len() {
        let key = keyed[start].0;
        let mut end = start;
        let mut sum = [0f64; 3];
        while end < keyed.len() && keyed[end].0 == key {
            let p = &points[keyed[end].1 as usize];
            for a in 0..3 {
                sum[a] += p[a] as f64;
            }
            end += 1;
        }
        let n = (end - start) as f64;
        out.push(sum.map(|s| (s / n) as f32));
        start = end;
    }
    Ok(out)
}
