//! The non-learned geometry between the backbones and the matchers: back-projection
//! (docs/method/06-patches.md §6.1), projection (§6.2), image patches of the three pyramid levels
//! (§6.3), point patches (§6.4, [`partition_points`](crate::geometry::partition_points)) and the
//! bilateral patch-pair overlap (§6.5).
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

use std::collections::HashSet;
use std::fmt;

use rayon::prelude::*;

use super::preset::Preset;
use crate::geometry::{BackProjection, PointPatches};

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

fn check_intrinsics(k: [f32; 4]) -> Result<(), PatchError> {
    let ok = k.iter().all(|v| v.is_finite()) && k[0] > 0.0 && k[1] > 0.0;
    if ok {
        Ok(())
    } else {
        Err(PatchError::BadIntrinsics(k))
    }
}

/// Back-projects a depth map in millimetres (§6.1): z = depth/1000, 0 beyond 6 m;
/// X = ((col − cx)·z)/fx, Y = ((row − cy)·z)/fy, Z = z, in f32 as the model does; a pixel is
/// valid iff z > 0 and invalid pixels sit at (0, 0, 0). (The data loader's f64
/// [`crate::geometry::camera::back_project`] fills the same type for the ground truth.)
pub fn back_project(
    depth_mm: &[f32],
    height: usize,
    width: usize,
    k: [f32; 4],
) -> Result<BackProjection, PatchError> {
    if depth_mm.len() != height * width {
        return Err(PatchError::DepthSize {
            len: depth_mm.len(),
            height,
            width,
        });
    }
    check_intrinsics(k)?;
    if let Some(index) = depth_mm.iter().position(|d| !(d.is_finite() && *d >= 0.0)) {
        return Err(PatchError::BadDepth {
            index,
            value: depth_mm[index],
        });
    }
    let [fx, fy, cx, cy] = k;
    let (points, valid) = depth_mm
        .par_iter()
        .enumerate()
        .map(|(i, &mm)| {
            let z = mm / DEPTH_SCALE;
            let z = if z > MAX_DEPTH { 0.0 } else { z };
            if z > 0.0 {
                let (row, col) = ((i / width) as f32, (i % width) as f32);
                ([(col - cx) * z / fx, (row - cy) * z / fy, z], true)
            } else {
                ([0.0; 3], false)
            }
        })
        .unzip();
    Ok(BackProjection {
        width,
        height,
        points,
        valid,
    })
}

/// Fragment points moved to the camera frame, with their pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraPoints {
    /// x_cam = R·x + t, per axis ((r₀x + r₁y) + r₂z) + t.
    pub points: Vec<[f32; 3]>,
    /// (row, col) floats: no rounding, no bounds check (§6.2).
    pub pixels: Vec<[f32; 2]>,
}

/// Moves fragment-frame `points` to the camera by `cloud_to_camera` (row-major 4×4) and projects
/// them (§6.2): row = (fy·Y)/max(Z, 1e-8) + cy, col = (fx·X)/max(Z, 1e-8) + cx.
pub fn project_points(
    points: &[[f32; 3]],
    cloud_to_camera: &[f32; 16],
    k: [f32; 4],
) -> Result<CameraPoints, PatchError> {
    let t = cloud_to_camera;
    if t.iter().any(|v| !v.is_finite()) || t[12..] != [0.0, 0.0, 0.0, 1.0] {
        return Err(PatchError::BadTransform(*t));
    }
    check_intrinsics(k)?;
    if let Some(index) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(PatchError::NonFinitePoint { index });
    }
    let [fx, fy, cx, cy] = k;
    let (points, pixels) = points
        .par_iter()
        .map(|p| {
            let q: [f32; 3] = std::array::from_fn(|a| {
                t[4 * a] * p[0] + t[4 * a + 1] * p[1] + t[4 * a + 2] * p[2] + t[4 * a + 3]
            });
            let z = q[2].max(MIN_PROJECTION_DEPTH);
            (q, [fy * q[1] / z + cy, fx * q[0] / z + cx])
        })
        .unzip();
    Ok(CameraPoints { points, pixels })
}

/// One pyramid level of image patches (§6.3).
#[derive(Debug, Clone, PartialEq)]
pub struct PatchLevel {
    /// (rows, cols) of patches.
    pub grid: [usize; 2],
    /// Block size in pixels (bh, bw) = (H/rows, W/cols).
    pub block: [usize; 2],
    /// Index of this level's first image node.
    pub node_offset: usize,
    /// Members per patch: (bh/2)·(bw/2).
    pub patch_size: usize,
    /// Flat pixel indices, `grid[0]·grid[1] × patch_size`, row-major over patches; patch (i, j)
    /// holds pixels (i·bh + 2a, j·bw + 2b), a-major then b: the even rows and columns.
    pub members: Vec<u32>,
}

