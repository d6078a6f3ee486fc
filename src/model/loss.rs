//! The circle losses as the reference implements them (docs/method/09-losses.md): the shared
//! circle loss (§9.1), the overlap-scaled coarse loss on patch features (§9.2) and the fine loss
//! on sampled pixel-point pairs (§9.3).
//!
//! Where the reference would return NaN (no valid row or no valid column), these return `None`:
//! the training loop skips such a sample and counts it, instead of propagating NaN.

use super::patches::PatchOverlap;
use super::preset::LossConfig;
use autodiff::{Error, Tape, Tensor, Var};

/// Margins, optima and log-scale of one circle loss.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Circle {
    pub positive_margin: f32,
    pub negative_margin: f32,
    pub positive_optimal: f32,
    pub negative_optimal: f32,
    pub log_scale: f32,
}

impl Circle {
    pub fn coarse(cfg: &LossConfig) -> Circle {
        Circle::with_scale(cfg, cfg.coarse_log_scale)
    }

    pub fn fine(cfg: &LossConfig) -> Circle {
        Circle::with_scale(cfg, cfg.fine_log_scale)
    }

    fn with_scale(cfg: &LossConfig, log_scale: f32) -> Circle {
        Circle {
            positive_margin: cfg.positive_margin,
            negative_margin: cfg.negative_margin,
            positive_optimal: cfg.positive_optimal,
            negative_optimal: cfg.negative_optimal,
            log_scale,
        }
    }
}

/// Circle loss of the distances `d` `[R, C]` with row-major positive / negative masks and
/// optional positive scales `[R, C]` (§9.1): weights max(0, D − Op)·S on positives and
/// max(0, On − D) on negatives, held constant; log-sum-exp over *all* entries of a row (the
/// inactive ones add exp(0) = 1 each, as in the reference); softplus / γ; the mean over rows
/// with a positive and a negative, likewise over columns, averaged. `None` when either set of
/// rows or columns is empty.
pub fn circle_loss(
    tape: &mut Tape,
    d: Var,
    positive: &[bool],
    negative: &[bool],
    scales: Option<&Tensor>,
    c: &Circle,
) -> Result<Option<Var>, Error> {
    let dv = tape.get(d, "circle_loss")?;
    let (rows, cols) = match *dv.shape() {
        [r, c] => (r, c),
        _ => {
            return Err(Error::Shape {
                op: "circle_loss",
                detail: format!("distances must be [R, C], got {:?}", dv.shape()),
            })
        }
    };
    let n = rows * cols;
    if positive.len() != n || negative.len() != n || scales.is_some_and(|s| s.numel() != n) {
        return Err(Error::Shape {
            op: "circle_loss",
            detail: format!(
                "masks of {} / {} entries{} for a {rows}×{cols} distance matrix",
                positive.len(),
                negative.len(),
                scales.map_or(String::new(), |s| format!(", scales {:?}", s.shape()))
            ),
        });
    }
    let valid = |along_rows: bool| -> Vec<u32> {
        let (count, other) = if along_rows {
            (rows, cols)
        } else {
            (cols, rows)
        };
        let at = |m: &[bool], i: usize, j: usize| {
            if along_rows {
                m[i * cols + j]
            } else {
                m[j * cols + i]
            }
        };
        (0..count)
            .filter(|&i| {
                (0..other).any(|j| at(positive, i, j)) && (0..other).any(|j| at(negative, i, j))
            })
            .map(|i| i as u32)
            .collect()
    };
    let (valid_rows, valid_cols) = (valid(true), valid(false));
    if valid_rows.is_empty() || valid_cols.is_empty() {
        return Ok(None);
    }
    // The weights, computed from D's value: they carry no gradient (stop-gradient).
    let values = dv.data();
    let mut wp = vec![0.0f32; n];
    let mut wn = vec![0.0f32; n];
    for i in 0..n {
        if positive[i] {
            wp[i] = (values[i] - c.positive_optimal).max(0.0) * scales.map_or(1.0, |s| s.data()[i]);
        }
        if negative[i] {
            wn[i] = (c.negative_optimal - values[i]).max(0.0);
        }
    }
    let wp = tape.constant(Tensor::new(&[rows, cols], wp)?);
    let wn = tape.constant(Tensor::new(&[rows, cols], wn)?);
    let a_pos = tape.add_scalar(d, -c.positive_margin)?;
    let a_pos = tape.mul(a_pos, wp)?;
    let a_pos = tape.scale(a_pos, c.log_scale)?;
    let neg_d = tape.scale(d, -1.0)?;
    let a_neg = tape.add_scalar(neg_d, c.negative_margin)?;
    let a_neg = tape.mul(a_neg, wn)?;
    let a_neg = tape.scale(a_neg, c.log_scale)?;
    let mut halves = Vec::with_capacity(2);
    for (axis, count, keep) in [(1usize, rows, &valid_rows), (0usize, cols, &valid_cols)] {
        let lp = tape.logsumexp(a_pos, axis, false)?;
        let ln = tape.logsumexp(a_neg, axis, false)?;
        let t = tape.add(lp, ln)?;
        let t = tape.softplus(t)?;
        let t = tape.scale(t, 1.0 / c.log_scale)?;
        let t = tape.reshape(t, &[count, 1])?;
        let t = tape.index_select(t, keep.as_slice())?;
        halves.push(tape.mean(t, &[], false)?);
    }
    let sum = tape.add(halves[0], halves[1])?;
    Ok(Some(tape.scale(sum, 0.5)?))
}

