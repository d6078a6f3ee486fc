//! LayerNorm and GroupNorm (biased variance, statistics accumulated in f64) and their
//! derivatives. Both normalise a set of elements to x̂ = (x − μ)·rstd, rstd = 1/√(σ² + eps),
//! then apply a per-channel affine y = x̂·w + b.
//!
//! Derivative over one set of n elements, with ĝ = g·w:
//! dx = rstd · (ĝ − mean(ĝ) − x̂·mean(ĝ·x̂)); dw = Σ g·x̂; db = Σ g (over all sets).

use super::reduce::lane_sum_with;
use super::PAR_ELEMENTS;
use crate::ops::elementwise::{leaky_relu, leaky_relu_grad, CHUNK};
use crate::tape::GroupLayout;
use crate::{Error, Tensor};
use rayon::prelude::*;

/// Output, per-set means and per-set rstd.
type Normed = (Tensor, Vec<f32>, Vec<f32>);

fn check_affine(
    op: &'static str,
    x: &Tensor,
    c: usize,
    w: &Tensor,
    b: &Tensor,
) -> Result<(), Error> {
    if w.shape() != [c] || b.shape() != [c] {
        return Err(Error::Shape {
            op,
            detail: format!(
                "x {:?} needs weight and bias [{c}], got {:?} and {:?}",
                x.shape(),
                w.shape(),
                b.shape()
            ),
        });
    }
    Ok(())
}

crate::simd_kernel! {
    /// Mean and rstd of `v`, both sums in f64 over 8 interleaved partial sums: one running sum is a
    /// chain of dependent adds, which made the statistics of a large GroupNorm latency-bound. A
    /// `simd_kernel!` (4 f64 lanes instead of 2).
    fn stats(v: &[f32], eps: f32) -> (f32, f32) {
        let n = v.len().max(1) as f64;
        let mean = lane_sum_with::<f64, 8>(v, |x| x as f64) / n;
        let var = lane_sum_with::<f64, 8>(v, |x| (x as f64 - mean).powi(2)) / n;
        (mean as f32, (1.0 / (var + eps as f64).sqrt()) as f32)
    }
}

/// The two sums Σ f(a[i], b[i]) in f64, in the order of [`stats`]' sums.
fn lane_sum_pairs(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> (f64, f64)) -> (f64, f64) {
    const LANES: usize = 8;
    let (mut acc0, mut acc1) = ([0.0f64; LANES], [0.0f64; LANES]);
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ta, tb) = (ca.remainder(), cb.remainder());
    for (xa, xb) in ca.zip(cb) {
        for i in 0..LANES {
            let (u, v) = f(xa[i], xb[i]);
            acc0[i] += u;
            acc1[i] += v;
        }
    }
    let (mut s0, mut s1) = (0.0f64, 0.0f64);
    for (&x, &y) in ta.iter().zip(tb) {
        let (u, v) = f(x, y);
        s0 += u;
        s1 += v;
    }
    for (u, v) in acc0.into_iter().zip(acc1) {
        s0 += u;
        s1 += v;
    }
    (s0, s1)
}

/// Rows per task of the row-parallel norm loops: a fixed count (about `CHUNK` elements), so
/// the blocks whose partial sums are added in order never depend on the thread count.
fn block_rows(c: usize) -> usize {
    (CHUNK / c.max(1)).max(1)
}

/// Per-block partial sums `f(first row, rows) -> Vec<f64>` over fixed blocks of rows (in
/// parallel when large), added in block order.
fn block_sums(
    rows: usize,
    c: usize,
    len: usize,
    f: impl Fn(usize, usize) -> Vec<f64> + Sync,
) -> Vec<f64> {
    let per = block_rows(c);
    let blocks: Vec<usize> = (0..rows.div_ceil(per)).collect();
    let part = |&b: &usize| f(b * per, per.min(rows - b * per));
    let partials: Vec<Vec<f64>> = if rows * c >= PAR_ELEMENTS {
        blocks.par_iter().map(part).collect()
    } else {
        blocks.iter().map(part).collect()
    };
    let mut acc = vec![0.0f64; len];
    for p in partials {
        acc.iter_mut().zip(p).for_each(|(a, v)| *a += v);
    }
    acc
}

/// Per channel of a row-major `[rows, c]` buffer, Σ over rows of `f(channel, value)`, as
/// fixed-block partial sums.
fn channel_sums(x: &[f32], c: usize, f: impl Fn(usize, f32) -> f64 + Sync) -> Vec<f64> {
    block_sums(x.len() / c.max(1), c, c, |first, n| {
        let mut acc = vec![0.0f64; c];
        for row in x[first * c..(first + n) * c].chunks(c) {
            for (ch, (a, &v)) in acc.iter_mut().zip(row).enumerate() {
                *a += f(ch, v);
            }
        }
        acc
    })
}

