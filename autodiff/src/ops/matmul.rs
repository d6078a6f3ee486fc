//! Matrix products on faer's GEMM: plain/batched `matmul` with transposes as strided views (no
//! copies), `linear` in PyTorch's layout, and the parallelism policy shared with `conv`.

use crate::{Error, Tensor};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Products with fewer multiply-adds than this run on one thread: below it, splitting into
/// bands costs more than the second core gains (the crossover was measured; see
/// docs/performance.md, "autodiff/src/ops/matmul.rs").
pub const PAR_MIN_MACS: usize = 192 * 192 * 192;

/// The parallelism faer should use for an m×n×k product.
pub fn gemm_par(m: usize, n: usize, k: usize) -> Par {
    if m * n * k >= PAR_MIN_MACS && rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// A row-major `rows × cols` buffer as a faer view, transposed (a stride swap) if `trans`.
pub fn view(data: &[f32], rows: usize, cols: usize, trans: bool) -> MatRef<'_, f32> {
    let m = MatRef::from_row_major_slice(data, rows, cols);
    if trans {
        m.transpose()
    } else {
        m
    }
}

/// How a parallel product is split over the rayon threads, by the layouts faer's kernel
/// (private-gemm-x86 in faer 0.24) runs fast and slow. faer's own parallel split sizes its
/// blocks from the cache sizes the OS reports, which on a VM can be the host's shared L3; one
/// sequential faer product per thread on its own band of dst runs at faer's single-core speed on
/// each core instead, and beat faer's split on every A·B shape measured.
///
/// With A stored transposed (every weight gradient Xᵀ·dY) faer does not pack A and runs at half
/// speed even on one core. Copying each band's rows of A into a row-major buffer,
/// `TRANSPOSE_DEPTH` columns at a time, costs m·k moves against 2·m·k·n flops: it pays for wide
/// products. For narrow ones (few columns of dst against a large A) tiles of dst read A in place
/// and do better, so n picks the scheme (`TRANSPOSE_MIN_COLS`).
///
/// A·Bᵀ stays with faer's split: bands won at 1024³ but lost badly at 2048³.
///
/// Deep products with a small dst (every weight gradient: dY·Xᵀ over all pixels or points) are
/// split along the depth instead, one partial dst per thread summed at the end (m·n adds against
/// 2·m·n·k flops).
///
/// The figures behind each rule are in docs/performance.md ("autodiff/src/ops/matmul.rs");
/// re-measure with `cargo bench -p autodiff --bench gemm` before changing one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Split {
    FaerParallel,
    Bands,
    TransposedBands,
    Tiles,
    Depth,
}

/// A product is deep, and split along its depth, from this many times its larger dst side on.
const DEPTH_SPLIT_RATIO: usize = 4;

/// Narrowest dst (columns) for which copying transposed A into bands beats tiles.
const TRANSPOSE_MIN_COLS: usize = 512;
/// Columns of A copied per step of a transposed band (its buffer is band rows × this).
const TRANSPOSE_DEPTH: usize = 512;
/// Tile of dst, and depth step, in the tiled scheme: dst tile (256 KB) and the panels of A and B
/// it reads stay in the 2 MB L2.
const TILE_ROWS: usize = 128;
const TILE_COLS: usize = 512;
const TILE_DEPTH: usize = 256;

