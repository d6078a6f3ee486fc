//! Test-time matching: coarse patch pairs from node features
//! (docs/method/07-coarse-matching.md §7.1) and pixel–point correspondences inside them
//! (docs/method/08-fine-matching.md §8). Neither has parameters; both read plain tensors.
//!
//! Conventions:
//! - features are unit rows of f32 [`Tensor`]s: image nodes `[num image nodes, d]` numbered as in
//!   [`ImagePatches`], point nodes `[N₃, d]`, pixels `[H·W, c]` (flat index row·W + col), points
//!   `[N₀, c]`; the point sentinel N₀ has the zero feature;
//! - **top-k tie rule**: among equal values the lower index ranks first (PyTorch's CPU `topk`
//!   leaves ties unspecified); k larger than the candidates available is clamped to their count,
//!   where the reference would fail (docs/method/13-differences.md §15);
//! - empty inputs (no valid node on a side, no coarse pair) give empty outputs;
//! - dot products are f32: the coarse ones through the engine's GEMM, the fine ones as
//!   sequential sums; their summation order differs from PyTorch's, so decisions within a few
//!   ulps of a tie or a threshold may differ from the reference (the fixture of
//!   fixtures/reference/gen_matching.py is checked to have none).

use std::fmt;

use autodiff::Tensor;
use rayon::prelude::*;

use super::patches::ImagePatches;
use super::preset::MatchingConfig;
use crate::geometry::PointPatches;

#[derive(Debug, Clone, PartialEq)]
pub enum MatchingError {
    /// A tensor or mask has the wrong shape (`what` names it; shapes as found and expected).
    Shape {
        what: &'static str,
        expected: String,
        found: String,
    },
    /// A feature is NaN or infinite.
    NonFinite { what: &'static str, index: usize },
    /// A coarse pair names a node that does not exist.
    NodeOutOfRange {
        what: &'static str,
        node: usize,
        count: usize,
    },
}

impl fmt::Display for MatchingError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MatchingError::Shape {
                what,
                expected,
                found,
            } => write!(f, "{what}: expected shape {expected}, found {found}"),
            MatchingError::NonFinite { what, index } => {
                write!(f, "{what}: value {index} is NaN or infinite")
            }
            MatchingError::NodeOutOfRange { what, node, count } => {
                write!(f, "{what} {node} is out of range (there are {count})")
            }
        }
    }
}

impl std::error::Error for MatchingError {}

/// Rows × columns of a 2-D feature tensor with `rows` rows (any width unless `cols` is given).
fn features(
    t: &Tensor,
    what: &'static str,
    rows: usize,
    cols: Option<usize>,
) -> Result<usize, MatchingError> {
    let shape = t.shape();
    let ok = shape.len() == 2 && shape[0] == rows && cols.is_none_or(|c| shape[1] == c);
    if !ok {
        return Err(MatchingError::Shape {
            what,
            expected: format!("[{rows}, {}]", cols.map_or("d".into(), |c| c.to_string())),
            found: format!("{shape:?}"),
        });
    }
    if let Some(index) = t.data().iter().position(|v| !v.is_finite()) {
        return Err(MatchingError::NonFinite { what, index });
    }
    Ok(shape[1])
}

fn check_len(len: usize, what: &'static str, expected: usize) -> Result<(), MatchingError> {
    if len == expected {
        Ok(())
    } else {
        Err(MatchingError::Shape {
            what,
            expected: format!("[{expected}]"),
            found: format!("[{len}]"),
        })
    }
}

/// The positions of the `k` best of `values` (clamped to their count) where `a` beats `b` iff
/// `better(a, b)`, equal values ranked by position; best first.
fn top_k(
    values: impl Iterator<Item = f32>,
    k: usize,
    better: impl Fn(f32, f32) -> bool,
) -> Vec<usize> {
    let mut top: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
    for (i, v) in values.enumerate() {
        if k == 0 || (top.len() == k && !better(v, top[k - 1].0)) {
            continue;
        }
        // Behind every entry at least as good (they all came earlier).
        let at = top
            .iter()
            .position(|&(t, _)| better(v, t))
            .unwrap_or(top.len());
        top.insert(at, (v, i));
        top.truncate(k);
    }
    top.into_iter().map(|(_, i)| i).collect()
}

/// The rows `rows` of a checked `[n, c]` tensor as a `[rows.len(), c]` tensor; row n (the
/// point sentinel) is zero.
fn gather(t: &Tensor, rows: impl ExactSizeIterator<Item = usize>) -> Tensor {
    let c = t.shape()[1];
    let len = rows.len();
    let mut data = vec![0f32; len * c];
    for (out, r) in data.chunks_exact_mut(c.max(1)).zip(rows) {
        if let Some(row) = t.data().get(r * c..(r + 1) * c) {
            out.copy_from_slice(row);
        }
    }
    Tensor::new(&[len, c], data).expect("len × c values")
}

