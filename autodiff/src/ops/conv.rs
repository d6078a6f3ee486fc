//! 2-D convolution on faer GEMM, parallel over blocks of output rows, by one of three schemes.
//!
//! Stride 1 (every 3×3 of the backbone's blocks): shifted GEMMs. Each block's input rows are
//! zero-padded into a per-thread buffer, pixel-major (each pixel's C values together). Over the
//! padded width Wp, output pixel q = oy·Wp + ox reads padded pixel q + (i·Wp + j)·d at tap (i, j),
//! so a block of output rows is Σ_taps W_tap · (a window of the buffer): strided views, nothing
//! materialised. With d = 1 the kw taps of a kernel row read kw·C consecutive values, so each
//! kernel row is one GEMM of depth kw·C (3 GEMMs of depth 384 for a 3×3 on 128 channels, against
//! 9 of depth 128 in a channel-major buffer, faster per block (docs/performance.md)). The block's
//! pixels are the product's rows (a channel-major accumulator += windowᵀ · W_rowᵀ), so faer's
//! 24-row microkernel runs along pixels: with the output channels as rows, 32 or 128 of them
//! left 8 rows to its narrow remainder kernel (docs/performance.md). The Wp − OW columns past each row are computed and thrown away (2 of
//! 322 for a 3×3 on 320 columns). Backward: dX is the same forward with the
//! kernel flipped and transposed (padding d·(k−1) − p), dW_group += dY · windowᵀ with dY widened
//! to Wp by zero columns, so the thrown-away columns contribute nothing. A 3×3 undilated kernel
//! with at least 64 channels in and out over a large enough map takes Winograd F(2×2, 3×3)
//! instead, for the forward and for dX (`winograd.rs`: 16 products of depth C per 2×2 output
//! tile in place of 36 multiplies; the same padded pixel-major blocks; `winograd_pays`).
//!
//! Other strides: im2col. For a block of output rows of one sample, `cols` is the
//! `[C·kh·kw, rows·OW]` matrix whose column (oy, ox) holds the receptive field of that output
//! pixel (zeros in the padding). Then forward: Y_block = W · cols; backward: dW += dY_block ·
//! colsᵀ and d cols = Wᵀ · dY_block, which col2im scatters into a slab of dX rows owned by the
//! thread (consecutive blocks extend the same slab; slabs of different threads overlap by the
//! kernel halo and are summed at the end). Output maps of at most `WHOLE_MAP_PIXELS` (the patch
//! pyramid's) take im2col at any stride, as one block per sample whose products are split over
//! the threads. A 1×1, stride-1, unpadded convolution is neither:
//! one GEMM per sample, split over the threads inside.

use super::matmul::{gemm, gemm_with, view};
use super::winograd;
use crate::{Conv2d, Error, Tensor};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Target number of output pixels per block. Small enough that a block's cols matrix
/// (C·kh·kw × this, 1.5 MB for 128 channels 3×3) stays near L2 while im2col writes it and GEMM
/// reads it, large enough for GEMM efficiency; 320 is one row of the 240×320 feature map.
/// Larger blocks gained nothing per pixel (docs/performance.md), and one row of 320 keeps 240
/// blocks to balance over the threads.
const BLOCK_PIXELS: usize = 320;

/// Output maps of at most this many pixels (the patch pyramid's 12×16 and 6×8) are one im2col
/// block per sample whose product is split over the threads, whatever the stride: cut into
/// row blocks, each thread's product is too small to run at speed (docs/performance.md).
const WHOLE_MAP_PIXELS: usize = BLOCK_PIXELS;

/// Sizes of one convolution.
#[derive(Clone, Copy, Debug)]
struct Geom {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    oh: usize,
    ow: usize,
    s: usize,
    p: usize,
    d: usize,
}

impl Geom {
    fn new(x: &[usize], w: &[usize], b: Option<&[usize]>, cfg: Conv2d) -> Result<Geom, Error> {
        let bad = |why: &str| Error::Shape {
            op: "conv2d",
            detail: format!("x {x:?}, w {w:?}, b {b:?}, {cfg:?}: {why}"),
        };
        if cfg.stride == 0 || cfg.dilation == 0 {
            return Err(Error::Invalid {
                op: "conv2d",
                detail: format!("stride and dilation must be ≥ 1, got {cfg:?}"),
            });
        }
        if x.len() != 4 || w.len() != 4 {
            return Err(bad("need x [N, C, H, W] and w [O, C, kh, kw]"));
        }
        if x[1] != w[1] {
            return Err(bad("input channels differ"));
        }
        if b.is_some_and(|b| b != [w[0]]) {
            return Err(bad("bias must be [O]"));
        }
        let (s, p, d) = (cfg.stride, cfg.padding, cfg.dilation);
        let span_h = d * (w[2].max(1) - 1) + 1;
        let span_w = d * (w[3].max(1) - 1) + 1;
        if w[2] == 0 || w[3] == 0 || x[2] + 2 * p < span_h || x[3] + 2 * p < span_w {
            return Err(bad("kernel larger than the padded input"));
        }
        Ok(Geom {
            n: x[0],
            c: x[1],
            h: x[2],
            w: x[3],
            o: w[0],
            kh: w[2],
            kw: w[3],
            oh: (x[2] + 2 * p - span_h) / s + 1,
            ow: (x[3] + 2 * p - span_w) / s + 1,
            s,
            p,
            d,
        })
    }

    fn ckk(&self) -> usize {
        self.c * self.kh * self.kw
    }

    fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.s == 1 && self.p == 0
    }

    /// The shifted-GEMM form of this convolution, for stride 1 (a pointwise one needs neither).
    fn shifted(&self) -> Option<Shift> {
        (self.s == 1 && !self.is_pointwise()).then_some(Shift {
            c: self.c,
            h: self.h,
            w: self.w,
            o: self.o,
            kh: self.kh,
            kw: self.kw,
            ph: self.p,
            pw: self.p,
            d: self.d,
        })
    }

    /// dX of a stride-1 convolution as a forward one over dY with the flipped kernel, when the
    /// padding that needs, d·(k−1) − p, is not negative.
    fn shifted_adjoint(&self) -> Option<Shift> {
        let (span_h, span_w) = (self.d * (self.kh - 1), self.d * (self.kw - 1));
        // `then`, not `then_some`: the paddings underflow exactly when the condition is false.
        (self.shifted().is_some() && self.p <= span_h.min(span_w)).then(|| Shift {
            c: self.o,
            h: self.oh,
            w: self.ow,
            o: self.c,
            kh: self.kh,
            kw: self.kw,
            ph: span_h - self.p,
            pw: span_w - self.p,
            d: self.d,
        })
    }

    /// Whether the output map is small enough for one im2col block per sample with the product
    /// split over the threads ([`WHOLE_MAP_PIXELS`]).
    fn whole_map(&self) -> bool {
        self.oh * self.ow <= WHOLE_MAP_PIXELS
    }

    /// The product of one im2col block: split over the threads for a whole map, else sequential
    /// (the blocks are spread over the threads instead).
    fn block_par(&self, m: usize, n: usize, k: usize) -> Par {
        if self.whole_map() {
            super::matmul::gemm_par(m, n, k)
        } else {
            Par::Seq
        }
    }

    /// Output-row blocks `(sample, first row, end row)`.
    fn blocks(&self, pixels: usize) -> Vec<(usize, usize, usize)> {
        let rows = (pixels / self.ow.max(1)).max(1);
        (0..self.n)
            .flat_map(|n| {
                (0..self.oh)
                    .step_by(rows)
                    .map(move |r0| (n, r0, (r0 + rows).min(self.oh)))
            })
            .collect()
    }

    /// Input rows touched by output rows r0..r1 (clipped to the image).
    fn input_rows(&self, r0: usize, r1: usize) -> (usize, usize) {
        let lo = (r0 * self.s).saturating_sub(self.p);
        let hi = ((r1 - 1) * self.s + self.d * (self.kh - 1) + 1)
            .saturating_sub(self.p)
            .min(self.h);
        (lo, hi.max(lo))
    }

    /// Output columns ox whose tap at kernel column j lands inside the image, as a range.
    fn valid_ox(&self, j: usize) -> (usize, usize) {
        let off = j * self.d; // input column = ox·s + off − p
        let lo = if off >= self.p {
            0
        } else {
            (self.p - off).div_ceil(self.s)
        };
        let hi = if self.w + self.p > off {
            (self.w + self.p - off).div_ceil(self.s).min(self.ow)
        } else {
            0
        };
        (lo.min(hi), hi)
    }
}

/// Fills `cols` ([C·kh·kw, (r1−r0)·OW], row-major) for output rows r0..r1 of sample `xs`.
/// Every element is written (zeros in the padding), so the buffer is reused without clearing.
fn im2col(g: &Geom, xs: &[f32], r0: usize, r1: usize, cols: &mut Vec<f32>) {
    let nb = (r1 - r0) * g.ow;
    cols.resize(g.ckk() * nb, 0.0);
    for c in 0..g.c {
        let plane = &xs[c * g.h * g.w..(c + 1) * g.h * g.w];
        for i in 0..g.kh {
            for j in 0..g.kw {
                let row = &mut cols[((c * g.kh + i) * g.kw + j) * nb..][..nb];
                let (lo, hi) = g.valid_ox(j);
                for oy in r0..r1 {
                    let dst = &mut row[(oy - r0) * g.ow..][..g.ow];
                    let iy = (oy * g.s + i * g.d) as isize - g.p as isize;
                    if iy < 0 || iy >= g.h as isize || lo >= hi {
                        dst.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * g.w..][..g.w];
                    let first = lo * g.s + j * g.d - g.p;
                    dst[..lo].fill(0.0);
                    dst[hi..].fill(0.0);
                    if g.s == 1 {
                        dst[lo..hi].copy_from_slice(&src[first..first + (hi - lo)]);
                    } else {
                        for (k, d) in dst[lo..hi].iter_mut().enumerate() {
                            *d = src[first + k * g.s];
                        }
                    }
                }
            }
        }
    }
}

/// Adds `cols` (layout of `im2col`) into `slab` = dX rows `row_lo..` of one sample, laid out
/// `[rows, C, W]` so that a slab grows by appending rows.
fn col2im(g: &Geom, cols: &[f32], r0: usize, r1: usize, slab: &mut [f32], row_lo: usize) {
    let nb = (r1 - r0) * g.ow;
    for c in 0..g.c {
        for i in 0..g.kh {
            for j in 0..g.kw {
                let row = &cols[((c * g.kh + i) * g.kw + j) * nb..][..nb];
                let (lo, hi) = g.valid_ox(j);
                if lo >= hi {
                    continue;
                }
                for oy in r0..r1 {
                    let iy = (oy * g.s + i * g.d) as isize - g.p as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    let dst = &mut slab[((iy as usize - row_lo) * g.c + c) * g.w..][..g.w];
                    let src = &row[(oy - r0) * g.ow..][..g.ow];
                    let first = lo * g.s + j * g.d - g.p;
                    if g.s == 1 {
                        let dst = &mut dst[first..first + (hi - lo)];
                        dst.iter_mut().zip(&src[lo..hi]).for_each(|(d, &v)| *d += v);
                    } else {
                        for (k, &v) in src[lo..hi].iter().enumerate() {
                            dst[first + k * g.s] += v;
                        }
                    }
                }
            }
        }
    }
}

/// Output pixels per block of the shifted forward (3 padded rows of 322 at 320 columns). The
/// whole forward time was flat from 2 to 6 rows (docs/performance.md); fewer rows re-pad the
/// kernel's halo rows more often, more push the block (824 KB at 3 rows) and its accumulator
/// (494 KB) out of the 2 MB L2.
const SHIFT_BLOCK_PIXELS: usize = 1000;

/// Output pixels per block of the shifted dW: dW_tap += dY · windowᵀ has the block's pixels as
/// its depth, so blocks are longer than in the forward.
const SHIFT_DW_BLOCK_PIXELS: usize = 2048;

/// A stride-1 convolution over a zero-padded input: sizes and the padded layout.
#[derive(Clone, Copy, Debug)]
struct Shift {
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    ph: usize,
    pw: usize,
    d: usize,
}

impl Shift {
    fn hp(&self) -> usize {
        self.h + 2 * self.ph
    }

    fn wp(&self) -> usize {
        self.w + 2 * self.pw
    }

    fn oh(&self) -> usize {
        self.hp() - self.d * (self.kh - 1)
    }

    fn ow(&self) -> usize {
        self.wp() - self.d * (self.kw - 1)
    }

    /// Padded rows that output rows r0..r1 read: their own and the kernel's reach below.
    fn block_rows(&self, r0: usize, r1: usize) -> usize {
        r1 - r0 + self.d * (self.kh - 1)
    }

    /// Kernel taps `(i, j0, count)` taken together by one GEMM. A block stores each pixel's C
    /// values contiguously, so with d = 1 the kw taps of a kernel row read kw·C consecutive values
    /// per output pixel: one operand of depth kw·C. Dilated taps are d·C apart, so one per GEMM.
    fn groups(&self) -> Vec<(usize, usize, usize)> {
        let row: Vec<(usize, usize)> = if self.d == 1 {
            vec![(0, self.kw)]
        } else {
            (0..self.kw).map(|j| (j, 1)).collect()
        };
        (0..self.kh)
            .flat_map(|i| row.iter().map(move |&(j0, count)| (i, j0, count)))
            .collect()
    }

