//! Multi-head attention as one op (docs/method/04-transformer.md §4.4). Queries q `[nq, d]`,
//! keys k and values v `[nm, d]`, token-major as the linear layers make them; head h owns the
//! channels h·dh..(h+1)·dh (channel = head·dh + c, the reference's reshape to [N, H, dh]). Per
//! head, P_h = softmax(q_h k_hᵀ) along the memory axis and o_h = P_h v_h; o `[nq, d]` holds the
//! heads side by side again. The queries come scaled (the caller applies 1/√dh).
//!
//! Why one op: composed from split, batched products, softmax and merge, the [H, nq, nm] scores
//! went through memory four times per layer, and the head split and merge were copies of their
//! own. Here each block of a head's query rows is scored, normalised and multiplied while it sits
//! in L2, and the heads are read in place as column slices (faster than the composition at the
//! transformer's sizes: `cargo bench -p autodiff --bench attention`, docs/performance.md). The
//! softmax is the engine's lane softmax, so only the GEMMs' blocking can change a result's
//! rounding.
//!
//! Backward, with G = do: dv_h = Σ_blocks P_blkᵀ G_blk, dP = G_blk v_hᵀ,
//! dS = P ⊙ (dP − rowsum(P ⊙ dP)), dq_blk = dS k_h, dk_h = Σ_blocks dSᵀ q_blk.
//!
//! Parallelism: forward tasks are (head, block of [`BLOCK_ROWS`] query rows); backward tasks are
//! heads, each summing its blocks in order. No result depends on the thread count.

use super::matmul::faer_seq;
use super::reduce::{lane_dot, softmax_rows};
use crate::{Error, Tensor};
use faer::{Accum, MatMut, MatRef};
use rayon::prelude::*;

/// Query rows scored at a time: a block's scores (64 × nm floats, 196 KB at nm = 768) and, in
/// backward, their gradient stay in a 512 KB L2.
const BLOCK_ROWS: usize = 64;

/// The sizes of one attention op.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Heads {
    pub heads: usize,
    pub nq: usize,
    pub nm: usize,
    pub d: usize,
}

impl Heads {
    /// Checks q `[nq, d]`, k and v `[nm, d]`, `heads` dividing d, a non-empty memory.
    pub(crate) fn of(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> Result<Heads, Error> {
        let shapes = || format!("q {:?}, k {:?}, v {:?}", q.shape(), k.shape(), v.shape());
        let (&[nq, d], &[nm, dk], &[nv, dv]) = (q.shape(), k.shape(), v.shape()) else {
            return Err(Error::Shape {
                op: "attention",
                detail: format!("{}: each must be [tokens, channels]", shapes()),
            });
        };
        if dk != d || dv != d || nv != nm {
            return Err(Error::Shape {
                op: "attention",
                detail: format!("{}: k and v must be [nm, d] for q [nq, d]", shapes()),
            });
        }
        if heads == 0 || d == 0 || d % heads != 0 {
            return Err(Error::Invalid {
                op: "attention",
                detail: format!("{heads} heads do not divide {d} channels"),
            });
        }
        if nm == 0 {
            return Err(Error::Shape {
                op: "attention",
                detail: format!("{}: softmax over an empty memory", shapes()),
            });
        }
        Ok(Heads { heads, nq, nm, d })
    }

    fn dh(&self) -> usize {
        self.d / self.heads
    }

    /// Head h's columns of a token-major `[n, d]` buffer.
    fn head<'a>(&self, data: &'a [f32], n: usize, h: usize) -> MatRef<'a, f32> {
        let dh = self.dh();
        MatRef::from_row_major_slice(data, n, self.d).submatrix(0, h * dh, n, dh)
    }

    /// `[H, n, dh]` head-major buffer → token-major `[n, d]`.
    fn merge(&self, per_head: &[f32], n: usize) -> Vec<f32> {
        let dh = self.dh();
        let mut out = crate::pool::overwritten(n * self.d);
        if n == 0 {
            return out;
        }
        for (h, src) in per_head.chunks_exact(n * dh).enumerate() {
            for (row, s) in out.chunks_exact_mut(self.d).zip(src.chunks_exact(dh)) {
                row[h * dh..(h + 1) * dh].copy_from_slice(s);
            }
        }
        out
    }
}

