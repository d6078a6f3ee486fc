//! Rigid KPConv and the point blocks built on it (docs/method/03-point-backbone.md §3.2–§3.4).
//!
//! A KPConv layer from support points to query points through a neighbour table (sentinel =
//! number of supports): influences h[m, k, p] = max(0, 1 − ‖(s_j − q_m) − x_p‖ / σ) for the
//! layer's 15 kernel points x_p; aggregated g[m, p] = Σ_k h[m, k, p] f_j (engine op
//! `neighbor_sum`, which never stores the gathered rows); y = (Σ_p g[m, p] W_p) / n_m + b with
//! n_m = max(1, neighbours whose input features sum to > 0). Influences depend on geometry only,
//! so they are constants of the tape.

use super::layers::{free, GroupNorm, Unary};
use super::weights::{BufferId, Builder, Weights};
use autodiff::{Error, ParamId, Tape, Tensor, Var};
use rayon::prelude::*;
use std::sync::Arc;

/// The unit disposition of 15 kernel points (centre first), as tabulated in vision3d (digits kept
/// as published, beyond f32's precision).
#[allow(clippy::excessive_precision)]
pub const KERNEL_POINTS: [[f32; 3]; 15] = [
    [0.0, 0.0, 0.0],
    [-0.498206124465, 0.418267967155, 0.117367183193],
    [-0.241235648993, -0.342140483649, -0.511548096917],
    [-0.282880800740, -0.586142659162, 0.115532277200],
    [0.290540364217, -0.100932091544, -0.585091001775],
    [0.428200390450, 0.399298830256, -0.306818133982],
    [-0.635864927863, -0.081964407728, -0.160904029830],
    [-0.431810819166, -0.147294166441, 0.478309574787],
    [-0.044666001625, 0.279732141363, 0.597233081920],
    [0.225524170250, -0.344625435411, 0.507946590118],
    [0.638892123116, -0.169149059181, -0.011901081495],
    [-0.225524148702, 0.344625451131, -0.507946589026],
    [0.490546655453, 0.268807032351, 0.352192063638],
    [0.252330837923, -0.597066526044, -0.129511421276],
    [0.034153937943, 0.658583412664, 0.045139583770],
];

/// A layer's own kernel: the unit disposition with N(0, 0.01²) noise on every coordinate,
/// scaled by `radius`, then rotated by θ ~ U(0, 2π) about z (row vectors times the rotation
/// matrix, as the reference does). Saved with the weights; loaded weights replace it.
pub fn layer_kernel_points(radius: f32, rng: &mut crate::rng::SplitMix64) -> Tensor {
    let theta = rng.range(0.0, 2.0 * std::f64::consts::PI);
    let (s, c) = (theta.sin() as f32, theta.cos() as f32);
    let mut out = Vec::with_capacity(45);
    for p in KERNEL_POINTS {
        let q: Vec<f32> = p
            .iter()
            .map(|&v| (v + 0.01 * rng.normal() as f32) * radius)
            .collect();
        // [x, y, z] · [[c, s, 0], [−s, c, 0], [0, 0, 1]]
        out.extend([q[0] * c - q[1] * s, q[0] * s + q[1] * c, q[2]]);
    }
    Tensor::new(&[15, 3], out).expect("15 × 3 values")
}

/// One neighbourhood: query points, support points and the table between them.
#[derive(Clone, Debug)]
pub struct Neighborhood<'a> {
    pub queries: &'a [[f32; 3]],
    pub supports: &'a [[f32; 3]],
    /// Row-major M×K, entries < supports.len() or equal to it (sentinel).
    pub table: Arc<[u32]>,
    pub k: usize,
}

/// Lanes of the influence loop: the kernel points are taken 16 at a time, padded with points at
/// infinity (whose influence is exactly 0), so that each slot is two full 8-lane vectors with
/// no scalar tail (15 points left a 7-iteration scalar tail).
const LANES: usize = 16;

