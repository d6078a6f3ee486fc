//! Element-wise maps and NumPy-broadcast binary ops, plus the broadcast-undoing reduction
//! (`sum_to`, also the kernel of sum/mean) and the broadcast (`expand`) their gradients need.
//! The broadcasts the model uses (row vector, column, scalar) run over contiguous runs; others
//! walk strides.

use super::{strides, Offsets, PAR_ELEMENTS};
use crate::{Error, Tensor};
use rayon::prelude::*;

/// Length of the pieces parallel element-wise loops are cut into: fixed, so which elements
/// share a task (and the order of any sum) never depends on the thread count.
pub(crate) const CHUNK: usize = PAR_ELEMENTS / 4;

/// `f` applied to every element (in parallel for large tensors).
pub(crate) fn map(x: &Tensor, f: impl Fn(f32) -> f32 + Sync) -> Tensor {
    let src = x.data();
    let mut out = crate::pool::overwritten(src.len());
    if src.len() >= PAR_ELEMENTS {
        out.par_chunks_mut(CHUNK)
            .zip(src.par_chunks(CHUNK))
            .for_each(|(o, s)| o.iter_mut().zip(s).for_each(|(o, &s)| *o = f(s)));
    } else {
        out.iter_mut().zip(src).for_each(|(o, &s)| *o = f(s));
    }
    Tensor::from_parts(x.shape().to_vec(), out)
}

/// LeakyReLU: v above 0, v · slope otherwise (so f'(0) = slope).
#[inline(always)]
pub(crate) fn leaky_relu(v: f32, slope: f32) -> f32 {
    if v > 0.0 {
        v
    } else {
        v * slope
    }
}

/// LeakyReLU's backward: g where the input x was above 0, g · slope otherwise. Written as a
/// product with a selected factor (g · 1 is g, so the same bits as the two branches): as a
/// branch it was compiled as one, and on a feature map's irregular signs the mispredictions
/// dominated the pass (docs/performance.md).
#[inline(always)]
pub(crate) fn leaky_relu_grad(g: f32, x: f32, slope: f32) -> f32 {
    g * if x > 0.0 { 1.0 } else { slope }
}

/// `f(a_i, b_i)` for two equally long buffers (in parallel for large ones).
pub(crate) fn zip_map(
    shape: &[usize],
    a: &[f32],
    b: &[f32],
    f: impl Fn(f32, f32) -> f32 + Sync,
) -> Tensor {
    debug_assert_eq!(a.len(), b.len());
    let mut out = crate::pool::overwritten(a.len());
    if a.len() >= PAR_ELEMENTS {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(|(o, (a, b))| {
                o.iter_mut()
                    .zip(a.iter().zip(b))
                    .for_each(|(o, (&a, &b))| *o = f(a, b))
            });
    } else {
        out.iter_mut()
            .zip(a.iter().zip(b))
            .for_each(|(o, (&a, &b))| *o = f(a, b));
    }
    Tensor::from_parts(shape.to_vec(), out)
}

/// NumPy broadcast of two shapes (align right; each axis equal or 1).
pub(crate) fn broadcast_shape(
    op: &'static str,
    a: &[usize],
    b: &[usize],
) -> Result<Vec<usize>, Error> {
    let n = a.len().max(b.len());
    let mut out = vec![0; n];
    for i in 0..n {
        let da = if i + a.len() >= n {
            a[i + a.len() - n]
        } else {
            1
        };
        let db = if i + b.len() >= n {
            b[i + b.len() - n]
        } else {
            1
        };
        out[i] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => {
                return Err(Error::Shape {
                    op,
                    detail: format!("cannot broadcast {a:?} with {b:?}"),
                })
            }
        };
    }
    Ok(out)
}

