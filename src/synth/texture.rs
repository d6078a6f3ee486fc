//! Procedural surface textures, evaluated in each object's own surface coordinates (metres) so a
//! point looks the same from every view — that is what makes features matchable across frames.
//!
//! [`Material::random`] (the classic room) draws a base pattern (checker, stripes, marble, brick,
//! wood planks, tiles, spots) with per-cell random colours (no two bricks or stripes alike, so
//! nothing repeats exactly) under a multi-octave value-noise overlay. [`Material::varied`] (the
//! rooms of `matr synth --rooms`) also draws the surfaces matching finds hard: near-uniform paint
//! ([`Pattern::Plain`]) and exactly repeating grids, bands and boards, with little overlay, and
//! lends any surface any pattern family. Octaves finer than about two pixels are faded out and
//! hard edges are box-filtered over the pixel footprint, so textures do not alias into
//! view-dependent noise.

use crate::rng::{hash2, unit_f32, SplitMix64};

pub type Rgb = [f32; 3];

#[derive(Clone, Debug)]
pub enum Pattern {
    /// Squares of side `cell` alternating between two colour families, each square jittered.
    Checker { cell: f32 },
    /// Bands of width `period` (modulated by noise), each with its own palette colour.
    Stripes { period: f32 },
    /// Domain-warped noise mapped through the palette, with dark veins.
    Marble { scale: f32 },
    /// Staggered bricks `width × height` separated by mortar joints of width `mortar`.
    Brick {
        width: f32,
        height: f32,
        mortar: f32,
    },
    /// Planks of width `plank` and random length with growth rings every `ring` metres.
    Wood { plank: f32, ring: f32 },
    /// Square tiles of side `cell`, each a random palette colour, with grout lines.
    Tiles { cell: f32, grout: f32 },
    /// Discs of random radius and colour scattered one per `cell`-sized cell over a noisy background.
    Spots { cell: f32 },
    /// One flat colour: a low-texture surface (only the overlay varies it).
    Plain,
    /// Lines `line` wide every `cell` in both directions, all alike: a repetitive surface.
    Grid { cell: f32, line: f32 },
    /// Two-colour stripes of period `period`, the first colour covering `duty` of it, all alike.
    Bands { period: f32, duty: f32 },
    /// An exact two-colour checkerboard of side `cell` (no per-square variation).
    Board { cell: f32 },
}

/// What a material is for: decides the pattern family and colours.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Surface {
    Wall,
    Floor,
    Ceiling,
    Furniture,
    Object,
    Poster,
}

#[derive(Clone, Debug)]
pub struct Material {
    pub pattern: Pattern,
    /// Pattern colours; `palette[3]` is the tint blended in at large scale.
    pub palette: [Rgb; 4],
    /// Rotation of the pattern in its surface plane (radians).
    pub angle: f32,
    /// Amplitude of the multiplicative multi-scale noise overlay.
    pub detail: f32,
    /// Weight of the large-scale tint `palette[3]` (0.35 in the classic room).
    pub tint: f32,
    pub seed: u64,
}

fn hsv(h: f64, s: f64, v: f64) -> Rgb {
    let h = h.rem_euclid(1.0) * 6.0;
    let i = h.floor();
    let f = h - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let (r, g, b) = match i as i32 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [r as f32, g as f32, b as f32]
}

/// Four colours around a base hue; the first two differ clearly in brightness so patterns have
/// contrast even in grey (feature extractors mostly see luminance).
fn palette(rng: &mut SplitMix64, hue: f64, sat: (f64, f64), val: (f64, f64)) -> [Rgb; 4] {
    let v_hi = rng.range(val.0.max(val.1 - 0.25), val.1);
    let v_lo = (v_hi - rng.range(0.25, 0.45)).max(0.08);
    let spread = if rng.chance(0.3) {
        0.5
    } else {
        rng.range(-0.12, 0.12)
    };
    [
        hsv(hue, rng.range(sat.0, sat.1), v_hi),
        hsv(hue + spread, rng.range(sat.0, sat.1), v_lo),
        hsv(
            hue + rng.range(-0.2, 0.2),
            rng.range(sat.0, sat.1),
            rng.range(val.0, val.1),
        ),
        hsv(
            hue + rng.range(-0.3, 0.3),
            rng.range(sat.0, sat.1),
            rng.range(val.0, val.1),
        ),
    ]
}