    /// Fills `buf` with the zero-padded input rows that output rows r0..r1 of sample `xs`
    /// (`[C, H, W]`) read, pixel-major: `[block_rows, Wp, C]`, followed by the (kw − 1)·d·C
    /// zeros that the thrown-away columns of the last row read past the end. Padding per block
    /// keeps the input of the block's GEMMs in L2 and allocates nothing per call.
    fn pad_block(&self, xs: &[f32], r0: usize, r1: usize, buf: &mut Vec<f32>) {
        let tail = (self.kw - 1) * self.d;
        self.pad_rows(xs, r0, self.block_rows(r0, r1), self.wp(), tail, buf);
    }

    /// Padded rows `r0..r0 + rows` of sample `xs`, pixel-major `[rows, width, C]` with
    /// `width ≥ Wp` (columns past Wp are zeros, as are rows past Hp), then `tail` zero pixels.
    fn pad_rows(
        &self,
        xs: &[f32],
        r0: usize,
        rows: usize,
        width: usize,
        tail: usize,
        buf: &mut Vec<f32>,
    ) {
        let c = self.c;
        buf.clear();
        buf.resize((rows * width + tail) * c, 0.0);
        for r in 0..rows {
            // Padded row r0 + r holds input row r0 + r − ph, when that is inside the image.
            let Some(y) = (r0 + r).checked_sub(self.ph).filter(|&y| y < self.h) else {
                continue;
            };
            let row = &mut buf[(r * width + self.pw) * c..][..self.w * c];
            // 16 pixels × 16 channels at a time, transposed through a local tile.
            for x0 in (0..self.w).step_by(TILE) {
                let x1 = (x0 + TILE).min(self.w);
                for c0 in (0..c).step_by(TILE) {
                    let c1 = (c0 + TILE).min(c);
                    let mut t = Tile::default();
                    for (tc, ch) in t.0.iter_mut().zip(c0..c1) {
                        tc.load(&xs[(ch * self.h + y) * self.w..][x0..x1]);
                    }
                    for (k, px) in row[x0 * c..x1 * c].chunks_exact_mut(c).enumerate() {
                        t.column(k, &mut px[c0..c1]);
                    }
                }
            }
        }
    }

    /// Output-row blocks `(sample, first row, end row)` of at most about `pixels` padded pixels,
    /// as many per sample as a multiple of the thread count when there is one sample (otherwise
    /// one thread runs an extra block while the other idles; per-block GEMM speed hardly depends
    /// on the rows, so the smaller blocks cost nothing; docs/performance.md).
    /// Blocks hold a multiple of `unit` rows (but the last).
    fn blocks(&self, n: usize, pixels: usize, unit: usize) -> Vec<(usize, usize, usize)> {
        let oh = self.oh();
        let units = oh.div_ceil(unit);
        let mut per_sample = units.div_ceil((pixels / (unit * self.wp())).max(1));
        if n == 1 {
            per_sample = per_sample
                .next_multiple_of(rayon::current_num_threads())
                .min(units);
        }
        let rows = units.div_ceil(per_sample.max(1)).max(1) * unit;
        (0..n)
            .flat_map(|s| {
                (0..oh)
                    .step_by(rows)
                    .map(move |r0| (s, r0, (r0 + rows).min(oh)))
            })
            .collect()
    }

    /// The `[count·C, rows·Wp]` operand that taps (i, j0..j0 + count) read in `block` (from
    /// `pad_block(.., r0, r1, ..)`): output pixel q reads block pixel q + (i·Wp + j)·d.
    fn window<'a>(
        &self,
        block: &'a [f32],
        (i, j0, count): (usize, usize, usize),
        r0: usize,
        r1: usize,
    ) -> MatRef<'a, f32> {
        let (c, len) = (self.c, (r1 - r0) * self.wp());
        let start = (i * self.wp() + j0) * self.d * c;
        let end = start + (len - 1) * c + count * c;
        assert!(
            (self.d == 1 || count == 1) && end <= block.len(),
            "window past the padded block"
        );
        // SAFETY: column q is the count·C values from start + q·C on; the last column ends at
        // `end`, inside `block` (checked above), so every element of the view lies in the slice.
        unsafe { MatRef::from_raw_parts(block.as_ptr().add(start), count * c, len, 1, c as isize) }
    }
}

/// Where each value of the grouped weight layout comes from in `[O, C, kh, kw]` weights: one
/// row-major `[out, count·in]` matrix per group of `s.groups()` (column jj·in + ch for tap
/// (i, j0 + jj)), in group order. With `flip`, the layout of the adjoint convolution that gives
/// dX (`s` is then the adjoint: in and out swapped, and the kernel turned by 180°, tap (i, j) ←
/// (kh−1−i, kw−1−j)). The forward packs by it and the dW of `shifted_dw` unpacks by it.
fn group_layout(s: &Shift, flip: bool) -> Vec<usize> {
    let (kh, kw, out, inp) = (s.kh, s.kw, s.o, s.c);
    let mut source = Vec::with_capacity(kh * kw * out * inp);
    for (i, j0, count) in s.groups() {
        for o in 0..out {
            for j in j0..j0 + count {
                for ch in 0..inp {
                    source.push(if flip {
                        ((ch * out + o) * kh + kh - 1 - i) * kw + kw - 1 - j
                    } else {
                        ((o * inp + ch) * kh + i) * kw + j
                    });
                }
            }
        }
    }
    source
}

/// Weights `[O, C, kh, kw]` in the layout of [`group_layout`].
fn pack_groups(w: &[f32], s: &Shift, flip: bool) -> Vec<f32> {
    group_layout(s, flip).into_iter().map(|at| w[at]).collect()
}

/// Stride-1 convolution `[N, C, H, W]` → `[N, O, OH, OW]` of the `[O, C, kh, kw]` weights `w`,
/// or with `flip` of the adjoint convolution of those weights (the dX of a convolution; `s` is
/// then the adjoint's shape): by Winograd F(2×2, 3×3) where [`winograd_pays`], else by
/// shifted GEMMs.
fn stride1_conv(
    x: &[f32],
    n: usize,
    s: Shift,
    w: &[f32],
    flip: bool,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    stride1_conv_by(x, n, s, w, flip, bias, winograd_pays(&s))
}

/// Whether Winograd beats the shifted GEMMs: a 3×3 undilated kernel with at least 64 input and
/// output channels over at least 4096 output pixels. Its 16 products are [tiles, C]·[C, O]; at
/// 32 channels they are too thin for faer and the transforms cost as much as they save, and a
/// small map gives each block too few tiles (docs/performance.md, `conv.rs`).
fn winograd_pays(s: &Shift) -> bool {
    s.kh == 3 && s.kw == 3 && s.d == 1 && s.c.min(s.o) >= 64 && s.oh() * s.ow() >= 4096
}

