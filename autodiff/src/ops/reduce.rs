//! Reductions (sum/mean over several axes, max, log-sum-exp, softmax and L2 normalisation along
//! one axis) and the axis-wise loops of their derivatives.

use super::{check_axis, split_axis, PAR_ELEMENTS};
use crate::ops::elementwise::{sum_to, CHUNK};
use crate::{Error, Tensor};
use rayon::prelude::*;

/// Output shape after reducing `axes`, with and without the kept unit axes.
fn reduced_shapes(shape: &[usize], axes: &[usize], keepdim: bool) -> (Vec<usize>, Vec<usize>) {
    let keep: Vec<usize> = shape
        .iter()
        .enumerate()
        .map(|(i, &d)| if axes.contains(&i) { 1 } else { d })
        .collect();
    let out = if keepdim {
        keep.clone()
    } else {
        shape
            .iter()
            .enumerate()
            .filter(|(i, _)| !axes.contains(i))
            .map(|(_, &d)| d)
            .collect()
    };
    (out, keep)
}

/// Sum over `axes` (empty = all), accumulated in f64. Returns the result, the keep-dim shape
/// (for the gradient) and the number of elements summed into each output.
pub(crate) fn sum(
    x: &Tensor,
    axes: &[usize],
    keepdim: bool,
    op: &'static str,
) -> Result<(Tensor, Vec<usize>, usize), Error> {
    let all: Vec<usize>;
    let axes = if axes.is_empty() {
        all = (0..x.ndim()).collect();
        &all[..]
    } else {
        axes
    };
    for (i, &a) in axes.iter().enumerate() {
        check_axis(op, a, x.ndim())?;
        if axes[..i].contains(&a) {
            return Err(Error::Invalid {
                op,
                detail: format!("axis {a} repeated in {axes:?}"),
            });
        }
    }
    let (out_shape, keep) = reduced_shapes(x.shape(), axes, keepdim);
    let count = axes.iter().map(|&a| x.shape()[a]).product();
    let y = sum_to(x, &keep).view_as(&out_shape);
    Ok((y, keep, count))
}

/// Adjoint of `max`: each output gradient goes to its argmax.
pub(crate) fn max_backward(g: &Tensor, argmax: &[usize], shape: &[usize]) -> Tensor {
    let mut dx = Tensor::zeros(shape);
    let d = dx.data_mut();
    for (&at, &gv) in argmax.iter().zip(g.data()) {
        d[at] += gv;
    }
    dx
}

fn axis_output_shape(shape: &[usize], axis: usize, keepdim: bool) -> Vec<usize> {
    reduced_shapes(shape, &[axis], keepdim).0
}

/// Lanes of the axis-wise loops: each pass over the reduced axis k handles up to this many
/// adjacent inner positions, so a reduction over a leading axis reads contiguous runs and keeps
/// its running values in registers (and a last-axis reduction is the case of one lane).
const LANES: usize = 16;

/// Calls `f(o, block)` for every outer index o of a `(outer, n, inner)` split, `dst` being cut
/// into `out_block` elements per outer index; several outer indices per task, in parallel when
/// the input is large. Each block depends on its outer index only, so the split never changes
/// a bit.
fn per_outer<T: Send>(
    dst: &mut [T],
    out_block: usize,
    in_block: usize,
    f: impl Fn(usize, &mut [T]) + Sync,
) {
    if out_block == 0 {
        return;
    }
    let group = (CHUNK / in_block.max(1)).max(1);
    let task = |(t, d): (usize, &mut [T])| {
        for (j, b) in d.chunks_mut(out_block).enumerate() {
            f(t * group + j, b);
        }
    };
    let outer = dst.len() / out_block;
    if outer > 1 && outer * in_block >= PAR_ELEMENTS {
        dst.par_chunks_mut(group * out_block)
            .enumerate()
            .for_each(task);
    } else {
        dst.chunks_mut(group * out_block).enumerate().for_each(task);
    }
}

/// `(i0, width)` of the lane groups covering `inner` positions.
fn lane_groups(inner: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..inner)
        .step_by(LANES)
        .map(move |i0| (i0, LANES.min(inner - i0)))
}