impl Material {
    /// A random material suited to `surface`.
    pub fn random(rng: &mut SplitMix64, surface: Surface) -> Material {
        let seed = rng.next_u64();
        let angle = if rng.chance(0.5) {
            0.0
        } else {
            rng.range(-0.8, 0.8) as f32
        };
        let hue = rng.next_f64();
        let wood_hue = rng.range(0.04, 0.11);
        let pick = rng.next_f64();
        let (pattern, palette, detail) = match surface {
            Surface::Wall => {
                let pal = palette(rng, hue, (0.1, 0.6), (0.45, 0.95));
                let pattern = match (pick * 6.0) as u32 {
                    0 => Pattern::Stripes {
                        period: rng.range(0.04, 0.2) as f32,
                    },
                    1 => Pattern::Brick {
                        width: rng.range(0.18, 0.3) as f32,
                        height: rng.range(0.06, 0.1) as f32,
                        mortar: 0.012,
                    },
                    2 => Pattern::Marble {
                        scale: rng.range(0.2, 0.6) as f32,
                    },
                    3 => Pattern::Spots {
                        cell: rng.range(0.08, 0.25) as f32,
                    },
                    4 => Pattern::Checker {
                        cell: rng.range(0.1, 0.3) as f32,
                    },
                    _ => Pattern::Tiles {
                        cell: rng.range(0.1, 0.25) as f32,
                        grout: 0.008,
                    },
                };
                (pattern, pal, rng.range(0.25, 0.45) as f32)
            }
            Surface::Floor => {
                let pattern = match (pick * 3.0) as u32 {
                    0 | 1 => Pattern::Wood {
                        plank: rng.range(0.1, 0.2) as f32,
                        ring: rng.range(0.006, 0.02) as f32,
                    },
                    _ => Pattern::Tiles {
                        cell: rng.range(0.2, 0.45) as f32,
                        grout: 0.01,
                    },
                };
                let pal = match pattern {
                    Pattern::Wood { .. } => palette(rng, wood_hue, (0.4, 0.75), (0.3, 0.8)),
                    _ => palette(rng, hue, (0.05, 0.5), (0.3, 0.9)),
                };
                (pattern, pal, rng.range(0.3, 0.45) as f32)
            }
            Surface::Ceiling => {
                let pal = palette(rng, hue, (0.02, 0.2), (0.6, 0.95));
                let pattern = if pick < 0.5 {
                    Pattern::Tiles {
                        cell: rng.range(0.5, 0.65) as f32,
                        grout: 0.02,
                    }
                } else {
                    Pattern::Marble {
                        scale: rng.range(0.3, 0.8) as f32,
                    }
                };
                (pattern, pal, 0.3)
            }
            Surface::Furniture => {
                if pick < 0.6 {
                    let pal = palette(rng, wood_hue, (0.35, 0.8), (0.25, 0.85));
                    let pattern = Pattern::Wood {
                        plank: rng.range(0.08, 0.3) as f32,
                        ring: rng.range(0.005, 0.02) as f32,
                    };
                    (pattern, pal, rng.range(0.25, 0.4) as f32)
                } else {
                    let pal = palette(rng, hue, (0.2, 0.7), (0.3, 0.9));
                    let pattern = if pick < 0.8 {
                        Pattern::Marble {
                            scale: rng.range(0.1, 0.4) as f32,
                        }
                    } else {
                        Pattern::Stripes {
                            period: rng.range(0.02, 0.1) as f32,
                        }
                    };
                    (pattern, pal, rng.range(0.25, 0.4) as f32)
                }
            }
            Surface::Object | Surface::Poster => {
                let sat = if surface == Surface::Poster {
                    (0.4, 0.95)
                } else {
                    (0.3, 0.9)
                };
                let pal = palette(rng, hue, sat, (0.25, 1.0));
                let s = if surface == Surface::Poster { 1.5 } else { 0.5 };
                let pattern = match (pick * 5.0) as u32 {
                    0 => Pattern::Checker {
                        cell: (rng.range(0.02, 0.06) * s) as f32,
                    },
                    1 => Pattern::Stripes {
                        period: (rng.range(0.01, 0.05) * s) as f32,
                    },
                    2 => Pattern::Spots {
                        cell: (rng.range(0.03, 0.08) * s) as f32,
                    },
                    3 => Pattern::Tiles {
                        cell: (rng.range(0.02, 0.06) * s) as f32,
                        grout: 0.004,
                    },
                    _ => Pattern::Marble {
                        scale: (rng.range(0.05, 0.15) * s) as f32,
                    },
                };
                (pattern, pal, rng.range(0.2, 0.4) as f32)
            }
        };
        Material {
            pattern,
            palette,
            angle,
            detail,
            tint: 0.35,
            seed,
        }
    }