fn split_for(dst: &MatMut<'_, f32>, a: &MatRef<'_, f32>, b: &MatRef<'_, f32>) -> Split {
    let threads = rayon::current_num_threads();
    let (m, n) = (dst.nrows(), dst.ncols());
    let row_major = |rs: isize, cs: isize| cs == 1 && rs != 1;
    let dst_rm = dst.col_stride() == 1;
    let b_rm = row_major(b.row_stride(), b.col_stride());
    let a_rm = row_major(a.row_stride(), a.col_stride());
    let a_tr = a.row_stride() == 1 && a.col_stride() != 1;
    let k = a.ncols();
    if threads >= 2 && k >= DEPTH_SPLIT_RATIO * m.max(n) && k >= 2 * threads {
        Split::Depth
    } else if threads < 2 || !dst_rm || !b_rm || m.max(n) < 2 * threads {
        Split::FaerParallel
    } else if a_rm {
        Split::Bands
    } else if a_tr && n >= TRANSPOSE_MIN_COLS && m >= 2 * threads {
        Split::TransposedBands
    } else if a_tr && m.div_ceil(TILE_ROWS) * n.div_ceil(TILE_COLS) >= 2 * threads {
        Split::Tiles
    } else {
        Split::FaerParallel
    }
}

/// A sequential faer product `dst (+)= a · b`, leaving the vector state clean.
pub(crate) fn faer_seq(dst: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    faer::linalg::matmul::matmul(dst, beta, a, b, 1.0f32, Par::Seq);
    crate::simd::clear_upper_state();
}

/// `dst (+)= a · b` with an explicit parallelism: sequential faer, or one of the [`Split`]s
/// over the rayon threads.
pub fn gemm_with(
    dst: MatMut<'_, f32>,
    accumulate: bool,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    par: Par,
) {
    let beta = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    if par == Par::Seq {
        faer_seq(dst, beta, a, b);
        return;
    }
    match split_for(&dst, &a, &b) {
        Split::FaerParallel => {
            faer::linalg::matmul::matmul(dst, beta, a, b, 1.0f32, par);
            rayon::broadcast(|_| crate::simd::clear_upper_state());
        }
        Split::Bands => bands(dst, beta, a, b),
        Split::TransposedBands => transposed_bands(dst, beta, a, b),
        Split::Tiles => tiles(dst, beta, a, b),
        Split::Depth => depth_parts(dst, beta, a, b),
    }
}

/// One slice of the depth per thread: the first adds into dst, the others into zeroed buffers
/// that are then added to it.
fn depth_parts(mut dst: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let (m, n, k) = (dst.nrows(), dst.ncols(), a.ncols());
    let parts = rayon::current_num_threads();
    let step = k.div_ceil(parts);
    let slice = |p: usize| {
        let k0 = (p * step).min(k);
        (k0, step.min(k - k0))
    };
    // Written in full by their products: faer replaces dst even for an empty slice of the
    // depth (zeros; the k = 0 cases of `parallel_splits_match_naive` check it).
    let mut partials: Vec<Vec<f32>> = (1..parts)
        .map(|_| crate::pool::overwritten(m * n))
        .collect();
    rayon::scope(|scope| {
        for (p, buf) in (1..).zip(partials.iter_mut()) {
            let (k0, kk) = slice(p);
            scope.spawn(move |_| {
                let part = MatMut::from_row_major_slice_mut(buf, m, n);
                let (ap, bp) = (a.subcols(k0, kk), b.subrows(k0, kk));
                faer_seq(part, Accum::Replace, ap, bp);
            });
        }
        let (k0, kk) = slice(0);
        let (ap, bp) = (a.subcols(k0, kk), b.subrows(k0, kk));
        faer_seq(dst.as_mut(), beta, ap, bp);
    });
    for buf in partials {
        let part = MatRef::from_row_major_slice(&buf, m, n);
        faer::zip!(dst.as_mut(), part).for_each(|faer::unzip!(d, p)| *d += *p);
        crate::pool::recycle(buf);
    }
}

/// One band of dst per thread (rows, or columns when dst is wider than tall), sequential faer.
fn bands(dst: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let threads = rayon::current_num_threads();
    let seq = |d: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>| faer_seq(d, beta, a, b);
    if dst.nrows() >= dst.ncols() {
        let rows = dst.nrows().div_ceil(threads);
        dst.par_row_chunks_mut(rows).enumerate().for_each(|(i, d)| {
            let a = a.subrows(i * rows, d.nrows());
            seq(d, a, b)
        });
    } else {
        let cols = dst.ncols().div_ceil(threads);
        dst.par_col_chunks_mut(cols).enumerate().for_each(|(j, d)| {
            let b = b.subcols(j * cols, d.ncols());
            seq(d, a, b)
        });
    }
}

