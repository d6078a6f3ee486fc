//! Row gathers (with the neighbour-table sentinel) and column gathers, the weighted neighbour sums of KPConv and
//! the decoder, and the neighbourhood max-pool of the KPConv strided shortcut, with their
//! scatter-add adjoints. Tables are `u32` (as the geometry builds them), row-major M×K, with
//! the support count N as the sentinel.

use super::PAR_ELEMENTS;
use crate::ops::elementwise::CHUNK;
use crate::ops::matmul::{gemm_with, view};
use crate::{Error, Tensor};
use faer::{MatMut, Par};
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
    idx: &[u32],
    sentinel: bool,
    op: &'static str,
) -> Result<Tensor, Error> {
    let (rows, len) = rows_of(x, op)?;
    let limit = if sentinel { rows + 1 } else { rows };
    if let Some(bad) = idx.iter().find(|&&i| i as usize >= limit) {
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
    let mut out = crate::pool::overwritten(idx.len() * len);
    let d = x.data();
    let copy = |(dst, &i): (&mut [f32], &u32)| {
        let i = i as usize;
        if i < rows {
            dst.copy_from_slice(&d[i * len..(i + 1) * len]);
        } else {
            dst.fill(0.0);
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

/// Columns `idx` of a `[C, N]` matrix as the rows of `[idx.len(), C]` (a transpose and a row
/// gather in one pass, for a few pixels of a channel-major map); index N gives a zero row.
pub(crate) fn gather_columns(x: &Tensor, idx: &[u32]) -> Result<Tensor, Error> {
    let &[c, n] = x.shape() else {
        return Err(Error::Shape {
            op: "gather_columns",
            detail: format!("x must be [C, N], got {:?}", x.shape()),
        });
    };
    if let Some(bad) = idx.iter().find(|&&i| i as usize > n) {
        return Err(Error::Index {
            op: "gather_columns",
            detail: format!(
                "column {bad} of a tensor of shape {:?} (allowed ≤ {n})",
                x.shape()
            ),
        });
    }
    let mut out = crate::pool::overwritten(idx.len() * c);
    let d = x.data();
    let copy = |(dst, &i): (&mut [f32], &u32)| {
        let i = i as usize;
        if i < n {
            dst.iter_mut()
                .enumerate()
                .for_each(|(ch, v)| *v = d[ch * n + i]);
        } else {
            dst.fill(0.0);
        }
    };
    if c > 0 {
        if out.len() >= PAR_ELEMENTS {
            out.par_chunks_mut(c).zip(idx.par_iter()).for_each(copy);
        } else {
            out.chunks_mut(c).zip(idx.iter()).for_each(copy);
        }
    }
    Ok(Tensor::from_parts(vec![idx.len(), c], out))
}

/// Adjoint of [`gather_columns`]: `[C, N]` with row i of g added into column `idx[i]`, in
/// index order (the sums of [`scatter_add_rows`] on the transpose, bit for bit).
pub(crate) fn scatter_add_columns(g: &Tensor, idx: &[u32], shape: &[usize]) -> Tensor {
    let (c, n) = (shape[0], shape[1]);
    let gd = g.data();
    let mut out = crate::pool::filled(c * n, 0.0);
    let channel = |(ch, dst): (usize, &mut [f32])| {
        for (i, &j) in idx.iter().enumerate() {
            if (j as usize) < n {
                dst[j as usize] += gd[i * c + ch];
            }
        }
    };
    if n > 0 {
        if c * n >= PAR_ELEMENTS {
            out.par_chunks_mut(n).enumerate().for_each(channel);
        } else {
            out.chunks_mut(n).enumerate().for_each(channel);
        }
    }
    Tensor::from_parts(shape.to_vec(), out)
}

/// A table's entries grouped by the source row they name: the entries naming row j are
/// `entries[start[j]..start[j + 1]]`, in table order (a counting sort; sentinels, = `n`, last).
/// Summing each row's contributions in that order, one row per task, makes the scatter-add
/// adjoints bit-reproducible for any thread count without per-thread copies of the output.
fn invert(table: &[u32], n: usize) -> (Vec<usize>, Vec<u32>) {
    let mut start = vec![0usize; n + 2];
    for &j in table {
        start[j as usize + 1] += 1;
    }
    for j in 0..=n {
        start[j + 1] += start[j];
    }
    let mut fill = start.clone();
    let mut entries = vec![0u32; table.len()];
    for (e, &j) in table.iter().enumerate() {
        entries[fill[j as usize]] = e as u32;
        fill[j as usize] += 1;
    }
    (start, entries)
}

/// Adjoint of `gather_rows`: adds row `i` of `g` into row `idx[i]` (sentinel rows dropped),
/// through the inverted table: each output row sums its sources in increasing i, the order of
/// the sequential scatter.
pub(crate) fn scatter_add_rows(g: &Tensor, idx: &[u32], shape: &[usize]) -> Tensor {
    let rows = shape[0];
    let total: usize = shape.iter().product();
    let len = total.checked_div(rows).unwrap_or(0);
    let (start, entries) = invert(idx, rows);
    let gd = g.data();
    let mut out = crate::pool::overwritten(total);
    let row = |(j, dst): (usize, &mut [f32])| {
        dst.fill(0.0);
        for &e in &entries[start[j]..start[j + 1]] {
            let src = &gd[e as usize * len..(e as usize + 1) * len];
            dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
        }
    };
    if len > 0 {
        if total >= PAR_ELEMENTS {
            out.par_chunks_mut(len).enumerate().for_each(row);
        } else {
            out.chunks_mut(len).enumerate().for_each(row);
        }
    }
    Tensor::from_parts(shape.to_vec(), out)
}

/// Marks "the sentinel's zero row won the max" in `gather_max`'s argmax.
pub(crate) const SENTINEL_WON: u32 = u32::MAX;

/// For x `[N, C]` and an M×K table, `[M, C]` maxima over each row's neighbours (sentinel N =
/// zero vector) and, per output element, the winning source row (first maximum in table
/// order) or `SENTINEL_WON`.
pub(crate) fn gather_max(x: &Tensor, table: &[u32], k: usize) -> Result<(Tensor, Vec<u32>), Error> {
    if x.ndim() != 2 {
        return Err(Error::Shape {
            op: "gather_max",
            detail: format!("x must be [N, C], got {:?}", x.shape()),
        });
    }
    let (n, c) = (x.shape()[0], x.shape()[1]);
    let m = check_table(table, k, n, "gather_max")?;
    let mut out = crate::pool::overwritten(m * c);
    let mut arg = vec![0u32; m * c];
    let d = x.data();
    let zeros = vec![0.0f32; c];
    let row = |(q, (o, a)): (usize, (&mut [f32], &mut [u32]))| {
        max_row(o, a, &table[q * k..(q + 1) * k], d, &zeros)
    };
    if c > 0 {
        out.par_chunks_mut(c)
            .zip(arg.par_chunks_mut(c))
            .enumerate()
            .for_each(row);
    }
    Ok((Tensor::from_parts(vec![m, c], out), arg))
}

crate::simd_kernel! {
    /// One output row of `gather_max`: the channel-wise maximum over the `neighbours`' rows of x
    /// (`zeros` for a sentinel) and the winning row of each channel; a `simd_kernel!` (the selects
    /// are compute-bound).
    fn max_row(o: &mut [f32], a: &mut [u32], neighbours: &[u32], x: &[f32], zeros: &[f32]) {
        let c = o.len();
        o.fill(f32::NEG_INFINITY);
        a.fill(SENTINEL_WON);
        // Neighbour by neighbour over contiguous rows; a strict > keeps the first maximum.
        // Selects rather than branches, so the channel loop runs in vector lanes.
        for &j in neighbours {
            let (src, who_id) = match x.get(j as usize * c..(j as usize + 1) * c) {
                Some(src) => (src, j),
                None => (zeros, SENTINEL_WON),
            };
            for ((best, who), &v) in o.iter_mut().zip(a.iter_mut()).zip(src) {
                let wins = v > *best;
                *best = if wins { v } else { *best };
                *who = if wins { who_id } else { *who };
            }
        }
    }
}

/// Adjoint of `gather_max`: each output gradient goes to its winning row (sequential: one
/// add per output element, in query order).
pub(crate) fn gather_max_backward(g: &Tensor, argmax: &[u32], shape: &[usize]) -> Tensor {
    let (n, c) = (shape[0], shape[1]);
    let mut out = crate::pool::filled(n * c, 0.0);
    let gd = g.data();
    for (gs, who) in gd.chunks(c.max(1)).zip(argmax.chunks(c.max(1))) {
        for (ch, (&v, &w)) in gs.iter().zip(who).enumerate() {
            if w != SENTINEL_WON {
                out[w as usize * c + ch] += v;
            }
        }
    }
    Tensor::from_parts(shape.to_vec(), out)
}

/// Checks an M×K neighbour table against `n` support rows (sentinel = `n`).
fn check_table(table: &[u32], k: usize, n: usize, op: &'static str) -> Result<usize, Error> {
    if k == 0 || table.len() % k != 0 {
        return Err(Error::Shape {
            op,
            detail: format!("table of {} entries is not M×K with K = {k}", table.len()),
        });
    }
    if let Some(bad) = table.iter().find(|&&i| i as usize > n) {
        return Err(Error::Index {
            op,
            detail: format!("neighbour {bad} for {n} support rows (sentinel is {n})"),
        });
    }
    Ok(table.len() / k)
}

/// Weighted neighbour sums, the core of KPConv and of the decoder's interpolation: for x
/// `[N, C]`, an M×K table (sentinel N) and weights `[M, K, P]`, the output `[M, P, C]` holds
/// `out[m, p] = Σ_k w[m, k, p] · x[table[m, k]]`. The gathered `[M, K, C]` tensor (K/P times
/// the output) is never stored: each query gathers its K rows into an L1-sized scratch and
/// multiplies them by its weights with faer. Against accumulating `w · x[j]` row by row (this
/// crate's baseline-x86-64 loops, skipping zero weights) that made a level-0 KPConv's forward
/// about twice as fast (docs/performance.md); it is also no slower than the composition
/// `gather_rows` → batched `matmul`
/// (benches/kpconv.rs) while using a third of its memory. With one weight per neighbour
/// (P = 1, the interpolation) the rows are summed in place instead, in table order.
pub(crate) fn neighbor_sum(
    x: &Tensor,
    table: &[u32],
    k: usize,
    weights: &Tensor,
) -> Result<Tensor, Error> {
    const OP: &str = "neighbor_sum";
    if x.ndim() != 2 {
        return Err(Error::Shape {
            op: OP,
            detail: format!("x must be [N, C], got {:?}", x.shape()),
        });
    }
    let (n, c) = (x.shape()[0], x.shape()[1]);
    let m = check_table(table, k, n, OP)?;
    if weights.ndim() != 3 || weights.shape()[0] != m || weights.shape()[1] != k {
        return Err(Error::Shape {
            op: OP,
            detail: format!(
                "weights must be [M, K, P] = [{m}, {k}, P] for the table, got {:?}",
                weights.shape()
            ),
        });
    }
    let p = weights.shape()[2];
    let mut out = crate::pool::overwritten(m * p * c);
    let (xd, wd) = (x.data(), weights.data());
    if p == 1 {
        // One weight per neighbour (the decoder's interpolation): each row is a weighted sum
        // of K rows of x, accumulated in place. The gather and a [1, K]·[K, C] product per
        // query cost more than the sum itself.
        let queries = |(t, o): (usize, &mut [f32])| {
            let first = t * QUERIES_PER_TASK;
            let q = first..first + o.len() / c;
            let (t, w) = (&table[q.start * k..q.end * k], &wd[q.start * k..q.end * k]);
            interpolation_sums(o, t, w, xd, c, k);
        };
        if c > 0 {
            out.par_chunks_mut(QUERIES_PER_TASK * c)
                .enumerate()
                .for_each(queries);
        }
        return Ok(Tensor::from_parts(vec![m, p, c], out));
    }
    // Per query: its K rows of x into a small scratch (zero rows for sentinels), then one
    // sequential faer product [P, K]·[K, C] with the weights read transposed in place.
    let queries = |(t, o): (usize, &mut [f32])| {
        let mut rows = vec![0.0f32; k * c];
        for (i, dst) in o.chunks_exact_mut(p * c).enumerate() {
            let q = t * QUERIES_PER_TASK + i;
            gather_into(&mut rows, &table[q * k..(q + 1) * k], xd, n, c);
            gemm_with(
                MatMut::from_row_major_slice_mut(dst, p, c),
                false,
                view(&wd[q * k * p..(q + 1) * k * p], k, p, true),
                view(&rows, k, c, false),
                Par::Seq,
            );
        }
    };
    if p * c > 0 {
        out.par_chunks_mut(QUERIES_PER_TASK * p * c)
            .enumerate()
            .for_each(queries);
    }
    Ok(Tensor::from_parts(vec![m, p, c], out))
}

crate::simd_kernel! {
    /// The interpolation's forward for consecutive queries: `out` row q = Σ_k w[q, k] · x[table[q,
    /// k]] over the query's K entries in table order (sentinels skipped); a `simd_kernel!`.
    fn interpolation_sums(
        out: &mut [f32],
        table: &[u32],
        weights: &[f32],
        x: &[f32],
        c: usize,
        k: usize,
    ) {
        if k == 0 {
            return out.fill(0.0);
        }
        for ((dst, row), wrow) in out
            .chunks_exact_mut(c)
            .zip(table.chunks_exact(k))
            .zip(weights.chunks_exact(k))
        {
            dst.fill(0.0);
            for (&j, &w) in row.iter().zip(wrow) {
                if let Some(src) = x.get(j as usize * c..(j as usize + 1) * c) {
                    dst.iter_mut().zip(src).for_each(|(d, &v)| *d += w * v);
                }
            }
        }
    }
}

crate::simd_kernel! {
    /// The interpolation's adjoint for consecutive queries: w[q, k] · g[q] added into row
    /// table[q, k] of `dx`, query by query in table order (sentinels skipped); a `simd_kernel!`.
    fn interpolation_scatter(
        dx: &mut [f32],
        table: &[u32],
        weights: &[f32],
        g: &[f32],
        c: usize,
        k: usize,
    ) {
        if k == 0 {
            return;
        }
        for ((gq, row), wrow) in g
            .chunks_exact(c)
            .zip(table.chunks_exact(k))
            .zip(weights.chunks_exact(k))
        {
            for (&j, &w) in row.iter().zip(wrow) {
                if let Some(dst) = dx.get_mut(j as usize * c..(j as usize + 1) * c) {
                    dst.iter_mut().zip(gq).for_each(|(d, &v)| *d += w * v);
                }
            }
        }
    }
}

/// Queries per rayon task of the neighbour sums (one scratch of K rows per task).
const QUERIES_PER_TASK: usize = 64;

/// Rows `idx` of the `[n, c]` buffer `x` into `dst` (`idx.len()` rows), zero rows for
/// sentinels (≥ n).
fn gather_into(dst: &mut [f32], idx: &[u32], x: &[f32], n: usize, c: usize) {
    for (row, &j) in dst.chunks_exact_mut(c).zip(idx) {
        let j = j as usize;
        if j < n {
            row.copy_from_slice(&x[j * c..(j + 1) * c]);
        } else {
            row.fill(0.0);
        }
    }
}

/// Query blocks of `neighbor_sum_backward`: at most this many private copies of dx.
const SCATTER_BLOCKS: usize = 8;
/// The same for one weight per neighbour (P = 1).
const INTERPOLATION_BLOCKS: usize = 2;

/// Adjoint of `neighbor_sum` with respect to x: `dx[j] = Σ_{(m, k): table[m, k] = j} Σ_p
/// w[m, k, p] · g[m, p]`, walked in query order like the forward: per query one faer product
/// `[K, P]·[P, C]` gives the K rows it sends back (g and the weights read once, contiguously),
/// which are added to their source rows of dx (P times smaller than g when M = N, so it stays
/// in cache). The queries are cut into a fixed number of blocks (from the shapes only), each
/// adds into its own copy of dx, and the copies are summed in block order: bit-reproducible for
/// any thread count. (Walking an inverted table per source row instead reads g at random, and
/// was clearly slower, as was the row-by-row loop before the faer products; docs/performance.md.)
pub(crate) fn neighbor_sum_backward(
    g: &Tensor,
    table: &[u32],
    k: usize,
    weights: &Tensor,
    n: usize,
) -> Tensor {
    let (m, p) = (weights.shape()[0], weights.shape()[2]);
    let c = g.numel().checked_div(m * p).unwrap_or(0);
    let (gd, wd) = (g.data(), weights.data());
    // Enough queries per block to outweigh clearing and summing its n·c copy. With one weight
    // per neighbour a query adds only K·C values, and its scattered adds into copies larger
    // than L2 made more blocks slower (docs/performance.md, `index.rs`).
    let blocks = if p == 1 {
        INTERPOLATION_BLOCKS.min(m.max(1))
    } else {
        (m * k / n.max(1)).clamp(1, SCATTER_BLOCKS)
    };
    let per = m.div_ceil(blocks).max(1);
    let block = |b: usize| {
        let mut dx = crate::pool::filled(n * c, 0.0);
        let queries = b * per..((b + 1) * per).min(m);
        if p == 1 {
            // One weight per neighbour: w · g[q] straight into each source row.
            let (q, gq) = (&queries, &gd[queries.start * c..queries.end * c]);
            let (t, w) = (&table[q.start * k..q.end * k], &wd[q.start * k..q.end * k]);
            interpolation_scatter(&mut dx, t, w, gq, c, k);
            return dx;
        }
        let mut rows = vec![0.0f32; k * c];
        for q in queries {
            // The K rows this query sends back, [K, P]·[P, C], added to their sources.
            gemm_with(
                MatMut::from_row_major_slice_mut(&mut rows, k, c),
                false,
                view(&wd[q * k * p..(q + 1) * k * p], k, p, false),
                view(&gd[q * p * c..(q + 1) * p * c], p, c, false),
                Par::Seq,
            );
            for (src, &j) in rows.chunks_exact(c).zip(&table[q * k..(q + 1) * k]) {
                let j = j as usize;
                if j < n {
                    let dst = &mut dx[j * c..(j + 1) * c];
                    dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
                }
            }
        }
        dx
    };
    if c == 0 {
        return Tensor::zeros(&[n, c]);
    }
    let mut copies: Vec<Vec<f32>> = if m * k * c >= PAR_ELEMENTS {
        (0..blocks).into_par_iter().map(block).collect()
    } else {
        (0..blocks).map(block).collect()
    };
    let mut out = copies.remove(0);
    let add = |(i, dst): (usize, &mut [f32])| {
        for copy in &copies {
            let src = &copy[i * CHUNK..i * CHUNK + dst.len()];
            dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
        }
    };
    out.par_chunks_mut(CHUNK).enumerate().for_each(add);
    Tensor::from_parts(vec![n, c], out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `simd_kernel!`s (the AVX2 + FMA build when the CPU has it) give their baseline
    /// build's bits: the max pooling row and the interpolation's sums and scatter.
    #[test]
    fn kernels_give_the_baseline_bits() {
        let mut rng = crate::rng::SplitMix64::new(5);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (n, m, k, c) in [(9, 4, 3, 1), (50, 20, 7, 13), (200, 64, 42, 64)] {
            let x = rng.uniform_vec(n * c, -2.0, 2.0);
            // Entries up to n inclusive: n is the sentinel.
            let table: Vec<u32> = (0..m * k)
                .map(|_| (rng.next_u64() % (n as u64 + 1)) as u32)
                .collect();
            let w = rng.uniform_vec(m * k, 0.0, 1.0);
            let zeros = vec![0.0f32; c];
            let nb = &table[..k];
            let (mut o1, mut a1, mut o2, mut a2) =
                (vec![0.0; c], vec![0; c], vec![0.0; c], vec![0; c]);
            max_row(&mut o1, &mut a1, nb, &x, &zeros);
            max_row::baseline(&mut o2, &mut a2, nb, &x, &zeros);
            assert_eq!((bits(&o1), a1), (bits(&o2), a2), "max row, C {c}");
            let (mut got, mut want) = (vec![0.0; m * c], vec![0.0; m * c]);
            interpolation_sums(&mut got, &table, &w, &x, c, k);
            interpolation_sums::baseline(&mut want, &table, &w, &x, c, k);
            assert_eq!(bits(&got), bits(&want), "interpolation sums, C {c}");
            let g = rng.uniform_vec(m * c, -1.0, 1.0);
            let (mut got, mut want) = (vec![0.0; n * c], vec![0.0; n * c]);
            interpolation_scatter(&mut got, &table, &w, &g, c, k);
            interpolation_scatter::baseline(&mut want, &table, &w, &g, c, k);
            assert_eq!(bits(&got), bits(&want), "interpolation scatter, C {c}");
        }
    }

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
    fn gather_columns_is_the_transposed_row_gather_bit_for_bit() {
        let mut rng = crate::rng::SplitMix64::new(43);
        // Large enough for the parallel paths (PAR_ELEMENTS) and small; repeated indices and
        // sentinels, so the backward sums several rows into a column.
        for (c, n, m) in [(3, 5, 7), (32, 600, 2304)] {
            let x = Tensor::uniform(&[c, n], -1.0, 1.0, &mut rng);
            let idx: Vec<u32> = (0..m)
                .map(|_| (rng.next_u64() % (n as u64 + 1)) as u32)
                .collect();
            let transposed = crate::ops::shape::permute(&x, &[1, 0]).unwrap();
            let want = gather_rows(&transposed, &idx, true, "gather_rows").unwrap();
            let got = gather_columns(&x, &idx).unwrap();
            assert_eq!(got.shape(), want.shape());
            assert_eq!(got.data(), want.data(), "{c}×{n}, {m} indices");
            let g = Tensor::uniform(&[m, c], -1.0, 1.0, &mut rng);
            let rows = scatter_add_rows(&g, &idx, &[n, c]);
            let want = crate::ops::shape::permute(&rows, &[1, 0]).unwrap();
            let got = scatter_add_columns(&g, &idx, &[c, n]);
            assert_eq!(got.data(), want.data(), "{c}×{n}, {m} indices: backward");
        }
        let x = Tensor::zeros(&[2, 3]);
        assert!(gather_columns(&x, &[4]).is_err());
        assert!(gather_columns(&Tensor::zeros(&[6]), &[0]).is_err());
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

    /// gather_max (AVX2 on this CPU when it has it) against the plain branchy loop, exactly:
    /// maxima and winners, with sentinels and repeated rows (ties keep the first).
    #[test]
    fn gather_max_equals_the_plain_loop() {
        let mut rng = crate::rng::SplitMix64::new(8);
        let (n, c, m, k) = (50, 37, 40, 9);
        let x = Tensor::uniform(&[n, c], -1.0, 1.0, &mut rng);
        let table: Vec<u32> = (0..m * k).map(|_| rng.below(n + 3).min(n) as u32).collect();
        let (y, arg) = gather_max(&x, &table, k).unwrap();
        for q in 0..m {
            for ch in 0..c {
                let (mut best, mut who) = (f32::NEG_INFINITY, SENTINEL_WON);
                for &j in &table[q * k..(q + 1) * k] {
                    let v = if (j as usize) < n {
                        x.data()[j as usize * c + ch]
                    } else {
                        0.0
                    };
                    if v > best {
                        best = v;
                        who = if (j as usize) < n { j } else { SENTINEL_WON };
                    }
                }
                assert_eq!(
                    (y.data()[q * c + ch], arg[q * c + ch]),
                    (best, who),
                    "{q} {ch}"
                );
            }
        }
    }

    /// Naive neighbour sum through an explicit gather, for the kernel test.
    fn neighbor_sum_naive(x: &Tensor, table: &[u32], k: usize, w: &Tensor) -> Vec<f32> {
        let (n, c) = (x.shape()[0], x.shape()[1]);
        let (m, p) = (w.shape()[0], w.shape()[2]);
        let mut out = vec![0.0f32; m * p * c];
        for q in 0..m {
            for s in 0..k {
                let j = table[q * k + s] as usize;
                for pi in 0..p {
                    for ch in 0..c {
                        let v = if j < n { x.data()[j * c + ch] } else { 0.0 };
                        out[(q * p + pi) * c + ch] += w.data()[(q * k + s) * p + pi] * v;
                    }
                }
            }
        }
        out
    }

    #[test]
    fn neighbor_sum_matches_naive_and_its_adjoint() {
        let mut rng = crate::rng::SplitMix64::new(5);
        let (n, c, m, k) = (7, 3, 5, 4);
        let x = Tensor::uniform(&[n, c], -1.0, 1.0, &mut rng);
        // P = 1 is the interpolation's own path.
        for p in [2, 1] {
            let w = Tensor::uniform(&[m, k, p], -1.0, 1.0, &mut rng);
            let table: Vec<u32> = (0..m * k).map(|_| rng.below(n + 1) as u32).collect();
            let y = neighbor_sum(&x, &table, k, &w).unwrap();
            assert_eq!(y.shape(), &[m, p, c]);
            let want = neighbor_sum_naive(&x, &table, k, &w);
            for (a, b) in y.data().iter().zip(&want) {
                assert!((a - b).abs() < 1e-6, "{a} vs {b}");
            }
            // <g, A x> = <Aᵀ g, x> for the adjoint.
            let g = Tensor::uniform(&[m, p, c], -1.0, 1.0, &mut rng);
            let dx = neighbor_sum_backward(&g, &table, k, &w, n);
            let dot = |a: &Tensor, b: &Tensor| -> f64 {
                (a.data().iter().zip(b.data()))
                    .map(|(&a, &b)| a as f64 * b as f64)
                    .sum()
            };
            let (lhs, rhs) = (dot(&g, &y), dot(&dx, &x));
            assert!((lhs - rhs).abs() < 1e-5, "{lhs} vs {rhs}");
        }
        assert!(neighbor_sum(&x, &[0, 8, 0, 0], 4, &Tensor::zeros(&[1, 4, 1])).is_err());
        assert!(neighbor_sum(&x, &[0; 20], k, &Tensor::zeros(&[m, k + 1, 2])).is_err());
    }
}