    /// A material of the varied rooms: for `surface`, with some probability near-uniform or
    /// exactly repetitive (how likely depends on the surface: plain walls and ceilings are common),
    /// else a [`Material::random`] of `surface` or, a third of the time, of another surface kind
    /// (striped floors, brick furniture), with a wider range of overlay strength.
    pub fn varied(rng: &mut SplitMix64, surface: Surface) -> Material {
        let (plain, repetitive) = match surface {
            Surface::Wall => (0.3, 0.25),
            Surface::Ceiling => (0.5, 0.2),
            Surface::Floor => (0.15, 0.3),
            Surface::Furniture => (0.2, 0.15),
            Surface::Object => (0.1, 0.2),
            Surface::Poster => (0.0, 0.2),
        };
        let pick = rng.next_f64();
        if pick < plain + repetitive {
            let seed = rng.next_u64();
            let hue = rng.next_f64();
            let palette = palette(rng, hue, (0.0, 0.7), (0.2, 0.95));
            let pattern = if pick < plain {
                Pattern::Plain
            } else {
                match rng.below(3) {
                    0 => {
                        let cell = rng.range(0.05, 0.6) as f32;
                        Pattern::Grid {
                            cell,
                            line: cell * rng.range(0.03, 0.15) as f32,
                        }
                    }
                    1 => Pattern::Bands {
                        period: rng.range(0.03, 0.3) as f32,
                        duty: rng.range(0.2, 0.6) as f32,
                    },
                    _ => Pattern::Board {
                        cell: rng.range(0.05, 0.4) as f32,
                    },
                }
            };
            let angle = if rng.chance(0.7) {
                0.0
            } else {
                rng.range(-0.8, 0.8) as f32
            };
            return Material {
                pattern,
                palette,
                angle,
                detail: rng.range(0.01, 0.08) as f32,
                tint: rng.range(0.0, 0.15) as f32,
                seed,
            };
        }
        const KINDS: [Surface; 6] = [
            Surface::Wall,
            Surface::Floor,
            Surface::Ceiling,
            Surface::Furniture,
            Surface::Object,
            Surface::Poster,
        ];
        let kind = if rng.chance(1.0 / 3.0) {
            KINDS[rng.below(KINDS.len())]
        } else {
            surface
        };
        let mut m = Material::random(rng, kind);
        m.detail = rng.range(0.1, 0.5) as f32;
        m.tint = rng.range(0.1, 0.45) as f32;
        m
    }

    /// Albedo at surface coordinates `uv` (metres) of face `face`, for a pixel covering about
    /// `footprint` metres of surface.
    pub fn albedo(&self, uv: [f64; 2], face: u32, footprint: f32) -> Rgb {
        let fseed = hash2(self.seed, face as u64);
        // Each face starts somewhere else in the pattern, so box faces are not copies of each other.
        let u0 = uv[0] as f32 + 7.0 * unit_f32(hash2(fseed, 1));
        let v0 = uv[1] as f32 + 7.0 * unit_f32(hash2(fseed, 2));
        let (s, c) = self.angle.sin_cos();
        let (u, v) = (c * u0 - s * v0, s * u0 + c * v0);
        let fp = footprint.max(1e-4);
        let seed = self.seed;
        let pal = &self.palette;
        let base = match self.pattern {
            Pattern::Checker { cell } => checker(u, v, cell, fp, pal, seed),
            Pattern::Stripes { period } => stripes(u, v, period, fp, pal, seed),
            Pattern::Marble { scale } => marble(u, v, scale, fp, pal, seed),
            Pattern::Brick {
                width,
                height,
                mortar,
            } => brick(u, v, width, height, mortar, fp, pal, seed),
            Pattern::Wood { plank, ring } => wood(u, v, plank, ring, fp, pal, seed),
            Pattern::Tiles { cell, grout } => tiles(u, v, cell, grout, fp, pal, seed),
            Pattern::Spots { cell } => spots(u, v, cell, fp, pal, seed),
            Pattern::Plain => pal[0],
            Pattern::Grid { cell, line } => grid(u, v, cell, line, fp, pal),
            Pattern::Bands { period, duty } => bands(u, period, duty, fp, pal),
            Pattern::Board { cell } => board(u, v, cell, fp, pal),
        };
        // Multi-scale overlay from ~1 m blotches down to the pixel footprint, and a large tint.
        let grain = 1.0 + self.detail * 2.0 * fbm(u, v, 0.7, fp, seed ^ 0xD00D);
        let tint = self.tint * smooth01(value_noise(u / 1.3, v / 1.3, seed ^ 0x7157));
        let mut out = [0.0; 3];
        for k in 0..3 {
            out[k] = (mix(base[k], pal[3][k], tint) * grain).clamp(0.0, 1.0);
        }
        out
    }
}