/// [`stride1_conv`] with the scheme chosen by the caller (`winograd` needs a 3×3 undilated
/// kernel).
fn stride1_conv_by(
    x: &[f32],
    n: usize,
    s: Shift,
    w: &[f32],
    flip: bool,
    bias: Option<&[f32]>,
    winograd: bool,
) -> Vec<f32> {
    if !winograd {
        return shifted_conv(x, n, s, &pack_groups(w, &s, flip), bias);
    }
    let (out, inp) = (s.o, s.c);
    let u = winograd::filters(out, inp, |o, ch, i, j| {
        w[if flip {
            ((ch * out + o) * 3 + 2 - i) * 3 + 2 - j
        } else {
            ((o * inp + ch) * 3 + i) * 3 + j
        }]
    });
    winograd_conv(x, n, s, &u, bias)
}

/// The output `[N, O, OH, OW]` cut into one column block per output-row block, each with its
/// `(sample, first row, end row)`.
fn row_block_jobs<'a>(
    out: &'a mut [f32],
    s: &Shift,
    blocks: &[(usize, usize, usize)],
) -> Vec<((usize, usize, usize), MatMut<'a, f32>)> {
    let (oh, ow) = (s.oh(), s.ow());
    let mut jobs = Vec::with_capacity(blocks.len());
    let mut next = 0;
    for (sample, out_n) in out.chunks_mut(s.o * oh * ow).enumerate() {
        let mut rest = MatMut::from_row_major_slice_mut(out_n, s.o, oh * ow);
        while next < blocks.len() && blocks[next].0 == sample {
            let (_, r0, r1) = blocks[next];
            let (head, tail) = rest.split_at_col_mut((r1 - r0) * ow);
            jobs.push((blocks[next], head));
            rest = tail;
            next += 1;
        }
    }
    jobs
}

/// Writes a pixel-major block `acc` (`rows` output rows of `stride` pixels, `o` values each;
/// columns past OW ignored) into its channel-major column block `dst` (`[O, rows·OW]`) with
/// the bias, 16 pixels × 16 channels at a time through a local tile.
fn store_channel_major(
    acc: &[f32],
    stride: usize,
    rows: usize,
    ow: usize,
    dst: MatMut<'_, f32>,
    bias: Option<&[f32]>,
) {
    let o = dst.nrows();
    let mut out_rows: Vec<&mut [f32]> = dst
        .row_iter_mut()
        .map(|r| {
            r.try_as_row_major_mut()
                .expect("output rows are contiguous")
        })
        .map(|r| r.as_slice_mut())
        .collect();
    for oy in 0..rows {
        for x0 in (0..ow).step_by(TILE) {
            let x1 = (x0 + TILE).min(ow);
            let tile = &acc[(oy * stride + x0) * o..(oy * stride + x1) * o];
            for o0 in (0..o).step_by(TILE) {
                let o1 = (o0 + TILE).min(o);
                let mut t = Tile::default();
                for (tp, px) in t.0.iter_mut().zip(tile.chunks_exact(o)) {
                    tp.load(&px[o0..o1]);
                }
                for (k, row) in out_rows[o0..o1].iter_mut().enumerate() {
                    let out = &mut row[oy * ow + x0..oy * ow + x1];
                    t.column(k, out);
                    if let Some(b) = bias {
                        out.iter_mut().for_each(|v| *v += b[o0 + k]);
                    }
                }
            }
        }
    }
}

/// Writes a channel-major block `acc` (`[O, len]`, rows of `stride` pixels; columns past OW
/// ignored) into its column block `dst` (`[O, rows·OW]`) with the bias.
fn store_rows(
    acc: &[f32],
    len: usize,
    stride: usize,
    rows: usize,
    ow: usize,
    mut dst: MatMut<'_, f32>,
    bias: Option<&[f32]>,
) {
    for (o, mut row) in dst.as_mut().row_iter_mut().enumerate() {
        let out = row
            .as_mut()
            .try_as_row_major_mut()
            .expect("output rows are contiguous")
            .as_slice_mut();
        let src = &acc[o * len..(o + 1) * len];
        let b = bias.map_or(0.0, |b| b[o]);
        for oy in 0..rows {
            for (d, &v) in out[oy * ow..(oy + 1) * ow]
                .iter_mut()
                .zip(&src[oy * stride..])
            {
                *d = v + b;
            }
        }
    }
}

/// Stride-1 convolution by shifted GEMMs; `weights` as from `pack_groups` for this `s`.
fn shifted_conv(x: &[f32], n: usize, s: Shift, weights: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    let (oh, ow, wp, chw) = (s.oh(), s.ow(), s.wp(), s.c * s.h * s.w);
    // Every element is written once, by the block that holds its row.
    let mut out = crate::pool::overwritten(n * s.o * oh * ow);
    let blocks = s.blocks(n, SHIFT_BLOCK_PIXELS, 1);
    let groups = s.groups();
    row_block_jobs(&mut out, &s, &blocks)
        .into_par_iter()
        .for_each_init(
            || (Vec::new(), Vec::new()),
            |(block, acc), ((sample, r0, r1), dst)| {
                s.pad_block(&x[sample * chw..(sample + 1) * chw], r0, r1, block);
                let len = (r1 - r0) * wp;
                acc.resize(len * s.o, 0.0);
                let mut accm = MatMut::from_column_major_slice_mut(&mut acc[..len * s.o], len, s.o);
                let mut at = 0;
                for (gi, &group) in groups.iter().enumerate() {
                    let depth = group.2 * s.c;
                    let wg = view(&weights[at..][..s.o * depth], s.o, depth, false);
                    at += s.o * depth;
                    let beta = if gi == 0 { Accum::Replace } else { Accum::Add };
                    let win = s.window(block, group, r0, r1);
                    super::matmul::faer_seq(accm.as_mut(), beta, win.transpose(), wg.transpose());
                }
                store_rows(acc, len, wp, r1 - r0, ow, dst, bias);
            },
        );
    out
}

/// Values of the transformed input and the products (16·tiles·(C + O)) per Winograd block:
/// about 1 MB, so that both stay in L2 between the transforms and the 16 products.
const WINOGRAD_BLOCK_VALUES: usize = 1 << 17;

