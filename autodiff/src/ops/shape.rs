//! Axis bookkeeping: concatenation, slicing and permutation (copies into fresh contiguous
//! buffers; a reshape is a view and lives in `tape.rs`), with the splits and pads their
//! gradients need.

use super::{check_axis, split_axis, strides, Offsets, PAR_ELEMENTS};
use crate::ops::elementwise::CHUNK;
use crate::{Error, Tensor};
use rayon::prelude::*;

/// Concatenation along `axis`: copy each input's (axis × inner) block per outer index.
pub(crate) fn concat(xs: &[&Tensor], axis: usize) -> Result<Tensor, Error> {
    let first = xs.first().ok_or(Error::Invalid {
        op: "concat",
        detail: "no inputs".into(),
    })?;
    check_axis("concat", axis, first.ndim())?;
    for x in xs {
        let same_rank = x.ndim() == first.ndim();
        if !same_rank
            || x.shape()
                .iter()
                .zip(first.shape())
                .enumerate()
                .any(|(i, (a, b))| i != axis && a != b)
        {
            let shapes: Vec<_> = xs.iter().map(|x| x.shape().to_vec()).collect();
            return Err(Error::Shape {
                op: "concat",
                detail: format!("shapes {shapes:?} along axis {axis}"),
            });
        }
    }
    let mut shape = first.shape().to_vec();
    shape[axis] = xs.iter().map(|x| x.shape()[axis]).sum();
    let (_, n, inner) = split_axis(&shape, axis);
    let mut out = crate::pool::overwritten(shape.iter().product());
    // Each outer index's output run is its inputs' blocks side by side.
    let run = n * inner;
    let copy = |o: usize, dst: &mut [f32]| {
        let mut at = 0;
        for x in xs {
            let block = x.shape()[axis] * inner;
            dst[at..at + block].copy_from_slice(&x.data()[o * block..(o + 1) * block]);
            at += block;
        }
    };
    per_run(&mut out, run, copy);
    Ok(Tensor::from_parts(shape, out))
}

/// Elements `start..end` along `axis`.
pub(crate) fn slice(x: &Tensor, axis: usize, start: usize, end: usize) -> Result<Tensor, Error> {
    check_axis("slice", axis, x.ndim())?;
    if start > end || end > x.shape()[axis] {
        return Err(Error::Index {
            op: "slice",
            detail: format!(
                "range {start}..{end} on axis {axis} of shape {:?}",
                x.shape()
            ),
        });
    }
    let (outer, n, inner) = split_axis(x.shape(), axis);
    let block = (end - start) * inner;
    let mut out = crate::pool::overwritten(outer * block);
    per_run(&mut out, block, |o, dst| {
        dst.copy_from_slice(&x.data()[(o * n + start) * inner..(o * n + end) * inner])
    });
    let mut shape = x.shape().to_vec();
    shape[axis] = end - start;
    Ok(Tensor::from_parts(shape, out))
}

/// Calls `f(o, run)` for each consecutive `run`-long piece of `out` (one per outer index):
/// several per task, in parallel when `out` is large (a copy, so the split changes no bit).
fn per_run(out: &mut [f32], run: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    if run == 0 {
        return;
    }
    let per_task = (CHUNK / run).max(1);
    let task = |(t, d): (usize, &mut [f32])| {
        for (i, piece) in d.chunks_mut(run).enumerate() {
            f(t * per_task + i, piece);
        }
    };
    if out.len() >= PAR_ELEMENTS {
        out.par_chunks_mut(per_task * run)
            .enumerate()
            .for_each(task);
    } else {
        out.chunks_mut(per_task * run).enumerate().for_each(task);
    }
}

/// The adjoint of `slice`: `g` placed at `start` along `axis` in zeros of `shape`.
pub(crate) fn unslice(g: &Tensor, shape: &[usize], axis: usize, start: usize) -> Tensor {
    let (outer, n, inner) = split_axis(shape, axis);
    let len = g.shape()[axis];
    let mut out = crate::pool::overwritten(outer * n * inner);
    per_run(&mut out, n * inner, |o, dst| {
        let (before, rest) = dst.split_at_mut(start * inner);
        let (inside, after) = rest.split_at_mut(len * inner);
        before.fill(0.0);
        inside.copy_from_slice(&g.data()[o * len * inner..(o + 1) * len * inner]);
        after.fill(0.0);
    });
    Tensor::from_parts(shape.to_vec(), out)
}

