//! The bilateral patch-pair overlap (docs/method/06-patches.md §6.5): the coarse ground truth,
//! searched only between pairs that can have any (see [`patch_overlaps`]).

use std::collections::HashSet;

use rayon::prelude::*;

use super::{d2, pair_d2, sq_norm, CameraPoints, ImagePatches, PatchError, CENTRE_EPS, SENTINEL};
use crate::geometry::{BackProjection, PointPatches};
use crate::model::preset::Preset;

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

/// The radii of the overlap test (preset `loss.matching_radius_3d` / `_2d`: 0.0375 m, and 8 px
/// at a 640-pixel-wide input).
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