/// `f(first row, rows of dst)` over fixed blocks of rows of a row-major `[rows, c]` buffer, in
/// parallel when large.
fn per_rows(dst: &mut [f32], c: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let per = block_rows(c);
    let task = |(b, d): (usize, &mut [f32])| f(b * per, d);
    if c == 0 {
        return;
    }
    if dst.len() >= PAR_ELEMENTS {
        dst.par_chunks_mut(per * c).enumerate().for_each(task);
    } else {
        dst.chunks_mut(per * c).enumerate().for_each(task);
    }
}

/// LayerNorm over the last axis; rows in parallel.
pub(crate) fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Normed, Error> {
    let c = *x.shape().last().ok_or(Error::Shape {
        op: "layer_norm",
        detail: "x is a scalar".into(),
    })?;
    check_affine("layer_norm", x, c, w, b)?;
    let rows = x.numel() / c.max(1);
    let (xd, wd, bd) = (x.data(), w.data(), b.data());
    let row_stats = |r: usize| stats(&xd[r * c..(r + 1) * c], eps);
    let (means, rstds): (Vec<f32>, Vec<f32>) = if x.numel() >= PAR_ELEMENTS {
        (0..rows).into_par_iter().map(row_stats).unzip()
    } else {
        (0..rows).map(row_stats).unzip()
    };
    let mut y = crate::pool::overwritten(x.numel());
    per_rows(&mut y, c, |first, d| {
        for (r, dst) in d.chunks_mut(c).enumerate() {
            let row = first + r;
            let (m, s) = (means[row], rstds[row]);
            for (i, (d, &v)) in dst.iter_mut().zip(&xd[row * c..(row + 1) * c]).enumerate() {
                *d = (v - m) * s * wd[i] + bd[i];
            }
        }
    });
    Ok((Tensor::from_parts(x.shape().to_vec(), y), means, rstds))
}

/// Gradients (dx, dw, db) of LayerNorm: dx row by row, dw and db as per-block partial sums.
pub(crate) fn layer_norm_backward(
    x: &Tensor,
    w: &Tensor,
    g: &Tensor,
    mean: &[f32],
    rstd: &[f32],
) -> [Tensor; 3] {
    let c = w.numel();
    let rows = x.numel() / c.max(1);
    let (xd, gd, wd) = (x.data(), g.data(), w.data());
    let mut dx = crate::pool::overwritten(x.numel());
    per_rows(&mut dx, c, |first, d| {
        for (r, dxs) in d.chunks_mut(c).enumerate() {
            let row = first + r;
            let (xs, gs) = (&xd[row * c..(row + 1) * c], &gd[row * c..(row + 1) * c]);
            let (mu, rs) = (mean[row], rstd[row]);
            let (mut mean_gh, mut mean_ghx) = (0.0f64, 0.0f64);
            for i in 0..c {
                let xh = (xs[i] - mu) * rs;
                let gh = gs[i] * wd[i];
                mean_gh += gh as f64;
                mean_ghx += (gh * xh) as f64;
            }
            let (mean_gh, mean_ghx) = ((mean_gh / c as f64) as f32, (mean_ghx / c as f64) as f32);
            for i in 0..c {
                let xh = (xs[i] - mu) * rs;
                dxs[i] = rs * (gs[i] * wd[i] - mean_gh - xh * mean_ghx);
            }
        }
    });
    // [dw | db] per block of rows.
    let sums = block_sums(rows, c, 2 * c, |first, n| {
        let mut acc = vec![0.0f64; 2 * c];
        for row in first..first + n {
            let (xs, gs) = (&xd[row * c..(row + 1) * c], &gd[row * c..(row + 1) * c]);
            let (mu, rs) = (mean[row], rstd[row]);
            for i in 0..c {
                acc[i] += (gs[i] * ((xs[i] - mu) * rs)) as f64;
                acc[c + i] += gs[i] as f64;
            }
        }
        acc
    });
    let f = |v: &[f64]| Tensor::from_parts(vec![c], v.iter().map(|&v| v as f32).collect());
    [
        Tensor::from_parts(x.shape().to_vec(), dx),
        f(&sums[..c]),
        f(&sums[c..]),
    ]
}