impl PatchLevel {
    pub fn num_patches(&self) -> usize {
        self.grid[0] * self.grid[1]
    }

    /// The flat pixel indices of local patch `patch`.
    pub fn patch(&self, patch: usize) -> &[u32] {
        &self.members[patch * self.patch_size..(patch + 1) * self.patch_size]
    }
}

/// Image patches of the three levels for an H×W image and coarse grid (gh, gw).
#[derive(Debug, Clone, PartialEq)]
pub struct ImagePatches {
    pub height: usize,
    pub width: usize,
    /// Finest first: grids (gh, gw), (gh/2, gw/2), (gh/4, gw/4).
    pub levels: [PatchLevel; NUM_LEVELS],
}

impl ImagePatches {
    /// Needs gh, gw multiples of 4 that divide H, W with even finest blocks (so every level's
    /// block has even sides), as the preset validation also demands.
    pub fn new(height: usize, width: usize, grid: [usize; 2]) -> Result<Self, PatchError> {
        let bad = |problem| PatchError::BadGrid {
            height,
            width,
            grid,
            problem,
        };
        let [gh, gw] = grid;
        if gh == 0 || gw == 0 || gh % 4 != 0 || gw % 4 != 0 {
            return Err(bad(
                "the grid must be positive multiples of 4 (two halvings)",
            ));
        }
        if height % gh != 0 || width % gw != 0 {
            return Err(bad("the grid must divide the image"));
        }
        if (height / gh) % 2 != 0 || (width / gw) % 2 != 0 {
            return Err(bad(
                "the finest blocks must have even sides (even rows/cols are sampled)",
            ));
        }
        if height * width > u32::MAX as usize {
            return Err(bad("more pixels than a u32 index can address"));
        }
        let mut offset = 0;
        let levels = std::array::from_fn(|l| {
            let g = [gh >> l, gw >> l];
            let block = [height / g[0], width / g[1]];
            let (half_h, half_w) = (block[0] / 2, block[1] / 2);
            let mut members = Vec::with_capacity(g[0] * g[1] * half_h * half_w);
            for i in 0..g[0] {
                for j in 0..g[1] {
                    for a in 0..half_h {
                        for b in 0..half_w {
                            let (row, col) = (i * block[0] + 2 * a, j * block[1] + 2 * b);
                            members.push((row * width + col) as u32);
                        }
                    }
                }
            }
            let level = PatchLevel {
                grid: g,
                block,
                node_offset: offset,
                patch_size: half_h * half_w,
                members,
            };
            offset += g[0] * g[1];
            level
        });
        Ok(ImagePatches {
            height,
            width,
            levels,
        })
    }

    /// The patches of a preset's input size and coarse grid.
    pub fn for_preset(preset: &Preset) -> Result<Self, PatchError> {
        Self::new(
            preset.image.height,
            preset.image.width,
            preset.image.coarse_grid,
        )
    }

    /// Image nodes over the three levels (1008 for a 24×32 grid).
    pub fn num_nodes(&self) -> usize {
        self.levels.iter().map(PatchLevel::num_patches).sum()
    }

    /// (level, local patch index) of image node `node`, None beyond the last level.
    pub fn locate(&self, node: usize) -> Option<(usize, usize)> {
        self.levels.iter().enumerate().find_map(|(l, level)| {
            let local = node.checked_sub(level.node_offset)?;
            (local < level.num_patches()).then_some((l, local))
        })
    }

    /// Flat pixel indices of image node `node` (None beyond the last node).
    pub fn members(&self, node: usize) -> Option<&[u32]> {
        let (l, local) = self.locate(node)?;
        Some(self.levels[l].patch(local))
    }

    /// Every pixel a patch holds, flat and ascending: the even rows and columns (each level's
    /// members are these pixels, grouped differently). Fine features are computed for these.
    pub fn sampled_pixels(&self) -> Vec<u32> {
        (0..self.height)
            .step_by(2)
            .flat_map(|row| {
                (0..self.width)
                    .step_by(2)
                    .map(move |col| row * self.width + col)
            })
            .map(|p| p as u32)
            .collect()
    }