/// Strides that read a tensor of shape `from` at every position of the broadcast shape `to`.
pub(crate) fn broadcast_strides(from: &[usize], to: &[usize]) -> Vec<usize> {
    let s = strides(from);
    let pad = to.len() - from.len();
    (0..to.len())
        .map(|i| {
            if i < pad || from[i - pad] == 1 {
                0
            } else {
                s[i - pad]
            }
        })
        .collect()
}

/// How an operand of shape `from` is read at the positions of the broadcast shape `to`, for
/// the common cases that have a contiguous loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Pattern {
    /// Same element count: read position i at i.
    Full,
    /// Leading broadcast axes only (a row vector `[C]` over `[N, C]`): position i reads
    /// element `i % len`.
    Inner(usize),
    /// Trailing broadcast axes only (a column `[N, 1]` over `[N, C]`, or a scalar): position i
    /// reads element `i / run`.
    Outer(usize),
    /// Broadcast axes on both sides of a kept one: the strided `Offsets` walk.
    General,
}

impl Pattern {
    /// The pattern of `from` (right-aligned, axes equal or 1) read at every position of `to`.
    pub(crate) fn of(from: &[usize], to: &[usize]) -> Pattern {
        let n: usize = from.iter().product();
        let total: usize = to.iter().product();
        if n == total {
            return Pattern::Full;
        }
        let pad = to.len() - from.len();
        let kept = |i: usize| i >= pad && from[i - pad] == to[i];
        // Is the operand's extent exactly an inner suffix or an outer prefix of `to`?
        let first_kept = (0..to.len()).find(|&i| kept(i) && to[i] != 1);
        let last_kept = (0..to.len()).rev().find(|&i| kept(i) && to[i] != 1);
        let (Some(lo), Some(hi)) = (first_kept, last_kept) else {
            return Pattern::Outer(total.max(1)); // a scalar (or only unit axes)
        };
        let is_broadcast = |i: usize| !kept(i) && to[i] != 1;
        let suffix = (lo..to.len()).all(|i| !is_broadcast(i));
        let prefix = (0..=hi).all(|i| !is_broadcast(i));
        if suffix {
            Pattern::Inner(n.max(1))
        } else if prefix {
            Pattern::Outer(total / n.max(1))
        } else {
            Pattern::General
        }
    }
}

/// Where a run of broadcast positions reads its operand.
#[derive(Clone, Copy)]
enum Read {
    /// From this offset on, one element per position.
    From(usize),
    /// This one element for the whole run.
    Value(usize),
}

/// Splits positions `start..start + len` into runs over which `pat` (not `General`) reads the
/// operand contiguously or as one value, calling `run(offset in the range, run length, read)`.
fn runs(pat: Pattern, start: usize, len: usize, mut run: impl FnMut(usize, usize, Read)) {
    let mut done = 0;
    while done < len {
        let i = start + done;
        let (n, read) = match pat {
            Pattern::Full => (len - done, Read::From(i)),
            Pattern::Inner(l) => ((l - i % l).min(len - done), Read::From(i % l)),
            Pattern::Outer(r) => ((r - i % r).min(len - done), Read::Value(i / r)),
            Pattern::General => unreachable!("general broadcasts walk offsets"),
        };
        run(done, n, read);
        done += n;
    }
}