/// (samples, channels, positions per channel) of a group-norm input.
fn group_dims(
    x: &Tensor,
    groups: usize,
    layout: GroupLayout,
    op: &'static str,
) -> Result<(usize, usize, usize), Error> {
    let s = x.shape();
    let (n, c, p) = match layout {
        GroupLayout::Nchw if s.len() >= 2 => (s[0], s[1], s[2..].iter().product()),
        GroupLayout::Points if s.len() == 2 => (1, s[1], s[0]),
        _ => {
            let want = if layout == GroupLayout::Points {
                "[N, C]"
            } else {
                "[N, C, ...]"
            };
            return Err(Error::Shape {
                op,
                detail: format!("x must be {want}, got {s:?}"),
            });
        }
    };
    if groups == 0 || c % groups != 0 {
        return Err(Error::Invalid {
            op,
            detail: format!("{groups} groups do not divide {c} channels (x {s:?})"),
        });
    }
    Ok((n, c, p))
}

/// GroupNorm; sets are (sample, group) for NCHW, (group) over all points for point sets.
/// GroupNorm, plus `residual` (x's shape) and then LeakyReLU(`slope`) when given (applied as
/// each value is written).
#[allow(clippy::too_many_arguments)]
pub(crate) fn group_norm(
    x: &Tensor,
    groups: usize,
    w: &Tensor,
    b: &Tensor,
    eps: f32,
    layout: GroupLayout,
    op: &'static str,
    slope: Option<f32>,
    residual: Option<&Tensor>,
) -> Result<Normed, Error> {
    let (n, c, p) = group_dims(x, groups, layout, op)?;
    check_affine(op, x, c, w, b)?;
    if let Some(r) = residual.filter(|r| r.shape() != x.shape()) {
        return Err(Error::Shape {
            op,
            detail: format!("residual {:?} for x {:?}: must match", r.shape(), x.shape()),
        });
    }
    let residual = residual.map(Tensor::data);
    let cpg = c / groups;
    let (wd, bd) = (w.data(), b.data());
    // Every element is written below (each set's block, or each block of point rows).
    let mut y = crate::pool::overwritten(x.numel());
    let (mut means, mut rstds) = (vec![0.0; n * groups], vec![0.0; n * groups]);
    match layout {
        GroupLayout::Nchw => {
            // Each (sample, group) is one contiguous block of cpg·p elements.
            let block = (cpg * p).max(1);
            y.par_chunks_mut(block)
                .zip(x.data().par_chunks(block))
                .zip(means.par_iter_mut().zip(rstds.par_iter_mut()))
                .enumerate()
                .for_each(|(set, ((dst, src), (mean, rstd)))| {
                    (*mean, *rstd) = stats(src, eps);
                    let c0 = (set % groups) * cpg;
                    for (ci, (d, s)) in dst
                        .chunks_mut(p.max(1))
                        .zip(src.chunks(p.max(1)))
                        .enumerate()
                    {
                        let (scale, shift) = (
                            *rstd * wd[c0 + ci],
                            bd[c0 + ci] - *mean * *rstd * wd[c0 + ci],
                        );
                        let pairs = d.iter_mut().zip(s);
                        let at = set * block + ci * p;
                        match (slope, residual.map(|r| &r[at..at + s.len()])) {
                            (None, None) => pairs.for_each(|(d, &s)| *d = s * scale + shift),
                            (None, Some(r)) => {
                                (pairs.zip(r)).for_each(|((d, &s), &r)| *d = s * scale + shift + r)
                            }
                            (Some(a), None) => {
                                pairs.for_each(|(d, &s)| *d = leaky_relu(s * scale + shift, a))
                            }
                            (Some(a), Some(r)) => (pairs.zip(r)).for_each(|((d, &s), &r)| {
                                *d = leaky_relu(s * scale + shift + r, a)
                            }),
                        }
                    }
                });
        }
        GroupLayout::Points => {
            // Statistics of each group over all points: per-channel block partial sums (a
            // contiguous loop over the row, no channel-to-group division per element), then
            // the squared deviations from the group means the same way (two passes, as
            // `stats`).
            let (xd, rows) = (x.data(), p);
            let count = (rows * cpg).max(1) as f64;
            let per_group = |per_channel: Vec<f64>| -> Vec<f64> {
                per_channel.chunks(cpg).map(|g| g.iter().sum()).collect()
            };
            let mu: Vec<f64> = per_group(channel_sums(xd, c, |_, v| v as f64))
                .into_iter()
                .map(|s| s / count)
                .collect();
            let mu_c: Vec<f64> = (0..c).map(|ch| mu[ch / cpg]).collect();
            let sq = per_group(channel_sums(xd, c, |ch, v| (v as f64 - mu_c[ch]).powi(2)));
            for gr in 0..groups {
                means[gr] = mu[gr] as f32;
                rstds[gr] = (1.0 / (sq[gr] / count + eps as f64).sqrt()) as f32;
            }
            // y = x·scale + shift per channel.
            let scale: Vec<f32> = (0..c).map(|ch| rstds[ch / cpg] * wd[ch]).collect();
            let shift: Vec<f32> = (0..c)
                .map(|ch| bd[ch] - means[ch / cpg] * scale[ch])
                .collect();
            per_rows(&mut y, c, |first, d| {
                for (r, dst) in d.chunks_mut(c).enumerate() {
                    let row = (first + r) * c..(first + r + 1) * c;
                    let terms = dst.iter_mut().zip(&xd[row.clone()]).zip(&scale).zip(&shift);
                    match (slope, residual.map(|res| &res[row])) {
                        (None, None) => terms.for_each(|(((d, &v), &a), &b)| *d = v * a + b),
                        (None, Some(res)) => (terms.zip(res))
                            .for_each(|((((d, &v), &a), &b), &r)| *d = v * a + b + r),
                        (Some(s), None) => {
                            terms.for_each(|(((d, &v), &a), &b)| *d = leaky_relu(v * a + b, s))
                        }
                        (Some(s), Some(res)) => {
                            (terms.zip(res)).for_each(|((((d, &v), &a), &b), &r)| {
                                *d = leaky_relu(v * a + b + r, s)
                            })
                        }
                    }
                }
            });
        }
    }
    Ok((Tensor::from_parts(x.shape().to_vec(), y), means, rstds))
}

