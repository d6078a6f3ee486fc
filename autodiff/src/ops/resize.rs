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

/// Separably: each source row is interpolated along x once (`rows`, one per source row),
/// then each output row is the blend of its two rows along y, a contiguous loop. The same
/// expressions as the four-tap formula per pixel, so the same bits, with the x taps computed
/// per source row instead of twice per output row (docs/performance.md).
pub(crate) fn resize_bilinear(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor, Error> {
    let (planes, h, w) = dims(x.shape(), out_h, out_w, "resize_bilinear")?;
    let (ty, tx) = (taps(h, out_h), taps(w, out_w));
    // Every output pixel of every plane is written below.
    let mut out = crate::pool::overwritten(planes * out_h * out_w);
    out.par_chunks_mut(out_h * out_w)
        .zip(x.data().par_chunks(h * w))
        .for_each_init(Vec::new, |rows, (dst, src)| {
            rows.clear();
            for r in src.chunks_exact(w) {
                rows.extend(
                    tx.iter()
                        .map(|&(x0, x1, wx)| (1.0 - wx) * r[x0] + wx * r[x1]),
                );
            }
            for (d, &(y0, y1, wy)) in dst.chunks_exact_mut(out_w).zip(&ty) {
                let (top, bottom) = (&rows[y0 * out_w..][..out_w], &rows[y1 * out_w..][..out_w]);
                for ((d, &t), &b) in d.iter_mut().zip(top).zip(bottom) {
                    *d = (1.0 - wy) * t + wy * b;
                }
            }
        });
    let s = x.shape();
    Ok(Tensor::from_parts(vec![s[0], s[1], out_h, out_w], out))
}

/// Adjoint, separably as the forward: each output row's gradient is spread onto its two
/// source rows along y (contiguous), then each of those rows onto its x taps.
pub(crate) fn resize_bilinear_backward(g: &Tensor, in_shape: &[usize]) -> Tensor {
    let (out_h, out_w) = (g.shape()[2], g.shape()[3]);
    let (planes, h, w) =
        dims(in_shape, out_h, out_w, "resize_bilinear").expect("checked in forward");
    let (ty, tx) = (taps(h, out_h), taps(w, out_w));
    let mut dx = crate::pool::filled(planes * h * w, 0.0);
    dx.par_chunks_mut(h * w)
        .zip(g.data().par_chunks(out_h * out_w))
        .for_each_init(Vec::new, |rows, (dst, src)| {
            rows.clear();
            rows.resize(h * out_w, 0.0);
            for (gr, &(y0, y1, wy)) in src.chunks_exact(out_w).zip(&ty) {
                let top = &mut rows[y0 * out_w..][..out_w];
                top.iter_mut()
                    .zip(gr)
                    .for_each(|(t, &v)| *t += (1.0 - wy) * v);
                let bottom = &mut rows[y1 * out_w..][..out_w];
                bottom.iter_mut().zip(gr).for_each(|(b, &v)| *b += wy * v);
            }
            for (d, r) in dst.chunks_exact_mut(w).zip(rows.chunks_exact(out_w)) {
                for (&(x0, x1, wx), &v) in tx.iter().zip(r) {
                    d[x0] += (1.0 - wx) * v;
                    d[x1] += wx * v;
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

    /// The separable forward against the four-tap formula per output pixel, bit for bit, and
    /// its adjoint against the per-pixel scatter of the same weights, up and down in each
    /// axis, with several planes.
    #[test]
    fn separable_passes_equal_the_four_tap_formula() {
        let mut rng = crate::rng::SplitMix64::new(3);
        for (h, w, oh, ow) in [
            (5, 7, 11, 13),
            (12, 9, 5, 20),
            (1, 6, 3, 1),
            (30, 40, 24, 32),
        ] {
            let x = Tensor::uniform(&[2, 3, h, w], -1.0, 1.0, &mut rng);
            let g = Tensor::uniform(&[2, 3, oh, ow], -1.0, 1.0, &mut rng);
            let (ty, tx) = (taps(h, oh), taps(w, ow));
            let (mut want, mut want_dx) = (Vec::new(), vec![0.0f64; 6 * h * w]);
            for plane in 0..6 {
                let src = &x.data()[plane * h * w..][..h * w];
                for (oy, &(y0, y1, wy)) in ty.iter().enumerate() {
                    for (ox, &(x0, x1, wx)) in tx.iter().enumerate() {
                        let top = (1.0 - wx) * src[y0 * w + x0] + wx * src[y0 * w + x1];
                        let bottom = (1.0 - wx) * src[y1 * w + x0] + wx * src[y1 * w + x1];
                        want.push((1.0 - wy) * top + wy * bottom);
                        let v = g.data()[(plane * oh + oy) * ow + ox] as f64;
                        let (wy, wx) = (wy as f64, wx as f64);
                        let at = |y: usize, x: usize| plane * h * w + y * w + x;
                        want_dx[at(y0, x0)] += (1.0 - wy) * (1.0 - wx) * v;
                        want_dx[at(y0, x1)] += (1.0 - wy) * wx * v;
                        want_dx[at(y1, x0)] += wy * (1.0 - wx) * v;
                        want_dx[at(y1, x1)] += wy * wx * v;
                    }
                }
            }
            assert_eq!(resize_bilinear(&x, oh, ow).unwrap().data(), &want[..]);
            let dx = resize_bilinear_backward(&g, x.shape());
            for (got, want) in dx.data().iter().zip(&want_dx) {
                assert!(
                    (*got as f64 - want).abs() <= 1e-5 * (1.0 + want.abs()),
                    "{got} vs {want}"
                );
            }
        }
    }
}