    /// The position of flat pixel `pixel` in [`ImagePatches::sampled_pixels`]; None for a pixel
    /// no patch holds (an odd row or column, or beyond the image).
    pub fn sample_index(&self, pixel: u32) -> Option<usize> {
        let (row, col) = (pixel as usize / self.width, pixel as usize % self.width);
        (row < self.height && row % 2 == 0 && col % 2 == 0)
            .then(|| (row / 2) * (self.width / 2) + col / 2)
    }

    /// Validity of every image node for coarse matching (docs/method/07-coarse-matching.md §7.1):
    /// with the query's depth map, a patch is valid iff a member has depth, as in the reference
    /// evaluation; without one, every node is valid (a deployment choice: the reference always
    /// has the depth).
    pub fn node_validity(&self, depth: Option<&BackProjection>) -> Result<Vec<bool>, PatchError> {
        let Some(depth) = depth else {
            return Ok(vec![true; self.num_nodes()]);
        };
        self.check_depth(depth)?;
        Ok(self
            .levels
            .iter()
            .flat_map(|level| {
                level
                    .members
                    .chunks_exact(level.patch_size)
                    .map(|m| m.iter().any(|&p| depth.valid[p as usize]))
            })
            .collect())
    }

    fn check_depth(&self, depth: &BackProjection) -> Result<(), PatchError> {
        let expected = self.height * self.width;
        for (what, found) in [
            ("back-projected pixels", depth.points.len()),
            ("depth validity mask", depth.valid.len()),
            ("back-projection width × height", depth.width * depth.height),
        ] {
            if found != expected {
                return Err(PatchError::Mismatch {
                    what,
                    expected,
                    found,
                });
            }
        }
        Ok(())
    }
}

/// One patch pair with overlap on both sides (§6.5 step 6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatchOverlap {
    /// Image node, with its level's offset.
    pub image_node: u32,
    pub point_node: u32,
    /// Overlapped valid pixels / valid pixels.
    pub ratio_image: f32,
    /// Overlapped valid points / valid points (the kept members).
    pub ratio_points: f32,
}

/// The radii of the overlap test (preset `loss.matching_radius_3d` / `_2d`: 0.0375 m, 8 px).
/// The candidate test widens the sum of the two patch radii by `radius_3d` as well.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OverlapRadii {
    pub radius_3d: f32,
    pub radius_2d: f32,
}

impl OverlapRadii {
    /// The ground-truth matching radii of a preset's losses.
    pub fn for_preset(preset: &Preset) -> Self {
        OverlapRadii {
            radius_3d: preset.loss.matching_radius_3d,
            radius_2d: preset.loss.matching_radius_2d,
        }
    }
}

/// A patch's bounding sphere over its valid members (§6.5 step 1).
#[derive(Debug, Clone, Copy)]
struct Sphere {
    centre: [f32; 3],
    /// ‖centre‖², for the candidate test's expanded distance.
    sq_centre: f32,
    radius: f32,
}

/// Centre = Σ valid / (count + 1e-6) (sequential sums in member order), radius = max direct
/// distance of a valid member to it; None without a valid member.
fn sphere(members: impl Iterator<Item = ([f32; 3], bool)> + Clone) -> Option<Sphere> {
    let mut sum = [0f32; 3];
    let mut count = 0usize;
    for (p, valid) in members.clone() {
        if valid {
            sum = [sum[0] + p[0], sum[1] + p[1], sum[2] + p[2]];
            count += 1;
        }
    }
    if count == 0 {
        return None;
    }
    let denominator = count as f32 + CENTRE_EPS;
    let centre = sum.map(|s| s / denominator);
    let far = members
        .filter(|(_, v)| *v)
        .map(|(p, _)| d2(&p, &centre))
        .fold(0f32, f32::max);
    Some(Sphere {
        centre,
        sq_centre: sq_norm(&centre),
        radius: far.sqrt(),
    })
}

/// A patch's members as the pair search sees them (structure of arrays, member order kept).
///
/// An invalid member whose 3D point equals an earlier invalid member's is left out: its
/// squared distance to every member of the other side equals the earlier one's, so it is never
/// the *first* nearest member, and an invalid member is never counted. This drops all but one
/// of the pixels without depth (all at the origin) and all but one point-patch padding column
/// (all at [`SENTINEL`]), which is most of the search for sparse patches, and changes no result.
#[derive(Default)]
struct Members {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    sq: Vec<f32>,
    /// Pixel (row, col) of each member.
    row: Vec<f32>,
    col: Vec<f32>,
    valid: Vec<bool>,
    valid_count: usize,
}