/// Maximum along `axis` and, per output element, the flat index of the first maximum.
pub(crate) fn max(x: &Tensor, axis: usize, keepdim: bool) -> Result<(Tensor, Vec<usize>), Error> {
    check_axis("max", axis, x.ndim())?;
    let (outer, n, inner) = split_axis(x.shape(), axis);
    if n == 0 {
        return Err(Error::Shape {
            op: "max",
            detail: format!("empty axis {axis} of {:?}", x.shape()),
        });
    }
    let d = x.data();
    let mut arg = vec![0usize; outer * inner];
    per_outer(&mut arg, inner, n * inner, |o, args| {
        let base = o * n * inner;
        for (i0, w) in lane_groups(inner) {
            let best = &mut args[i0..i0 + w];
            best.iter_mut()
                .enumerate()
                .for_each(|(j, b)| *b = base + i0 + j);
            for k in 1..n {
                let row = base + k * inner + i0;
                for (j, b) in best.iter_mut().enumerate() {
                    if d[row + j] > d[*b] {
                        *b = row + j;
                    }
                }
            }
        }
    });
    let vals = arg.iter().map(|&a| d[a]).collect();
    Ok((
        Tensor::from_parts(axis_output_shape(x.shape(), axis, keepdim), vals),
        arg,
    ))
}