/// The gradient through LeakyReLU(`slope`) from its output `y` (for a slope ≥ 0, y > 0
/// exactly where the input was).
pub(crate) fn leaky_relu_backward(g: &Tensor, y: &Tensor, slope: f32) -> Tensor {
    super::elementwise::zip_map(g.shape(), g.data(), y.data(), |g, y| {
        leaky_relu_grad(g, y, slope)
    })
}

/// Gradients (dx, dw, db) of GroupNorm; with `leaky` = (slope, the op's output), of GroupNorm
/// followed by that LeakyReLU.
#[allow(clippy::too_many_arguments)]
pub(crate) fn group_norm_backward(
    x: &Tensor,
    w: &Tensor,
    g: &Tensor,
    groups: usize,
    layout: GroupLayout,
    mean: &[f32],
    rstd: &[f32],
    leaky: Option<(f32, &Tensor)>,
) -> [Tensor; 3] {
    let (_, c, p) = group_dims(x, groups, layout, "group_norm").expect("checked in forward");
    let cpg = c / groups;
    let wd = w.data();
    let count = (cpg * p) as f64;
    // Every element is written below, as in the forward.
    let mut dx = crate::pool::overwritten(x.numel());
    let (mut dw, mut db) = (vec![0.0f64; c], vec![0.0f64; c]);
    match layout {
        GroupLayout::Nchw => {
            let block = (cpg * p).max(1);
            // Per set: dx block, plus that set's (dw, db) contributions for its channels.
            let partial: Vec<(Vec<f64>, Vec<f64>)> = dx
                .par_chunks_mut(block)
                .zip(x.data().par_chunks(block).zip(g.data().par_chunks(block)))
                .enumerate()
                .map(|(set, (dxs, (xs, gs)))| {
                    // Through the activation first (its mask read off the output y: for
                    // slope ≥ 0, y > 0 exactly where the input was), into a set-sized scratch
                    // that stays in cache for the two passes below.
                    let through;
                    let gs = match leaky {
                        None => gs,
                        Some((a, y)) => {
                            let ys = &y.data()[set * block..set * block + gs.len()];
                            through = (gs.iter().zip(ys))
                                .map(|(&g, &y)| leaky_relu_grad(g, y, a))
                                .collect::<Vec<f32>>();
                            &through[..]
                        }
                    };
                    let (mu, rs) = (mean[set], rstd[set]);
                    let c0 = (set % groups) * cpg;
                    let (mut sum_gh, mut sum_ghx) = (0.0f64, 0.0f64);
                    let (mut pdw, mut pdb) = (vec![0.0f64; cpg], vec![0.0f64; cpg]);
                    for ci in 0..cpg {
                        let channel = ci * p..(ci + 1) * p;
                        let (gx, gs_sum) =
                            lane_sum_pairs(&xs[channel.clone()], &gs[channel], |xv, gv| {
                                let xh = (xv - mu) * rs;
                                ((gv * xh) as f64, gv as f64)
                            });
                        pdw[ci] = gx;
                        pdb[ci] = gs_sum;
                        sum_gh += gs_sum * wd[c0 + ci] as f64;
                        sum_ghx += gx * wd[c0 + ci] as f64;
                    }
                    let (mean_gh, mean_ghx) = ((sum_gh / count) as f32, (sum_ghx / count) as f32);
                    for ci in 0..cpg {
                        let wc = wd[c0 + ci];
                        for j in ci * p..(ci + 1) * p {
                            let xh = (xs[j] - mu) * rs;
                            dxs[j] = rs * (gs[j] * wc - mean_gh - xh * mean_ghx);
                        }
                    }
                    (pdw, pdb)
                })
                .collect();
            for (set, (pdw, pdb)) in partial.into_iter().enumerate() {
                let c0 = (set % groups) * cpg;
                for ci in 0..cpg {
                    dw[c0 + ci] += pdw[ci];
                    db[c0 + ci] += pdb[ci];
                }
            }
        }
        GroupLayout::Points => {
            // Both passes below take g through the activation where they read it (its mask
            // read off the output y) rather than from a tensor of its own.
            let gd = g.data();
            let leaky = leaky.map(|(a, y)| (y.data(), a));
            let (xd, rows) = (x.data(), p);
            // The group statistics spread to one value per channel, so the row loops below run
            // over contiguous channels with no channel-to-group division.
            let spread = |v: &[f32]| -> Vec<f32> { (0..c).map(|ch| v[ch / cpg]).collect() };
            let (mean_c, rstd_c) = (spread(mean), spread(rstd));
            // [dw | db] per block of rows, added in block order.
            let sums = block_sums(rows, c, 2 * c, |first, n| {
                let mut acc = vec![0.0f64; 2 * c];
                let span = first * c..(first + n) * c;
                let leaky = leaky.map(|(y, a)| (&y[span.clone()], a));
                let (xs, gs) = (&xd[span.clone()], &gd[span]);
                point_grad_sums(xs, gs, leaky, &mean_c, &rstd_c, &mut acc);
                acc
            });
            dw.copy_from_slice(&sums[..c]);
            db.copy_from_slice(&sums[c..]);
            let mut mean_gh = vec![0.0f32; groups];
            let mut mean_ghx = vec![0.0f32; groups];
            for gr in 0..groups {
                let (mut a, mut b) = (0.0f64, 0.0f64);
                for ch in gr * cpg..(gr + 1) * cpg {
                    a += db[ch] * wd[ch] as f64;
                    b += dw[ch] * wd[ch] as f64;
                }
                mean_gh[gr] = (a / count) as f32;
                mean_ghx[gr] = (b / count) as f32;
            }
            let (mgh_c, mghx_c) = (spread(&mean_gh), spread(&mean_ghx));
            let per_channel = [&mean_c[..], &rstd_c, wd, &mgh_c, &mghx_c];
            per_rows(&mut dx, c, |first, d| {
                let span = first * c..first * c + d.len();
                let leaky = leaky.map(|(y, a)| (&y[span.clone()], a));
                let (xs, gs) = (&xd[span.clone()], &gd[span]);
                point_grad_dx(xs, gs, leaky, per_channel, d);
            });
        }
    }
    let f = |v: Vec<f64>| Tensor::from_parts(vec![c], v.into_iter().map(|v| v as f32).collect());
    [Tensor::from_parts(x.shape().to_vec(), dx), f(dw), f(db)]
}

