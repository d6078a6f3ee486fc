//! Grid (voxel) subsampling: the barycentre of every occupied voxel
//! (docs/method/03-point-backbone.md §3.1, docs/conventions.md).

use std::fmt;

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use rayon::prelude::*;

/// Bits per axis of the packed voxel key; 2²¹ voxels per axis (52 km at 2.5 cm) is plenty indoors.
const KEY_BITS: u32 = 21;

/// Multiplicative hash for the packed voxel keys (SipHash is needlessly slow for trusted u64s);
/// the map's fusion ([`crate::map::build`]) keys its voxels the same way.
#[derive(Default)]
pub(crate) struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_u64(&mut self, key: u64) {
        self.0 = (self.0 ^ key)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .rotate_left(29);
    }
}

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
    let mut max = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            min[a] = min[a].min(p[a]);
            max[a] = max[a].max(p[a]);
        }
    }
    let origin = min.map(|m| (m / voxel).floor() * voxel);
    let voxel_coord = |p: &[f32; 3], a: usize| ((p[a] - origin[a]) / voxel).floor();
    // The largest voxel coordinate is the max corner's (floor is monotone), so one check
    // up front keeps the per-point key computation infallible (and a fast indexed collect).
    let limit = (1u64 << KEY_BITS) as f32;
    for a in 0..3 {
        let c = voxel_coord(&max, a);
        if c >= limit {
            return Err(GridError::ExtentTooLarge { voxels: c as f64 });
        }
    }
    let keys: Vec<u64> = points
        .par_iter()
        .map(|p| {
            (0..3).fold(0u64, |key, a| {
                // min ≥ origin, so coordinates are ≥ 0 up to rounding; the saturating cast
                // clamps the rounding away and, on x ≥ 0, truncation is the floor (and much
                // cheaper than a libm `floorf` call).
                (key << KEY_BITS) | ((p[a] - origin[a]) / voxel) as u64
            })
        })
        .collect();

    // One sequential pass: each voxel's sum runs in input order (deterministic, and the same
    // order as NumPy's `add.at` in the reference fixtures). The map stays small (one entry per
    // occupied voxel), so this is much faster than sorting all points. Consecutive points (the
    // pixels of a depth row) mostly share a voxel, so the last voxel's slot is remembered.
    let mut slots: HashMap<u64, usize, BuildHasherDefault<KeyHasher>> = HashMap::default();
    let mut occupied: Vec<(u64, [f64; 3], u32)> = Vec::new();
    let mut last: Option<(u64, usize)> = None;
    for (p, &key) in points.iter().zip(&keys) {
        let slot = match last {
            Some((k, slot)) if k == key => slot,
            _ => {
                let slot = *slots.entry(key).or_insert_with(|| {
                    occupied.push((key, [0.0; 3], 0));
                    occupied.len() - 1
                });
                last = Some((key, slot));
                slot
            }
        };
        let entry = &mut occupied[slot];
        for (sum, &c) in entry.1.iter_mut().zip(p) {
            *sum += c as f64;
        }
        entry.2 += 1;
    }
    occupied.par_sort_unstable_by_key(|v| v.0);
    let out = occupied
        .into_iter()
        .map(|(_, sum, n)| sum.map(|s| (s / n as f64) as f32))
        .collect();
    Ok(out)
}