/// Output axis i = input axis `perm[i]`.
pub(crate) fn permute(x: &Tensor, perm: &[usize]) -> Result<Tensor, Error> {
    let ndim = x.ndim();
    let mut seen = vec![false; ndim];
    if perm.len() != ndim
        || perm
            .iter()
            .any(|&p| p >= ndim || std::mem::replace(&mut seen[p], true))
    {
        return Err(Error::Invalid {
            op: "permute",
            detail: format!(
                "{perm:?} is not a permutation of the axes of shape {:?}",
                x.shape()
            ),
        });
    }
    let shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
    let mut out = crate::pool::overwritten(x.numel());
    permute_into(&mut out, x.data(), x.shape(), perm);
    Ok(Tensor::from_parts(shape, out))
}

/// Input axes merged where they stay adjacent and in order under `perm`, unit axes dropped:
/// (collapsed input shape, collapsed permutation). `[L, H, D]` by `[1, 0, 2]` stays 3 axes;
/// `[B, C, H, W]` by `[0, 2, 3, 1]` becomes `[B, C, HW]` by `[0, 2, 1]`.
fn collapse(shape: &[usize], perm: &[usize]) -> (Vec<usize>, Vec<usize>) {
    let perm: Vec<usize> = perm.iter().copied().filter(|&p| shape[p] != 1).collect();
    // Groups of input axes in output order: a new group unless the axis follows the previous one.
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for &p in &perm {
        match groups.last_mut() {
            Some(g) if *g.last().expect("groups are non-empty") + 1 == p => g.push(p),
            _ => groups.push(vec![p]),
        }
    }
    // Collapsed input axes are the groups sorted by their first input axis.
    let mut order: Vec<usize> = (0..groups.len()).collect();
    order.sort_by_key(|&g| groups[g][0]);
    let in_shape: Vec<usize> = (order.iter())
        .map(|&g| groups[g].iter().map(|&a| shape[a]).product())
        .collect();
    let mut new_perm = vec![0; groups.len()];
    for (collapsed_axis, &g) in order.iter().enumerate() {
        new_perm[g] = collapsed_axis;
    }
    (in_shape, new_perm)
}

/// Side of the square tiles of a transpose: 32×32 f32 = 4 KB read and written per tile.
const TILE: usize = 32;

/// `dst` = `src` (of `shape`) permuted by `perm`, in parallel for large tensors. After
/// collapsing axes: a permutation that keeps the last axis copies whole runs; a (batched)
/// transpose of the last two axes goes tile by tile, so that both sides are read and written in
/// cache lines rather than one element per line; anything else walks offsets.
fn permute_into(dst: &mut [f32], src: &[f32], shape: &[usize], perm: &[usize]) {
    let (cs, cp) = collapse(shape, perm);
    let rank = cs.len();
    let par = src.len() >= PAR_ELEMENTS;
    if rank <= 1 {
        dst.copy_from_slice(src);
        return;
    }
    let in_strides = strides(&cs);
    let out_shape: Vec<usize> = cp.iter().map(|&p| cs[p]).collect();
    let read: Vec<usize> = cp.iter().map(|&p| in_strides[p]).collect();
    if cp[rank - 1] == rank - 1 {
        // Runs of the last axis, moved whole; the outer axes walk offsets.
        let run = cs[rank - 1];
        let block = (CHUNK / run).max(1);
        let copy = |(b, d): (usize, &mut [f32])| {
            let walk = Offsets::starting_at(&out_shape[..rank - 1], &read[..rank - 1], b * block);
            for (row, off) in d.chunks_mut(run).zip(walk) {
                row.copy_from_slice(&src[off..off + run]);
            }
        };
        if par {
            dst.par_chunks_mut(block * run).enumerate().for_each(copy);
        } else {
            dst.chunks_mut(block * run).enumerate().for_each(copy);
        }
    } else if rank == 2 || (rank == 3 && cp == [0, 2, 1]) {
        let (r, c) = (cs[rank - 2], cs[rank - 1]);
        // One task per band of TILE output rows (input columns) of one batch entry.
        let bands = c.div_ceil(TILE);
        let band = |(i, d): (usize, &mut [f32])| {
            let (batch, c0) = (i / bands, (i % bands) * TILE);
            let s = &src[batch * r * c..(batch + 1) * r * c];
            let width = d.len() / r; // output rows in this band
            for r0 in (0..r).step_by(TILE) {
                for cc in 0..width {
                    let row = &mut d[cc * r..(cc + 1) * r];
                    for rr in r0..(r0 + TILE).min(r) {
                        row[rr] = s[rr * c + c0 + cc];
                    }
                }
            }
        };
        // Bands of each batch entry: TILE output rows of r elements, the last one shorter.
        let tasks = dst.chunks_mut(r * c).flat_map(|d| d.chunks_mut(TILE * r));
        if par {
            let tasks: Vec<_> = tasks.enumerate().collect();
            tasks.into_par_iter().for_each(band);
        } else {
            tasks.enumerate().for_each(band);
        }
    } else {
        let piece = |(i, d): (usize, &mut [f32])| {
            let walk = Offsets::starting_at(&out_shape, &read, i * CHUNK);
            for (o, off) in d.iter_mut().zip(walk) {
                *o = src[off];
            }
        };
        if par {
            dst.par_chunks_mut(CHUNK).enumerate().for_each(piece);
        } else {
            dst.chunks_mut(CHUNK).enumerate().for_each(piece);
        }
    }
}