/// o `[nq, d]` and, if `keep_probs`, the probabilities P `[H, nq, nm]` backward needs.
pub(crate) fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    keep_probs: bool,
) -> Result<(Tensor, Option<Tensor>), Error> {
    let s = Heads::of(q, k, v, heads)?;
    let (nq, nm, dh) = (s.nq, s.nm, s.dh());
    let mut per_head = crate::pool::overwritten(heads * nq * dh);
    let mut probs = keep_probs.then(|| crate::pool::overwritten(heads * nq * nm));
    // One block of one head: scores into `p` (rows × nm), softmax in place, p · v_h into `o`.
    let block = |h: usize, b: usize, p: &mut [f32], o: &mut [f32]| {
        let rows = o.len() / dh;
        let r0 = b * BLOCK_ROWS;
        let p = &mut p[..rows * nm];
        let q_blk = s.head(q.data(), nq, h).subrows(r0, rows);
        let scores = MatMut::from_row_major_slice_mut(p, rows, nm);
        faer_seq(
            scores,
            Accum::Replace,
            q_blk,
            s.head(k.data(), nm, h).transpose(),
        );
        softmax_rows(p, nm);
        let p = MatRef::from_row_major_slice(p, rows, nm);
        let o = MatMut::from_row_major_slice_mut(o, rows, dh);
        faer_seq(o, Accum::Replace, p, s.head(v.data(), nm, h));
    };
    if nq > 0 {
        let head_out = per_head.par_chunks_mut(nq * dh).enumerate();
        match &mut probs {
            Some(probs) => head_out
                .zip(probs.par_chunks_mut(nq * nm))
                .for_each(|((h, oh), ph)| {
                    (oh.par_chunks_mut(BLOCK_ROWS * dh))
                        .zip(ph.par_chunks_mut(BLOCK_ROWS * nm))
                        .enumerate()
                        .for_each(|(b, (o, p))| block(h, b, p, o))
                }),
            None => head_out.for_each(|(h, oh)| {
                (oh.par_chunks_mut(BLOCK_ROWS * dh).enumerate()).for_each_init(
                    || vec![0.0f32; BLOCK_ROWS * nm],
                    |scratch, (b, o)| block(h, b, scratch, o),
                )
            }),
        }
    }
    let out = Tensor::from_parts(vec![nq, s.d], s.merge(&per_head, nq));
    crate::pool::recycle(per_head);
    let probs = probs.map(|p| Tensor::from_parts(vec![heads, nq, nm], p));
    Ok((out, probs))
}