/// Bands of dst rows, each copying its rows of (transposed) A into a row-major buffer
/// `TRANSPOSE_DEPTH` columns at a time before a sequential product.
fn transposed_bands(dst: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let rows = dst.nrows().div_ceil(rayon::current_num_threads());
    let depth = a.ncols();
    dst.par_row_chunks_mut(rows)
        .enumerate()
        .for_each(|(i, mut d)| {
            let band = a.subrows(i * rows, d.nrows());
            // Each panel is written in full before it is read.
            let mut buf = crate::pool::overwritten(d.nrows() * TRANSPOSE_DEPTH.min(depth));
            if depth == 0 && beta == Accum::Replace {
                d.fill(0.0);
            }
            for k0 in (0..depth).step_by(TRANSPOSE_DEPTH) {
                let k = TRANSPOSE_DEPTH.min(depth - k0);
                let panel = &mut buf[..d.nrows() * k];
                copy_to_row_major(band.subcols(k0, k), panel);
                let panel = MatRef::from_row_major_slice(panel, d.nrows(), k);
                let step = if k0 == 0 { beta } else { Accum::Add };
                let bk = b.subrows(k0, k);
                faer_seq(d.as_mut(), step, panel, bk);
            }
            crate::pool::recycle(buf);
        });
}

/// `dst` = `src` in row-major order, whatever `src`'s strides, in square blocks so that a
/// column-major `src` is read a few cache lines at a time (faer's `copy_from` walked it element
/// by element, several times slower; docs/performance.md).
fn copy_to_row_major(src: MatRef<'_, f32>, dst: &mut [f32]) {
    const BLOCK: usize = 32;
    let (rows, cols) = (src.nrows(), src.ncols());
    for i0 in (0..rows).step_by(BLOCK) {
        for j0 in (0..cols).step_by(BLOCK) {
            for i in i0..(i0 + BLOCK).min(rows) {
                let out = &mut dst[i * cols + j0..i * cols + (j0 + BLOCK).min(cols)];
                for (j, o) in (j0..).zip(out) {
                    *o = src[(i, j)];
                }
            }
        }
    }
}

/// Tiles of dst spread over the threads, each a sequential product in `TILE_DEPTH` steps.
fn tiles(dst: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let depth = a.ncols();
    dst.par_row_chunks_mut(TILE_ROWS)
        .enumerate()
        .flat_map(|(bi, rows)| {
            rows.par_col_chunks_mut(TILE_COLS)
                .enumerate()
                .map(move |(bj, tile)| (bi * TILE_ROWS, bj * TILE_COLS, tile))
        })
        .for_each(|(i0, j0, mut tile)| {
            let (m, n) = (tile.nrows(), tile.ncols());
            if depth == 0 && beta == Accum::Replace {
                tile.fill(0.0);
            }
            for k0 in (0..depth).step_by(TILE_DEPTH) {
                let k = TILE_DEPTH.min(depth - k0);
                let step = if k0 == 0 { beta } else { Accum::Add };
                let (at, bt) = (a.submatrix(i0, k0, m, k), b.submatrix(k0, j0, k, n));
                faer_seq(tile.as_mut(), step, at, bt);
            }
        });
}

/// `dst (+)= a · b`, parallel when large enough.
pub fn gemm(dst: MatMut<'_, f32>, accumulate: bool, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let par = gemm_par(a.nrows(), b.ncols(), a.ncols());
    gemm_with(dst, accumulate, a, b, par);
}

/// Shapes of a (batched) product: batch dims, stored (rows, cols) of a and b, and (m, k, n).
struct MatmulDims {
    batch: Vec<usize>,
    a_rc: (usize, usize),
    b_rc: (usize, usize),
    m: usize,
    k: usize,
    n: usize,
}