#[inline]
fn mix(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

#[inline]
fn mix3(a: &Rgb, b: &Rgb, t: f32) -> Rgb {
    [mix(a[0], b[0], t), mix(a[1], b[1], t), mix(a[2], b[2], t)]
}

#[inline]
fn scale3(a: &Rgb, s: f32) -> Rgb {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline]
fn smooth01(t: f32) -> f32 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[inline]
fn cell_hash(seed: u64, i: i32, j: i32) -> u64 {
    hash2(seed, ((i as u32 as u64) << 32) | j as u32 as u64)
}

/// A cheap 32-bit integer mixer ("lowbias32", C. Wellons) for the noise lattice, the hot loop.
#[inline]
fn hash32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7FEB_352D);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846C_A68B);
    x ^ (x >> 16)
}

/// floor() as an integer without a libm call (the default target lacks SSE4.1 `roundss`).
#[inline]
fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    t - ((t as f32) > x) as i32
}

/// Integer part (towards −∞) and fraction in [0, 1).
#[inline]
fn split(x: f32) -> (i32, f32) {
    let i = floor_i32(x);
    (i, x - i as f32)
}

/// Smooth value noise in [0, 1] with unit lattice spacing.
fn value_noise(x: f32, y: f32, seed: u64) -> f32 {
    let (i, j) = (floor_i32(x), floor_i32(y));
    let (tx, ty) = (x - i as f32, y - j as f32);
    // Quintic fade: continuous second derivative, no visible lattice creases.
    let sx = tx * tx * tx * (tx * (tx * 6.0 - 15.0) + 10.0);
    let sy = ty * ty * ty * (ty * (ty * 6.0 - 15.0) + 10.0);
    let s = (seed ^ (seed >> 32)) as u32;
    // One mixer call per corner on a multiplicative combination of the lattice coordinates.
    let n = |i: i32, j: i32| {
        let key = (i as u32).wrapping_mul(0x27D4_EB2D) ^ (j as u32).wrapping_mul(0x1656_67B1) ^ s;
        // Via i32: u32 → f32 has no single instruction on x86-64 without AVX-512.
        (hash32(key) >> 8) as i32 as f32 * (1.0 / 16_777_216.0)
    };
    let top = mix(n(i, j), n(i + 1, j), sx);
    let bottom = mix(n(i, j + 1), n(i + 1, j + 1), sx);
    mix(top, bottom, sy)
}

/// Fractal sum of value-noise octaves from `wavelength` metres down to the pixel footprint,
/// roughly in [-0.5, 0.5]. Octaves shorter than 5 footprints fade out and stop at 2.5.
fn fbm(x: f32, y: f32, wavelength: f32, footprint: f32, seed: u64) -> f32 {
    const GAIN: f32 = 0.68; // high: fine octaves keep enough contrast to be matchable
    const LACUNARITY: f32 = 2.3; // not 2, so octaves do not line up on a common lattice
    let (rs, rc) = 0.62f32.sin_cos(); // rotate each octave, also against lattice alignment
    let (mut px, mut py) = (x / wavelength, y / wavelength);
    let (mut wl, mut amp, mut sum, mut norm) = (wavelength, 1.0f32, 0.0f32, 0.0f32);
    for octave in 0..10u64 {
        let weight = (wl / (2.5 * footprint) - 1.0).clamp(0.0, 1.0);
        norm += amp;
        if weight == 0.0 {
            // Finer octaves would fade too; still count their amplitude so contrast does not
            // depend on distance.
            norm += amp * GAIN / (1.0 - GAIN);
            break;
        }
        sum += amp * weight * (value_noise(px, py, seed.wrapping_add(octave)) - 0.5);
        let (nx, ny) = (rc * px - rs * py, rs * px + rc * py);
        px = nx * LACUNARITY + 17.3;
        py = ny * LACUNARITY - 9.1;
        wl /= LACUNARITY;
        amp *= GAIN;
    }
    2.0 * sum / norm
}

/// Box-filter weights of a point at fraction `f` ∈ [0, 1) of its band over a window of half-width
/// `w` (band units): the share falling in the previous, own and next band.
#[inline]
fn band_weights(f: f32, w: f32) -> [f32; 3] {
    let w = w.clamp(1e-6, 0.5);
    let prev = ((w - f) / (2.0 * w)).max(0.0);
    let next = ((f + w - 1.0) / (2.0 * w)).max(0.0);
    [prev, 1.0 - prev - next, next]
}