impl Members {
    fn new(members: impl Iterator<Item = ([f32; 3], [f32; 2], bool)>) -> Self {
        let mut m = Members {
            x: Vec::new(),
            y: Vec::new(),
            z: Vec::new(),
            sq: Vec::new(),
            row: Vec::new(),
            col: Vec::new(),
            valid: Vec::new(),
            valid_count: 0,
        };
        let mut invalid_seen: HashSet<[u32; 3]> = HashSet::new();
        for (p, pixel, valid) in members {
            if !valid && !invalid_seen.insert(p.map(f32::to_bits)) {
                continue;
            }
            m.x.push(p[0]);
            m.y.push(p[1]);
            m.z.push(p[2]);
            m.sq.push(sq_norm(&p));
            m.row.push(pixel[0]);
            m.col.push(pixel[1]);
            m.valid.push(valid);
            m.valid_count += valid as usize;
        }
        m
    }

    fn len(&self) -> usize {
        self.x.len()
    }

    fn point(&self, i: usize) -> [f32; 3] {
        [self.x[i], self.y[i], self.z[i]]
    }

    fn sphere(&self) -> Option<Sphere> {
        sphere((0..self.len()).map(|i| (self.point(i), self.valid[i])))
    }

    /// The bounding box of the valid members (None without any).
    fn bounds(&self) -> Option<BoundingBox> {
        (0..self.len())
            .filter(|&i| self.valid[i])
            .fold(None, |b, i| {
                let p = self.point(i);
                let b = b.unwrap_or(BoundingBox { lo: p, hi: p });
                Some(BoundingBox {
                    lo: std::array::from_fn(|a| b.lo[a].min(p[a])),
                    hi: std::array::from_fn(|a| b.hi[a].max(p[a])),
                })
            })
    }

    /// Largest ‖p‖ over the valid members (0 without any).
    fn max_norm(&self) -> f32 {
        (0..self.len())
            .filter(|&i| self.valid[i])
            .map(|i| self.sq[i])
            .fold(0f32, f32::max)
            .sqrt()
    }

    /// Replaces `out` by the members (valid or not, order kept) within squared distance
    /// `reach2` of `bounds`: the only ones that can be, or block, an overlap with a patch whose
    /// valid members lie in that box (see [`patch_overlaps`]). `out`'s storage is reused.
    fn near_into(&self, bounds: &BoundingBox, reach2: f32, out: &mut Members) {
        out.clear();
        for i in (0..self.len()).filter(|&i| bounds.gap2(&self.point(i)) < reach2) {
            out.x.push(self.x[i]);
            out.y.push(self.y[i]);
            out.z.push(self.z[i]);
            out.sq.push(self.sq[i]);
            out.row.push(self.row[i]);
            out.col.push(self.col[i]);
            out.valid.push(self.valid[i]);
            out.valid_count += self.valid[i] as usize;
        }
    }

    fn clear(&mut self) {
        for v in [
            &mut self.x,
            &mut self.y,
            &mut self.z,
            &mut self.sq,
            &mut self.row,
            &mut self.col,
        ] {
            v.clear();
        }
        self.valid.clear();
        self.valid_count = 0;
    }
}

/// An axis-aligned box in 3D.
#[derive(Debug, Clone, Copy)]
struct BoundingBox {
    lo: [f32; 3],
    hi: [f32; 3],
}

impl BoundingBox {
    /// Squared distance from `p` to the box (0 inside).
    fn gap2(&self, p: &[f32; 3]) -> f32 {
        let gap: [f32; 3] =
            std::array::from_fn(|a| (self.lo[a] - p[a]).max(p[a] - self.hi[a]).max(0.0));
        sq_norm(&gap)
    }

    /// Squared distance between the two boxes (0 when they meet).
    fn gap2_box(&self, other: &BoundingBox) -> f32 {
        let gap: [f32; 3] = std::array::from_fn(|a| {
            (self.lo[a] - other.hi[a])
                .max(other.lo[a] - self.hi[a])
                .max(0.0)
        });
        sq_norm(&gap)
    }
}