fn dims(a: &[usize], b: &[usize], trans_a: bool, trans_b: bool) -> Result<MatmulDims, Error> {
    let bad = |why: &str| Error::Shape {
        op: "matmul",
        detail: format!("a {a:?} (trans {trans_a}) and b {b:?} (trans {trans_b}): {why}"),
    };
    if a.len() < 2 || a.len() != b.len() {
        return Err(bad("need two 2-D, or two equally ranked batched, operands"));
    }
    let r = a.len();
    if a[..r - 2] != b[..r - 2] {
        return Err(bad("batch axes differ"));
    }
    let a_rc = (a[r - 2], a[r - 1]);
    let b_rc = (b[r - 2], b[r - 1]);
    let (m, k) = if trans_a { (a_rc.1, a_rc.0) } else { a_rc };
    let (k2, n) = if trans_b { (b_rc.1, b_rc.0) } else { b_rc };
    if k != k2 {
        return Err(bad("inner dimensions differ"));
    }
    Ok(MatmulDims {
        batch: a[..r - 2].to_vec(),
        a_rc,
        b_rc,
        m,
        k,
        n,
    })
}

/// Runs `job(batch_index, dst_chunk)` over equal chunks of `out`, in parallel across batches
/// when each product is too small to parallelise inside.
fn per_batch(out: &mut [f32], chunk: usize, macs: usize, job: impl Fn(usize, &mut [f32]) + Sync) {
    if chunk == 0 {
        return;
    }
    if macs < PAR_MIN_MACS && out.len() > chunk {
        out.par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| job(i, c));
    } else {
        out.chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| job(i, c));
    }
}

/// `op(a) · op(b)` over the last two axes.
pub fn matmul(a: &Tensor, b: &Tensor, trans_a: bool, trans_b: bool) -> Result<Tensor, Error> {
    let d = dims(a.shape(), b.shape(), trans_a, trans_b)?;
    let mut shape = d.batch.clone();
    shape.extend([d.m, d.n]);
    // Every element is written by a product that replaces dst, unless the depth is empty.
    let numel = shape.iter().product();
    let mut out = if d.k > 0 {
        crate::pool::overwritten(numel)
    } else {
        crate::pool::filled(numel, 0.0)
    };
    let (asz, bsz) = (d.a_rc.0 * d.a_rc.1, d.b_rc.0 * d.b_rc.1);
    // Threads go either across batches (small products) or inside each product (see per_batch).
    let par_inner = d.batch.iter().product::<usize>() == 1 || d.m * d.n * d.k >= PAR_MIN_MACS;
    per_batch(&mut out, d.m * d.n, d.m * d.n * d.k, |i, dst| {
        let av = view(
            &a.data()[i * asz..(i + 1) * asz],
            d.a_rc.0,
            d.a_rc.1,
            trans_a,
        );
        let bv = view(
            &b.data()[i * bsz..(i + 1) * bsz],
            d.b_rc.0,
            d.b_rc.1,
            trans_b,
        );
        let dst = MatMut::from_row_major_slice_mut(dst, d.m, d.n);
        let par = if par_inner {
            gemm_par(d.m, d.n, d.k)
        } else {
            Par::Seq
        };
        gemm_with(dst, false, av, bv, par);
    });
    Ok(Tensor::from_parts(shape, out))
}

