//! Winograd F(2×2, 3×3) transforms, for the stride-1, undilated 3×3 convolutions of
//! `conv.rs` (the forward and the dX of every 3×3 block of the image backbone).
//!
//! A 2×2 output tile y of a 3×3 filter g over a 4×4 input tile d is y = Aᵀ[(G g Gᵀ) ⊙ (Bᵀ d B)]A
//! (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016). Over channels the
//! ⊙ becomes 16 independent products, one per position ξ of the 4×4 transformed tile:
//! M_ξ [tiles, O] = V_ξ [tiles, C] · U_ξ [C, O], 16 multiplies per output tile and channel pair
//! against 36 for the direct convolution (2.25× fewer). B and A hold only 0 and ±1, and G only
//! 0, ±½ and 1 (exact halvings), so the transforms add and subtract; in f32 the result differs
//! from the direct sum by a few roundings of the input's magnitude (the tests bound it).
//!
//! Layouts: the padded input block is pixel-major (`[rows, width, C]`, as the shifted scheme
//! pads it), the transformed input V and the products M are 16 row-major planes
//! `[16][tiles][C]` and `[16][tiles][O]` (tile t = ty·tiles_x + tx), the transformed filters U
//! `[16][C][O]`, and the output block pixel-major `[2·tile_rows, 2·tiles_x, O]`. Channels are
//! the innermost axis everywhere, so each transform is a loop of vector adds over channels.

/// The transformed filters U = G g Gᵀ, `[16, inp, out]` row-major (ξ = 4·row + column of the
/// 4×4 tile), of the convolution whose 3×3 filter from input channel `ch` to output channel
/// `o` has tap (i, j) = `tap(o, ch, i, j)`. Computed in f64 and rounded once.
pub(super) fn filters(
    out: usize,
    inp: usize,
    tap: impl Fn(usize, usize, usize, usize) -> f32,
) -> Vec<f32> {
    let mut u = vec![0.0f32; 16 * inp * out];
    for o in 0..out {
        for ch in 0..inp {
            let g = |i: usize, j: usize| tap(o, ch, i, j) as f64;
            // t = G g (4×3), then U = t Gᵀ (4×4); G's rows are g₀, (g₀+g₁+g₂)/2, (g₀−g₁+g₂)/2, g₂.
            let t: [[f64; 3]; 4] = [
                std::array::from_fn(|j| g(0, j)),
                std::array::from_fn(|j| 0.5 * (g(0, j) + g(1, j) + g(2, j))),
                std::array::from_fn(|j| 0.5 * (g(0, j) - g(1, j) + g(2, j))),
                std::array::from_fn(|j| g(2, j)),
            ];
            for (r, tr) in t.iter().enumerate() {
                let row = [
                    tr[0],
                    0.5 * (tr[0] + tr[1] + tr[2]),
                    0.5 * (tr[0] - tr[1] + tr[2]),
                    tr[2],
                ];
                for (q, v) in row.into_iter().enumerate() {
                    u[((4 * r + q) * inp + ch) * out + o] = v as f32;
                }
            }
        }
    }
    u
}

crate::simd_kernel! {
    /// V = Bᵀ d B for every 4×4 tile of `block` (`[≥ 2·tile_rows + 2, width, c]` pixel-major; tile
    /// (ty, tx) starts at pixel (2ty, 2tx)) into `v` (`[16][tile_rows·tiles_x][c]`); a
    /// `simd_kernel!`.
    pub(super) fn input_tiles(
        block: &[f32],
        width: usize,
        c: usize,
        tiles: (usize, usize),
        v: &mut [f32],
    ) {
        let (tile_rows, tiles_x) = tiles;
        let plane = tile_rows * tiles_x * c;
        for ty in 0..tile_rows {
            for tx in 0..tiles_x {
                let t = ty * tiles_x + tx;
                let at = |r: usize, q: usize, ch: usize| {
                    ((2 * ty + r) * width + 2 * tx + q) * c + ch
                };
                let mut ch = 0;
                while ch + 8 <= c {
                    input_tile::<8>(block, &at, ch, v, plane, t * c + ch);
                    ch += 8;
                }
                while ch < c {
                    input_tile::<1>(block, &at, ch, v, plane, t * c + ch);
                    ch += 1;
                }
            }
        }
    }
}

/// One tile's V for L channels from `ch` on: Bᵀ d B with Bᵀ = [1 0 −1 0; 0 1 1 0; 0 −1 1 0;
/// 0 1 0 −1], written to `v[ξ·plane + dst..][..L]`.
#[inline(always)]
fn input_tile<const L: usize>(
    block: &[f32],
    at: &impl Fn(usize, usize, usize) -> usize,
    ch: usize,
    v: &mut [f32],
    plane: usize,
    dst: usize,
) {
    let load = |r: usize, q: usize| -> [f32; L] {
        block[at(r, q, ch)..][..L].try_into().expect("L values")
    };
    // Columns first (d B per row), then rows (Bᵀ of that).
    let mut t = [[[0.0f32; L]; 4]; 4];
    for (r, tr) in t.iter_mut().enumerate() {
        let d = [load(r, 0), load(r, 1), load(r, 2), load(r, 3)];
        *tr = [
            sub(d[0], d[2]),
            add(d[1], d[2]),
            sub(d[2], d[1]),
            sub(d[1], d[3]),
        ];
    }
    for q in 0..4 {
        let col = [
            sub(t[0][q], t[2][q]),
            add(t[1][q], t[2][q]),
            sub(t[2][q], t[1][q]),
            sub(t[1][q], t[3][q]),
        ];
        for (r, values) in col.into_iter().enumerate() {
            v[(4 * r + q) * plane + dst..][..L].copy_from_slice(&values);
        }
    }
}