/// Fraction of the window [f - w, f + w] that lies inside [a, b].
#[inline]
fn coverage(f: f32, w: f32, a: f32, b: f32) -> f32 {
    let w = w.max(1e-6);
    ((f + w).min(b) - (f - w).max(a)).max(0.0) / (2.0 * w)
}

/// A palette colour with ±15 % brightness picked by a cell hash.
///
/// Sub-draws from one hash use `rotate_left`, never `>>`: [`unit_f32`] reads the top bits, so a
/// right shift would confine the value to a small range.
fn cell_colour(pal: &[Rgb; 4], h: u64, choices: usize) -> Rgb {
    let k = (h % choices as u64) as usize;
    scale3(&pal[k], 0.85 + 0.3 * unit_f32(h.rotate_left(8)))
}

fn checker(u: f32, v: f32, cell: f32, fp: f32, pal: &[Rgb; 4], seed: u64) -> Rgb {
    let (x, y) = (u / cell, v / cell);
    let ((i, fx), (j, fy)) = (split(x), split(y));
    let wx = band_weights(fx, fp / cell);
    let wy = band_weights(fy, fp / cell);
    let mut out = [0.0; 3];
    for (di, a) in wx.iter().enumerate() {
        for (dj, b) in wy.iter().enumerate() {
            let w = a * b;
            if w == 0.0 {
                continue;
            }
            let (ci, cj) = (i + di as i32 - 1, j + dj as i32 - 1);
            let h = cell_hash(seed, ci, cj);
            let family = if (ci + cj) & 1 == 0 { &pal[0] } else { &pal[1] };
            let c = mix3(family, &pal[2], 0.25 * unit_f32(h));
            let c = scale3(&c, 0.85 + 0.3 * unit_f32(h.rotate_left(8)));
            for k in 0..3 {
                out[k] += w * c[k];
            }
        }
    }
    out
}

fn stripes(u: f32, v: f32, period: f32, fp: f32, pal: &[Rgb; 4], seed: u64) -> Rgb {
    // A gentle noise warp makes band widths vary along the stripe.
    let s = (u + period * 1.5 * (value_noise(u / 0.7, v / 0.7, seed ^ 0x51) - 0.5)) / period;
    let (k, f) = split(s);
    let w = band_weights(f, fp / period);
    let mut out = [0.0; 3];
    for (d, wt) in w.iter().enumerate() {
        if *wt == 0.0 {
            continue;
        }
        let c = cell_colour(pal, cell_hash(seed, k + d as i32 - 1, 0), 3);
        for q in 0..3 {
            out[q] += wt * c[q];
        }
    }
    out
}

fn marble(u: f32, v: f32, scale: f32, fp: f32, pal: &[Rgb; 4], seed: u64) -> Rgb {
    // The warp only needs coarse octaves: its fine detail would be invisible after warping.
    let coarse = fp.max(scale / 10.0);
    let qx = fbm(u, v, scale, coarse, seed ^ 0xA1);
    let qy = fbm(u + 5.2, v + 1.3, scale, coarse, seed ^ 0xA2);
    let t = 0.5
        + 1.2
            * fbm(
                u + 1.6 * scale * qx,
                v + 1.6 * scale * qy,
                scale,
                fp.max(scale / 25.0), // finer detail comes from the common overlay
                seed ^ 0xA3,
            );
    let t = smooth01(t);
    let c = if t < 0.5 {
        mix3(&pal[1], &pal[2], t * 2.0)
    } else {
        mix3(&pal[2], &pal[0], t * 2.0 - 1.0)
    };
    // Thin dark veins where the warped field crosses a level set.
    let vein_width = (fp / scale * 6.0).max(0.04);
    let vein = (((t * 9.0).fract() - 0.5).abs() * 2.0 - (1.0 - vein_width)).max(0.0) / vein_width;
    let c = scale3(&c, 1.0 - 0.5 * vein);
    // Terrazzo-like flecks: small sharp blobs where fine noise is high; big smooth marble alone
    // gives too few matchable features.
    const FLECK: f32 = 0.012;
    let f = value_noise(u / FLECK + 31.7, v / FLECK - 5.3, seed ^ 0xF1EC);
    let w = (fp / FLECK * 0.25).max(0.01); // edge softness in noise units, ~ one pixel
    let cover = ((f - 0.78) / w + 0.5).clamp(0.0, 1.0);
    let fleck = if seed & 1 == 0 { &pal[1] } else { &pal[3] };
    mix3(&c, fleck, 0.8 * cover)
}