/// `log Σ exp` along `axis`: m + log Σ exp(x − m) with m the maximum; −inf rows stay −inf.
/// The exponentials are [`exp_nonpositive`]'s (x − m ≤ 0), summed in f64.
pub(crate) fn logsumexp(x: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor, Error> {
    check_axis("logsumexp", axis, x.ndim())?;
    let (outer, n, inner) = split_axis(x.shape(), axis);
    let d = x.data();
    let mut out = crate::pool::overwritten(outer * inner);
    if inner == 1 {
        // The last axis: each slice is one contiguous row, reduced in lanes.
        per_outer(&mut out, 1, n, |o, dst| {
            dst[0] = lse_row(&d[o * n..(o + 1) * n]);
        });
        return Ok(Tensor::from_parts(
            axis_output_shape(x.shape(), axis, keepdim),
            out,
        ));
    }
    // One task per lane group of one outer slice (a column block of a matrix reduced along its
    // rows), so that a single slice, the loss's [R, C] along axis 0, still uses every thread.
    let group = |(t, dst): (usize, &mut [f32])| {
        let (o, i0) = (t / inner.div_ceil(LANES), t % inner.div_ceil(LANES) * LANES);
        let slice = &d[o * n * inner..(o + 1) * n * inner];
        lse_columns(slice, inner, i0, dst);
    };
    // Lane groups never straddle two outer slices: each slice's groups are cut on their own.
    let groups = out
        .chunks_mut(inner.max(1))
        .flat_map(|slice| slice.chunks_mut(LANES));
    if x.numel() >= PAR_ELEMENTS {
        groups
            .collect::<Vec<_>>()
            .into_par_iter()
            .enumerate()
            .for_each(group);
    } else {
        groups.enumerate().for_each(group);
    }
    Ok(Tensor::from_parts(
        axis_output_shape(x.shape(), axis, keepdim),
        out,
    ))
}

/// m + ln Σ exp(x − m) from the maximum m and the f64 sum (−inf for an all −inf slice).
#[inline(always)]
fn lse_finish(m: f32, s: f64) -> f32 {
    if m == f32::NEG_INFINITY {
        m
    } else {
        m + s.ln() as f32
    }
}

crate::simd_kernel! {
    /// logsumexp of one contiguous row; a `simd_kernel!` (the lane exponential is compute-bound).
    fn lse_row(row: &[f32]) -> f32 {
        let m = lane_max(row);
        lse_finish(
            m,
            lane_sum_with::<f64, 8>(row, |v| exp_nonpositive(v - m) as f64),
        )
    }
}

crate::simd_kernel! {
    /// logsumexp down the rows of the `[n, inner]` slice `d` for the `dst.len()` ≤ LANES columns
    /// from `i0` on; a `simd_kernel!` as [`lse_row`].
    fn lse_columns(d: &[f32], inner: usize, i0: usize, dst: &mut [f32]) {
        let (n, w) = (d.len() / inner, dst.len());
        let mut m = [f32::NEG_INFINITY; LANES];
        for k in 0..n {
            let row = &d[k * inner + i0..][..w];
            m.iter_mut().zip(row).for_each(|(m, &v)| *m = m.max(v));
        }
        let mut s = [0.0f64; LANES];
        for k in 0..n {
            let row = &d[k * inner + i0..][..w];
            for ((s, &m), &v) in s.iter_mut().zip(&m).zip(row) {
                *s += exp_nonpositive(v - m) as f64;
            }
        }
        for (j, o) in dst.iter_mut().enumerate() {
            *o = lse_finish(m[j], s[j]);
        }
    }
}

/// d logsumexp: g · exp(x − lse), broadcast along `axis`, by contiguous rows ([`lse_grad_row`]).
pub(crate) fn logsumexp_backward(x: &Tensor, lse: &Tensor, g: &Tensor, axis: usize) -> Tensor {
    let (_, n, inner) = split_axis(x.shape(), axis);
    let (d, l, gd) = (x.data(), lse.data(), g.data());
    let mut dx = crate::pool::overwritten(x.numel());
    // dx = g · e^(x − lse) (x − lse ≤ 0: lse is the max plus the log of a sum ≥ 1). Pieces of
    // about CHUNK values: along the last axis whole rows of n (one lse each), else rows of
    // `inner` values (row r of slice r / n, whose lse and g are `inner` contiguous values).
    let (row, params) = if inner == 1 { (n, 1) } else { (inner, inner) };
    let per = (CHUNK / row.max(1)).max(1);
    let task = |(t, dst): (usize, &mut [f32])| {
        for (i, out) in dst.chunks_exact_mut(row).enumerate() {
            let r = t * per + i;
            let o = if inner == 1 { r } else { r / n };
            let at = o * params..(o + 1) * params;
            let (x, l, g) = (&d[r * row..(r + 1) * row], &l[at.clone()], &gd[at]);
            lse_grad_row(out, x, l, g);
        }
    };
    if row > 0 {
        if dx.len() >= PAR_ELEMENTS {
            dx.par_chunks_mut(per * row).enumerate().for_each(task);
        } else {
            dx.chunks_mut(per * row).enumerate().for_each(task);
        }
    }
    Tensor::from_parts(x.shape().to_vec(), dx)
}

crate::simd_kernel! {
    /// One row of [`logsumexp_backward`]: `out = g · e^(x − l)` (0 where l = −∞, an all −∞ slice),
    /// with `l`, `g` one value for the whole row or one per element; on the lane exponential
    /// ([`exp_nonpositive`], not libm's `expf`), a `simd_kernel!`.
    fn lse_grad_row(out: &mut [f32], x: &[f32], l: &[f32], g: &[f32]) {
        let term = |x: f32, l: f32, g: f32| {
            let e = exp_nonpositive(x - l);
            if l == f32::NEG_INFINITY {
                0.0
            } else {
                g * e
            }
        };
        if let ([l], [g]) = (l, g) {
            out.iter_mut()
                .zip(x)
                .for_each(|(o, &x)| *o = term(x, *l, *g));
        } else {
            let params = l.iter().zip(g);
            out.iter_mut()
                .zip(x.iter().zip(params))
                .for_each(|(o, (&x, (&l, &g)))| *o = term(x, l, g));
        }
    }
}

/// Accumulators of the lane reductions: independent chains the compiler keeps in vector
/// registers; the order of the additions is fixed by the length alone.
const ACC: usize = 16;

/// max of `v` (−∞ if empty; NaNs ignored, as `f32::max` does).
#[inline(always)]
pub(crate) fn lane_max(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; ACC];
    let chunks = v.chunks_exact(ACC);
    let tail = chunks.remainder();
    for c in chunks {
        acc.iter_mut().zip(c).for_each(|(a, &x)| *a = a.max(x));
    }
    tail.iter()
        .chain(&acc)
        .fold(f32::NEG_INFINITY, |m, &x| m.max(x))
}

/// Σ f(v[i]) in `ACC` interleaved partial sums, then the tail, then the partials in order.
#[inline(always)]
pub(crate) fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    lane_sum_with::<f32, ACC>(v, f)
}

/// Σ f(v[i]) in `N` interleaved partial sums of type `T`, then the tail, then the partials in
/// order (the norms' statistics sum in f64).
#[inline(always)]
pub(crate) fn lane_sum_with<T, const N: usize>(v: &[f32], f: impl Fn(f32) -> T) -> T
where
    T: Copy + Default + std::ops::Add<Output = T>,
{
    let mut acc = [T::default(); N];
    let chunks = v.chunks_exact(N);
    let tail = chunks.remainder();
    for c in chunks {
        acc.iter_mut().zip(c).for_each(|(a, &x)| *a = *a + f(x));
    }
    tail.iter()
        .map(|&x| f(x))
        .chain(acc)
        .fold(T::default(), |s, x| s + x)
}