crate::simd_kernel! {
    /// y = Aᵀ M A for every tile, Aᵀ = [1 1 1 0; 0 1 −1 −1], from `m` (`[16][tiles][o]`) into
    /// `out` (`[2·tile_rows, 2·tiles_x, o]` pixel-major); a `simd_kernel!`.
    pub(super) fn output_tiles(
        m: &[f32],
        o: usize,
        tiles: (usize, usize),
        out: &mut [f32],
    ) {
        let (tile_rows, tiles_x) = tiles;
        let plane = tile_rows * tiles_x * o;
        let width = 2 * tiles_x;
        for ty in 0..tile_rows {
            for tx in 0..tiles_x {
                let t = ty * tiles_x + tx;
                let at = |i: usize, j: usize, ch: usize| {
                    ((2 * ty + i) * width + 2 * tx + j) * o + ch
                };
                let mut ch = 0;
                while ch + 8 <= o {
                    output_tile::<8>(m, plane, t * o + ch, &at, ch, out);
                    ch += 8;
                }
                while ch < o {
                    output_tile::<1>(m, plane, t * o + ch, &at, ch, out);
                    ch += 1;
                }
            }
        }
    }
}

/// One tile's 2×2 outputs for L channels from `ch` on.
#[inline(always)]
fn output_tile<const L: usize>(
    m: &[f32],
    plane: usize,
    src: usize,
    at: &impl Fn(usize, usize, usize) -> usize,
    ch: usize,
    out: &mut [f32],
) {
    // columns[q][r] = M[r][q]: plain loads (built with `array::from_fn`, the loads were not
    // inlined into the AVX2 build).
    let mut columns = [[[0f32; L]; 4]; 4];
    for (q, column) in columns.iter_mut().enumerate() {
        for (r, v) in column.iter_mut().enumerate() {
            v.copy_from_slice(&m[(4 * r + q) * plane + src..][..L]);
        }
    }
    // Rows first (Aᵀ M), then columns.
    let s = [
        columns.map(|c| add(add(c[0], c[1]), c[2])),
        columns.map(|c| sub(sub(c[1], c[2]), c[3])),
    ];
    for (i, si) in s.iter().enumerate() {
        let y0 = add(add(si[0], si[1]), si[2]);
        let y1 = sub(sub(si[1], si[2]), si[3]);
        out[at(i, 0, ch)..][..L].copy_from_slice(&y0);
        out[at(i, 1, ch)..][..L].copy_from_slice(&y1);
    }
}

#[inline(always)]
fn add<const L: usize>(a: [f32; L], b: [f32; L]) -> [f32; L] {
    std::array::from_fn(|l| a[l] + b[l])
}

#[inline(always)]
fn sub<const L: usize>(a: [f32; L], b: [f32; L]) -> [f32; L] {
    std::array::from_fn(|l| a[l] - b[l])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One output tile through the transforms equals the direct 3×3 correlation (f64 reference),
    /// and both transforms as `simd_kernel!`s give their baseline build's bits.
    #[test]
    fn transforms_give_the_direct_convolution() {
        let mut rng = crate::rng::SplitMix64::new(11);
        let (c, o, tiles) = (11, 9, (2, 3));
        let width = 2 * tiles.1 + 2;
        let rows = 2 * tiles.0 + 2;
        let x: Vec<f32> = (0..rows * width * c)
            .map(|_| rng.range(-1.0, 1.0) as f32)
            .collect();
        let w: Vec<f32> = (0..o * c * 9)
            .map(|_| rng.range(-1.0, 1.0) as f32)
            .collect();
        let tap = |oc: usize, ch: usize, i: usize, j: usize| w[((oc * c + ch) * 3 + i) * 3 + j];
        let u = filters(o, c, tap);
        let t = tiles.0 * tiles.1;
        let mut v = vec![0.0; 16 * t * c];
        input_tiles::baseline(&x, width, c, tiles, &mut v);
        let mut wide = vec![0.0; 16 * t * c];
        input_tiles(&x, width, c, tiles, &mut wide);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&wide), bits(&v), "input transform");
        let mut m = vec![0.0; 16 * t * o];
        for xi in 0..16 {
            for tt in 0..t {
                for oc in 0..o {
                    m[(xi * t + tt) * o + oc] = (0..c)
                        .map(|ch| v[(xi * t + tt) * c + ch] * u[(xi * c + ch) * o + oc])
                        .sum();
                }
            }
        }
        let mut y = vec![0.0; 2 * tiles.0 * 2 * tiles.1 * o];
        output_tiles::baseline(&m, o, tiles, &mut y);
        let mut wide = vec![0.0; y.len()];
        output_tiles(&m, o, tiles, &mut wide);
        assert_eq!(bits(&wide), bits(&y), "output transform");
        for oy in 0..2 * tiles.0 {
            for ox in 0..2 * tiles.1 {
                for oc in 0..o {
                    let mut want = 0.0f64;
                    for ch in 0..c {
                        for i in 0..3 {
                            for j in 0..3 {
                                want += x[((oy + i) * width + ox + j) * c + ch] as f64
                                    * tap(oc, ch, i, j) as f64;
                            }
                        }
                    }
                    let got = y[(oy * 2 * tiles.1 + ox) * o + oc] as f64;
                    // 99 products of values in [−1, 1]: a few f32 roundings of sums up to ~10.
                    assert!(
                        (got - want).abs() < 2e-5 * (1.0 + want.abs()),
                        "{got} vs {want}"
                    );
                }
            }
        }
    }
}