/// The squared reach of the exact pre-tests of a candidate pair. A pixel x can only be
/// overlapped, or be the nearest pixel of an overlapped point y, if d̂ = `pair_d2`(x, y) <
/// radius_3d² (up to the sqrt's rounding, 2u) for a valid y (and the other way round); d̂ errs
/// from the true ‖x − y‖² by at most ~5u·(‖x‖ + ‖y‖)² (u = 2⁻²⁴: three roundings
/// in each of ‖x‖², ⟨x, y⟩, ‖y‖², one in each of the two sums), so the true distance, and with
/// it the distance to the point patch's bounding box, is below √(radius_3d²(1 + 2u) + 8u·B) with
/// B = (2·`max_norm` + radius_3d)² ≥ (‖x‖ + ‖y‖)²; the last factor covers the rounding of the
/// f32 box distance itself. `max_norm` bounds ‖x‖ over the valid pixels and ‖y‖ over the valid
/// points (invalid pixels sit at the origin; padding, at the sentinel, is never that close).
fn pre_test_reach2(radius_3d: f32, max_norm: f32) -> f32 {
    let u = f32::EPSILON / 2.0;
    let b = (2.0 * max_norm + radius_3d).powi(2);
    (radius_3d * radius_3d * (1.0 + 2.0 * u) + 8.0 * u * b) * (1.0 + 8.0 * u)
}

/// One thread's buffers for the pair searches of [`patch_overlaps`], reused from pair to pair
/// (a level has thousands of small pairs, where allocating them cost more than the search).
#[derive(Default)]
struct PairScratch {
    img: Members,
    pcd: Members,
    search: NearestScratch,
}

/// §6.5 steps 3–5 for one pair: with d²ᵢⱼ = [`pair_d2`](image member i, point member j), each
/// side's members look up their nearest member of the other side (first index on ties, every
/// member taking part: invalid pixels at the origin, padding at the sentinel), and count as
/// overlapped when both ends are valid, the 3D distance is < radius_3d and the pixel distance
/// < radius_2d. Returns (overlapped pixels, overlapped points).
fn pair_overlap(
    img: &Members,
    pcd: &Members,
    radii: OverlapRadii,
    search: &mut NearestScratch,
) -> (usize, usize) {
    if img.len() == 0 || pcd.len() == 0 {
        return (0, 0);
    }
    let close = |i: usize, j: usize, d2: f32| {
        let (dr, dc) = (img.row[i] - pcd.row[j], img.col[i] - pcd.col[j]);
        img.valid[i]
            && pcd.valid[j]
            && d2.sqrt() < radii.radius_3d
            && (dr * dr + dc * dc).sqrt() < radii.radius_2d
    };
    // The longer side runs in the inner, vectorised loop; either way round the distances are
    // `pair_d2` with the pixel first, and both look-ups keep their first index on ties.
    let swapped = img.len() > pcd.len();
    if swapped {
        search.run(pcd, img, |sp, dot, sx| sx - 2.0 * dot + sp);
    } else {
        search.run(img, pcd, |sx, dot, sp| sx - 2.0 * dot + sp);
    }
    let (pixel_nearest, point_nearest) = if swapped {
        (&search.inner, &search.outer)
    } else {
        (&search.outer, &search.inner)
    };
    let overlapped_pixels = (pixel_nearest.iter().enumerate())
        .filter(|&(i, &(j, d2))| close(i, j as usize, d2))
        .count();
    let overlapped_points = (point_nearest.iter().enumerate())
        .filter(|&(j, &(i, d2))| close(i as usize, j, d2))
        .count();
    (overlapped_pixels, overlapped_points)
}

/// A member's nearest member on the other side: (index, squared distance).
type Nearest = (u32, f32);

/// The two-way nearest-member search and its buffers.
#[derive(Default)]
struct NearestScratch {
    /// For every member of the outer side, its nearest inner member; and the other way round.
    outer: Vec<Nearest>,
    inner: Vec<Nearest>,
    row: Vec<f32>,
}

impl NearestScratch {
    /// Fills `outer` and `inner` (first index on ties), the distance being
    /// max(`expanded`(‖outer‖², ⟨outer, inner⟩, ‖inner‖²), 0). Every loop is branch-free over
    /// the inner members so that it vectorises. Both sides are non-empty.
    fn run(&mut self, outer: &Members, inner: &Members, expanded: impl Fn(f32, f32, f32) -> f32) {
        let n = inner.len();
        self.inner.clear();
        self.inner.resize(n, (0, f32::INFINITY));
        self.row.resize(n, 0.0);
        self.outer.clear();
        for i in 0..outer.len() {
            let (x, sx) = (outer.point(i), outer.sq[i]);
            for (j, r) in self.row.iter_mut().enumerate() {
                let dot = x[0] * inner.x[j] + x[1] * inner.y[j] + x[2] * inner.z[j];
                *r = expanded(sx, dot, inner.sq[j]).max(0.0);
            }
            // Strict < keeps the first minimum of each column.
            for (&d, best) in self.row.iter().zip(&mut self.inner) {
                let closer = d < best.1;
                *best = if closer { (i as u32, d) } else { *best };
            }
            let min = self.row.iter().copied().fold(f32::INFINITY, f32::min);
            let first = self.row.iter().position(|&d| d == min).unwrap_or(0);
            self.outer.push((first as u32, min));
        }
    }
}

