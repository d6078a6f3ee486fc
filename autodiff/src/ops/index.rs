//! Row gathers (with the neighbour-table sentinel) and the neighbourhood max-pool of the KPConv
//! strided shortcut, with their scatter-add adjoints.

use super::PAR_ELEMENTS;
use crate::{Error, Tensor};
use rayon::prelude::*;

/// Rows and row length of a tensor seen as `[rows, rest...]`.
fn rows_of(x: &Tensor, op: &'static str) -> Result<(usize, usize), Error> {
    if x.ndim() == 0 {
        return Err(Error::Shape {
            op,
            detail: "cannot take rows of a scalar (shape [])".into(),
        });
    }
    let rows = x.shape()[0];
    Ok((rows, x.numel().checked_div(rows).unwrap_or(0)))
}

/// Rows `idx` of x's first axis; with `sentinel`, index `rows` gives a zero row.
pub(crate) fn gather_rows(
    x: &Tensor,
    idx: &[usize],
    sentinel: bool,
    op: &'static str,
) -> Result<Tensor, Error> {
    let (rows, len) = rows_of(x, op)?;
    let limit = if sentinel { rows + 1 } else { rows };
    if let Some(bad) = idx.iter().find(|&&i| i >= limit) {
        return Err(Error::Index {
            op,
            detail: format!(
                "row {bad} of a tensor of shape {:?} (allowed < {limit})",
                x.shape()
            ),
        });
    }
    let mut shape = x.shape().to_vec();
    shape[0] = idx.len();
    let mut out = vec![0.0; idx.len() * len];
    let d = x.data();
    let copy = |(dst, &i): (&mut [f32], &usize)| {
        if i < rows {
            dst.copy_from_slice(&d[i * len..(i + 1) * len]);
        }
    };
    if len > 0 {
        if out.len() >= PAR_ELEMENTS {
            out.par_chunks_mut(len).zip(idx.par_iter()).for_each(copy);
        } else {
            out.chunks_mut(len).zip(idx.iter()).for_each(copy);
        }
    }
    Ok(Tensor::from_parts(shape, out))
}

/// Adjoint of `gather_rows`: adds row `i` of `g` into row `idx[i]` (sentinel rows dropped).
pub(crate) fn scatter_add_rows(g: &Tensor, idx: &[usize], shape: &[usize]) -> Tensor {
    let rows = shape[0];
    let len = if idx.is_empty() {
        0
    } else {
        g.numel() / idx.len()
    };
    let mut out = vec![0.0; shape.iter().product()];
    for (src, &i) in g.data().chunks(len.max(1)).zip(idx) {
        if i < rows {
            out[i * len..(i + 1) * len]
                .iter_mut()
                .zip(src)
                .for_each(|(o, &v)| *o += v);
        }
    }
    Tensor::from_parts(shape.to_vec(), out)
}

/// Marks "the sentinel's zero row won the max" in `gather_max`'s argmax.
pub(crate) const SENTINEL_WON: usize = usize::MAX;

/// For x `[N, C]` and an M×K table, `[M, C]` maxima over each row's neighbours (sentinel N =
/// zero vector) and, per output element, the winning source row (first maximum in table
/// order) or `SENTINEL_WON`.
pub(crate) fn gather_max(
    x: &Tensor,
    table: &[usize],
    k: usize,
) -> Result<(Tensor, Vec<usize>), Error> {
    if x.ndim() != 2 {
        return Err(Error::Shape {
            op: "gather_max",
            detail: format!("x must be [N, C], got {:?}", x.shape()),
        });
    }
    if k == 0 || table.len() % k != 0 {
        return Err(Error::Shape {
            op: "gather_max",
            detail: format!("table of {} entries is not M×K with K = {k}", table.len()),
        });
    }
    let (n, c) = (x.shape()[0], x.shape()[1]);
    if let Some(bad) = table.iter().find(|&&i| i > n) {
        return Err(Error::Index {
            op: "gather_max",
            detail: format!(
                "neighbour {bad} for x of shape {:?} (sentinel is {n})",
                x.shape()
            ),
        });
    }
    let m = table.len() / k;
    let mut out = vec![0.0; m * c];
    let mut arg = vec![0usize; m * c];
    let d = x.data();
    let row = |(q, (o, a)): (usize, (&mut [f32], &mut [usize]))| {
        let neighbours = &table[q * k..(q + 1) * k];
        for ch in 0..c {
            let (mut best, mut who) = (f32::NEG_INFINITY, SENTINEL_WON);
            for &j in neighbours {
                let v = if j < n { d[j * c + ch] } else { 0.0 };
                if v > best {
                    best = v;
                    who = if j < n { j } else { SENTINEL_WON };
                }
            }
            o[ch] = best;
            a[ch] = who;
        }
    };
    if c > 0 {
        out.par_chunks_mut(c)
            .zip(arg.par_chunks_mut(c))
            .enumerate()
            .for_each(row);
    }
    Ok((Tensor::from_parts(vec![m, c], out), arg))
}

/// Adjoint of `gather_max`: each output gradient goes to its winning row.
pub(crate) fn gather_max_backward(g: &Tensor, argmax: &[usize], shape: &[usize]) -> Tensor {
    let c = shape[1];
    let mut out = vec![0.0; shape[0] * c];
    for (i, (&v, &who)) in g.data().iter().zip(argmax).enumerate() {
        if who != SENTINEL_WON {
            out[who * c + i % c] += v;
        }
    }
    Tensor::from_parts(shape.to_vec(), out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gather_rows_with_sentinel() {
        let x = Tensor::new(&[2, 2], vec![1., 2., 3., 4.]).unwrap();
        let y = gather_rows(&x, &[1, 2, 0, 1], true, "gather_rows").unwrap();
        assert_eq!(y.data(), &[3., 4., 0., 0., 1., 2., 3., 4.]);
        assert!(gather_rows(&x, &[2], false, "index_select").is_err());
        assert!(gather_rows(&x, &[3], true, "gather_rows").is_err());
        let g = Tensor::full(&[4, 2], 1.0);
        assert_eq!(
            scatter_add_rows(&g, &[1, 2, 0, 1], &[2, 2]).data(),
            &[1., 1., 2., 2.]
        );
    }

    #[test]
    fn gather_max_sentinel_clamps_at_zero() {
        // Rows: a = (-1, 5), b = (-2, 7); sentinel index 2.
        let x = Tensor::new(&[2, 2], vec![-1., 5., -2., 7.]).unwrap();
        let (y, arg) = gather_max(&x, &[0, 1, 1, 0, 0, 2], 2).unwrap();
        assert_eq!(y.data(), &[-1., 7., -1., 7., 0., 5.]);
        assert_eq!(arg, vec![0, 1, 0, 1, SENTINEL_WON, 0]);
        let g = Tensor::full(&[3, 2], 1.0);
        assert_eq!(
            gather_max_backward(&g, &arg, &[2, 2]).data(),
            &[2., 1., 0., 2.]
        );
        assert!(gather_max(&x, &[0, 3], 2).is_err());
        assert!(gather_max(&x, &[0, 1, 1], 2).is_err());
    }
}