/// Influences `[M, K, P]` of the kernel points `kernel` (P × 3, row-major) with extent `sigma`.
/// The kernel is read as coordinate columns so that the P distances of a slot are computed
/// lane-wise, branch-free, as the reference writes the formula; sentinel slots are zero-filled.
pub fn influences(nb: &Neighborhood, kernel: &[f32], sigma: f32) -> Tensor {
    let (m, k, p) = (nb.queries.len(), nb.k, kernel.len() / 3);
    let blocks: Vec<[[f32; LANES]; 3]> = kernel
        .chunks(3 * LANES)
        .map(|points| {
            let mut block = [[f32::INFINITY; LANES]; 3];
            for (i, point) in points.chunks_exact(3).enumerate() {
                (0..3).for_each(|axis| block[axis][i] = point[axis]);
            }
            block
        })
        .collect();
    // Every element is written below.
    let mut h = autodiff::pool::overwritten(m * k * p);
    h.par_chunks_mut(k * p).enumerate().for_each(|(q, row)| {
        let table = &nb.table[q * k..(q + 1) * k];
        let query = nb.queries[q];
        query_influences(query, table, nb.supports, &blocks, sigma, row);
    });
    Tensor::new(&[m, k, p], h).expect("M·K·P influences")
}

autodiff::simd_kernel! {
    /// One query's `[K, P]` influences (the rows of [`influences`]); a `simd_kernel!` (8 lanes of
    /// square roots and divisions, each exact, instead of 4).
    fn query_influences(
        query: [f32; 3],
        table: &[u32],
        supports: &[[f32; 3]],
        blocks: &[[[f32; LANES]; 3]],
        sigma: f32,
        out: &mut [f32],
    ) {
        let p = out.len() / table.len().max(1);
        for (&j, hs) in table.iter().zip(out.chunks_exact_mut(p.max(1))) {
            let Some(s) = supports.get(j as usize) else {
                hs.fill(0.0);
                continue;
            };
            let d = [s[0] - query[0], s[1] - query[1], s[2] - query[2]];
            for ([kx, ky, kz], out) in blocks.iter().zip(hs.chunks_mut(LANES)) {
                let mut lane = [0f32; LANES];
                for i in 0..LANES {
                    let e = [d[0] - kx[i], d[1] - ky[i], d[2] - kz[i]];
                    let d2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
                    lane[i] = (1.0 - d2.sqrt() / sigma).max(0.0);
                }
                out.iter_mut().zip(lane).for_each(|(o, v)| *o = v);
            }
        }
    }
}

/// `[M, 1]` of 1 / max(1, number of neighbours whose feature row sums to > 0) (§3.3).
fn inverse_counts(features: &Tensor, nb: &Neighborhood) -> Tensor {
    let c = features.shape()[1];
    let positive: Vec<bool> = features
        .data()
        .chunks_exact(c.max(1))
        .map(|row| row.iter().sum::<f32>() > 0.0)
        .collect();
    let inv = nb
        .table
        .chunks_exact(nb.k)
        .map(|row| {
            let n = row
                .iter()
                .filter(|&&j| positive.get(j as usize).copied().unwrap_or(false))
                .count();
            1.0 / n.max(1) as f32
        })
        .collect();
    Tensor::new(&[nb.queries.len(), 1], inv).expect("one count per query")
}

/// Rigid KPConv: `weights` `[P, Cin, Cout]`, `bias` `[Cout]`, buffer `kernel_points` `[P, 3]`.
#[derive(Clone, Debug)]
pub struct KpConv {
    weights: ParamId,
    bias: ParamId,
    kernel_points: BufferId,
    cin: usize,
    cout: usize,
    sigma: f32,
}

impl KpConv {
    pub fn new(b: &mut Builder, cin: usize, cout: usize, radius: f32, sigma: f32) -> KpConv {
        // Kaiming-uniform (a = √5) on the 3-D tensor: PyTorch's fan-in is Cin·Cout here.
        let bound = 1.0 / ((cin * cout) as f32).sqrt();
        let p = KERNEL_POINTS.len();
        let weights = b.uniform("weights", &[p, cin, cout], bound);
        let bias = b.uniform("bias", &[cout], bound);
        let kernel = layer_kernel_points(radius, b.rng());
        KpConv {
            weights,
            bias,
            kernel_points: b.buffer("kernel_points", kernel),
            cin,
            cout,
            sigma,
        }
    }