/// Σ a[i]·b[i] in the order of [`lane_sum`].
#[inline(always)]
pub(crate) fn lane_dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; ACC];
    let (ca, cb) = (a.chunks_exact(ACC), b.chunks_exact(ACC));
    let tail = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y);
    for (x, y) in ca.zip(cb) {
        for i in 0..ACC {
            acc[i] += x[i] * y[i];
        }
    }
    tail.chain(acc).fold(0.0, |s, x| s + x)
}

/// eˣ for x ≤ 0 (softmax's shifted scores) in straight-line arithmetic the compiler vectorises:
/// Cody–Waite reduction x = n·ln 2 + r, |r| ≤ ln 2 / 2, Cephes' degree-7 polynomial for eʳ (within
/// 2 ulp of the correctly rounded value, tested), 2ⁿ built in the exponent bits. Below −87 (e⁻⁸⁷ ≈
/// 1.6e−38, the edge of f32's normal range) it returns 0; NaN stays NaN. Not for x > 0.
#[inline(always)]
#[allow(clippy::excessive_precision)] // Cephes' coefficients as published
pub(crate) fn exp_nonpositive(x: f32) -> f32 {
    // Adding 1.5·2²³ rounds to an integer held in the low mantissa bits.
    const SHIFTER: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_359_375;
    const LN2_LO: f32 = -2.121_944_40e-4;
    let xc = if x < -87.0 { -87.0 } else { x };
    let t = xc * std::f32::consts::LOG2_E + SHIFTER;
    let n = t - SHIFTER;
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    let p = (((((1.987_569_150_0e-4 * r + 1.398_199_950_7e-3) * r + 8.333_451_907_3e-3) * r
        + 4.166_579_589_4e-2)
        * r
        + 1.666_666_545_9e-1)
        * r
        + 5.000_000_120_1e-1)
        * (r * r)
        + r
        + 1.0;
    // n ∈ [−126, 0]: its two's complement sits in t's low bits; (n + 127) is 2ⁿ's exponent.
    let n_bits = t.to_bits().wrapping_sub(SHIFTER.to_bits());
    let y = p * f32::from_bits(n_bits.wrapping_add(127) << 23);
    if x < -87.0 {
        0.0
    } else {
        y
    }
}

crate::simd_kernel! {
    /// Softmax of each `n`-long row of `p`, in place: max, exponentials ([`exp_nonpositive`]) and
    /// sum in vector lanes; a `simd_kernel!` (its exponentials are compute-bound).
    pub(crate) fn softmax_rows(p: &mut [f32], n: usize) {
        for row in p.chunks_exact_mut(n) {
            let m = lane_max(row);
            row.iter_mut().for_each(|x| *x = exp_nonpositive(*x - m));
            let inv = 1.0 / lane_sum(row, |x| x);
            row.iter_mut().for_each(|x| *x *= inv);
        }
    }
}

/// Softmax along `axis`.
pub(crate) fn softmax(x: &Tensor, axis: usize) -> Result<Tensor, Error> {
    check_axis("softmax", axis, x.ndim())?;
    let (_, n, inner) = split_axis(x.shape(), axis);
    let d = x.data();
    let mut y = crate::pool::overwritten(x.numel());
    if inner == 1 {
        // The last axis: each slice is one contiguous row (a scalar libm exp and one serial sum
        // had made softmax a tenth of the cpu preset's forward).
        per_outer(&mut y, n, n, |o, dst| {
            dst.copy_from_slice(&d[o * n..(o + 1) * n]);
            softmax_rows(dst, n);
        });
        return Ok(Tensor::from_parts(x.shape().to_vec(), y));
    }
    per_outer(&mut y, n * inner, n * inner, |o, dst| {
        let src = &d[o * n * inner..(o + 1) * n * inner];
        for (i0, w) in lane_groups(inner) {
            let mut m = [f32::NEG_INFINITY; LANES];
            for k in 0..n {
                let row = &src[k * inner + i0..][..w];
                m.iter_mut().zip(row).for_each(|(m, &v)| *m = m.max(v));
            }
            let mut s = [0.0f32; LANES];
            for k in 0..n {
                let at = k * inner + i0;
                for j in 0..w {
                    let e = (src[at + j] - m[j]).exp();
                    dst[at + j] = e;
                    s[j] += e;
                }
            }
            for k in 0..n {
                let at = k * inner + i0;
                for j in 0..w {
                    dst[at + j] *= 1.0 / s[j];
                }
            }
        }
    });
    Ok(Tensor::from_parts(x.shape().to_vec(), y))
}

