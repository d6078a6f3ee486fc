//! Element-wise maps and NumPy-broadcast binary ops, plus the broadcast-undoing reduction their
//! gradients need.

use super::{strides, Offsets, PAR_ELEMENTS};
use crate::{Error, Tensor};
use rayon::prelude::*;

/// `f` applied to every element (in parallel for large tensors).
pub(crate) fn map(x: &Tensor, f: impl Fn(f32) -> f32 + Sync) -> Tensor {
    let src = x.data();
    let mut out = crate::pool::overwritten(src.len());
    if src.len() >= PAR_ELEMENTS {
        out.par_chunks_mut(PAR_ELEMENTS / 4)
            .zip(src.par_chunks(PAR_ELEMENTS / 4))
            .for_each(|(o, s)| o.iter_mut().zip(s).for_each(|(o, &s)| *o = f(s)));
    } else {
        out.iter_mut().zip(src).for_each(|(o, &s)| *o = f(s));
    }
    Tensor::from_parts(x.shape().to_vec(), out)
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
        let c = PAR_ELEMENTS / 4;
        out.par_chunks_mut(c)
            .zip(a.par_chunks(c).zip(b.par_chunks(c)))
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

/// `f(a, b)` element-wise with NumPy broadcasting.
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
    if b.numel() == 1 && shape == a.shape() {
        let s = b.data()[0];
        return Ok(map(a, |v| f(v, s)));
    }
    if a.numel() == 1 && shape == b.shape() {
        let s = a.data()[0];
        return Ok(map(b, |v| f(s, v)));
    }
    let (ad, bd) = (a.data(), b.data());
    let oa = Offsets::new(&shape, &broadcast_strides(a.shape(), &shape));
    let ob = Offsets::new(&shape, &broadcast_strides(b.shape(), &shape));
    let data = oa.zip(ob).map(|(i, j)| f(ad[i], bd[j])).collect();
    Ok(Tensor::from_parts(shape, data))
}

/// Sums a gradient of the broadcast shape back down to an operand's `shape` (the adjoint of
/// broadcasting).
pub(crate) fn reduce_to_shape(g: Tensor, shape: &[usize]) -> Tensor {
    if g.shape() == shape {
        return g;
    }
    let mut out = vec![0.0f64; shape.iter().product()];
    for (o, &v) in Offsets::new(g.shape(), &broadcast_strides(shape, g.shape())).zip(g.data()) {
        out[o] += v as f64;
    }
    Tensor::from_parts(shape.to_vec(), out.into_iter().map(|v| v as f32).collect())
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
        assert_eq!(reduce_to_shape(g.clone(), &[4, 1]).data(), &[6.0; 4]);
        assert_eq!(reduce_to_shape(g, &[2, 1, 3]).data(), &[4.0; 6]);
    }

    #[test]
    fn softplus_threshold() {
        assert_eq!(softplus(25.0), 25.0);
        assert!((softplus(0.0) - 2f32.ln()).abs() < 1e-7);
        assert!((softplus_grad(0.0) - 0.5).abs() < 1e-7);
    }
}