/// (dq, dk, dv) of [`attention`] for the upstream gradient `g` `[nq, d]`, from the kept
/// probabilities.
pub(crate) fn attention_backward(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    probs: &Tensor,
    g: &Tensor,
    heads: usize,
) -> Result<(Tensor, Tensor, Tensor), Error> {
    let s = Heads::of(q, k, v, heads)?;
    let (nq, nm, dh) = (s.nq, s.nm, s.dh());
    if probs.shape() != [heads, nq, nm] || g.shape() != [nq, s.d] {
        return Err(Error::Shape {
            op: "attention backward",
            detail: format!(
                "probabilities {:?} and gradient {:?} for {heads} heads, nq {nq}, nm {nm}, d {}",
                probs.shape(),
                g.shape(),
                s.d
            ),
        });
    }
    let mut dq = crate::pool::overwritten(heads * nq * dh);
    let mut dk = crate::pool::filled(heads * nm * dh, 0.0);
    let mut dv = crate::pool::filled(heads * nm * dh, 0.0);
    if nq > 0 {
        (dq.par_chunks_mut(nq * dh))
            .zip(dk.par_chunks_mut(nm * dh))
            .zip(dv.par_chunks_mut(nm * dh))
            .enumerate()
            .for_each(|(h, ((dq_h, dk_h), dv_h))| {
                let mut ds = vec![0.0f32; BLOCK_ROWS * nm];
                let p_h = &probs.data()[h * nq * nm..(h + 1) * nq * nm];
                let (q_h, k_h, v_h) = (
                    s.head(q.data(), nq, h),
                    s.head(k.data(), nm, h),
                    s.head(v.data(), nm, h),
                );
                let g_h = s.head(g.data(), nq, h);
                for (b, dq_blk) in dq_h.chunks_mut(BLOCK_ROWS * dh).enumerate() {
                    let (r0, rows) = (b * BLOCK_ROWS, dq_blk.len() / dh);
                    let p = &p_h[r0 * nm..(r0 + rows) * nm];
                    let p_blk = MatRef::from_row_major_slice(p, rows, nm);
                    let g_blk = g_h.subrows(r0, rows);
                    let dv_m = MatMut::from_row_major_slice_mut(dv_h, nm, dh);
                    faer_seq(dv_m, Accum::Add, p_blk.transpose(), g_blk);
                    let ds = &mut ds[..rows * nm];
                    let dp = MatMut::from_row_major_slice_mut(ds, rows, nm);
                    faer_seq(dp, Accum::Replace, g_blk, v_h.transpose());
                    for (d_row, p_row) in ds.chunks_exact_mut(nm).zip(p.chunks_exact(nm)) {
                        let dot = lane_dot(p_row, d_row);
                        for (d, &p) in d_row.iter_mut().zip(p_row) {
                            *d = p * (*d - dot);
                        }
                    }
                    let ds = MatRef::from_row_major_slice(ds, rows, nm);
                    let dq_m = MatMut::from_row_major_slice_mut(dq_blk, rows, dh);
                    faer_seq(dq_m, Accum::Replace, ds, k_h);
                    let dk_m = MatMut::from_row_major_slice_mut(dk_h, nm, dh);
                    faer_seq(dk_m, Accum::Add, ds.transpose(), q_h.subrows(r0, rows));
                }
            });
    }
    let merged = |per_head: Vec<f32>, n: usize| {
        let t = Tensor::from_parts(vec![n, s.d], s.merge(&per_head, n));
        crate::pool::recycle(per_head);
        t
    };
    Ok((merged(dq, nq), merged(dk, nm), merged(dv, nm)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// The composition the op replaces, in plain loops with f64 sums.
    fn naive(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> (Vec<f64>, Vec<f64>) {
        let (nq, d, nm) = (q.shape()[0], q.shape()[1], k.shape()[0]);
        let dh = d / heads;
        let (qd, kd, vd) = (q.data(), k.data(), v.data());
        let mut out = vec![0.0f64; nq * d];
        let mut probs = vec![0.0f64; heads * nq * nm];
        for h in 0..heads {
            for i in 0..nq {
                let s: Vec<f64> = (0..nm)
                    .map(|j| {
                        (0..dh)
                            .map(|c| qd[i * d + h * dh + c] as f64 * kd[j * d + h * dh + c] as f64)
                            .sum()
                    })
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
                for j in 0..nm {
                    let p = (s[j] - m).exp() / z;
                    probs[(h * nq + i) * nm + j] = p;
                    for c in 0..dh {
                        out[i * d + h * dh + c] += p * vd[j * d + h * dh + c] as f64;
                    }
                }
            }
        }
        (out, probs)
    }

    fn random(shape: &[usize], rng: &mut SplitMix64) -> Tensor {
        Tensor::uniform(shape, -1.5, 1.5, rng)
    }

    /// Random q `[nq, d]`, k and v `[nm, d]`.
    fn operands(nq: usize, nm: usize, d: usize, rng: &mut SplitMix64) -> [Tensor; 3] {
        [[nq, d], [nm, d], [nm, d]].map(|s| random(&s, rng))
    }

    fn assert_close(what: &str, got: &[f32], want: &[f64], rel: f64) {
        let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            let err = (g as f64 - w).abs();
            assert!(
                err <= rel * (w.abs() + scale),
                "{what}[{i}]: {g} against {w}"
            );
        }
        assert_eq!(got.len(), want.len(), "{what}: length");
    }

    /// Shapes around the block size (one, several and a partial block of query rows), one and
    /// several heads, head widths that are not multiples of a vector.
    const SHAPES: [(usize, usize, usize, usize); 6] = [
        (1, 1, 4, 1),
        (7, 9, 16, 4),
        (64, 33, 12, 3),
        (150, 70, 20, 4),
        (65, 200, 8, 2),
        (0, 5, 8, 2),
    ];

    #[test]
    fn forward_equals_the_composition() {
        let mut rng = SplitMix64::new(11);
        for (nq, nm, d, heads) in SHAPES {
            let [q, k, v] = operands(nq, nm, d, &mut rng);
            let (want_o, want_p) = naive(&q, &k, &v, heads);
            for keep in [true, false] {
                let (o, p) = attention(&q, &k, &v, heads, keep).unwrap();
                assert_eq!(o.shape(), [nq, d]);
                assert_close("o", o.data(), &want_o, 1e-5);
                assert_eq!(p.is_some(), keep);
                if let Some(p) = p {
                    assert_eq!(p.shape(), [heads, nq, nm]);
                    assert_close("p", p.data(), &want_p, 1e-5);
                }
            }
        }
    }

    /// The backward against central differences of ⟨g, o⟩ in f64 arithmetic (the naive forward),
    /// at about 48 evenly spread entries of each gradient.
    #[test]
    fn backward_equals_finite_differences() {
        let mut rng = SplitMix64::new(12);
        for (nq, nm, d, heads) in SHAPES {
            let [q, k, v] = operands(nq, nm, d, &mut rng);
            let g = random(&[nq, d], &mut rng);
            let (_, p) = attention(&q, &k, &v, heads, true).unwrap();
            let (dq, dk, dv) = attention_backward(&q, &k, &v, &p.unwrap(), &g, heads).unwrap();
            let objective = |q: &Tensor, k: &Tensor, v: &Tensor| -> f64 {
                let (o, _) = naive(q, k, v, heads);
                o.iter().zip(g.data()).map(|(o, &g)| o * g as f64).sum()
            };
            let inputs = [&q, &k, &v];
            for (which, got) in [&dq, &dk, &dv].into_iter().enumerate() {
                let (mut want, mut picked) = (Vec::new(), Vec::new());
                for i in (0..got.numel()).step_by((got.numel() / 48).max(1)) {
                    let h = 1e-3f32;
                    let at = |delta: f32| {
                        let mut xs: Vec<Tensor> = inputs.iter().map(|t| (*t).clone()).collect();
                        let mut t = xs[which].data().to_vec();
                        t[i] += delta;
                        xs[which] = Tensor::new(inputs[which].shape(), t).unwrap();
                        objective(&xs[0], &xs[1], &xs[2])
                    };
                    // The perturbation as stored in f32, so the quotient is exact up to the
                    // O(h²) truncation.
                    let x = inputs[which].data()[i];
                    let step = ((x + h) - (x - h)) as f64;
                    want.push((at(h) - at(-h)) / step);
                    picked.push(got.data()[i]);
                }
                assert_close(["dq", "dk", "dv"][which], &picked, &want, 2e-4);
            }
        }
    }

    #[test]
    fn bad_operands_are_named() {
        let t = |s: &[usize]| Tensor::zeros(s);
        let err = |r: Result<(Tensor, Option<Tensor>), Error>| r.unwrap_err().to_string();
        assert!(
            err(attention(&t(&[2, 8]), &t(&[3, 8]), &t(&[3, 8]), 3, false)).contains("3 heads")
        );
        assert!(
            err(attention(&t(&[2, 8]), &t(&[3, 4]), &t(&[3, 8]), 2, false)).contains("k [3, 4]")
        );
        assert!(err(attention(&t(&[2, 8]), &t(&[0, 8]), &t(&[0, 8]), 2, false)).contains("empty"));
        assert!(err(attention(&t(&[8]), &t(&[3, 8]), &t(&[3, 8]), 2, false)).contains("q [8]"));
    }
}