#[allow(clippy::too_many_arguments)] // a pattern's own parameters plus the common ones
fn brick(
    u: f32,
    v: f32,
    width: f32,
    height: f32,
    mortar: f32,
    fp: f32,
    pal: &[Rgb; 4],
    seed: u64,
) -> Rgb {
    let y = v / height;
    let (row, fy) = split(y);
    // Half-brick stagger plus a little per-row jitter, as laid by hand.
    let shift = 0.5 * (row & 1) as f32 + 0.1 * (unit_f32(cell_hash(seed, row, -7)) - 0.5);
    let x = u / width + shift;
    let (col, fx) = split(x);
    let (mx, my) = (0.5 * mortar / width, 0.5 * mortar / height);
    let inside = coverage(fx, fp / width, mx, 1.0 - mx) * coverage(fy, fp / height, my, 1.0 - my);
    let h = cell_hash(seed, col, row);
    let c = mix3(&pal[0], &pal[1], unit_f32(h));
    let c = scale3(&c, 0.85 + 0.3 * unit_f32(h.rotate_left(8)));
    mix3(&pal[2], &c, inside)
}

fn wood(u: f32, v: f32, plank: f32, ring: f32, fp: f32, pal: &[Rgb; 4], seed: u64) -> Rgb {
    // Planks run along u; each has its own length, colour and ring pattern.
    let y = v / plank;
    let (row, fy) = split(y);
    let hr = cell_hash(seed, row, 3);
    let length = 0.6 + 1.2 * unit_f32(hr);
    let x = u / length + unit_f32(hr.rotate_left(20));
    let (col, fx) = split(x);
    let joint = 0.004;
    let inside = coverage(fy, fp / plank, joint / plank, 1.0 - joint / plank)
        * coverage(fx, fp / length, joint / length, 1.0 - joint / length);
    let hp = cell_hash(seed, col, row);
    let pseed = hp ^ seed;
    // Rings: level sets of a noise-warped distance across the plank, as in a flat-sawn board.
    let warp = 0.03 * fbm(u * 0.15, v, 0.05, fp.max(0.004), pseed);
    let g = ((v - row as f32 * plank) + warp + 0.5 * unit_f32(hp)) / ring;
    let ring_t = if ring > 2.0 * fp {
        let r = (g.fract() - 0.5).abs() * 2.0;
        r * r * r
    } else {
        0.15 // rings finer than the pixel average out
    };
    let streak = fbm(u * 0.08, v, 0.03, fp, pseed ^ 0x5);
    let light = scale3(&pal[0], 0.85 + 0.3 * unit_f32(hp.rotate_left(8)));
    let dark = mix3(&pal[1], &pal[2], 0.3);
    let c = mix3(&light, &dark, (0.7 * ring_t + 0.8 * streak).clamp(0.0, 1.0));
    scale3(&c, 0.35 + 0.65 * inside)
}

#[allow(clippy::too_many_arguments)]
fn tiles(u: f32, v: f32, cell: f32, grout: f32, fp: f32, pal: &[Rgb; 4], seed: u64) -> Rgb {
    let (x, y) = (u / cell, v / cell);
    let ((i, fx), (j, fy)) = (split(x), split(y));
    let g = 0.5 * grout / cell;
    let inside = coverage(fx, fp / cell, g, 1.0 - g) * coverage(fy, fp / cell, g, 1.0 - g);
    let h = cell_hash(seed, i, j);
    let c = cell_colour(pal, h, 3);
    // A soft glaze gradient inside each tile.
    let glaze = 0.9 + 0.2 * value_noise(fx * 2.0 + i as f32 * 3.1, fy * 2.0, h);
    let grout_colour = mix3(&pal[2], &[0.25, 0.25, 0.25], 0.5);
    mix3(&grout_colour, &scale3(&c, glaze), inside)
}