/// `f(a, b)` element-wise with NumPy broadcasting. When one operand has the output's shape and
/// the other is a row, column or scalar broadcast (the model's biases, scales and masks), the
/// loop runs over contiguous runs in fixed chunks, in parallel for large outputs.
pub(crate) fn binary(
    op: &'static str,
    a: &Tensor,
    b: &Tensor,
    f: impl Fn(f32, f32) -> f32 + Sync,
) -> Result<Tensor, Error> {
    if a.shape() == b.shape() {
        return Ok(zip_map(a.shape(), a.data(), b.data(), f));
    }
    let shape = broadcast_shape(op, a.shape(), b.shape())?;
    let total: usize = shape.iter().product();
    let (pa, pb) = (
        Pattern::of(a.shape(), &shape),
        Pattern::of(b.shape(), &shape),
    );
    let (ad, bd) = (a.data(), b.data());
    let mut out = crate::pool::overwritten(total);
    // `full` is read at every position, `other` through its pattern; `swap` restores (a, b).
    let mut fast = |full: &[f32], other: &[f32], pat: Pattern, swap: bool| {
        let piece = |(c, o): (usize, &mut [f32])| {
            let start = c * CHUNK;
            runs(pat, start, o.len(), |at, n, read| {
                let (dst, src) = (&mut o[at..at + n], &full[start + at..start + at + n]);
                match read {
                    Read::From(off) => {
                        let oth = &other[off..off + n];
                        for ((d, &p), &q) in dst.iter_mut().zip(src).zip(oth) {
                            *d = if swap { f(q, p) } else { f(p, q) };
                        }
                    }
                    Read::Value(k) => {
                        let q = other[k];
                        for (d, &p) in dst.iter_mut().zip(src) {
                            *d = if swap { f(q, p) } else { f(p, q) };
                        }
                    }
                }
            });
        };
        if total >= PAR_ELEMENTS {
            out.par_chunks_mut(CHUNK).enumerate().for_each(piece);
        } else {
            out.chunks_mut(CHUNK).enumerate().for_each(piece);
        }
    };
    match (pa, pb) {
        (Pattern::Full, p) if p != Pattern::General => fast(ad, bd, p, false),
        (p, Pattern::Full) if p != Pattern::General => fast(bd, ad, p, true),
        _ => {
            let oa = Offsets::new(&shape, &broadcast_strides(a.shape(), &shape));
            let ob = Offsets::new(&shape, &broadcast_strides(b.shape(), &shape));
            for ((o, i), j) in out.iter_mut().zip(oa).zip(ob) {
                *o = f(ad[i], bd[j]);
            }
        }
    }
    Ok(Tensor::from_parts(shape, out))
}

/// `src` (of shape `from`) broadcast to `to`, times `scale`: the gradient of sum and mean.
pub(crate) fn expand(src: &Tensor, from: &[usize], to: &[usize], scale: f32) -> Tensor {
    let total: usize = to.iter().product();
    let sd = src.data();
    let pat = Pattern::of(from, to);
    let mut out = crate::pool::overwritten(total);
    if pat == Pattern::General {
        let walk = Offsets::new(to, &broadcast_strides(from, to));
        for (o, i) in out.iter_mut().zip(walk) {
            *o = sd[i] * scale;
        }
    } else {
        let piece = |(c, o): (usize, &mut [f32])| {
            runs(pat, c * CHUNK, o.len(), |at, n, read| {
                let dst = &mut o[at..at + n];
                match read {
                    Read::From(off) => {
                        for (d, &s) in dst.iter_mut().zip(&sd[off..off + n]) {
                            *d = s * scale;
                        }
                    }
                    Read::Value(k) => dst.fill(sd[k] * scale),
                }
            });
        };
        if total >= PAR_ELEMENTS {
            out.par_chunks_mut(CHUNK).enumerate().for_each(piece);
        } else {
            out.chunks_mut(CHUNK).enumerate().for_each(piece);
        }
    }
    Tensor::from_parts(to.to_vec(), out)
}