crate::simd_kernel! {
    /// Point-layout GroupNorm backward, Σ over rows of g·x̂ and of g per channel into
    /// `acc = [dw | db]` (rows of `c` = `mean_c.len()` values); a `simd_kernel!` (the f64 sums are
    /// compute-bound: 4 f64 lanes instead of 2).
    fn point_grad_sums(
        x: &[f32],
        g: &[f32],
        leaky: Option<(&[f32], f32)>,
        mean_c: &[f32],
        rstd_c: &[f32],
        acc: &mut [f64],
    ) {
        #[inline(always)]
        fn sums<const LEAKY: bool>(
            x: &[f32],
            g: &[f32],
            (y, slope): (&[f32], f32),
            mean_c: &[f32],
            rstd_c: &[f32],
            acc: &mut [f64],
        ) {
            let c = mean_c.len();
            let (dws, dbs) = acc.split_at_mut(c);
            let rows = x.chunks_exact(c).zip(g.chunks_exact(c));
            for ((xs, gs), ys) in rows.zip(y.chunks_exact(c)) {
                for ch in 0..c {
                    let g = upstream::<LEAKY>(gs[ch], ys[ch], slope);
                    dws[ch] += (g * (xs[ch] - mean_c[ch]) * rstd_c[ch]) as f64;
                    dbs[ch] += g as f64;
                }
            }
        }
        // Without the activation y is not read: g stands in for it.
        match leaky {
            Some(ys) => sums::<true>(x, g, ys, mean_c, rstd_c, acc),
            None => sums::<false>(x, g, (g, 0.0), mean_c, rstd_c, acc),
        }
    }
}