fn spots(u: f32, v: f32, cell: f32, fp: f32, pal: &[Rgb; 4], seed: u64) -> Rgb {
    let t = 0.5 + fbm(u, v, cell * 3.0, fp.max(cell / 8.0), seed ^ 0x99);
    let background = mix3(&pal[0], &pal[2], t.clamp(0.0, 1.0));
    let (x, y) = (u / cell, v / cell);
    let (i, j) = (floor_i32(x), floor_i32(y));
    let (fx, fy) = (x - i as f32, y - j as f32);
    // A disc (radius < 0.6, centre inside its cell) covers nothing at 0.6 + the filter window
    // from its cell, so such neighbours are skipped before hashing; 1e-3 cells of margin dwarf
    // the rounding of the distances.
    let reach = 0.6 + (fp / cell).max(1e-6) + 1e-3;
    let gap = |d: i32, f: f32| match d {
        -1 => f,
        0 => 0.0,
        _ => 1.0 - f,
    };
    let mut out = background;
    // Discs may reach into neighbouring cells, so look at the 3×3 block.
    for di in -1..=1 {
        for dj in -1..=1 {
            let (gx, gy) = (gap(di, fx), gap(dj, fy));
            if gx * gx + gy * gy >= reach * reach {
                continue;
            }
            let h = cell_hash(seed, i + di, j + dj);
            if unit_f32(h.rotate_left(3)) < 0.25 {
                continue; // some cells stay empty
            }
            let cx = (i + di) as f32 + unit_f32(h);
            let cy = (j + dj) as f32 + unit_f32(h.rotate_left(24));
            let r = 0.15 + 0.45 * unit_f32(h.rotate_left(44));
            let d = ((x - cx).powi(2) + (y - cy).powi(2)).sqrt();
            let cover = coverage(d, fp / cell, -1.0, r);
            if cover > 0.0 {
                let c = cell_colour(pal, h.rotate_left(5), 2);
                let c = if (h >> 60) & 1 == 0 {
                    c
                } else {
                    mix3(&c, &pal[3], 0.6)
                };
                out = mix3(&out, &c, cover);
            }
        }
    }
    out
}

/// Share of the window [f - w, f + w] (cell units) covered by the bands [k + a, k + b] of the
/// cells k = -1, 0, 1 around it: a repeating feature box-filtered across cell borders.
#[inline]
fn periodic_coverage(f: f32, w: f32, a: f32, b: f32) -> f32 {
    let w = w.min(0.5);
    (coverage(f, w, a - 1.0, b - 1.0) + coverage(f, w, a, b) + coverage(f, w, a + 1.0, b + 1.0))
        .min(1.0)
}

fn grid(u: f32, v: f32, cell: f32, line: f32, fp: f32, pal: &[Rgb; 4]) -> Rgb {
    let ((_, fx), (_, fy)) = (split(u / cell), split(v / cell));
    let (g, w) = (0.5 * line / cell, fp / cell);
    let lx = periodic_coverage(fx, w, -g, g);
    let ly = periodic_coverage(fy, w, -g, g);
    mix3(&pal[0], &pal[1], 1.0 - (1.0 - lx) * (1.0 - ly))
}

fn bands(u: f32, period: f32, duty: f32, fp: f32, pal: &[Rgb; 4]) -> Rgb {
    let (_, f) = split(u / period);
    mix3(
        &pal[1],
        &pal[0],
        periodic_coverage(f, fp / period, 0.0, duty),
    )
}