/// d softmax: y ⊙ (g − Σ g⊙y) along `axis`.
pub(crate) fn softmax_backward(y: &Tensor, g: &Tensor, axis: usize) -> Tensor {
    let (_, n, inner) = split_axis(y.shape(), axis);
    let (yd, gd) = (y.data(), g.data());
    let mut dx = crate::pool::overwritten(y.numel());
    if inner == 1 {
        per_outer(&mut dx, n, n, |o, dst| {
            let (yr, gr) = (&yd[o * n..(o + 1) * n], &gd[o * n..(o + 1) * n]);
            let dot = lane_dot(yr, gr);
            for ((d, &y), &g) in dst.iter_mut().zip(yr).zip(gr) {
                *d = y * (g - dot);
            }
        });
        return Tensor::from_parts(y.shape().to_vec(), dx);
    }
    per_outer(&mut dx, n * inner, n * inner, |o, dst| {
        let base = o * n * inner;
        for (i0, w) in lane_groups(inner) {
            let mut dot = [0.0f32; LANES];
            for k in 0..n {
                let at = base + k * inner + i0;
                for j in 0..w {
                    dot[j] += gd[at + j] * yd[at + j];
                }
            }
            for k in 0..n {
                let at = k * inner + i0;
                for j in 0..w {
                    dst[at + j] = yd[base + at + j] * (gd[base + at + j] - dot[j]);
                }
            }
        }
    });
    Tensor::from_parts(y.shape().to_vec(), dx)
}

/// ‖v‖ accumulated in f64 over 8 interleaved partial sums (fixed order).
fn row_norm(v: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = v.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        acc.iter_mut()
            .zip(c)
            .for_each(|(a, &x)| *a += (x as f64) * (x as f64));
    }
    let tail = tail.iter().map(|&x| (x as f64) * (x as f64));
    tail.chain(acc).fold(0.0, |s, x| s + x).sqrt()
}

/// Per-slice Euclidean norms along `axis`, laid out as (outer, inner).
fn norms(x: &Tensor, axis: usize) -> Vec<f32> {
    let (outer, n, inner) = split_axis(x.shape(), axis);
    let d = x.data();
    let mut out = vec![0.0; outer * inner];
    if inner == 1 {
        per_outer(&mut out, 1, n, |o, dst| {
            dst[0] = row_norm(&d[o * n..(o + 1) * n]) as f32;
        });
        return out;
    }
    per_outer(&mut out, inner, n * inner, |o, dst| {
        let base = o * n * inner;
        for (i0, w) in lane_groups(inner) {
            let mut s = [0.0f64; LANES];
            for k in 0..n {
                let row = &d[base + k * inner + i0..][..w];
                s.iter_mut()
                    .zip(row)
                    .for_each(|(s, &v)| *s += (v as f64).powi(2));
            }
            for (o, s) in dst[i0..i0 + w].iter_mut().zip(s) {
                *o = s.sqrt() as f32;
            }
        }
    });
    out
}

/// `x / max(‖x‖, eps)` along `axis`.
pub(crate) fn l2_normalize(x: &Tensor, axis: usize, eps: f32) -> Result<Tensor, Error> {
    check_axis("l2_normalize", axis, x.ndim())?;
    let (_, n, inner) = split_axis(x.shape(), axis);
    let d = x.data();
    let mut y = crate::pool::overwritten(x.numel());
    if inner == 1 {
        // Rows (feature vectors): the norm in f64 lanes, one reciprocal per row.
        per_outer(&mut y, n, n, |o, dst| {
            let src = &d[o * n..(o + 1) * n];
            let inv = 1.0 / (row_norm(src) as f32).max(eps);
            dst.iter_mut().zip(src).for_each(|(o, &v)| *o = v * inv);
        });
        return Ok(Tensor::from_parts(x.shape().to_vec(), y));
    }
    let nrm = norms(x, axis);
    per_outer(&mut y, n * inner, n * inner, |o, dst| {
        let src = &d[o * n * inner..(o + 1) * n * inner];
        for k in 0..n {
            for i in 0..inner {
                let inv = 1.0 / nrm[o * inner + i].max(eps);
                dst[k * inner + i] = src[k * inner + i] * inv;
            }
        }
    });
    Ok(Tensor::from_parts(x.shape().to_vec(), y))
}

