//! Colour handling: reading images with errors in words, the 7-Scenes 585/525 zoom
//! (docs/method/01-data.md §1.3) and the model's grayscale input (§1.2).

use crate::geometry::depth::image_error_sentence;
use image::{DynamicImage, RgbImage};
use std::path::Path;

/// Opens and decodes the PNG or JPEG at `path`; the error is a sentence naming the file.
pub fn read_image(path: &Path) -> Result<DynamicImage, String> {
    image::open(path).map_err(|e| format!("{}: {}", path.display(), image_error_sentence(&e)))
}

/// Focal length of the 7-Scenes depth camera, whose intrinsics the zoomed colour image adopts.
pub const SEVEN_SCENES_DEPTH_FOCAL: f64 = 585.0;
/// Approximate focal length of the 7-Scenes colour camera.
pub const SEVEN_SCENES_COLOUR_FOCAL: f64 = 525.0;

/// Zooms a colour image about (cx, cy) by `depth_focal / colour_focal`, keeping its size: output
/// pixel (row v′, col u′) samples the input bilinearly at (cy + (v′ − cy)·s, cx + (u′ − cx)·s) with
/// s = colour_focal / depth_focal. Samples outside the image take the nearest edge pixel (for
/// 585/525 about the centre they never leave it). Values are rounded to the nearest integer.
pub fn zoom_about(
    image: &RgbImage,
    cx: f64,
    cy: f64,
    colour_focal: f64,
    depth_focal: f64,
) -> RgbImage {
    let (w, h) = image.dimensions();
    let s = colour_focal / depth_focal;
    let src = image.as_raw();
    let axis = |n: u32, c: f64| -> Vec<(usize, usize, f64)> {
        (0..n)
            .map(|o| {
                let x = (c + (o as f64 - c) * s).clamp(0.0, (n - 1) as f64);
                let x0 = x.floor() as usize;
                let x1 = (x0 + 1).min(n as usize - 1);
                (x0, x1, x - x0 as f64)
            })
            .collect()
    };
    let cols = axis(w, cx);
    let rows = axis(h, cy);
    let mut out = RgbImage::new(w, h);
    let dst: &mut [u8] = &mut out;
    for (v, &(r0, r1, fr)) in rows.iter().enumerate() {
        for (u, &(c0, c1, fc)) in cols.iter().enumerate() {
            for ch in 0..3 {
                let at = |r: usize, c: usize| src[(r * w as usize + c) * 3 + ch] as f64;
                let top = at(r0, c0) * (1.0 - fc) + at(r0, c1) * fc;
                let bottom = at(r1, c0) * (1.0 - fc) + at(r1, c1) * fc;
                let value = top * (1.0 - fr) + bottom * fr;
                dst[(v * w as usize + u) * 3 + ch] = value.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

/// The 7-Scenes colour calibration: zoom by 585/525 about the depth camera's principal point.
pub fn seven_scenes_zoom(image: &RgbImage, cx: f64, cy: f64) -> RgbImage {
    zoom_about(
        image,
        cx,
        cy,
        SEVEN_SCENES_COLOUR_FOCAL,
        SEVEN_SCENES_DEPTH_FOCAL,
    )
}

/// Luminance weights of scikit-image's `rgb2gray` (ITU-R BT.709), applied to values in [0, 1].
pub const GRAY_WEIGHTS: [f64; 3] = [0.2125, 0.7154, 0.0721];

/// The model's image input before mean removal: row-major H·W values in [0, 1], as scikit-image's
/// grayscale `imread` gives them for RGB files. RGBA is alpha-composited on white first.
/// Decision for files that are already gray (scikit-image would return them unscaled): value/255, so
/// a gray image and its RGB copy give the same input.
pub fn grayscale(image: &DynamicImage) -> Vec<f32> {
    let to_unit = |x: u8| x as f64 / 255.0;
    let luminance =
        |r: f64, g: f64, b: f64| GRAY_WEIGHTS[0] * r + GRAY_WEIGHTS[1] * g + GRAY_WEIGHTS[2] * b;
    match image {
        DynamicImage::ImageLuma8(gray) => {
            gray.as_raw().iter().map(|&x| to_unit(x) as f32).collect()
        }
        DynamicImage::ImageRgb8(rgb) => rgb
            .as_raw()
            .chunks_exact(3)
            .map(|p| luminance(to_unit(p[0]), to_unit(p[1]), to_unit(p[2])) as f32)
            .collect(),
        other => {
            let rgba = other.to_rgba8();
            rgba.as_raw()
                .chunks_exact(4)
                .map(|p| {
                    let a = to_unit(p[3]);
                    let on_white = |c: u8| to_unit(c) * a + (1.0 - a);
                    luminance(on_white(p[0]), on_white(p[1]), on_white(p[2])) as f32
                })
                .collect()
        }
    }
}

/// Subtracts the image's mean (docs/method/01-data.md §1.2 step 7), accumulated in f64.
pub fn remove_mean(values: &mut [f32]) {
    if values.is_empty() {
        return;
    }
    let mean = values.iter().map(|&x| x as f64).sum::<f64>() / values.len() as f64;
    for x in values.iter_mut() {
        *x = (*x as f64 - mean) as f32;
    }
}