/// Coarse loss (§9.2) between unit image node features `[R, d]` and unit point node features
/// `[C, d]`: feature distance sqrt(max(0, 2 − 2⟨f, g⟩) + 1e-8), positives where the smaller
/// overlap ratio exceeds `coarse_positive_overlap` (scaled by its square root), negatives where it
/// is below `coarse_negative_overlap` (the reference fills its "max overlap" matrix from the min,
/// so this is the test it really makes); pairs not listed have overlap 0.
pub fn coarse_loss(
    tape: &mut Tape,
    image_nodes: Var,
    point_nodes: Var,
    overlaps: &[PatchOverlap],
    cfg: &LossConfig,
) -> Result<Option<Var>, Error> {
    let rows = tape.get(image_nodes, "coarse_loss")?.shape()[0];
    let cols = tape.get(point_nodes, "coarse_loss")?.shape()[0];
    let mut min_overlap = vec![0.0f32; rows * cols];
    for o in overlaps {
        let (i, j) = (o.image_node as usize, o.point_node as usize);
        if i >= rows || j >= cols {
            return Err(Error::Index {
                op: "coarse_loss",
                detail: format!(
                    "overlap of image node {} and point node {} for {rows} × {cols} nodes",
                    o.image_node, o.point_node
                ),
            });
        }
        min_overlap[i * cols + j] = o.ratio_image.min(o.ratio_points);
    }
    let positive: Vec<bool> = min_overlap
        .iter()
        .map(|&m| m > cfg.coarse_positive_overlap)
        .collect();
    let negative: Vec<bool> = min_overlap
        .iter()
        .map(|&m| m < cfg.coarse_negative_overlap)
        .collect();
    let scales = Tensor::new(
        &[rows, cols],
        min_overlap.iter().map(|m| m.sqrt()).collect(),
    )?;
    let dot = tape.matmul(image_nodes, point_nodes, false, true)?;
    let d2 = tape.scale(dot, -2.0)?;
    let d2 = tape.add_scalar(d2, 2.0)?;
    let d2 = tape.clamp(d2, 0.0, f32::INFINITY)?;
    let d2 = tape.add_scalar(d2, 1e-8)?;
    let d = tape.sqrt(d2)?;
    circle_loss(
        tape,
        d,
        &positive,
        &negative,
        Some(&scales),
        &Circle::coarse(cfg),
    )
}

/// The geometry of the M sampled ground-truth pairs of the fine loss (§9.3): for each sampled
/// pixel its back-projected 3D point (camera frame) and (row, col); for each sampled point its
/// camera-frame position and projected (row, col).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FinePairs {
    pub pixel_points: Vec<[f32; 3]>,
    pub pixels: Vec<[f32; 2]>,
    pub points: Vec<[f32; 3]>,
    pub projections: Vec<[f32; 2]>,
}

/// Fine loss (§9.3) between the sampled pixels' fine features `[M, c]` and the sampled points'
/// `[M, c]`: every pixel against every point, positives within `matching_radius_3d` and
/// `matching_radius_2d`, negatives beyond `fine_negative_radius_3d` or `fine_negative_radius_2d`,
/// on the *squared* feature distance ‖f‖² − 2⟨f, g⟩ + ‖g‖² clamped at 0.
pub fn fine_loss(
    tape: &mut Tape,
    pixel_features: Var,
    point_features: Var,
    pairs: &FinePairs,
    cfg: &LossConfig,
) -> Result<Option<Var>, Error> {
    let m = pairs.pixels.len();
    if [
        pairs.pixel_points.len(),
        pairs.points.len(),
        pairs.projections.len(),
    ] != [m, m, m]
    {
        return Err(Error::Shape {
            op: "fine_loss",
            detail: "the four lists of FinePairs differ in length".into(),
        });
    }
    let mut positive = vec![false; m * m];
    let mut negative = vec![false; m * m];
    for i in 0..m {
        for j in 0..m {
            let (a, b) = (pairs.pixel_points[i], pairs.points[j]);
            let d3 = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
            let (p, q) = (pairs.pixels[i], pairs.projections[j]);
            let d2 = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
            positive[i * m + j] = d3 < cfg.matching_radius_3d && d2 < cfg.matching_radius_2d;
            negative[i * m + j] =
                d3 > cfg.fine_negative_radius_3d || d2 > cfg.fine_negative_radius_2d;
        }
    }
    let sq = |tape: &mut Tape, x: Var| -> Result<Var, Error> {
        let x2 = tape.mul(x, x)?;
        tape.sum(x2, &[1], true)
    };
    let fi = sq(tape, pixel_features)?;
    let gj = sq(tape, point_features)?;
    let gj = tape.reshape(gj, &[1, m])?;
    let dot = tape.matmul(pixel_features, point_features, false, true)?;
    let d = tape.scale(dot, -2.0)?;
    let d = tape.add(d, fi)?;
    let d = tape.add(d, gj)?;
    let d = tape.clamp(d, 0.0, f32::INFINITY)?;
    circle_loss(tape, d, &positive, &negative, None, &Circle::fine(cfg))
}