fn board(u: f32, v: f32, cell: f32, fp: f32, pal: &[Rgb; 4]) -> Rgb {
    let ((i, fx), (j, fy)) = (split(u / cell), split(v / cell));
    let wx = band_weights(fx, fp / cell);
    let wy = band_weights(fy, fp / cell);
    let mut out = [0.0; 3];
    for (di, a) in wx.iter().enumerate() {
        for (dj, b) in wy.iter().enumerate() {
            let c = &pal[((i + di as i32 + j + dj as i32) & 1) as usize];
            for k in 0..3 {
                out[k] += a * b * c[k];
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_continuous_across_lattice_lines() {
        for k in 0..100 {
            let y = k as f32 * 0.137;
            let a = value_noise(3.0 - 1e-4, y, 1);
            let b = value_noise(3.0 + 1e-4, y, 1);
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
    }

    #[test]
    fn fine_octaves_fade_with_distance_but_contrast_stays_bounded() {
        let close = (0..1000)
            .map(|i| fbm(i as f32 * 0.003, 0.5, 1.0, 0.001, 4))
            .collect::<Vec<_>>();
        assert!(close.iter().all(|x| x.abs() <= 1.0));
        // At a 10 cm footprint only the 1 m and ~0.5 m octaves remain: neighbouring samples 3 mm
        // apart differ by much less than at a 1 mm footprint.
        let rough = |fp: f32| -> f32 {
            (0..999)
                .map(|i| {
                    let a = fbm(i as f32 * 0.003, 0.5, 1.0, fp, 4);
                    let b = fbm((i + 1) as f32 * 0.003, 0.5, 1.0, fp, 4);
                    (a - b).abs()
                })
                .sum()
        };
        assert!(rough(0.1) < 0.3 * rough(0.001));
    }

    #[test]
    fn spots_cover_part_of_the_surface_with_varied_discs() {
        let pal = [
            [1.0, 1.0, 1.0],
            [0.0, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, 0.5, 0.5],
        ];
        let n = 10_000;
        // Background is near 0.5..1 grey; discs are white, black or their mix with grey.
        let dark = (0..n)
            .filter(|k| {
                let c = spots(
                    (k % 100) as f32 * 0.01,
                    (k / 100) as f32 * 0.01,
                    0.1,
                    0.002,
                    &pal,
                    77,
                );
                c[0] < 0.3
            })
            .count();
        assert!(
            (0.03..0.4).contains(&(dark as f64 / n as f64)),
            "dark disc fraction {dark}/{n}"
        );
    }

    #[test]
    fn per_cell_draws_span_their_range() {
        // Sub-draws of one hash must each be uniform in [0, 1), not squeezed by a shift.
        let pal = [[1.0, 1.0, 1.0]; 4];
        let brightness: Vec<f32> = (0..2000)
            .map(|i| cell_colour(&pal, cell_hash(5, i, 0), 1)[0])
            .collect();
        let lo = brightness.iter().cloned().fold(f32::INFINITY, f32::min);
        let hi = brightness.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        assert!(lo < 0.87 && hi > 1.13, "brightness range {lo}..{hi}");
    }

    #[test]
    fn band_weights_sum_to_one_and_vanish_inside() {
        for f in [0.0, 0.01, 0.3, 0.5, 0.97, 0.999] {
            let w = band_weights(f, 0.05);
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            assert!(w.iter().all(|&x| x >= 0.0));
        }
        assert_eq!(band_weights(0.5, 0.05), [0.0, 1.0, 0.0]);
    }

    #[test]
    fn every_surface_kind_gives_varied_in_range_albedo() {
        let mut rng = SplitMix64::new(1);
        for surface in [
            Surface::Wall,
            Surface::Floor,
            Surface::Ceiling,
            Surface::Furniture,
            Surface::Object,
            Surface::Poster,
        ] {
            for _ in 0..20 {
                let m = Material::random(&mut rng, surface);
                let samples: Vec<f32> = (0..400)
                    .map(|i| {
                        let c =
                            m.albedo([(i % 20) as f64 * 0.037, (i / 20) as f64 * 0.041], 0, 0.002);
                        assert!(c.iter().all(|x| (0.0..=1.0).contains(x)));
                        c[0] + c[1] + c[2]
                    })
                    .collect();
                let mean = samples.iter().sum::<f32>() / 400.0;
                let var = samples.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 400.0;
                assert!(var > 1e-3, "{surface:?} {:?}: variance {var}", m.pattern);
            }
        }
    }

    #[test]
    fn varied_materials_include_plain_and_exactly_repeating_surfaces() {
        let mut rng = SplitMix64::new(2);
        let (mut plain, mut repeating) = (0, 0);
        for _ in 0..200 {
            let m = Material::varied(&mut rng, Surface::Wall);
            let c = m.albedo([0.3, 0.7], 1, 0.002);
            assert!(c.iter().all(|x| (0.0..=1.0).contains(x)));
            let pal = &m.palette;
            match m.pattern {
                Pattern::Plain => plain += 1,
                Pattern::Grid { cell, line } => {
                    repeating += 1;
                    for i in 0..50 {
                        let (u, v) = (i as f32 * 0.0137, i as f32 * 0.0291);
                        let a = grid(u, v, cell, line, 0.001, pal);
                        let b = grid(u + 3.0 * cell, v - 2.0 * cell, cell, line, 0.001, pal);
                        assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-3));
                    }
                }
                Pattern::Bands { .. } | Pattern::Board { .. } => repeating += 1,
                _ => {}
            }
        }
        // Walls: 30 % plain, 25 % repetitive.
        assert!((35..85).contains(&plain), "{plain} plain");
        assert!((25..75).contains(&repeating), "{repeating} repeating");
    }

    #[test]
    fn periodic_coverage_filters_across_cell_borders() {
        // A line centred on the border, seen through a window straddling it, is fully covered.
        assert!((periodic_coverage(0.99, 0.005, -0.05, 0.05) - 1.0).abs() < 1e-6);
        assert!((periodic_coverage(0.01, 0.005, -0.05, 0.05) - 1.0).abs() < 1e-6);
        assert_eq!(periodic_coverage(0.5, 0.01, -0.05, 0.05), 0.0);
        // A window wider than the line sees its share.
        assert!((periodic_coverage(0.0, 0.2, -0.05, 0.05) - 0.25).abs() < 1e-6);
    }
}