/// A 3×3 undilated stride-1 convolution by Winograd F(2×2, 3×3) (`winograd.rs`); `u` from
/// `winograd::filters`. Per block of output rows (an even count but the last): the padded
/// input rows, their transformed 4×4 tiles, 16 sequential faer products and the inverse
/// transform into a pixel-major block, stored channel-major. Partial tiles at an odd last row
/// or column read zero padding and their extra outputs are dropped.
fn winograd_conv(x: &[f32], n: usize, s: Shift, u: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
    let (oh, ow, chw) = (s.oh(), s.ow(), s.c * s.h * s.w);
    let tiles_x = ow.div_ceil(2);
    let width = 2 * tiles_x + 2;
    let mut out = crate::pool::overwritten(n * s.o * oh * ow);
    let pixels = 4 * WINOGRAD_BLOCK_VALUES / (16 * (s.c + s.o));
    let blocks = s.blocks(n, pixels, 2);
    row_block_jobs(&mut out, &s, &blocks)
        .into_par_iter()
        .for_each_init(
            || (Vec::new(), Vec::new(), Vec::new(), Vec::new()),
            |(block, v, m, acc), ((sample, r0, r1), dst)| {
                let tiles = ((r1 - r0).div_ceil(2), tiles_x);
                let t = tiles.0 * tiles.1;
                let xs = &x[sample * chw..(sample + 1) * chw];
                s.pad_rows(xs, r0, 2 * tiles.0 + 2, width, 0, block);
                v.resize(16 * t * s.c, 0.0);
                winograd::input_tiles(block, width, s.c, tiles, v);
                m.resize(16 * t * s.o, 0.0);
                for xi in 0..16 {
                    super::matmul::faer_seq(
                        MatMut::from_row_major_slice_mut(&mut m[xi * t * s.o..][..t * s.o], t, s.o),
                        Accum::Replace,
                        view(&v[xi * t * s.c..][..t * s.c], t, s.c, false),
                        view(&u[xi * s.c * s.o..][..s.c * s.o], s.c, s.o, false),
                    );
                }
                acc.resize(4 * t * s.o, 0.0);
                winograd::output_tiles(m, s.o, tiles, acc);
                store_channel_major(acc, 2 * tiles_x, r1 - r0, ow, dst, bias);
            },
        );
    out
}

/// Side of the tiles through which the shifted scheme transposes between channel-major tensors
/// and its pixel-major blocks.
const TILE: usize = 16;

/// One row of a [`Tile`].
#[derive(Clone, Copy, Default)]
struct TileRow([f32; TILE]);

impl TileRow {
    /// Copies `src` (at most `TILE` values) to the row's start. A full row is a fixed-size copy
    /// (vector moves) rather than a `memmove` call, which a run-time length makes of it and
    /// which showed in profiles (docs/performance.md).
    #[inline(always)]
    fn load(&mut self, src: &[f32]) {
        match <&[f32; TILE]>::try_from(src) {
            Ok(full) => self.0 = *full,
            Err(_) => self.0[..src.len()].copy_from_slice(src),
        }
    }
}

/// A `TILE × TILE` block, small enough for L1, through which values are transposed.
#[derive(Default)]
struct Tile([TileRow; TILE]);

impl Tile {
    /// Writes column `k` (element k of rows 0..dst.len()) into `dst`.
    #[inline(always)]
    fn column(&self, k: usize, dst: &mut [f32]) {
        dst.iter_mut().zip(&self.0).for_each(|(d, r)| *d = r.0[k]);
    }
}

/// dW of a stride-1 convolution by shifted GEMMs, laid out as `group_layout(.., flip = false)`:
/// per group dW_g += dY_wide · window_gᵀ, summed over blocks.
fn shifted_dw(x: &[f32], gy: &[f32], n: usize, s: Shift) -> Vec<f32> {
    let (oh, ow, wp) = (s.oh(), s.ow(), s.wp());
    let size = s.kh * s.kw * s.o * s.c;
    let blocks = s.blocks(n, SHIFT_DW_BLOCK_PIXELS, 1);
    let groups = s.groups();
    let chw = s.c * s.h * s.w;
    let partials: Vec<Vec<f32>> = blocks
        .par_chunks(chunk_per_thread(blocks.len()))
        .map(|chunk| {
            chunk.iter().fold(
                (Vec::new(), Vec::new(), Vec::new()),
                |(mut dw, mut wide, mut block), &(sample, r0, r1)| {
                    if dw.is_empty() {
                        dw = vec![0.0; size];
                    }
                    s.pad_block(&x[sample * chw..(sample + 1) * chw], r0, r1, &mut block);
                    let len = (r1 - r0) * wp;
                    wide.clear();
                    wide.resize(s.o * len, 0.0);
                    let gs = &gy[sample * s.o * oh * ow..][..s.o * oh * ow];
                    for o in 0..s.o {
                        let src = &gs[o * oh * ow + r0 * ow..][..(r1 - r0) * ow];
                        let dst = &mut wide[o * len..(o + 1) * len];
                        for (d, g) in dst.chunks_exact_mut(wp).zip(src.chunks_exact(ow)) {
                            d[..ow].copy_from_slice(g);
                        }
                    }
                    let gv = view(&wide, s.o, len, false);
                    let mut at = 0;
                    for &group in &groups {
                        let depth = group.2 * s.c;
                        let dwg = &mut dw[at..][..s.o * depth];
                        at += s.o * depth;
                        let dst = MatMut::from_row_major_slice_mut(dwg, s.o, depth);
                        let win = s.window(&block, group, r0, r1).transpose();
                        super::matmul::faer_seq(dst, Accum::Add, gv, win);
                    }
                    (dw, wide, block)
                },
            )
        })
        .map(|(dw, _, _)| dw)
        .collect();
    let mut dw = vec![0.0; size];
    for p in partials.iter().filter(|p| !p.is_empty()) {
        dw.iter_mut().zip(p).for_each(|(a, &b)| *a += b);
    }
    dw
}

/// Consecutive blocks per partial sum in the backward passes: one chunk per thread, fixed by
/// the block count, so that partials are summed in the same grouping and order on every run
/// (rayon's own `fold` groups by how work happened to be stolen, which changes the bits).
fn chunk_per_thread(blocks: usize) -> usize {
    blocks.div_ceil(rayon::current_num_threads()).max(1)
}

/// Convolution forward: `[N, O, OH, OW]`.
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, cfg: Conv2d) -> Result<Tensor, Error> {
    let g = Geom::new(x.shape(), w.shape(), b.map(Tensor::shape), cfg)?;
    let shape = vec![g.n, g.o, g.oh, g.ow];
    if let Some(s) = g.shifted().filter(|_| !g.whole_map()) {
        let out = stride1_conv(x.data(), g.n, s, w.data(), false, b.map(Tensor::data));
        return Ok(Tensor::from_parts(shape, out));
    }
    if g.is_pointwise() {
        return Ok(Tensor::from_parts(shape, pointwise(x, w, b, &g)));
    }
    let (ohw, chw) = (g.oh * g.ow, g.c * g.h * g.w);
    // Every block's columns are written: the bias, then the product added, or the product
    // alone replacing them (the depth C·kh·kw is never empty).
    let mut out = crate::pool::overwritten(g.n * g.o * ohw);
    let wv = view(w.data(), g.o, g.ckk(), false);
    // Split the output into one column block per job (disjoint faer views of each sample).
    let mut jobs = Vec::new();
    let blocks = g.blocks(BLOCK_PIXELS);
    let mut next = 0;
    for (n, out_n) in out.chunks_mut(g.o * ohw).enumerate() {
        let mut rest = MatMut::from_row_major_slice_mut(out_n, g.o, ohw);
        while next < blocks.len() && blocks[next].0 == n {
            let (_, r0, r1) = blocks[next];
            let (head, tail) = rest.split_at_col_mut((r1 - r0) * g.ow);
            jobs.push((blocks[next], head));
            rest = tail;
            next += 1;
        }
    }
    jobs.into_par_iter()
        .for_each_init(Vec::new, |cols, ((n, r0, r1), mut dst)| {
            let xs = &x.data()[n * chw..(n + 1) * chw];
            let nb = (r1 - r0) * g.ow;
            // The bias is written into the (cache-resident) block and the product added to it,
            // instead of a separate pass over the whole output.
            if let Some(b) = b {
                for (o, &bias) in b.data().iter().enumerate() {
                    dst.as_mut().row_mut(o).fill(bias);
                }
            }
            im2col(&g, xs, r0, r1, cols);
            let cols = view(cols, g.ckk(), nb, false);
            gemm_with(dst, b.is_some(), wv, cols, g.block_par(g.o, nb, g.ckk()));
        });
    Ok(Tensor::from_parts(shape, out))
}