/// One coarse correspondence: an image node (with its level's offset) and a point node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarsePair {
    pub image_node: u32,
    pub point_node: u32,
    /// Feature distance sqrt(max(0, 2 − 2⟨f, g⟩) + 1e-8).
    pub distance: f32,
}

/// Added under the square root of the feature distance, as the reference.
pub const DISTANCE_EPS: f32 = 1e-8;

/// Coarse matching (§7.1) between valid image and point nodes: mutual top-k on the feature
/// distance (k = `coarse_topk`, clamped to the valid count of each side), then the survivors
/// with distance ≤ `coarse_threshold`, unless fewer than n = min(`min_coarse_pairs`, survivors)
/// pass: then the n closest survivors. The output is in row-major (image node, point node)
/// order when the threshold decides, else ascending by distance (equal distances row-major).
pub fn coarse_matching(
    image_nodes: &Tensor,
    point_nodes: &Tensor,
    image_valid: &[bool],
    point_valid: &[bool],
    config: &MatchingConfig,
) -> Result<Vec<CoarsePair>, MatchingError> {
    let d = features(image_nodes, "image node features", image_valid.len(), None)?;
    features(
        point_nodes,
        "point node features",
        point_valid.len(),
        Some(d),
    )?;
    let rows: Vec<usize> = (0..image_valid.len()).filter(|&i| image_valid[i]).collect();
    let cols: Vec<usize> = (0..point_valid.len()).filter(|&j| point_valid[j]).collect();
    if rows.is_empty() || cols.is_empty() {
        return Ok(Vec::new());
    }
    let f = gather(image_nodes, rows.iter().copied());
    let g = gather(point_nodes, cols.iter().copied());
    let similarity =
        autodiff::ops::matmul::matmul(&f, &g, false, true).expect("[rows, d] · [cols, d]ᵀ");
    let (m, n) = (rows.len(), cols.len());
    let dist: Vec<f32> = similarity
        .data()
        .iter()
        .map(|&s| ((2.0 - 2.0 * s).max(0.0) + DISTANCE_EPS).sqrt())
        .collect();
    let closer = |a: f32, b: f32| a < b;
    let k = config.coarse_topk;
    let mut in_row = vec![false; m * n];
    for i in 0..m {
        for j in top_k(dist[i * n..(i + 1) * n].iter().copied(), k, closer) {
            in_row[i * n + j] = true;
        }
    }
    let mut survivors = Vec::new();
    for j in 0..n {
        for i in top_k((0..m).map(|i| dist[i * n + j]), k, closer) {
            if in_row[i * n + j] {
                survivors.push(i * n + j);
            }
        }
    }
    // Column-wise discovery; the reference enumerates the mutual mask row-major.
    survivors.sort_unstable();
    let pair = |e: usize| CoarsePair {
        image_node: rows[e / n] as u32,
        point_node: cols[e % n] as u32,
        distance: dist[e],
    };
    let floor = config.min_coarse_pairs.min(survivors.len());
    let passing: Vec<usize> = survivors
        .iter()
        .copied()
        .filter(|&e| dist[e] <= config.coarse_threshold)
        .collect();
    if passing.len() >= floor {
        return Ok(passing.into_iter().map(pair).collect());
    }
    // A stable sort keeps row-major order among equal distances.
    survivors.sort_by(|&a, &b| dist[a].total_cmp(&dist[b]));
    Ok(survivors.into_iter().take(floor).map(pair).collect())
}