/// d normalize: (g − y·⟨y, g⟩)/‖x‖ where ‖x‖ > eps, else g/eps (the clamp is constant there).
pub(crate) fn l2_normalize_backward(
    x: &Tensor,
    y: &Tensor,
    g: &Tensor,
    axis: usize,
    eps: f32,
) -> Tensor {
    let (_, n, inner) = split_axis(x.shape(), axis);
    let nrm = norms(x, axis);
    let (yd, gd) = (y.data(), g.data());
    let mut dx = crate::pool::overwritten(x.numel());
    per_outer(&mut dx, n * inner, n * inner, |o, dst| {
        let base = o * n * inner;
        for (i0, w) in lane_groups(inner) {
            let mut dot = [0.0f32; LANES];
            for k in 0..n {
                let at = base + k * inner + i0;
                for j in 0..w {
                    dot[j] += yd[at + j] * gd[at + j];
                }
            }
            for k in 0..n {
                let at = k * inner + i0;
                for j in 0..w {
                    let r = nrm[o * inner + i0 + j];
                    let (gv, yv) = (gd[base + at + j], yd[base + at + j]);
                    dst[at + j] = if r > eps {
                        (gv - yv * dot[j]) / r
                    } else {
                        gv / eps
                    };
                }
            }
        }
    });
    Tensor::from_parts(x.shape().to_vec(), dx)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `simd_kernel!`s (the AVX2 + FMA build when the CPU has it) give their baseline
    /// build's bits: softmax rows, logsumexp along rows and down columns, and its backward.
    #[test]
    fn kernels_give_the_baseline_bits() {
        let mut rng = crate::rng::SplitMix64::new(21);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for n in [1, 7, 16, 33, 768] {
            let x = Tensor::uniform(&[5, n], -30.0, 30.0, &mut rng);
            let (mut got, mut want) = (x.data().to_vec(), x.data().to_vec());
            softmax_rows(&mut got, n);
            softmax_rows::baseline(&mut want, n);
            assert_eq!(bits(&got), bits(&want), "softmax rows, n {n}");
            let row = x.data();
            let (got, want) = (lse_row(row), lse_row::baseline(row));
            assert_eq!(got.to_bits(), want.to_bits(), "logsumexp row, n {n}");
            for inner in [1, 3, LANES] {
                let d = &row[..row.len() / inner * inner];
                let (mut got, mut want) = ([0.0f32; LANES], [0.0f32; LANES]);
                lse_columns(d, inner, 0, &mut got[..inner]);
                lse_columns::baseline(d, inner, 0, &mut want[..inner]);
                assert_eq!(bits(&got), bits(&want), "logsumexp columns, n {n}");
            }
            let g = rng.uniform_vec(5 * n, -1.0, 1.0);
            let l: Vec<f32> = (0..5 * n)
                .map(|i| lse_row(&row[i / n * n..][..n]))
                .collect();
            let (x, l1, g1) = (&row[..n], &l[..1], &g[..1]);
            let (mut got, mut want) = (vec![0.0; n], vec![0.0; n]);
            lse_grad_row(&mut got, x, l1, g1);
            lse_grad_row::baseline(&mut want, x, l1, g1);
            assert_eq!(
                bits(&got),
                bits(&want),
                "logsumexp backward, one lse, n {n}"
            );
            let (x, l, g) = (row, &l[..], &g[..]);
            let (mut got, mut want) = (vec![0.0; 5 * n], vec![0.0; 5 * n]);
            lse_grad_row(&mut got, x, l, g);
            lse_grad_row::baseline(&mut want, x, l, g);
            assert_eq!(bits(&got), bits(&want), "logsumexp backward, n {n}");
        }
    }

    #[test]
    fn exp_nonpositive_within_two_ulp() {
        // Every 997th f32 in [−87, 0] (about 1.1 M values) and +0 against the correctly rounded e^x
        // (f64 exp, one rounding): at most 2 ulp, the bound the polynomial is documented with.
        // Negative f32s are the bit patterns from −0 (1 << 31) up to −87.
        let (zero, lo) = ((-0.0f32).to_bits(), (-87.0f32).to_bits());
        let mut worst = 0u32;
        for bits in (zero..=lo).step_by(997).chain([lo, 0]) {
            let x = f32::from_bits(bits);
            let (got, want) = (exp_nonpositive(x), (x as f64).exp() as f32);
            worst = worst.max(got.to_bits().abs_diff(want.to_bits()));
        }
        assert!(worst <= 2, "{worst} ulp");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-87.5), 0.0);
        assert_eq!(exp_nonpositive(f32::NEG_INFINITY), 0.0);
        assert!(exp_nonpositive(f32::NAN).is_nan());
    }

    #[test]
    fn lane_reductions_match_plain_loops() {
        // Lengths around the lane count exercise the tail; sums of small integers are exact in
        // any order, so the results must be equal.
        for len in [0, 1, 15, 16, 17, 40, 768] {
            let v: Vec<f32> = (0..len).map(|i| ((i * 7) % 13) as f32 - 6.0).collect();
            let w: Vec<f32> = (0..len).map(|i| ((i * 5) % 11) as f32).collect();
            let max = v.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
            assert_eq!(lane_max(&v), max);
            assert_eq!(
                lane_sum(&v, |x| 2.0 * x),
                v.iter().map(|x| 2.0 * x).sum::<f32>()
            );
            let dot: f32 = v.iter().zip(&w).map(|(a, b)| a * b).sum();
            assert_eq!(lane_dot(&v, &w), dot);
            let norm = v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
            assert_eq!(row_norm(&v), norm);
        }
    }

    fn t(shape: &[usize], v: &[f32]) -> Tensor {
        Tensor::new(shape, v.to_vec()).unwrap()
    }

    #[test]
    fn sum_over_axes_and_keepdim() {
        let x = t(&[2, 3], &[1., 2., 3., 4., 5., 6.]);
        let (y, keep, n) = sum(&x, &[1], false, "sum").unwrap();
        assert_eq!(
            (y.shape(), y.data(), &keep[..], n),
            (&[2][..], &[6., 15.][..], &[2, 1][..], 3)
        );
        let (y, _, _) = sum(&x, &[0], true, "sum").unwrap();
        assert_eq!((y.shape(), y.data()), (&[1, 3][..], &[5., 7., 9.][..]));
        let (y, _, n) = sum(&x, &[], false, "sum").unwrap();
        assert_eq!((y.shape(), y.data(), n), (&[][..], &[21.][..], 6));
        assert!(sum(&x, &[2], false, "sum").is_err());
        assert!(sum(&x, &[1, 1], false, "sum").is_err());
    }

    #[test]
    fn max_takes_first_argmax() {
        let x = t(&[2, 3], &[1., 7., 7., 2., 0., 2.]);
        let (y, arg) = max(&x, 1, false).unwrap();
        assert_eq!((y.data(), &arg[..]), (&[7., 2.][..], &[1, 3][..]));
        let (y, arg) = max(&x, 0, true).unwrap();
        assert_eq!(
            (y.shape(), y.data(), &arg[..]),
            (&[1, 3][..], &[2., 7., 7.][..], &[3, 1, 2][..])
        );
    }

    #[test]
    fn logsumexp_and_softmax_are_stable() {
        let x = t(&[1, 3], &[1000., 1000., f32::NEG_INFINITY]);
        let l = logsumexp(&x, 1, false).unwrap();
        assert!((l.data()[0] - (1000. + 2f32.ln())).abs() < 1e-3);
        let s = softmax(&x, 1).unwrap();
        assert_eq!(s.data(), &[0.5, 0.5, 0.0]);
        let ninf = t(&[2], &[f32::NEG_INFINITY; 2]);
        assert_eq!(
            logsumexp(&ninf, 0, false).unwrap().data(),
            &[f32::NEG_INFINITY]
        );
    }

    #[test]
    fn l2_normalize_clamps_small_norms() {
        let x = t(&[2, 2], &[3., 4., 0., 0.]);
        let y = l2_normalize(&x, 1, 1e-12).unwrap();
        assert_eq!(y.data(), &[0.6, 0.8, 0., 0.]);
    }
}