/// Sums `x` down to `shape` (right-aligned, each axis equal or 1): the adjoint of broadcasting,
/// and the kernel of `sum`/`mean` (with `shape` the keep-dim shape). Accumulates in f64. Row
/// sums (trailing axes reduced) give each output to one task; column sums (leading axes
/// reduced) add per-block partial sums over fixed blocks of rows, then the partials in block
/// order, so the bits do not depend on the thread count.
pub(crate) fn sum_to(x: &Tensor, shape: &[usize]) -> Tensor {
    let xd = x.data();
    let n: usize = shape.iter().product();
    if xd.is_empty() {
        return Tensor::zeros(shape);
    }
    let out: Vec<f32> = match Pattern::of(shape, x.shape()) {
        Pattern::Full => xd.to_vec(),
        Pattern::Outer(r) => {
            let row = |s: &[f32]| s.iter().map(|&v| v as f64).sum::<f64>() as f32;
            if xd.len() >= PAR_ELEMENTS {
                xd.par_chunks(r).map(row).collect()
            } else {
                xd.chunks(r).map(row).collect()
            }
        }
        Pattern::Inner(l) => {
            let block_rows = (CHUNK / l).max(1);
            let partial = |rows: &[f32]| {
                let mut acc = vec![0.0f64; l];
                for r in rows.chunks(l) {
                    acc.iter_mut().zip(r).for_each(|(a, &v)| *a += v as f64);
                }
                acc
            };
            let partials: Vec<Vec<f64>> = if xd.len() >= PAR_ELEMENTS {
                xd.par_chunks(block_rows * l).map(partial).collect()
            } else {
                xd.chunks(block_rows * l).map(partial).collect()
            };
            let mut acc = vec![0.0f64; l];
            for p in partials {
                acc.iter_mut().zip(p).for_each(|(a, v)| *a += v);
            }
            acc.into_iter().map(|v| v as f32).collect()
        }
        Pattern::General => {
            let mut acc = vec![0.0f64; n];
            let walk = Offsets::new(x.shape(), &broadcast_strides(shape, x.shape()));
            for (o, &v) in walk.zip(xd) {
                acc[o] += v as f64;
            }
            acc.into_iter().map(|v| v as f32).collect()
        }
    };
    Tensor::from_parts(shape.to_vec(), out)
}

/// The gradient of a broadcast operand of `shape`: `g` itself when nothing was broadcast.
pub(crate) fn reduce_to_shape(g: Tensor, shape: &[usize]) -> Tensor {
    if g.shape() == shape {
        g
    } else {
        sum_to(&g, shape)
    }
}

/// `dst += src` element-wise (gradient accumulation), in parallel for large buffers.
pub(crate) fn add_into(dst: &mut [f32], src: &[f32]) {
    let add = |(d, s): (&mut [f32], &[f32])| d.iter_mut().zip(s).for_each(|(d, &s)| *d += s);
    if dst.len() >= PAR_ELEMENTS {
        dst.par_chunks_mut(CHUNK)
            .zip(src.par_chunks(CHUNK))
            .for_each(add);
    } else {
        add((dst, src));
    }
}

/// PyTorch softplus with beta 1 and threshold 20: linear above 20 (where log1p(eˣ) = x in f32).
pub(crate) fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

/// d softplus / dx = sigmoid(x), 1 above the threshold.
pub(crate) fn softplus_grad(x: f32) -> f32 {
    if x > 20.0 {
        1.0
    } else {
        1.0 / (1.0 + (-x).exp())
    }
}