/// The inverse permutation (for the gradient of `permute`).
pub(crate) fn inverse_permutation(perm: &[usize]) -> Vec<usize> {
    let mut inv = vec![0; perm.len()];
    for (i, &p) in perm.iter().enumerate() {
        inv[p] = i;
    }
    inv
}

#[cfg(test)]
mod tests {
    use super::*;

    fn iota(shape: &[usize]) -> Tensor {
        let n = shape.iter().product::<usize>();
        Tensor::new(shape, (0..n).map(|v| v as f32).collect()).unwrap()
    }

    #[test]
    fn concat_slice_roundtrip() {
        let a = iota(&[2, 2, 3]);
        let b = iota(&[2, 1, 3]);
        let c = concat(&[&a, &b], 1).unwrap();
        assert_eq!(c.shape(), &[2, 3, 3]);
        assert_eq!(&c.data()[..9], &[0., 1., 2., 3., 4., 5., 0., 1., 2.]);
        assert_eq!(slice(&c, 1, 0, 2).unwrap(), a);
        assert_eq!(slice(&c, 1, 2, 3).unwrap(), b);
        assert!(concat(&[&a, &iota(&[3, 1, 3])], 1).is_err());
        assert!(slice(&c, 1, 2, 4).is_err());
        let u = unslice(&b, &[2, 3, 3], 1, 2);
        assert_eq!(slice(&u, 1, 2, 3).unwrap(), b);
        assert_eq!(u.data().iter().sum::<f32>(), b.data().iter().sum::<f32>());
    }

    /// Every path of `permute_into` (runs, tiles, batched tiles, offsets; sequential and
    /// parallel sizes) against the plain offset walk.
    #[test]
    fn permute_paths_match_the_offset_walk() {
        let cases: [(&[usize], &[usize]); 7] = [
            (&[37, 45], &[1, 0]),
            (&[300, 270], &[1, 0]),
            (&[3, 70, 301], &[0, 2, 1]),
            (&[64, 8, 130], &[1, 0, 2]),
            (&[2, 5, 1, 7], &[3, 2, 0, 1]),
            (&[20, 30, 40, 5], &[2, 0, 3, 1]),
            (&[1, 64, 33, 40], &[0, 2, 3, 1]),
        ];
        for (shape, perm) in cases {
            let x = iota(shape);
            let in_strides = strides(shape);
            let out_shape: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
            let read: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
            let want: Vec<f32> = Offsets::new(&out_shape, &read)
                .map(|o| x.data()[o])
                .collect();
            assert_eq!(
                permute(&x, perm).unwrap().data(),
                &want[..],
                "{shape:?} {perm:?}"
            );
        }
        assert_eq!(
            collapse(&[2, 3, 4, 5], &[0, 2, 3, 1]),
            (vec![2, 3, 20], vec![0, 2, 1])
        );
    }

    #[test]
    fn permute_matches_index_formula() {
        let x = iota(&[2, 3, 4]);
        let y = permute(&x, &[2, 0, 1]).unwrap();
        assert_eq!(y.shape(), &[4, 2, 3]);
        for i in 0..4 {
            for j in 0..2 {
                for k in 0..3 {
                    assert_eq!(y.data()[(i * 2 + j) * 3 + k], x.data()[(j * 3 + k) * 4 + i]);
                }
            }
        }
        assert_eq!(permute(&y, &inverse_permutation(&[2, 0, 1])).unwrap(), x);
        assert!(permute(&x, &[0, 0, 1]).is_err());
    }
}