/// The bilateral patch-pair overlaps of all three levels (§6.5), without the dense
/// nodes × N₃ × members search: per level, the candidate pairs are the (image patch, point
/// patch) pairs, both valid, whose centres are closer than R_img + R_pcd + radius_3d (expanded
/// squared distance, then sqrt). The nearest-member search of a candidate then runs only over
/// the members within reach (`pre_test_reach2`) of the bounding box of the other side's valid
/// members, and not at all when the two boxes are out of reach or no valid pixel is within it
/// (most candidates of the coarse levels). No result changes: a pixel is overlapped only with a
/// valid point closer than radius_3d, and a point only with a valid pixel, so every overlap's
/// nearest member is kept, with every member tied with it; a member whose nearest member in the
/// full search is out of reach is not overlapped, and its nearest in the kept ones is no
/// closer. tests/model_matching.rs checks the result against the dense search over every pair
/// of valid patches.
///
/// `point_patches` is the partition of the level-0 cloud (§6.4) and `camera` those points moved
/// by the transform and projected. Pairs with both ratios > 0 are returned level by level, and
/// within a level row-major over (image patch, point patch), the order in which the reference
/// enumerates the nonzero entries of its candidate mask.
pub fn patch_overlaps(
    image: &ImagePatches,
    depth: &BackProjection,
    point_patches: &PointPatches,
    camera: &CameraPoints,
    radii: OverlapRadii,
) -> Result<Vec<PatchOverlap>, PatchError> {
    image.check_depth(depth)?;
    let n0 = point_patches.point_to_node.len();
    for (what, found) in [
        ("camera points (level-0 points)", camera.points.len()),
        ("projected pixels (level-0 points)", camera.pixels.len()),
    ] {
        if found != n0 {
            return Err(PatchError::Mismatch {
                what,
                expected: n0,
                found,
            });
        }
    }
    let width = point_patches.width;
    let num_nodes = point_patches.num_nodes;
    for (what, found) in [
        (
            "point patch table (nodes × width)",
            point_patches.indices.len(),
        ),
        ("point patch mask (nodes × width)", point_patches.mask.len()),
    ] {
        if found != num_nodes * width {
            return Err(PatchError::Mismatch {
                what,
                expected: num_nodes * width,
                found,
            });
        }
    }
    if point_patches.node_valid.len() != num_nodes {
        return Err(PatchError::Mismatch {
            what: "point node validity",
            expected: num_nodes,
            found: point_patches.node_valid.len(),
        });
    }
    if let Some(&bad) = point_patches.indices.iter().find(|&&i| i as usize > n0) {
        return Err(PatchError::Mismatch {
            what: "point patch index (at most the sentinel N₀)",
            expected: n0,
            found: bad as usize,
        });
    }

    let point_members: Vec<Members> = (0..num_nodes)
        .into_par_iter()
        .map(|node| {
            let row = point_patches.row(node);
            let mask = &point_patches.mask[node * width..(node + 1) * width];
            Members::new(row.iter().zip(mask).map(|(&i, &valid)| {
                let i = i as usize;
                match camera.points.get(i) {
                    Some(&p) => (p, camera.pixels[i], valid),
                    None => ([SENTINEL; 3], [SENTINEL; 2], valid),
                }
            }))
        })
        .collect();
    let point_spheres: Vec<Option<Sphere>> = point_members
        .iter()
        .zip(&point_patches.node_valid)
        .map(|(m, &valid)| valid.then(|| m.sphere()).flatten())
        .collect();

    let point_bounds: Vec<Option<BoundingBox>> =
        point_members.iter().map(Members::bounds).collect();
    let point_norm = point_members
        .iter()
        .map(Members::max_norm)
        .fold(0f32, f32::max);
    let pixel_norm = (0..depth.points.len())
        .filter(|&p| depth.valid[p])
        .map(|p| sq_norm(&depth.points[p]))
        .fold(0f32, f32::max)
        .sqrt();
    let reach2 = pre_test_reach2(radii.radius_3d, point_norm.max(pixel_norm));

    let mut overlaps = Vec::new();
    for level in &image.levels {
        let image_members: Vec<Members> = (0..level.num_patches())
            .into_par_iter()
            .map(|patch| {
                Members::new(level.patch(patch).iter().map(|&p| {
                    let p = p as usize;
                    let pixel = [(p / image.width) as f32, (p % image.width) as f32];
                    (depth.points[p], pixel, depth.valid[p])
                }))
            })
            .collect();
        let image_spheres: Vec<Option<Sphere>> =
            image_members.par_iter().map(Members::sphere).collect();
        let image_bounds: Vec<Option<BoundingBox>> =
            image_members.par_iter().map(Members::bounds).collect();
        let candidates: Vec<(usize, usize)> = image_spheres
            .iter()
            .enumerate()
            .flat_map(|(i, si)| {
                point_spheres.iter().enumerate().filter_map(move |(j, sj)| {
                    let (si, sj) = (si.as_ref()?, sj.as_ref()?);
                    let d2 = pair_d2(si.sq_centre, &si.centre, sj.sq_centre, &sj.centre);
                    (d2.sqrt() < si.radius + sj.radius + radii.radius_3d).then_some((i, j))
                })
            })
            .collect();
        let found: Vec<Option<PatchOverlap>> = candidates
            .par_iter()
            .map_init(PairScratch::default, |scratch, &(i, j)| {
                let (ib, pb) = (image_bounds[i].as_ref()?, point_bounds[j].as_ref()?);
                if ib.gap2_box(pb) >= reach2 {
                    return None;
                }
                let (img, pcd) = (&image_members[i], &point_members[j]);
                img.near_into(pb, reach2, &mut scratch.img);
                if scratch.img.valid_count == 0 {
                    return None;
                }
                pcd.near_into(ib, reach2, &mut scratch.pcd);
                let (ov_img, ov_pcd) =
                    pair_overlap(&scratch.img, &scratch.pcd, radii, &mut scratch.search);
                let ratio_image = ov_img as f32 / img.valid_count as f32;
                let ratio_points = ov_pcd as f32 / pcd.valid_count as f32;
                (ratio_image > 0.0 && ratio_points > 0.0).then_some(PatchOverlap {
                    image_node: (level.node_offset + i) as u32,
                    point_node: j as u32,
                    ratio_image,
                    ratio_points,
                })
            })
            .collect();
        overlaps.extend(found.into_iter().flatten());
    }
    Ok(overlaps)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patches_sample_even_pixels_level_by_level() {
        let preset = Preset::load("paper-7scenes").unwrap();
        let p = ImagePatches::for_preset(&preset).unwrap();
        assert_eq!(p.num_nodes(), 1008);
        let radii = OverlapRadii::for_preset(&preset);
        assert_eq!((radii.radius_3d, radii.radius_2d), (0.0375, 8.0));
        let sizes: Vec<_> = p.levels.iter().map(|l| l.patch_size).collect();
        assert_eq!(sizes, [100, 400, 1600]);
        let offsets: Vec<_> = p.levels.iter().map(|l| l.node_offset).collect();
        assert_eq!(offsets, [0, 768, 960]);
        // Node 768 + 16 + 1 = level 1, patch (1, 1): block 40×40 from (40, 40).
        let m = p.members(768 + 17).unwrap();
        assert_eq!(m[0], 40 * 640 + 40);
        assert_eq!(m[1], 40 * 640 + 42);
        assert_eq!(m[20], 42 * 640 + 40);
        assert_eq!(p.locate(1007), Some((2, 47)));
        assert_eq!(p.locate(1008), None);
        for bad in [[24, 30], [36, 32], [96, 32]] {
            let e = ImagePatches::new(480, 640, bad).err();
            assert!(matches!(e, Some(PatchError::BadGrid { .. })), "{bad:?}");
        }
    }

    #[test]
    fn sampled_pixels_are_every_levels_members() {
        let p = ImagePatches::new(48, 64, [8, 8]).unwrap();
        let sampled = p.sampled_pixels();
        assert_eq!(sampled.len(), 24 * 32);
        for level in &p.levels {
            let mut members = level.members.clone();
            members.sort_unstable();
            assert_eq!(members, sampled, "grid {:?}", level.grid);
        }
        for (i, &px) in sampled.iter().enumerate() {
            assert_eq!(p.sample_index(px), Some(i));
        }
        for odd in [1, 64, 65, 64 * 3 + 2, 48 * 64] {
            assert_eq!(p.sample_index(odd), None, "pixel {odd}");
        }
    }

    #[test]
    fn back_projection_follows_the_model() {
        let k = [500.0, 400.0, 1.5, 0.5];
        let depth = [2000.0, 0.0, 6000.0, 6001.0, 65535.0, 1500.0];
        let b = back_project(&depth, 2, 3, k).unwrap();
        assert_eq!(b.valid, [true, false, true, false, false, true]);
        assert_eq!(
            b.points[0],
            [(0.0 - 1.5) * 2.0 / 500.0, -0.5 * 2.0 / 400.0, 2.0]
        );
        assert_eq!(b.points[3], [0.0; 3]);
        assert_eq!(b.points[5][2], 1.5);
        assert!(matches!(
            back_project(&depth, 3, 3, k),
            Err(PatchError::DepthSize { .. })
        ));
        assert!(matches!(
            back_project(&[-1.0], 1, 1, k),
            Err(PatchError::BadDepth { index: 0, .. })
        ));
        assert!(back_project(&depth, 2, 3, [0.0, 1.0, 0.0, 0.0]).is_err());
        let p = ImagePatches::new(8, 8, [4, 4]).unwrap();
        assert_eq!(p.node_validity(None).unwrap(), vec![true; 21]);
        assert!(p.node_validity(Some(&b)).is_err());
    }

    #[test]
    fn projection_moves_then_divides() {
        let mut t = [0f32; 16];
        for i in [0, 5, 10, 15] {
            t[i] = 1.0;
        }
        t[11] = 1.0; // z + 1
        let c = project_points(
            &[[0.5, -0.25, 1.0], [0.0, 0.0, -1.0]],
            &t,
            [100.0, 200.0, 3.0, 4.0],
        )
        .unwrap();
        assert_eq!(c.points[0], [0.5, -0.25, 2.0]);
        assert_eq!(
            c.pixels[0],
            [200.0 * -0.25 / 2.0 + 4.0, 100.0 * 0.5 / 2.0 + 3.0]
        );
        // On the camera plane: Z clamps to 1e-8, the pixel stays finite.
        assert!(c.pixels[1].iter().all(|v| v.is_finite()));
        t[12] = 1.0;
        assert!(matches!(
            project_points(&[], &t, [1.0; 4]),
            Err(PatchError::BadTransform(_))
        ));
    }

    /// Seeded members on a coarse lattice, so that many distances tie exactly.
    fn lattice_members(rng: &mut crate::rng::SplitMix64, n: usize) -> Members {
        Members::new((0..n).map(|_| {
            let p = [0, 1, 2].map(|_| (rng.next_u64() % 4) as f32 * 0.25);
            let pixel = [(rng.next_u64() % 8) as f32, (rng.next_u64() % 8) as f32];
            (p, pixel, rng.next_u64() % 5 != 0)
        }))
    }

    #[test]
    fn nearest_search_is_the_brute_force_either_way_round_in_reused_buffers() {
        let mut rng = crate::rng::SplitMix64::new(41);
        // One scratch for every case, larger ones before smaller: nothing stale may leak.
        let mut search = NearestScratch::default();
        for (na, nb) in [(1, 1), (3, 40), (40, 3), (17, 17), (100, 9)] {
            let (a, b) = (lattice_members(&mut rng, na), lattice_members(&mut rng, nb));
            let d = |i: usize, j: usize| pair_d2(a.sq[i], &a.point(i), b.sq[j], &b.point(j));
            // First index of the minimum, by strict < in index order.
            let first_min = |n: usize, f: &dyn Fn(usize) -> f32| {
                (0..n).fold((0u32, f32::INFINITY), |best, k| {
                    if f(k) < best.1 {
                        (k as u32, f(k))
                    } else {
                        best
                    }
                })
            };
            let a_nearest: Vec<_> = (0..a.len())
                .map(|i| first_min(b.len(), &|j| d(i, j)))
                .collect();
            let b_nearest: Vec<_> = (0..b.len())
                .map(|j| first_min(a.len(), &|i| d(i, j)))
                .collect();
            search.run(&a, &b, |sa, dot, sb| sa - 2.0 * dot + sb);
            assert_eq!(search.outer, a_nearest, "{na} × {nb}");
            assert_eq!(search.inner, b_nearest, "{na} × {nb}");
            search.run(&b, &a, |sb, dot, sa| sa - 2.0 * dot + sb);
            assert_eq!(search.outer, b_nearest, "{na} × {nb} swapped");
            assert_eq!(search.inner, a_nearest, "{na} × {nb} swapped");
        }
    }
}
