//! Raster primitives on an 8-bit RGB image: lines, discs, square splats, a depth colormap and
//! text in a built-in 5×7 bitmap font (upper case, digits, a little punctuation: no font file or
//! dependency), shared by the registration picture and `curves.png`; `alpha` 1 paints exactly.
//!
//! Coordinates are pixels (row, col) as floats, pixel centres at integers (docs/conventions.md);
//! a shape is rounded to whole pixels and clipped to the image, so anything may be drawn partly or
//! wholly outside it. `alpha` blends over what is there: 1 paints, 0 leaves the image alone.

use image::{Rgb, RgbImage};

/// Blends `colour` into pixel (row, col) when it lies inside the image.
pub fn blend(img: &mut RgbImage, row: i64, col: i64, colour: Rgb<u8>, alpha: f32) {
    if row < 0 || col < 0 || row >= img.height() as i64 || col >= img.width() as i64 {
        return;
    }
    let p = img.get_pixel_mut(col as u32, row as u32);
    for (old, new) in p.0.iter_mut().zip(colour.0) {
        *old = (*old as f32 * (1.0 - alpha) + new as f32 * alpha).round() as u8;
    }
}

/// Paints row `row` over the columns `cols` (clipped to the image).
pub fn hline(img: &mut RgbImage, row: i64, cols: std::ops::RangeInclusive<i64>, colour: Rgb<u8>) {
    for col in cols {
        blend(img, row, col, colour, 1.0);
    }
}

/// Paints column `col` over the rows `rows` (clipped to the image).
pub fn vline(img: &mut RgbImage, col: i64, rows: std::ops::RangeInclusive<i64>, colour: Rgb<u8>) {
    for row in rows {
        blend(img, row, col, colour, 1.0);
    }
}

/// Bresenham's line between the pixels nearest `from` and `to` (both ends included): exactly one
/// pixel per step along the major axis, so a blended line never darkens a pixel twice.
pub fn line(img: &mut RgbImage, from: [f64; 2], to: [f64; 2], colour: Rgb<u8>, alpha: f32) {
    let (r, c) = (from[0].round() as i64, from[1].round() as i64);
    let (r1, c1) = (to[0].round() as i64, to[1].round() as i64);
    // A far-off end (a point projected behind the camera lands ~1e9 px away) is not walked:
    // such a line is clipped to nothing useful anyway.
    let limit = 16 * (img.width() + img.height()) as i64;
    if [r, c, r1, c1].iter().any(|v| v.abs() > limit) {
        return;
    }
    walk_line((r, c), (r1, c1), |r, c| blend(img, r, c, colour, alpha));
}

/// Visits Bresenham's pixels (row, col) from `from` to `to`, both ends included, one per step
/// along the major axis.
pub fn walk_line(from: (i64, i64), to: (i64, i64), mut visit: impl FnMut(i64, i64)) {
    let ((mut r, mut c), (r1, c1)) = (from, to);
    let (dc, dr) = ((c1 - c).abs(), -(r1 - r).abs());
    let (sc, sr) = ((c1 - c).signum(), (r1 - r).signum());
    let mut err = dc + dr;
    loop {
        visit(r, c);
        if r == r1 && c == c1 {
            return;
        }
        let e2 = 2 * err;
        if e2 >= dr {
            err += dr;
            c += sc;
        }
        if e2 <= dc {
            err += dc;
            r += sr;
        }
    }
}

/// The pixels within `radius` of the pixel nearest `centre` (distance between pixel centres).
pub fn disc(img: &mut RgbImage, centre: [f64; 2], radius: f64, colour: Rgb<u8>, alpha: f32) {
    let (r0, c0) = (centre[0].round() as i64, centre[1].round() as i64);
    let reach = radius.floor() as i64;
    for dr in -reach..=reach {
        for dc in -reach..=reach {
            if ((dr * dr + dc * dc) as f64) <= radius * radius {
                blend(img, r0 + dr, c0 + dc, colour, alpha);
            }
        }
    }
}

/// The Turbo colormap (Google, 2019) at `t` in [0, 1] (clamped): dark blue → cyan → green →
/// yellow → red, by its published polynomial approximation.
pub fn turbo(t: f64) -> Rgb<u8> {
    let t = t.clamp(0.0, 1.0);
    let poly = |c: [f64; 6]| {
        let v = c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))));
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    Rgb([
        poly([
            0.135_721_38,
            4.615_392_60,
            -42.660_322_58,
            132.131_082_34,
            -152.942_393_96,
            59.286_379_43,
        ]),
        poly([
            0.091_402_61,
            2.194_188_39,
            4.842_966_58,
            -14.185_033_33,
            4.277_298_57,
            2.829_566_04,
        ]),
        poly([
            0.106_673_30,
            12.641_946_08,
            -60.582_048_36,
            110.362_767_71,
            -89.903_109_12,
            27.348_249_73,
        ]),
    ])
}