/// g as the point-layout kernels read it: through the fused LeakyReLU when `LEAKY` (from the
/// output y), else as it is.
#[inline(always)]
fn upstream<const LEAKY: bool>(g: f32, y: f32, slope: f32) -> f32 {
    if LEAKY {
        leaky_relu_grad(g, y, slope)
    } else {
        g
    }
}

crate::simd_kernel! {
    /// Point-layout GroupNorm backward, dx = rstd·(g·w − mean(g·w) − x̂·mean(g·w·x̂)) per row, with
    /// `[mean, rstd, w, mean(g·w), mean(g·w·x̂)]` spread per channel; a `simd_kernel!`.
    fn point_grad_dx(
        x: &[f32],
        g: &[f32],
        leaky: Option<(&[f32], f32)>,
        per_channel: [&[f32]; 5],
        dx: &mut [f32],
    ) {
        #[inline(always)]
        fn rows<const LEAKY: bool>(
            x: &[f32],
            g: &[f32],
            (y, slope): (&[f32], f32),
            [mean, rstd, w, mgh, mghx]: [&[f32]; 5],
            dx: &mut [f32],
        ) {
            let c = mean.len();
            let rows = x
                .chunks_exact(c)
                .zip(g.chunks_exact(c))
                .zip(y.chunks_exact(c));
            for (((xs, gs), ys), dxs) in rows.zip(dx.chunks_exact_mut(c)) {
                for ch in 0..c {
                    let g = upstream::<LEAKY>(gs[ch], ys[ch], slope);
                    let xh = (xs[ch] - mean[ch]) * rstd[ch];
                    dxs[ch] = rstd[ch] * (g * w[ch] - mgh[ch] - xh * mghx[ch]);
                }
            }
        }
        match leaky {
            Some(ys) => rows::<true>(x, g, ys, per_channel, dx),
            None => rows::<false>(x, g, (g, 0.0), per_channel, dx),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// The `simd_kernel!`s (the AVX2 + FMA build when the CPU has it) give their baseline
    /// build's bits: the statistics and both point-layout backward passes, with and without
    /// the fused LeakyReLU.
    #[test]
    fn kernels_give_the_baseline_bits() {
        let mut rng = SplitMix64::new(8);
        for (rows, c) in [(1, 1), (7, 5), (33, 64)] {
            let x = rng.uniform_vec(rows * c, -2.0, 3.0);
            let got = stats(&x, 1e-5);
            let want = stats::baseline(&x, 1e-5);
            assert_eq!(
                (got.0.to_bits(), got.1.to_bits()),
                (want.0.to_bits(), want.1.to_bits()),
                "stats, {rows}×{c}"
            );
            let g = rng.uniform_vec(rows * c, -1.0, 1.0);
            let y = rng.uniform_vec(rows * c, -1.0, 1.0);
            let pc: Vec<Vec<f32>> = (0..5).map(|_| rng.uniform_vec(c, 0.5, 1.5)).collect();
            let per_channel = [&pc[0][..], &pc[1], &pc[2], &pc[3], &pc[4]];
            for leaky in [None, Some((&y[..], 0.1))] {
                let (mut got, mut want) = (vec![0.0f64; 2 * c], vec![0.0f64; 2 * c]);
                point_grad_sums(&x, &g, leaky, &pc[0], &pc[1], &mut got);
                point_grad_sums::baseline(&x, &g, leaky, &pc[0], &pc[1], &mut want);
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "grad sums, {rows}×{c}");
                let (mut got, mut want) = (vec![0.0f32; rows * c], vec![0.0f32; rows * c]);
                point_grad_dx(&x, &g, leaky, per_channel, &mut got);
                point_grad_dx::baseline(&x, &g, leaky, per_channel, &mut want);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "grad dx, {rows}×{c}");
            }
        }
    }

    /// Naive GroupNorm reference in f64 for an explicit list of element sets.
    fn naive(
        x: &[f32],
        sets: &[Vec<usize>],
        chan: impl Fn(usize) -> usize,
        w: &[f32],
        b: &[f32],
    ) -> Vec<f32> {
        let mut y = crate::pool::filled(x.len(), 0.0);
        for set in sets {
            let n = set.len() as f64;
            let mean = set.iter().map(|&i| x[i] as f64).sum::<f64>() / n;
            let var = set
                .iter()
                .map(|&i| (x[i] as f64 - mean).powi(2))
                .sum::<f64>()
                / n;
            for &i in set {
                let c = chan(i);
                y[i] =
                    ((x[i] as f64 - mean) / (var + 1e-5).sqrt() * w[c] as f64 + b[c] as f64) as f32;
            }
        }
        y
    }

    #[test]
    fn group_norm_layouts_match_naive() {
        let mut rng = SplitMix64::new(3);
        let (n, c, p, groups) = (2, 6, 5, 3);
        let x = Tensor::new(&[n, c, p], rng.uniform_vec(n * c * p, -2.0, 3.0)).unwrap();
        let w = Tensor::new(&[c], rng.uniform_vec(c, 0.5, 1.5)).unwrap();
        let b = Tensor::new(&[c], rng.uniform_vec(c, -1.0, 1.0)).unwrap();
        let (y, _, _) = group_norm(
            &x,
            groups,
            &w,
            &b,
            1e-5,
            GroupLayout::Nchw,
            "gn",
            None,
            None,
        )
        .unwrap();
        let sets: Vec<Vec<usize>> = (0..n * groups)
            .map(|s| (s * 2 * p..(s + 1) * 2 * p).collect())
            .collect();
        let want = naive(x.data(), &sets, |i| (i / p) % c, w.data(), b.data());
        for (a, e) in y.data().iter().zip(&want) {
            assert!((a - e).abs() < 1e-5, "{a} vs {e}");
        }
        // Points: [N=7, C=6], 3 groups over all points.
        let xp = Tensor::new(&[7, c], rng.uniform_vec(7 * c, -2.0, 3.0)).unwrap();
        let (y, _, _) = group_norm(
            &xp,
            groups,
            &w,
            &b,
            1e-5,
            GroupLayout::Points,
            "gnp",
            None,
            None,
        )
        .unwrap();
        let sets: Vec<Vec<usize>> = (0..groups)
            .map(|g| (0..7 * c).filter(|i| (i % c) / 2 == g).collect())
            .collect();
        let want = naive(xp.data(), &sets, |i| i % c, w.data(), b.data());
        for (a, e) in y.data().iter().zip(&want) {
            assert!((a - e).abs() < 1e-5, "{a} vs {e}");
        }
        assert!(group_norm(&xp, 4, &w, &b, 1e-5, GroupLayout::Points, "gnp", None, None).is_err());
        assert!(group_norm(
            &xp,
            3,
            &b,
            &Tensor::zeros(&[5]),
            1e-5,
            GroupLayout::Points,
            "gnp",
            None,
            None
        )
        .is_err());
    }

    /// GroupNorm with the fused LeakyReLU gives the bits of GroupNorm followed by the
    /// separate activation, forward and backward, on both layouts (maps large enough for the
    /// parallel paths), for a slope > 0 and for 0.
    #[test]
    fn fused_leaky_relu_equals_the_two_ops_bit_for_bit() {
        let mut rng = SplitMix64::new(9);
        let cases = [
            (vec![2, 32, 40, 50], GroupLayout::Nchw, 8),
            (vec![3000, 48], GroupLayout::Points, 12),
        ];
        for (shape, layout, groups) in cases {
            let c = shape[1];
            let numel: usize = shape.iter().product();
            let x = Tensor::new(&shape, rng.uniform_vec(numel, -2.0, 3.0)).unwrap();
            let g = Tensor::new(&shape, rng.uniform_vec(numel, -1.0, 1.0)).unwrap();
            let w = Tensor::new(&[c], rng.uniform_vec(c, 0.5, 1.5)).unwrap();
            let b = Tensor::new(&[c], rng.uniform_vec(c, -1.0, 1.0)).unwrap();
            let (pre, mean, rstd) =
                group_norm(&x, groups, &w, &b, 1e-5, layout, "gn", None, None).unwrap();
            for slope in [0.1, 0.0] {
                let (y, m2, r2) =
                    group_norm(&x, groups, &w, &b, 1e-5, layout, "gn", Some(slope), None).unwrap();
                let want: Vec<f32> = pre.data().iter().map(|&v| leaky_relu(v, slope)).collect();
                assert_eq!(y.data(), &want[..], "{layout:?} forward");
                assert_eq!((&m2, &r2), (&mean, &rstd));
                // The activation's backward as Tape::leaky_relu's rule, from the pre-activation.
                let through: Vec<f32> = (g.data().iter().zip(pre.data()))
                    .map(|(&g, &v)| if v > 0.0 { g } else { g * slope })
                    .collect();
                let through = Tensor::new(&shape, through).unwrap();
                let want =
                    group_norm_backward(&x, &w, &through, groups, layout, &mean, &rstd, None);
                let got = group_norm_backward(
                    &x,
                    &w,
                    &g,
                    groups,
                    layout,
                    &mean,
                    &rstd,
                    Some((slope, &y)),
                );
                for (got, want) in got.iter().zip(&want) {
                    assert_eq!(
                        got.data(),
                        want.data(),
                        "{layout:?} backward, slope {slope}"
                    );
                }
            }
        }
    }

    /// GroupNorm with the residual and LeakyReLU fused gives the bits of GroupNorm, the sum and
    /// the activation as three tape ops: the output and the gradients of x, w, b and the
    /// residual, on both layouts, for a slope > 0 and for 0; a residual of another shape is
    /// refused.
    #[test]
    fn fused_residual_equals_the_three_ops_bit_for_bit() {
        use crate::{ParamStore, Tape};
        let mut rng = SplitMix64::new(10);
        for shape in [vec![2, 32, 40, 50], vec![3000, 32]] {
            let points = shape.len() == 2;
            let numel: usize = shape.iter().product();
            let mut values = |len, lo, hi| rng.uniform_vec(len, lo, hi);
            let x = Tensor::new(&shape, values(numel, -2.0, 3.0)).unwrap();
            let r = Tensor::new(&shape, values(numel, -1.5, 1.5)).unwrap();
            let g = Tensor::new(&shape, values(numel, -1.0, 1.0)).unwrap();
            let w = Tensor::new(&[32], values(32, 0.5, 1.5)).unwrap();
            let b = Tensor::new(&[32], values(32, -1.0, 1.0)).unwrap();
            for slope in [0.1, 0.0] {
                let run = |fused: bool| {
                    let mut tape = Tape::new();
                    let [xv, rv, wv, bv] = [&x, &r, &w, &b].map(|t| tape.input(t.clone()));
                    let y = match (fused, points) {
                        (true, false) => {
                            tape.group_norm_add_leaky_relu(xv, 8, wv, bv, 1e-5, rv, slope)
                        }
                        (true, true) => {
                            tape.group_norm_points_add_leaky_relu(xv, 8, wv, bv, 1e-5, rv, slope)
                        }
                        (false, _) => {
                            let n = if points {
                                tape.group_norm_points(xv, 8, wv, bv, 1e-5)
                            } else {
                                tape.group_norm(xv, 8, wv, bv, 1e-5)
                            };
                            let s = tape.add(n.unwrap(), rv).unwrap();
                            tape.leaky_relu(s, slope)
                        }
                    }
                    .unwrap();
                    let y_val = tape.value(y).clone();
                    let grads = tape
                        .backward_with(y, g.clone(), &mut ParamStore::new())
                        .unwrap();
                    let grad = |v| grads.wrt(v).expect("a gradient").data().to_vec();
                    (y_val, [grad(xv), grad(wv), grad(bv), grad(rv)])
                };
                let (want_y, want) = run(false);
                let (got_y, got) = run(true);
                assert_eq!(
                    got_y.data(),
                    want_y.data(),
                    "{shape:?} forward, slope {slope}"
                );
                let names = ["x", "w", "b", "residual"];
                for (name, (got, want)) in names.iter().zip(got.iter().zip(&want)) {
                    assert_eq!(got, want, "{shape:?} gradient of {name}, slope {slope}");
                }
            }
        }
        let mut tape = Tape::new();
        let x = tape.input(Tensor::full(&[2, 32, 4, 5], 1.0));
        let [w, b] = [(); 2].map(|_| tape.input(Tensor::full(&[32], 1.0)));
        let short = tape.input(Tensor::zeros(&[2, 32, 4, 4]));
        let err = tape.group_norm_add_leaky_relu(x, 8, w, b, 1e-5, short, 0.1);
        assert!(err
            .unwrap_err()
            .to_string()
            .contains("residual [2, 32, 4, 4]"));
    }

    #[test]
    fn layer_norm_normalises_rows() {
        let x = Tensor::new(&[2, 4], vec![1., 2., 3., 4., -1., 0., 0., 1.]).unwrap();
        let (y, m, _) =
            layer_norm(&x, &Tensor::full(&[4], 1.0), &Tensor::zeros(&[4]), 0.0).unwrap();
        assert_eq!(m, vec![2.5, 0.0]);
        let row: f32 = y.data()[..4].iter().map(|v| v * v).sum();
        assert!((row - 4.0).abs() < 1e-5);
    }
}
