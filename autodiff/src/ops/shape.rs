//! Axis bookkeeping: concatenation, slicing and permutation (copies into fresh contiguous
//! buffers), with the splits and pads their gradients need.

use super::{check_axis, split_axis, strides, Offsets};
use crate::{Error, Tensor};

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
    let (outer, _, inner) = split_axis(&shape, axis);
    let mut out = Vec::with_capacity(shape.iter().product());
    for o in 0..outer {
        for x in xs {
            let block = x.shape()[axis] * inner;
            out.extend_from_slice(&x.data()[o * block..(o + 1) * block]);
        }
    }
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
    let mut out = Vec::with_capacity(outer * (end - start) * inner);
    for o in 0..outer {
        out.extend_from_slice(&x.data()[(o * n + start) * inner..(o * n + end) * inner]);
    }
    let mut shape = x.shape().to_vec();
    shape[axis] = end - start;
    Ok(Tensor::from_parts(shape, out))
}

/// The adjoint of `slice`: `g` placed at `start` along `axis` in zeros of `shape`.
pub(crate) fn unslice(g: &Tensor, shape: &[usize], axis: usize, start: usize) -> Tensor {
    let (outer, n, inner) = split_axis(shape, axis);
    let len = g.shape()[axis];
    let mut out = vec![0.0; shape.iter().product()];
    for o in 0..outer {
        out[(o * n + start) * inner..(o * n + start + len) * inner]
            .copy_from_slice(&g.data()[o * len * inner..(o + 1) * len * inner]);
    }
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
    let in_strides = strides(x.shape());
    let shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
    let read: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
    let d = x.data();
    let data = Offsets::new(&shape, &read).map(|o| d[o]).collect();
    Ok(Tensor::from_parts(shape, data))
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