/// Gradients of `matmul` for the operands that need one, as GEMMs on transposed views:
/// with G = dC, d op(a) = G·op(b)ᵀ and d op(b) = op(a)ᵀ·G, transposed back when the operand was
/// used transposed.
pub(crate) fn matmul_backward(
    a: &Tensor,
    b: &Tensor,
    g: &Tensor,
    trans_a: bool,
    trans_b: bool,
    need_a: bool,
    need_b: bool,
) -> (Option<Tensor>, Option<Tensor>) {
    let d = dims(a.shape(), b.shape(), trans_a, trans_b).expect("shapes were checked in forward");
    let (asz, bsz, gsz) = (d.a_rc.0 * d.a_rc.1, d.b_rc.0 * d.b_rc.1, d.m * d.n);
    let (ar, ac) = d.a_rc;
    let (br, bc) = d.b_rc;
    let macs = d.m * d.n * d.k;
    let par_inner = d.batch.iter().product::<usize>() == 1 || macs >= PAR_MIN_MACS;
    let par = |m, n, k| {
        if par_inner {
            gemm_par(m, n, k)
        } else {
            Par::Seq
        }
    };
    let da = need_a.then(|| {
        let mut out = crate::pool::filled(a.numel(), 0.0);
        per_batch(&mut out, asz, macs, |i, dst| {
            let gi = &g.data()[i * gsz..(i + 1) * gsz];
            let bi = &b.data()[i * bsz..(i + 1) * bsz];
            let dst = MatMut::from_row_major_slice_mut(dst, ar, ac);
            if trans_a {
                gemm_with(
                    dst,
                    false,
                    view(bi, br, bc, trans_b),
                    view(gi, d.m, d.n, true),
                    par(d.k, d.m, d.n),
                );
            } else {
                gemm_with(
                    dst,
                    false,
                    view(gi, d.m, d.n, false),
                    view(bi, br, bc, !trans_b),
                    par(d.m, d.k, d.n),
                );
            }
        });
        Tensor::from_parts(a.shape().to_vec(), out)
    });
    let db = need_b.then(|| {
        let mut out = crate::pool::filled(b.numel(), 0.0);
        per_batch(&mut out, bsz, macs, |i, dst| {
            let gi = &g.data()[i * gsz..(i + 1) * gsz];
            let ai = &a.data()[i * asz..(i + 1) * asz];
            let dst = MatMut::from_row_major_slice_mut(dst, br, bc);
            if trans_b {
                gemm_with(
                    dst,
                    false,
                    view(gi, d.m, d.n, true),
                    view(ai, ar, ac, trans_a),
                    par(d.n, d.k, d.m),
                );
            } else {
                gemm_with(
                    dst,
                    false,
                    view(ai, ar, ac, !trans_a),
                    view(gi, d.m, d.n, false),
                    par(d.k, d.n, d.m),
                );
            }
        });
        Tensor::from_parts(b.shape().to_vec(), out)
    });
    (da, db)
}

/// Row count and feature sizes of `linear`, checking x `[.., in]`, w `[out, in]`, b `[out]`.
fn linear_dims(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<(usize, usize, usize), Error> {
    let bad = || Error::Shape {
        op: "linear",
        detail: format!(
            "x {:?}, w {:?}, b {:?}: need x [.., in], w [out, in], b [out]",
            x.shape(),
            w.shape(),
            b.map(|b| b.shape().to_vec())
        ),
    };
    if x.ndim() == 0 || w.ndim() != 2 || w.shape()[1] != x.shape()[x.ndim() - 1] {
        return Err(bad());
    }
    let (out, inp) = (w.shape()[0], w.shape()[1]);
    if b.is_some_and(|b| b.shape() != [out]) {
        return Err(bad());
    }
    Ok((x.numel() / inp.max(1), inp, out))
}

/// `x · wᵀ + b` over the last axis of x.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor, Error> {
    let (rows, inp, outf) = linear_dims(x, w, b)?;
    // The bias rows or a product that replaces dst write every element, unless there is
    // neither a bias nor any depth.
    let mut out = if b.is_some() || inp > 0 {
        crate::pool::overwritten(rows * outf)
    } else {
        crate::pool::filled(rows * outf, 0.0)
    };
    if let Some(b) = b {
        for row in out.chunks_mut(outf.max(1)) {
            row.copy_from_slice(b.data());
        }
    }
    let dst = MatMut::from_row_major_slice_mut(&mut out, rows, outf);
    gemm(
        dst,
        b.is_some(),
        view(x.data(), rows, inp, false),
        view(w.data(), outf, inp, true),
    );
    let mut shape = x.shape().to_vec();
    *shape.last_mut().expect("x has rank ≥ 1") = outf;
    Ok(Tensor::from_parts(shape, out))
}