/// A 1×1, stride-1, unpadded convolution is one product per sample, Y_n = W · X_n (+ b), each
/// split over the threads by `gemm` (faster than one sequential product per block of pixels;
/// docs/performance.md).
fn pointwise(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: &Geom) -> Vec<f32> {
    let (hw, wv) = (g.h * g.w, view(w.data(), g.o, g.c, false));
    let mut out = crate::pool::overwritten(g.n * g.o * hw);
    for (xs, out_n) in x
        .data()
        .chunks_exact(g.c * hw)
        .zip(out.chunks_exact_mut(g.o * hw))
    {
        if let Some(b) = b {
            for (row, &bias) in out_n.chunks_exact_mut(hw).zip(b.data()) {
                row.fill(bias);
            }
        }
        let dst = MatMut::from_row_major_slice_mut(out_n, g.o, hw);
        gemm(dst, b.is_some(), wv, view(xs, g.c, hw, false));
    }
    out
}

/// dX and dW of [`pointwise`]: dX_n = Wᵀ · dY_n, dW = Σ_n dY_n · X_nᵀ.
fn pointwise_backward(
    x: &Tensor,
    w: &Tensor,
    gy: &Tensor,
    g: &Geom,
    [need_x, need_w]: [bool; 2],
) -> (Option<Tensor>, Option<Tensor>) {
    let hw = g.h * g.w;
    let dx = need_x.then(|| {
        let mut dx = crate::pool::overwritten(x.numel());
        let wt = view(w.data(), g.o, g.c, true);
        for (dx_n, gy_n) in dx
            .chunks_exact_mut(g.c * hw)
            .zip(gy.data().chunks_exact(g.o * hw))
        {
            let dst = MatMut::from_row_major_slice_mut(dx_n, g.c, hw);
            gemm(dst, false, wt, view(gy_n, g.o, hw, false));
        }
        Tensor::from_parts(x.shape().to_vec(), dx)
    });
    let dw = need_w.then(|| {
        let mut dw = vec![0.0; g.o * g.c];
        let samples = x
            .data()
            .chunks_exact(g.c * hw)
            .zip(gy.data().chunks_exact(g.o * hw));
        for (i, (xs, gy_n)) in samples.enumerate() {
            let dst = MatMut::from_row_major_slice_mut(&mut dw, g.o, g.c);
            gemm(
                dst,
                i > 0,
                view(gy_n, g.o, hw, false),
                view(xs, g.c, hw, true),
            );
        }
        Tensor::from_parts(w.shape().to_vec(), dw)
    });
    (dx, dw)
}

/// db: the sum of dY over samples and pixels, per output channel (in f64).
fn bias_gradient(gy: &Tensor, o: usize, ohw: usize) -> Tensor {
    let plane_sums: Vec<f64> = gy
        .data()
        .par_chunks(ohw.max(1))
        .map(|plane| plane.iter().map(|&v| v as f64).sum())
        .collect();
    let mut db = vec![0.0f64; o];
    for (i, s) in plane_sums.into_iter().enumerate() {
        db[i % o] += s;
    }
    Tensor::from_parts(vec![o], db.into_iter().map(|v| v as f32).collect())
}

/// Per-thread accumulators of the im2col backward pass.
#[derive(Default)]
struct Partial {
    dw: Vec<f32>,
    /// (sample, first input row, `[rows, C, W]` gradient slab).
    slabs: Vec<(usize, usize, Vec<f32>)>,
    cols: Vec<f32>,
    dcols: Vec<f32>,
}

