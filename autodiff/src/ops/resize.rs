//! Bilinear resize with align_corners = true (docs/method/02-image-backbone.md §2.1) and its
//! adjoint.
//!
//! Source coordinate of output index i: i·(n_in − 1)/(n_out − 1) (0 when n_out = 1), computed
//! in f32 as PyTorch's CPU kernel does: scale first, then scale·i.

use crate::{Error, Tensor};
use rayon::prelude::*;

/// For one axis: (lower source index, upper source index, weight of the upper one).
fn taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = if n_out > 1 {
        (n_in - 1) as f32 / (n_out - 1) as f32
    } else {
        0.0
    };
    (0..n_out)
        .map(|i| {
            let src = scale * i as f32;
            let lo = (src as usize).min(n_in - 1);
            let hi = (lo + 1).min(n_in - 1);
            (lo, hi, src - lo as f32)
        })
        .collect()
}

fn dims(
    x: &[usize],
    out_h: usize,
    out_w: usize,
    op: &'static str,
) -> Result<(usize, usize, usize), Error> {
    if x.len() != 4 || x[2] == 0 || x[3] == 0 || out_h == 0 || out_w == 0 {
        return Err(Error::Shape {
            op,
            detail: format!("x {x:?} must be non-empty [N, C, H, W], target {out_h}×{out_w}"),
        });
    }
    Ok((x[0] * x[1], x[2], x[3]))
}

pub(crate) fn resize_bilinear(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor, Error> {
    let (planes, h, w) = dims(x.shape(), out_h, out_w, "resize_bilinear")?;
    let (ty, tx) = (taps(h, out_h), taps(w, out_w));
    // Every output pixel of every plane is written below.
    let mut out = crate::pool::overwritten(planes * out_h * out_w);
    out.par_chunks_mut(out_h * out_w)
        .zip(x.data().par_chunks(h * w))
        .for_each(|(dst, src)| {
            for (oy, &(y0, y1, wy)) in ty.iter().enumerate() {
                let (r0, r1) = (&src[y0 * w..(y0 + 1) * w], &src[y1 * w..(y1 + 1) * w]);
                for (ox, &(x0, x1, wx)) in tx.iter().enumerate() {
                    let top = (1.0 - wx) * r0[x0] + wx * r0[x1];
                    let bottom = (1.0 - wx) * r1[x0] + wx * r1[x1];
                    dst[oy * out_w + ox] = (1.0 - wy) * top + wy * bottom;
                }
            }
        });
    let s = x.shape();
    Ok(Tensor::from_parts(vec![s[0], s[1], out_h, out_w], out))
}

/// Adjoint: every output gradient is spread onto its four taps with the same weights.
pub(crate) fn resize_bilinear_backward(g: &Tensor, in_shape: &[usize]) -> Tensor {
    let (out_h, out_w) = (g.shape()[2], g.shape()[3]);
    let (planes, h, w) =
        dims(in_shape, out_h, out_w, "resize_bilinear").expect("checked in forward");
    let (ty, tx) = (taps(h, out_h), taps(w, out_w));
    let mut dx = crate::pool::filled(planes * h * w, 0.0);
    dx.par_chunks_mut(h * w)
        .zip(g.data().par_chunks(out_h * out_w))
        .for_each(|(dst, src)| {
            for (oy, &(y0, y1, wy)) in ty.iter().enumerate() {
                for (ox, &(x0, x1, wx)) in tx.iter().enumerate() {
                    let v = src[oy * out_w + ox];
                    dst[y0 * w + x0] += (1.0 - wy) * (1.0 - wx) * v;
                    dst[y0 * w + x1] += (1.0 - wy) * wx * v;
                    dst[y1 * w + x0] += wy * (1.0 - wx) * v;
                    dst[y1 * w + x1] += wy * wx * v;
                }
            }
        });
    Tensor::from_parts(in_shape.to_vec(), dx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corners_are_kept_and_midpoints_interpolated() {
        // 2×2 -> 3×3: align_corners keeps the corners, the centre is the mean.
        let x = Tensor::new(&[1, 1, 2, 2], vec![0., 1., 2., 3.]).unwrap();
        let y = resize_bilinear(&x, 3, 3).unwrap();
        assert_eq!(y.data(), &[0., 0.5, 1., 1., 1.5, 2., 2., 2.5, 3.]);
        // Downsampling 1×5 -> 1×3 picks 0, 2, 4 exactly.
        let x = Tensor::new(&[1, 1, 1, 5], vec![1., 2., 3., 4., 5.]).unwrap();
        assert_eq!(resize_bilinear(&x, 1, 3).unwrap().data(), &[1., 3., 5.]);
        assert!(resize_bilinear(&Tensor::zeros(&[1, 2, 2]), 3, 3).is_err());
    }
}