/// Gradients of `linear`: dx = G·w, dw = Gᵀ·x, db = column sums of G.
pub(crate) fn linear_backward(
    x: &Tensor,
    w: &Tensor,
    g: &Tensor,
    need: [bool; 3],
) -> (Option<Tensor>, Option<Tensor>, Option<Tensor>) {
    let (outf, inp) = (w.shape()[0], w.shape()[1]);
    let rows = x.numel() / inp.max(1);
    let gv = view(g.data(), rows, outf, false);
    // Both products below PAR_MIN_MACS would run on one thread one after the other: side by
    // side instead, one per thread.
    let side_by_side =
        need[0] && need[1] && rows * inp * outf < PAR_MIN_MACS && rayon::current_num_threads() > 1;
    let dx = || {
        need[0].then(|| {
            // A product that replaces dst writes every element, unless its depth is empty.
            let mut d = if outf > 0 {
                crate::pool::overwritten(x.numel())
            } else {
                crate::pool::filled(x.numel(), 0.0)
            };
            gemm(
                MatMut::from_row_major_slice_mut(&mut d, rows, inp),
                false,
                gv,
                view(w.data(), outf, inp, false),
            );
            Tensor::from_parts(x.shape().to_vec(), d)
        })
    };
    let dw = || {
        need[1].then(|| {
            let mut d = crate::pool::filled(w.numel(), 0.0);
            gemm(
                MatMut::from_row_major_slice_mut(&mut d, outf, inp),
                false,
                view(g.data(), rows, outf, true),
                view(x.data(), rows, inp, false),
            );
            Tensor::from_parts(w.shape().to_vec(), d)
        })
    };
    let (dx, dw) = if side_by_side {
        rayon::join(dx, dw)
    } else {
        (dx(), dw())
    };
    // Column sums of G, as the adjoint of broadcasting b over the rows.
    let db = need[2].then(|| crate::ops::elementwise::sum_to(&g.view_as(&[rows, outf]), &[outf]));
    (dx, dw, db)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn rand(shape: &[usize], rng: &mut SplitMix64) -> Tensor {
        Tensor::uniform(shape, -1.0, 1.0, rng)
    }

    /// Naive triple loop on stored layouts: the oracle for every transpose combination.
    fn naive(a: &Tensor, b: &Tensor, ta: bool, tb: bool) -> Vec<f32> {
        let r = a.ndim();
        let (ar, ac) = (a.shape()[r - 2], a.shape()[r - 1]);
        let (br, bc) = (b.shape()[r - 2], b.shape()[r - 1]);
        let (m, k) = if ta { (ac, ar) } else { (ar, ac) };
        let n = if tb { br } else { bc };
        let batches: usize = a.shape()[..r - 2].iter().product();
        let mut out = Vec::new();
        for bi in 0..batches {
            let ad = &a.data()[bi * ar * ac..];
            let bd = &b.data()[bi * br * bc..];
            for i in 0..m {
                for j in 0..n {
                    let mut s = 0.0f64;
                    for p in 0..k {
                        let av = if ta { ad[p * ac + i] } else { ad[i * ac + p] };
                        let bv = if tb { bd[j * bc + p] } else { bd[p * bc + j] };
                        s += av as f64 * bv as f64;
                    }
                    out.push(s as f32);
                }
            }
        }
        out
    }

    /// Per batch, the transpose of a row-major r×c matrix.
    fn transpose_last2(v: &[f32], batch: usize, r: usize, c: usize) -> Vec<f32> {
        let mut out = vec![0.0; v.len()];
        for b in 0..batch {
            for i in 0..r {
                for j in 0..c {
                    out[b * r * c + j * r + i] = v[b * r * c + i * c + j];
                }
            }
        }
        out
    }

    fn assert_close(got: &[f32], want: &[f32], tol: f32) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * (1.0 + w.abs()),
                "element {i}: {g} vs {w}"
            );
        }
    }

    #[test]
    fn matmul_all_layouts_match_naive() {
        let mut rng = SplitMix64::new(1);
        // Sizes on both sides of the parallel threshold, batched and not.
        for &(batch, m, k, n) in &[
            (1usize, 3usize, 4usize, 5usize),
            (1, 200, 190, 210),
            (3, 7, 9, 11),
            (2, 160, 170, 180),
            (2, 200, 190, 210),
        ] {
            for ta in [false, true] {
                for tb in [false, true] {
                    let a_shape = if ta { [batch, k, m] } else { [batch, m, k] };
                    let b_shape = if tb { [batch, n, k] } else { [batch, k, n] };
                    let (a_shape, b_shape): (&[usize], &[usize]) = if batch == 1 {
                        (&a_shape[1..], &b_shape[1..])
                    } else {
                        (&a_shape, &b_shape)
                    };
                    let a = rand(a_shape, &mut rng);
                    let b = rand(b_shape, &mut rng);
                    let c = matmul(&a, &b, ta, tb).unwrap();
                    assert_close(c.data(), &naive(&a, &b, ta, tb), 1e-5);
                    // Backward: d op(a) = G·op(b)ᵀ, d op(b) = op(a)ᵀ·G, transposed back.
                    let g = rand(c.shape(), &mut rng);
                    let (da, db) = matmul_backward(&a, &b, &g, ta, tb, true, true);
                    let d_opa = naive(&g, &b, false, !tb);
                    let d_opb = naive(&a, &g, !ta, false);
                    let want_a = if ta {
                        transpose_last2(&d_opa, batch, m, k)
                    } else {
                        d_opa
                    };
                    let want_b = if tb {
                        transpose_last2(&d_opb, batch, k, n)
                    } else {
                        d_opb
                    };
                    assert_close(da.unwrap().data(), &want_a, 1e-5);
                    assert_close(db.unwrap().data(), &want_b, 1e-5);
                }
            }
        }
    }

    /// Every parallel split against the naive product: each (m, k, n, layout) case names the
    /// split it must take, so a change of policy cannot silently skip a scheme. Depths cover
    /// one and several steps of the banded and tiled schemes, and an empty one; with and
    /// without accumulation.
    #[test]
    fn parallel_splits_match_naive() {
        let mut rng = SplitMix64::new(3);
        let cases = [
            // (m, k, n), (trans a, trans b, column-major dst), split
            ((300, 300, 1100), (false, false, false), Split::Bands),
            ((1100, 300, 30), (false, false, false), Split::Bands),
            ((300, 0, 1100), (false, false, false), Split::Bands),
            (
                (300, 1100, 600),
                (true, false, false),
                Split::TransposedBands,
            ),
            ((300, 0, 600), (true, false, false), Split::TransposedBands),
            ((700, 600, 200), (true, false, false), Split::Tiles),
            ((700, 0, 200), (true, false, false), Split::Tiles),
            ((5, 20, 7), (true, false, false), Split::FaerParallel),
            ((40, 2001, 30), (false, false, false), Split::Depth),
            ((40, 2001, 30), (true, false, false), Split::Depth),
            ((30, 2001, 40), (false, true, false), Split::Depth),
            ((30, 2001, 40), (false, false, true), Split::Depth),
            ((300, 300, 1100), (false, true, false), Split::FaerParallel),
            ((300, 300, 1100), (false, false, true), Split::FaerParallel),
        ];
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        // More threads than depth steps fit: the last slices are empty (4×17×4 on 8 threads).
        let wide_pool = rayon::ThreadPoolBuilder::new()
            .num_threads(8)
            .build()
            .unwrap();
        let (a, b) = (rand(&[4, 17], &mut rng), rand(&[17, 4], &mut rng));
        let mut got = vec![0.0; 16];
        wide_pool.install(|| {
            let dst = MatMut::from_row_major_slice_mut(&mut got, 4, 4);
            let (av, bv) = (view(a.data(), 4, 17, false), view(b.data(), 17, 4, false));
            assert_eq!(split_for(&dst, &av, &bv), Split::Depth);
            gemm_with(dst, false, av, bv, Par::rayon(0));
        });
        assert_close(&got, &naive(&a, &b, false, false), 1e-5);
        for ((m, k, n), (ta, tb, dst_col_major), split) in cases {
            for accumulate in [false, true] {
                let a_shape = if ta { [k, m] } else { [m, k] };
                let b_shape = if tb { [n, k] } else { [k, n] };
                let (a, b) = (rand(&a_shape, &mut rng), rand(&b_shape, &mut rng));
                let start = rand(&[m, n], &mut rng);
                let mut want = naive(&a, &b, ta, tb);
                if accumulate {
                    want.iter_mut().zip(start.data()).for_each(|(w, s)| *w += s);
                }
                // A column-major dst is the row-major [n, m] buffer, transposed.
                let mut buf = if dst_col_major {
                    transpose_last2(start.data(), 1, m, n)
                } else {
                    start.data().to_vec()
                };
                let dst = if dst_col_major {
                    MatMut::from_row_major_slice_mut(&mut buf, n, m).transpose_mut()
                } else {
                    MatMut::from_row_major_slice_mut(&mut buf, m, n)
                };
                let (av, bv) = (
                    view(a.data(), a.shape()[0], a.shape()[1], ta),
                    view(b.data(), b.shape()[0], b.shape()[1], tb),
                );
                pool.install(|| {
                    assert_eq!(split_for(&dst, &av, &bv), split, "{m}×{k}×{n} {ta} {tb}");
                    gemm_with(dst, accumulate, av, bv, Par::rayon(0));
                });
                let got = if dst_col_major {
                    transpose_last2(&buf, 1, n, m)
                } else {
                    buf
                };
                // f32 sums of k products of magnitude ≤ 1, in faer's blocked order: the
                // rounding grows with k, so the bound is 1e-7·k (1.1e-4 at k = 1100).
                assert_close(&got, &want, 1e-7 * k.max(100) as f32);
            }
        }
    }

    #[test]
    fn matmul_rejects_bad_shapes() {
        let a = Tensor::zeros(&[2, 3]);
        let e = matmul(&a, &Tensor::zeros(&[2, 3]), false, false).unwrap_err();
        assert!(e.to_string().contains("[2, 3]"), "{e}");
        assert!(matmul(&a, &Tensor::zeros(&[2, 3]), false, true).is_ok());
        assert!(matmul(
            &Tensor::zeros(&[2, 2, 3]),
            &Tensor::zeros(&[3, 3, 4]),
            false,
            false
        )
        .is_err());
    }

    #[test]
    fn linear_matches_naive() {
        let mut rng = SplitMix64::new(2);
        let x = rand(&[5, 2, 7], &mut rng);
        let w = rand(&[3, 7], &mut rng);
        let b = rand(&[3], &mut rng);
        let y = linear(&x, &w, Some(&b)).unwrap();
        assert_eq!(y.shape(), &[5, 2, 3]);
        let x2 = x.clone().reshaped(&[10, 7]).unwrap();
        let mut want = naive(&x2, &w, false, true);
        for (i, v) in want.iter_mut().enumerate() {
            *v += b.data()[i % 3];
        }
        assert_close(y.data(), &want, 1e-5);
        assert!(linear(&x, &Tensor::zeros(&[3, 6]), None).is_err());
    }
}