/// Gradients (dx, dw, db) of `conv2d`, each computed only if asked for.
pub(crate) fn conv2d_backward(
    x: &Tensor,
    w: &Tensor,
    gy: &Tensor,
    cfg: Conv2d,
    need: [bool; 3],
) -> (Option<Tensor>, Option<Tensor>, Option<Tensor>) {
    let g = Geom::new(x.shape(), w.shape(), None, cfg).expect("checked in forward");
    let (ohw, chw, ckk) = (g.oh * g.ow, g.c * g.h * g.w, g.ckk());
    let [need_x, need_w, need_b] = need;
    let db = need_b.then(|| bias_gradient(gy, g.o, ohw));
    if let (Some(s), Some(adjoint), false) = (g.shifted(), g.shifted_adjoint(), g.whole_map()) {
        let dx = need_x.then(|| {
            let dx = stride1_conv(gy.data(), g.n, adjoint, w.data(), true, None);
            Tensor::from_parts(x.shape().to_vec(), dx)
        });
        let dw = need_w.then(|| {
            let grouped = shifted_dw(x.data(), gy.data(), g.n, s);
            let mut dw = vec![0.0; g.o * ckk];
            for (at, v) in group_layout(&s, false).into_iter().zip(grouped) {
                dw[at] = v;
            }
            Tensor::from_parts(w.shape().to_vec(), dw)
        });
        return (dx, dw, db);
    }
    if g.is_pointwise() {
        let (dx, dw) = pointwise_backward(x, w, gy, &g, [need_x, need_w]);
        return (dx, dw, db);
    }
    let wt = view(w.data(), g.o, ckk, true);
    let blocks = g.blocks(BLOCK_PIXELS);
    let partials: Vec<Partial> = if need_x || need_w {
        blocks
            .par_chunks(chunk_per_thread(blocks.len()))
            .map(|chunk| {
                chunk
                    .iter()
                    .fold(Partial::default(), |mut acc, &(n, r0, r1)| {
                        let xs = &x.data()[n * chw..(n + 1) * chw];
                        let nb = (r1 - r0) * g.ow;
                        let gv = view(
                            &gy.data()[n * g.o * ohw..(n + 1) * g.o * ohw],
                            g.o,
                            ohw,
                            false,
                        )
                        .subcols(r0 * g.ow, nb);
                        if need_w {
                            if acc.dw.is_empty() {
                                acc.dw = vec![0.0; g.o * ckk];
                            }
                            let dw = MatMut::from_row_major_slice_mut(&mut acc.dw, g.o, ckk);
                            im2col(&g, xs, r0, r1, &mut acc.cols);
                            let cols = view(&acc.cols, ckk, nb, true);
                            gemm_with(dw, true, gv, cols, g.block_par(g.o, ckk, nb));
                        }
                        if need_x {
                            acc.dcols.resize(ckk * nb, 0.0);
                            let dcols = MatMut::from_row_major_slice_mut(
                                &mut acc.dcols[..ckk * nb],
                                ckk,
                                nb,
                            );
                            gemm_with(dcols, false, wt, gv, g.block_par(ckk, nb, g.o));
                            let (lo, hi) = g.input_rows(r0, r1);
                            let row_len = g.c * g.w;
                            // Blocks arrive in order within a fold: extend the current slab if this
                            // block's rows start inside or right after it, else open a new one.
                            let extends = acc.slabs.last().is_some_and(|(sn, slo, slab)| {
                                *sn == n && lo >= *slo && lo <= slo + slab.len() / row_len
                            });
                            if !extends {
                                acc.slabs.push((n, lo, Vec::new()));
                            }
                            let (_, slo, slab) = acc.slabs.last_mut().expect("just ensured");
                            if slab.len() < (hi - *slo) * row_len {
                                slab.resize((hi - *slo) * row_len, 0.0);
                            }
                            col2im(&g, &acc.dcols[..ckk * nb], r0, r1, slab, *slo);
                        }
                        acc
                    })
            })
            .collect()
    } else {
        Vec::new()
    };
    let dw = need_w.then(|| {
        let mut dw = vec![0.0; g.o * ckk];
        for p in partials.iter().filter(|p| !p.dw.is_empty()) {
            dw.iter_mut().zip(&p.dw).for_each(|(a, &b)| *a += b);
        }
        Tensor::from_parts(w.shape().to_vec(), dw)
    });
    let dx = need_x.then(|| {
        let slabs: Vec<&(usize, usize, Vec<f32>)> =
            partials.iter().flat_map(|p| &p.slabs).collect();
        let mut dx = crate::pool::filled(x.numel(), 0.0);
        let plane = g.h * g.w;
        dx.par_chunks_mut(plane.max(1))
            .enumerate()
            .for_each(|(nc, dst)| {
                let (n, c) = (nc / g.c, nc % g.c);
                for (sn, lo, slab) in slabs.iter().map(|s| (s.0, s.1, &s.2)) {
                    if sn != n {
                        continue;
                    }
                    for (r, src) in slab.chunks(g.c * g.w).enumerate() {
                        let src = &src[c * g.w..(c + 1) * g.w];
                        let row = &mut dst[(lo + r) * g.w..(lo + r + 1) * g.w];
                        row.iter_mut().zip(src).for_each(|(a, &b)| *a += b);
                    }
                }
            });
        Tensor::from_parts(x.shape().to_vec(), dx)
    });
    (dx, dw, db)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn rand(shape: &[usize], rng: &mut SplitMix64) -> Tensor {
        Tensor::uniform(shape, -1.0, 1.0, rng)
    }

    /// Direct seven-loop convolution: the oracle.
    fn naive(x: &Tensor, w: &Tensor, b: Option<&Tensor>, cfg: Conv2d) -> Tensor {
        let g = Geom::new(x.shape(), w.shape(), None, cfg).unwrap();
        let mut out = vec![0.0; g.n * g.o * g.oh * g.ow];
        for n in 0..g.n {
            for o in 0..g.o {
                for oy in 0..g.oh {
                    for ox in 0..g.ow {
                        let mut s = b.map_or(0.0, |b| b.data()[o] as f64);
                        for c in 0..g.c {
                            for i in 0..g.kh {
                                for j in 0..g.kw {
                                    let iy = (oy * g.s + i * g.d) as isize - g.p as isize;
                                    let ix = (ox * g.s + j * g.d) as isize - g.p as isize;
                                    if iy >= 0
                                        && ix >= 0
                                        && (iy as usize) < g.h
                                        && (ix as usize) < g.w
                                    {
                                        let xv = x.data()[((n * g.c + c) * g.h + iy as usize)
                                            * g.w
                                            + ix as usize];
                                        let wv = w.data()[((o * g.c + c) * g.kh + i) * g.kw + j];
                                        s += xv as f64 * wv as f64;
                                    }
                                }
                            }
                        }
                        out[((n * g.o + o) * g.oh + oy) * g.ow + ox] = s as f32;
                    }
                }
            }
        }
        Tensor::new(&[g.n, g.o, g.oh, g.ow], out).unwrap()
    }

    /// Naive adjoints by brute force: dx and dw of ⟨gy, conv(x, w)⟩, from the definition.
    fn naive_backward(x: &Tensor, w: &Tensor, gy: &Tensor, cfg: Conv2d) -> (Vec<f32>, Vec<f32>) {
        let g = Geom::new(x.shape(), w.shape(), None, cfg).unwrap();
        let (mut dx, mut dw) = (vec![0.0f64; x.numel()], vec![0.0f64; w.numel()]);
        for n in 0..g.n {
            for o in 0..g.o {
                for oy in 0..g.oh {
                    for ox in 0..g.ow {
                        let gv = gy.data()[((n * g.o + o) * g.oh + oy) * g.ow + ox] as f64;
                        for c in 0..g.c {
                            for i in 0..g.kh {
                                for j in 0..g.kw {
                                    let iy = (oy * g.s + i * g.d) as isize - g.p as isize;
                                    let ix = (ox * g.s + j * g.d) as isize - g.p as isize;
                                    if iy >= 0
                                        && ix >= 0
                                        && (iy as usize) < g.h
                                        && (ix as usize) < g.w
                                    {
                                        let xi =
                                            ((n * g.c + c) * g.h + iy as usize) * g.w + ix as usize;
                                        let wi = ((o * g.c + c) * g.kh + i) * g.kw + j;
                                        dx[xi] += gv * w.data()[wi] as f64;
                                        dw[wi] += gv * x.data()[xi] as f64;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        (
            dx.into_iter().map(|v| v as f32).collect(),
            dw.into_iter().map(|v| v as f32).collect(),
        )
    }

    fn assert_close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len());
        for (i, (a, b)) in got.iter().zip(want).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "{what}[{i}]: {a} vs {b}"
            );
        }
    }

    #[test]
    fn both_schemes_match_naive_over_geometries() {
        let mut rng = SplitMix64::new(4);
        // (N, C, H, W, O, kh, kw, stride, pad, dilation): 3×3, 7×7 s2 (E1), 1×1 fast path,
        // 1×1 strided, dilated, rectangular strided, three (3×3, 3×3 s2, 1×1) with several row
        // blocks per sample, 5×5 unpadded; then stride 1 with a rectangular kernel, with several
        // dW blocks per sample, and with padding beyond d·(k−1) (dX falls back to im2col);
        // 3×3s at 64 channels, an odd-sized one in one block, one in several. Stride-1 maps of
        // at most WHOLE_MAP_PIXELS take im2col, so the last four repeat the 3×3, the dilated,
        // the rectangular and the over-padded case on maps large enough for shifted GEMMs.
        let cases = [
            (1, 3, 9, 11, 4, 3, 3, 1, 1, 1),
            (2, 2, 13, 12, 3, 7, 7, 2, 3, 1),
            (2, 5, 6, 7, 3, 1, 1, 1, 0, 1),
            (1, 4, 9, 9, 2, 1, 1, 2, 0, 1),
            (1, 2, 10, 10, 3, 3, 3, 1, 2, 2),
            (1, 3, 8, 9, 2, 2, 3, 3, 1, 1),
            (2, 2, 23, 70, 3, 3, 3, 1, 1, 1),
            (2, 3, 30, 80, 2, 3, 3, 2, 1, 1),
            (2, 4, 20, 64, 3, 1, 1, 1, 0, 1),
            (1, 1, 5, 5, 2, 5, 5, 1, 0, 1),
            (1, 3, 8, 9, 2, 2, 3, 1, 1, 1),
            (2, 2, 70, 40, 3, 3, 3, 1, 1, 1),
            (1, 2, 6, 7, 2, 3, 3, 1, 3, 1),
            (1, 64, 7, 9, 64, 3, 3, 1, 1, 1),
            (1, 64, 21, 10, 72, 3, 3, 1, 0, 1),
            (1, 3, 19, 21, 4, 3, 3, 1, 1, 1),
            (1, 2, 20, 20, 3, 3, 3, 1, 2, 2),
            (1, 3, 18, 20, 2, 2, 3, 1, 1, 1),
            (1, 2, 16, 20, 2, 3, 3, 1, 3, 1),
        ];
        for &(n, c, h, wd, o, kh, kw, s, p, d) in &cases {
            let cfg = Conv2d::new(s, p, d);
            let x = rand(&[n, c, h, wd], &mut rng);
            let w = rand(&[o, c, kh, kw], &mut rng);
            let b = rand(&[o], &mut rng);
            let y = conv2d(&x, &w, Some(&b), cfg).unwrap();
            let want = naive(&x, &w, Some(&b), cfg);
            assert_eq!(y.shape(), want.shape(), "case {cfg:?}");
            assert_close(y.data(), want.data(), "forward");
            let gy = rand(y.shape(), &mut rng);
            let (dx, dw, db) = conv2d_backward(&x, &w, &gy, cfg, [true, true, true]);
            let (ndx, ndw) = naive_backward(&x, &w, &gy, cfg);
            assert_close(dx.unwrap().data(), &ndx, "dx");
            assert_close(dw.unwrap().data(), &ndw, "dw");
            let db = db.unwrap();
            for oc in 0..o {
                let mut s = 0.0;
                for ni in 0..n {
                    s += gy.data()[(ni * o + oc) * y.shape()[2] * y.shape()[3]..]
                        [..y.shape()[2] * y.shape()[3]]
                        .iter()
                        .sum::<f32>();
                }
                assert!((db.data()[oc] - s).abs() < 1e-4);
            }
        }
    }

    /// Winograd forced on small channel counts (the automatic choice takes it from 64 on): the
    /// forward and dX (the flipped adjoint) against the naive loops, with 8-channel lanes and
    /// their tails, padded and unpadded, odd heights and widths (partial tiles), several blocks.
    #[test]
    fn winograd_matches_naive() {
        let mut rng = SplitMix64::new(12);
        // (N, C, H, W, O, pad)
        for (n, c, h, wd, o, p) in [
            (1, 3, 9, 11, 4, 1),
            (2, 11, 9, 13, 10, 1),
            (1, 9, 7, 8, 17, 0),
            (1, 8, 40, 30, 16, 1),
            (1, 2, 6, 7, 2, 2),
        ] {
            let cfg = Conv2d::new(1, p, 1);
            let g = Geom::new(&[n, c, h, wd], &[o, c, 3, 3], None, cfg).unwrap();
            let (s, adjoint) = (g.shifted().unwrap(), g.shifted_adjoint().unwrap());
            let x = rand(&[n, c, h, wd], &mut rng);
            let w = rand(&[o, c, 3, 3], &mut rng);
            let b = rand(&[o], &mut rng);
            let y = stride1_conv_by(x.data(), n, s, w.data(), false, Some(b.data()), true);
            assert_close(&y, naive(&x, &w, Some(&b), cfg).data(), "winograd forward");
            let gy = rand(&[n, o, g.oh, g.ow], &mut rng);
            let dx = stride1_conv_by(gy.data(), n, adjoint, w.data(), true, None, true);
            assert_close(&dx, &naive_backward(&x, &w, &gy, cfg).0, "winograd dx");
        }
    }

    /// The backward sums per-block partials; the grouping must not follow rayon's work
    /// stealing, so repeated runs on a busy pool give the same bits (both schemes).
    #[test]
    fn backward_is_bit_reproducible() {
        let mut rng = SplitMix64::new(8);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap();
        for cfg in [Conv2d::new(1, 1, 1), Conv2d::new(2, 1, 1)] {
            let x = rand(&[2, 6, 40, 50], &mut rng);
            let w = rand(&[5, 6, 3, 3], &mut rng);
            let gy = rand(conv2d(&x, &w, None, cfg).unwrap().shape(), &mut rng);
            let run = || {
                let (dx, dw, _) = conv2d_backward(&x, &w, &gy, cfg, [true, true, false]);
                (dx.unwrap(), dw.unwrap())
            };
            let first = pool.install(run);
            for _ in 0..4 {
                assert_eq!(pool.install(run), first, "{cfg:?}");
            }
        }
    }

    #[test]
    fn conv_rejects_bad_shapes() {
        let x = Tensor::zeros(&[1, 3, 4, 4]);
        let e = conv2d(
            &x,
            &Tensor::zeros(&[2, 2, 3, 3]),
            None,
            Conv2d::new(1, 1, 1),
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("[1, 3, 4, 4]") && e.to_string().contains("[2, 2, 3, 3]"),
            "{e}"
        );
        assert!(conv2d(&x, &Tensor::zeros(&[2, 3, 5, 5]), None, Conv2d::default()).is_err());
        assert!(conv2d(
            &x,
            &Tensor::zeros(&[2, 3, 3, 3]),
            None,
            Conv2d::new(0, 0, 1)
        )
        .is_err());
        assert!(conv2d(
            &x,
            &Tensor::zeros(&[2, 3, 3, 3]),
            Some(&Tensor::zeros(&[3])),
            Conv2d::default()
        )
        .is_err());
    }
}