    /// `x`: support features `[N_s, Cin]`; returns query features `[M, Cout]`.
    pub fn forward(
        &self,
        tape: &mut Tape,
        w: &Weights,
        x: Var,
        nb: &Neighborhood,
    ) -> Result<Var, Error> {
        let h = Arc::new(influences(
            nb,
            w.buffer(self.kernel_points).data(),
            self.sigma,
        ));
        let inv = inverse_counts(tape.get(x, "kpconv")?, nb);
        let p = KERNEL_POINTS.len();
        let m = nb.queries.len();
        // Intermediates are freed as soon as they are consumed (on an inference tape the
        // [M, P·Cin] sums are the largest values of the point backbone).
        let g0 = tape.neighbor_sum(x, nb.table.clone(), nb.k, h)?;
        let g = tape.reshape(g0, &[m, p * self.cin])?;
        let kw = tape.param(&w.params, self.weights);
        let kw = tape.reshape(kw, &[p * self.cin, self.cout])?;
        let y0 = tape.matmul(g, kw, false, false)?;
        free(tape, &[g0, g]);
        let inv = tape.constant(inv);
        let y1 = tape.mul(y0, inv)?;
        free(tape, &[y0]);
        let bias = tape.param(&w.params, self.bias);
        let y = tape.add(y1, bias)?;
        free(tape, &[y1]);
        Ok(y)
    }
}

/// KPConv → GroupNorm over all points → LeakyReLU (`conv.*`, `norm.norm.*`).
#[derive(Clone, Debug)]
pub struct KpConvBlock {
    conv: KpConv,
    norm: GroupNorm,
}

impl KpConvBlock {
    pub fn new(b: &mut Builder, cin: usize, cout: usize, radius: f32, sigma: f32) -> Self {
        KpConvBlock {
            conv: KpConv::new(&mut b.scope("conv"), cin, cout, radius, sigma),
            norm: GroupNorm::new(&mut b.scope("norm").scope("norm"), cout),
        }
    }

    pub fn forward(
        &self,
        tape: &mut Tape,
        w: &Weights,
        x: Var,
        nb: &Neighborhood,
    ) -> Result<Var, Error> {
        let c = self.conv.forward(tape, w, x, nb)?;
        let y = self.norm.forward_points_leaky(tape, w, c)?;
        free(tape, &[c]);
        Ok(y)
    }
}

/// Bottleneck residual block (§3.4): Unary(Cin→Cout/4, LReLU) → KPConvBlock → Unary(→Cout),
/// plus the input (max-pooled over the table when strided, then a Unary when the width
/// changes); LeakyReLU of the sum.
#[derive(Clone, Debug)]
pub struct KpResidualBlock {
    unary1: Unary,
    conv: KpConvBlock,
    unary2: Unary,
    unary_shortcut: Option<Unary>,
    strided: bool,
}