/// Pixels a character advances by, and the text's height, at scale 1.
pub const GLYPH_ADVANCE: i64 = 6;
pub const GLYPH_HEIGHT: i64 = 7;

/// `text` with its top-left corner at pixel (row, col), each font pixel a `scale`-sided square;
/// lower case is drawn as upper case, characters the font lacks as '?'.
pub fn text(img: &mut RgbImage, [row, col]: [i64; 2], text: &str, colour: Rgb<u8>, scale: i64) {
    for (i, c) in text.chars().enumerate() {
        let left = col + i as i64 * GLYPH_ADVANCE * scale;
        for (r, bits) in glyph(c.to_ascii_uppercase()).iter().enumerate() {
            for c in 0..5 {
                if bits & (0x10 >> c) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let (y, x) = (row + r as i64 * scale + dy, left + c * scale + dx);
                            blend(img, y, x, colour, 1.0);
                        }
                    }
                }
            }
        }
    }
}

/// The 5×7 glyph of `c`: seven rows, bit 4 the leftmost column; '?' for characters it lacks.
fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        ' ' => [0; 7],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0, 0x04],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const WHITE: Rgb<u8> = Rgb([255, 255, 255]);

    fn painted(img: &RgbImage) -> Vec<(u32, u32)> {
        let mut v: Vec<(u32, u32)> = img
            .enumerate_pixels()
            .filter(|(_, _, p)| p.0 != [0, 0, 0])
            .map(|(c, r, _)| (r, c))
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_line_covers_exactly_its_pixels() {
        let mut img = RgbImage::new(8, 6);
        // From (row 0, col 0) to (row 2, col 5): one pixel per column at row round(0.4 · col)
        // (no column sits at a half, so the expected set is unambiguous).
        line(&mut img, [0.0, 0.0], [2.0, 5.0], WHITE, 1.0);
        assert_eq!(
            painted(&img),
            vec![(0, 0), (0, 1), (1, 2), (1, 3), (2, 4), (2, 5)]
        );
        // The same line drawn backwards, and a vertical and a diagonal one, from rounded ends.
        let mut back = RgbImage::new(8, 6);
        line(&mut back, [2.2, 4.9], [-0.3, 0.1], WHITE, 1.0);
        assert_eq!(painted(&back), painted(&img));
        let mut img = RgbImage::new(8, 6);
        line(&mut img, [1.0, 6.0], [4.0, 6.0], WHITE, 1.0);
        line(&mut img, [5.0, 0.0], [3.0, 2.0], WHITE, 1.0);
        assert_eq!(
            painted(&img),
            vec![(1, 6), (2, 6), (3, 2), (3, 6), (4, 1), (4, 6), (5, 0)]
        );
    }

    #[test]
    fn shapes_clip_to_the_image_and_alpha_blends() {
        let mut img = RgbImage::new(4, 4);
        line(&mut img, [-3.0, -3.0], [1.0, 1.0], WHITE, 1.0);
        assert_eq!(painted(&img), vec![(0, 0), (1, 1)]);
        let mut img = RgbImage::new(5, 5);
        disc(&mut img, [0.0, 0.0], 1.0, Rgb([200, 100, 0]), 0.5);
        assert_eq!(painted(&img), vec![(0, 0), (0, 1), (1, 0)]);
        assert_eq!(img.get_pixel(1, 0).0, [100, 50, 0]);
        // Ends a billion pixels away (behind the camera) draw nothing and do not hang.
        line(&mut img, [2.0, 2.0], [1e9, -1e9], WHITE, 1.0);
        assert_eq!(img.get_pixel(2, 2).0, [0, 0, 0]);
    }

    #[test]
    fn turbo_runs_from_blue_to_red() {
        // The polynomial evaluated independently (Python, f64, ·255 rounded) at 0, 0.5 and 1.
        assert_eq!(turbo(0.0).0, [35, 23, 27]);
        assert_eq!(turbo(0.5).0, [150, 250, 80]);
        assert_eq!(turbo(1.0).0, [144, 13, 0]);
        assert_eq!(turbo(-1.0), turbo(0.0));
        assert_eq!(turbo(2.0), turbo(1.0));
    }
}