pub(crate) fn check_mask(op: &'static str, mask: &[bool], shape: &[usize]) -> Result<(), Error> {
    let n: usize = shape.iter().product();
    if mask.len() != n {
        return Err(Error::Shape {
            op,
            detail: format!(
                "mask of {} entries for a tensor of shape {shape:?}",
                mask.len()
            ),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcasting_matches_numpy_rules() {
        let a = Tensor::new(&[2, 1, 3], (0..6).map(|v| v as f32).collect()).unwrap();
        let b = Tensor::new(&[4, 1], vec![10.0, 20.0, 30.0, 40.0]).unwrap();
        let y = binary("add", &a, &b, |p, q| p + q).unwrap();
        assert_eq!(y.shape(), &[2, 4, 3]);
        for i in 0..2 {
            for j in 0..4 {
                for k in 0..3 {
                    let expect = (i * 3 + k) as f32 + 10.0 * (j + 1) as f32;
                    assert_eq!(y.data()[(i * 4 + j) * 3 + k], expect);
                }
            }
        }
        assert!(binary("add", &a, &Tensor::zeros(&[2]), |p, q| p + q).is_err());
        // The adjoint of that broadcast: sum back.
        let g = Tensor::full(&[2, 4, 3], 1.0);
        assert_eq!(sum_to(&g, &[4, 1]).data(), &[6.0; 4]);
        assert_eq!(sum_to(&g, &[2, 1, 3]).data(), &[4.0; 6]);
    }

    #[test]
    fn patterns_of_the_common_broadcasts() {
        assert_eq!(Pattern::of(&[5], &[3, 5]), Pattern::Inner(5));
        assert_eq!(Pattern::of(&[1, 4, 5], &[3, 4, 5]), Pattern::Inner(20));
        assert_eq!(Pattern::of(&[3, 1], &[3, 5]), Pattern::Outer(5));
        assert_eq!(Pattern::of(&[], &[3, 5]), Pattern::Outer(15));
        assert_eq!(Pattern::of(&[1, 1], &[3, 5]), Pattern::Outer(15));
        assert_eq!(Pattern::of(&[3, 1, 1], &[3, 4, 5]), Pattern::Outer(20));
        assert_eq!(Pattern::of(&[1, 4, 1], &[3, 4, 5]), Pattern::General);
        assert_eq!(Pattern::of(&[4, 1], &[4, 1]), Pattern::Full);
        assert_eq!(Pattern::of(&[1, 5], &[1, 5]), Pattern::Full);
    }

    /// The contiguous fast paths against the general strided walk, at sizes that take the
    /// parallel pieces and cut rows across them.
    #[test]
    fn fast_paths_match_the_strided_walk() {
        let mut rng = crate::rng::SplitMix64::new(9);
        let naive = |a: &Tensor, b: &Tensor| {
            let shape = broadcast_shape("t", a.shape(), b.shape()).unwrap();
            let oa = Offsets::new(&shape, &broadcast_strides(a.shape(), &shape));
            let ob = Offsets::new(&shape, &broadcast_strides(b.shape(), &shape));
            let d: Vec<f32> = oa.zip(ob).map(|(i, j)| a.data()[i] - b.data()[j]).collect();
            Tensor::new(&shape, d).unwrap()
        };
        let naive_sum = |x: &Tensor, shape: &[usize]| {
            let mut acc = vec![0.0f64; shape.iter().product()];
            let walk = Offsets::new(x.shape(), &broadcast_strides(shape, x.shape()));
            for (o, &v) in walk.zip(x.data()) {
                acc[o] += v as f64;
            }
            acc
        };
        let full = Tensor::uniform(&[3, 301, 97], -1.0, 1.0, &mut rng);
        for small in [
            vec![97],
            vec![301, 97],
            vec![3, 1, 1],
            vec![3, 301, 1],
            vec![1],
        ] {
            let s = Tensor::uniform(&small, -1.0, 1.0, &mut rng);
            assert_eq!(
                binary("t", &full, &s, |p, q| p - q).unwrap(),
                naive(&full, &s)
            );
            assert_eq!(
                binary("t", &s, &full, |p, q| p - q).unwrap(),
                naive(&s, &full)
            );
            let e = expand(&s, &small, full.shape(), 0.5);
            let want = naive(&Tensor::zeros(full.shape()), &s);
            assert!(e
                .data()
                .iter()
                .zip(want.data())
                .all(|(a, b)| *a == -2.0 * b * 0.25));
            let got = sum_to(&full, &small);
            for (g, w) in got.data().iter().zip(naive_sum(&full, &small)) {
                assert!(
                    (*g as f64 - w).abs() <= 1e-6 * w.abs().max(1.0),
                    "{small:?}"
                );
            }
        }
    }

    #[test]
    fn softplus_threshold() {
        assert_eq!(softplus(25.0), 25.0);
        assert!((softplus(0.0) - 2f32.ln()).abs() < 1e-7);
        assert!((softplus_grad(0.0) - 0.5).abs() < 1e-7);
    }
}