impl KpResidualBlock {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        b: &mut Builder,
        cin: usize,
        cout: usize,
        radius: f32,
        sigma: f32,
        strided: bool,
    ) -> Self {
        let mid = cout / 4;
        KpResidualBlock {
            unary1: Unary::new(&mut b.scope("unary1"), cin, mid, true),
            conv: KpConvBlock::new(&mut b.scope("conv"), mid, mid, radius, sigma),
            unary2: Unary::new(&mut b.scope("unary2"), mid, cout, false),
            unary_shortcut: (cin != cout)
                .then(|| Unary::new(&mut b.scope("unary_shortcut"), cin, cout, false)),
            strided,
        }
    }

    pub fn forward(
        &self,
        tape: &mut Tape,
        w: &Weights,
        x: Var,
        nb: &Neighborhood,
    ) -> Result<Var, Error> {
        let r1 = self.unary1.forward(tape, w, x)?;
        let r2 = self.conv.forward(tape, w, r1, nb)?;
        free(tape, &[r1]);
        let pooled = if self.strided {
            tape.gather_max(x, &nb.table, nb.k)?
        } else {
            x
        };
        let s = match &self.unary_shortcut {
            Some(u) => u.forward(tape, w, pooled)?,
            None => pooled,
        };
        // x itself is the caller's (a block output it keeps).
        let temporaries: Vec<Var> = [pooled, s].into_iter().filter(|&v| v != x).collect();
        let out = self.unary2.forward_add_leaky(tape, w, r2, s)?;
        free(tape, &[r2]);
        free(tape, &temporaries);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The influence `simd_kernel!` (the AVX2 + FMA build when the CPU has it) gives its
    /// baseline build's bits.
    #[test]
    fn influences_give_the_baseline_bits() {
        let mut rng = autodiff::rng::SplitMix64::new(4);
        let mut point = || [0; 3].map(|_| rng.uniform(-1.0, 1.0));
        let supports: Vec<[f32; 3]> = (0..40).map(|_| point()).collect();
        let query = point();
        let mut blocks = vec![[[f32::INFINITY; LANES]; 3]; 2];
        for (i, [x, y, z]) in (0..2 * LANES - 1).map(|_| point()).enumerate() {
            let b = &mut blocks[i / LANES];
            (b[0][i % LANES], b[1][i % LANES], b[2][i % LANES]) = (x, y, z);
        }
        // Entries up to 40 inclusive: 40 is the sentinel.
        let table: Vec<u32> = (0..41).rev().step_by(3).collect();
        let p = 2 * LANES - 1;
        let (mut got, mut want) = (vec![0.0; table.len() * p], vec![0.0; table.len() * p]);
        query_influences(query, &table, &supports, &blocks, 0.7, &mut got);
        query_influences::baseline(query, &table, &supports, &blocks, 0.7, &mut want);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want));
    }

    #[test]
    fn influences_match_the_formula_and_sentinels_are_zero() {
        let queries = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let supports = [[0.05, 0.0, 0.0], [1.0, 0.02, 0.0]];
        let nb = Neighborhood {
            queries: &queries,
            supports: &supports,
            table: vec![0, 2, 1, 0].into(),
            k: 2,
        };
        let kernel = [0.0, 0.0, 0.0, 0.05, 0.0, 0.0];
        let h = influences(&nb, &kernel, 0.1);
        // Query 0: support 0 at 5 cm (0.5 from the centre point, 1 from the point at 5 cm), then
        // a sentinel. Query 1: support 1 at 2 cm, then support 0, out of reach.
        let off_centre = 1.0 - (0.05f32 * 0.05 + 0.02 * 0.02).sqrt() / 0.1;
        let want = [0.5, 1.0, 0.0, 0.0, 0.8, off_centre, 0.0, 0.0];
        for (got, want) in h.data().iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{:?}", h.data());
        }
    }

    /// The lane blocks give the formula's exact bits for every kernel size, across the
    /// 16-point block edge (15 as the model, 16, 17) and for a short one.
    #[test]
    fn influences_equal_the_formula_bit_for_bit() {
        let mut rng = crate::rng::SplitMix64::new(5);
        let mut coord = || rng.range(-0.1, 0.1) as f32;
        let queries: Vec<[f32; 3]> = (0..7).map(|_| [coord(), coord(), coord()]).collect();
        let supports: Vec<[f32; 3]> = (0..9).map(|_| [coord(), coord(), coord()]).collect();
        let k = 4;
        let table: Vec<u32> = (0..queries.len() * k)
            .map(|i| (i * 5 % 10) as u32)
            .collect();
        let nb = Neighborhood {
            queries: &queries,
            supports: &supports,
            table: table.clone().into(),
            k,
        };
        for p in [1, 15, 16, 17] {
            let kernel: Vec<f32> = (0..3 * p).map(|_| coord()).collect();
            let sigma = 0.06;
            let h = influences(&nb, &kernel, sigma);
            for (at, &got) in h.data().iter().enumerate() {
                let (slot, point) = (at / p, at % p);
                let want = match supports.get(table[slot] as usize) {
                    None => 0.0,
                    Some(s) => {
                        let q = queries[slot / k];
                        let e: Vec<f32> = (0..3)
                            .map(|a| s[a] - q[a] - kernel[3 * point + a])
                            .collect();
                        let d2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
                        (1.0 - d2.sqrt() / sigma).max(0.0)
                    }
                };
                assert_eq!(got.to_bits(), want.to_bits(), "P {p}, entry {at}");
            }
            assert!(h.data().iter().any(|&v| v > 0.0), "P {p}: some influence");
        }
    }

    #[test]
    fn density_counts_only_positive_feature_sums() {
        let queries = [[0.0; 3]];
        let supports = [[0.0; 3]; 3];
        let nb = Neighborhood {
            queries: &queries,
            supports: &supports,
            table: vec![0, 1, 2, 3].into(),
            k: 4,
        };
        let f = Tensor::new(&[3, 2], vec![1.0, -0.5, -1.0, 0.5, 0.0, 0.0]).unwrap();
        assert_eq!(inverse_counts(&f, &nb).data(), &[1.0]);
        let f = Tensor::new(&[3, 2], vec![1.0, 0.5, 1.0, 0.5, 0.0, 0.0]).unwrap();
        assert_eq!(inverse_counts(&f, &nb).data(), &[0.5]);
    }
}