/// One fine correspondence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FineMatch {
    /// (row, col) of the pixel.
    pub pixel: [u32; 2],
    /// Index into the level-0 points.
    pub point: u32,
    /// ⟨f, g⟩, the cosine of the two unit features.
    pub score: f32,
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Fine matching (§8) inside every coarse pair: the image patch's sampled pixels (all of them,
/// with or without depth) against the point patch's K_p columns, S = (1 + ⟨f, g⟩)/2 (padding
/// columns exactly 0.5), mutual top-k (k = `fine_topk`; the row top-k runs over all K_p
/// columns, padding included, the column top-k over the patch's pixels), kept when
/// S > `fine_score_threshold` and the column is a real point. Correspondences of all pairs are
/// de-duplicated by the key pixel·N₀ + point and returned ascending by it.
///
/// `pixel_features` holds the unit features of the patches' pixels only, row i for pixel
/// [`ImagePatches::sampled_pixels`]`()[i]` (nothing else of F_img is read).
pub fn fine_matching(
    pairs: &[CoarsePair],
    image: &ImagePatches,
    point_patches: &PointPatches,
    pixel_features: &Tensor,
    point_features: &Tensor,
    config: &MatchingConfig,
) -> Result<Vec<FineMatch>, MatchingError> {
    let n0 = point_patches.point_to_node.len();
    let c = features(
        pixel_features,
        "pixel features (the patches' pixels)",
        (image.height / 2) * (image.width / 2),
        None,
    )?;
    features(point_features, "point features", n0, Some(c))?;
    let width = point_patches.width;
    let cells = point_patches.num_nodes * width;
    check_len(
        point_patches.mask.len(),
        "point patch mask (nodes × width)",
        cells,
    )?;
    check_len(
        point_patches.indices.len(),
        "point patch table (nodes × width)",
        cells,
    )?;
    for p in pairs {
        if image.members(p.image_node as usize).is_none() {
            return Err(MatchingError::NodeOutOfRange {
                what: "image node",
                node: p.image_node as usize,
                count: image.num_nodes(),
            });
        }
        if p.point_node as usize >= point_patches.num_nodes {
            return Err(MatchingError::NodeOutOfRange {
                what: "point node",
                node: p.point_node as usize,
                count: point_patches.num_nodes,
            });
        }
    }
    if let Some(&bad) = point_patches.indices.iter().find(|&&i| i as usize > n0) {
        return Err(MatchingError::NodeOutOfRange {
            what: "point patch member",
            node: bad as usize,
            count: n0,
        });
    }
    let zero = vec![0f32; c];
    let row_of = |p: u32| {
        image
            .sample_index(p)
            .expect("patch members are sampled pixels")
    };
    let pixel_row = |p: u32| &pixel_features.data()[row_of(p) * c..(row_of(p) + 1) * c];
    let point_row = |q: u32| {
        let q = q as usize;
        point_features
            .data()
            .get(q * c..(q + 1) * c)
            .unwrap_or(&zero)
    };
    let (k, threshold) = (config.fine_topk, config.fine_score_threshold);
    let mut found: Vec<(u64, FineMatch)> = pairs
        .par_iter()
        .flat_map_iter(|pair| {
            let pixels = image.members(pair.image_node as usize).expect("checked");
            let node = pair.point_node as usize;
            let points = point_patches.row(node);
            let mask = &point_patches.mask[node * width..(node + 1) * width];
            let kp = points.len();
            // One GEMM per pair: [P, c] · [K_p, c]ᵀ (the sentinel rows are zero).
            let f = gather(pixel_features, pixels.iter().map(|&p| row_of(p)));
            let g = gather(point_features, points.iter().map(|&q| q as usize));
            let cosines =
                autodiff::ops::matmul::matmul(&f, &g, false, true).expect("[P, c] · [K_p, c]ᵀ");
            let score: Vec<f32> = cosines.data().iter().map(|&d| 0.5 * (1.0 + d)).collect();
            let higher = |a: f32, b: f32| a > b;
            let mut in_row = vec![false; score.len()];
            for i in 0..pixels.len() {
                for j in top_k(score[i * kp..(i + 1) * kp].iter().copied(), k, higher) {
                    in_row[i * kp + j] = true;
                }
            }
            let mut out = Vec::new();
            for j in (0..kp).filter(|&j| mask[j]) {
                for i in top_k((0..pixels.len()).map(|i| score[i * kp + j]), k, higher) {
                    if in_row[i * kp + j] && score[i * kp + j] > threshold {
                        let (p, q) = (pixels[i], points[j]);
                        let w = image.width as u32;
                        out.push((
                            p as u64 * n0 as u64 + q as u64,
                            // Recomputed in one fixed order: a key found in several
                            // pairs gets the same score whichever copy survives.
                            FineMatch {
                                pixel: [p / w, p % w],
                                point: q,
                                score: dot(pixel_row(p), point_row(q)),
                            },
                        ));
                    }
                }
            }
            out
        })
        .collect();
    found.sort_unstable_by_key(|&(key, _)| key);
    found.dedup_by_key(|&mut (key, _)| key);
    Ok(found.into_iter().map(|(_, m)| m).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_ranks_ties_by_position_and_clamps() {
        let v = [3.0, 1.0, 2.0, 1.0, 0.5];
        assert_eq!(top_k(v.iter().copied(), 3, |a, b| a < b), [4, 1, 3]);
        assert_eq!(top_k(v.iter().copied(), 2, |a, b| a > b), [0, 2]);
        assert_eq!(top_k(v.iter().copied(), 9, |a, b| a < b), [4, 1, 3, 2, 0]);
        assert!(top_k(v.iter().copied(), 0, |a, b| a < b).is_empty());
        assert_eq!(top_k([1.0; 4].into_iter(), 2, |a, b| a > b), [0, 1]);
    }
}
