//! Training-time image augmentation (docs/method/01-data.md §1.2, matr's addition to the
//! reference, which augments the cloud only): photometric changes of the grey image and a random
//! crop, which is also the zoom (a window of 1/s of each side, resized back to the preset's size
//! by the network's input preparation, magnifies by s).
//!
//! Rules: every draw comes from the sample's own seeded generator, so a sample is the same bits
//! in every run and on resume. The crop moves pixels by whole pixels (image and depth alike, no
//! resampling here), so the intrinsics change exactly: the principal point shifts by the
//! window's corner. The grey image is in [0, 1] on entry and on exit (before mean removal).

use crate::geometry::Intrinsics;
use crate::rng::SplitMix64;

/// The ranges the augmentation draws from (uniform unless said otherwise).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ImageAugmentation {
    /// Zoom factor s: the crop window is 1/s of the image's width and height.
    pub zoom: (f64, f64),
    /// Extra independent shrink of the window's width and height (aspect change), as a factor.
    pub aspect: (f64, f64),
    /// Added to every grey value.
    pub brightness: (f64, f64),
    /// Multiplies the deviation from mid-grey.
    pub contrast: (f64, f64),
    /// Exponent applied to the grey values, drawn log-uniformly.
    pub gamma: (f64, f64),
    /// Probability of a blur, and the range of its Gaussian sigma in pixels.
    pub blur_probability: f64,
    pub blur_sigma: (f64, f64),
    /// Standard deviation of the per-pixel Gaussian noise is drawn from this range.
    pub noise_sigma: (f64, f64),
}

impl Default for ImageAugmentation {
    /// The reference's image zoom of 1.0–1.2 and moderate photometric changes.
    fn default() -> Self {
        ImageAugmentation {
            zoom: (1.0, 1.2),
            aspect: (0.95, 1.0),
            brightness: (-0.1, 0.1),
            contrast: (0.75, 1.3),
            gamma: (0.7, 1.4),
            blur_probability: 0.3,
            blur_sigma: (0.4, 1.2),
            noise_sigma: (0.0, 0.02),
        }
    }
}

/// An image with its depth and intrinsics, as the loader holds them.
pub struct View {
    pub width: usize,
    pub height: usize,
    /// Grey values in [0, 1], row-major.
    pub grey: Vec<f32>,
    /// Depth in millimetres, row-major, the same size.
    pub depth: Vec<u16>,
    pub intrinsics: Intrinsics,
}

impl ImageAugmentation {
    /// Crops `view` to a random window (the zoom) and changes its grey values.
    pub fn apply(&self, view: View, rng: &mut SplitMix64) -> View {
        let mut view = self.crop(view, rng);
        self.photometric(&mut view.grey, view.width, view.height, rng);
        view
    }

    fn crop(&self, view: View, rng: &mut SplitMix64) -> View {
        let s = rng.range(self.zoom.0, self.zoom.1);
        let side = |n: usize, rng: &mut SplitMix64| -> usize {
            let shrink = rng.range(self.aspect.0, self.aspect.1);
            ((n as f64 / s * shrink).round() as usize).clamp(8.min(n), n)
        };
        let (w, h) = (side(view.width, rng), side(view.height, rng));
        let x0 = (rng.next_f64() * (view.width - w + 1) as f64) as usize;
        let y0 = (rng.next_f64() * (view.height - h + 1) as f64) as usize;
        let (x0, y0) = (x0.min(view.width - w), y0.min(view.height - h));
        fn window<T: Copy>(
            data: &[T],
            stride: usize,
            (x0, y0, w, h): (usize, usize, usize, usize),
        ) -> Vec<T> {
            (y0..y0 + h)
                .flat_map(|r| data[r * stride + x0..r * stride + x0 + w].iter().copied())
                .collect()
        }
        let at = (x0, y0, w, h);
        let k = &view.intrinsics;
        let intrinsics = Intrinsics::new(k.fx(), k.fy(), k.cx() - x0 as f64, k.cy() - y0 as f64)
            .expect("a shifted principal point keeps the focal lengths valid");
        View {
            width: w,
            height: h,
            grey: window(&view.grey, view.width, at),
            depth: window(&view.depth, view.width, at),
            intrinsics,
        }
    }

    fn photometric(&self, grey: &mut [f32], width: usize, height: usize, rng: &mut SplitMix64) {
        let gamma = rng.range(self.gamma.0.ln(), self.gamma.1.ln()).exp();
        let contrast = rng.range(self.contrast.0, self.contrast.1);
        let brightness = rng.range(self.brightness.0, self.brightness.1);
        for v in grey.iter_mut() {
            let g = (*v as f64).clamp(0.0, 1.0).powf(gamma);
            *v = ((g - 0.5) * contrast + 0.5 + brightness).clamp(0.0, 1.0) as f32;
        }
        if rng.next_f64() < self.blur_probability {
            let sigma = rng.range(self.blur_sigma.0, self.blur_sigma.1);
            gaussian_blur(grey, width, height, sigma);
        }
        let sigma = rng.range(self.noise_sigma.0, self.noise_sigma.1);
        if sigma > 0.0 {
            for v in grey.iter_mut() {
                *v = (*v as f64 + rng.normal() * sigma).clamp(0.0, 1.0) as f32;
            }
        }
    }
}

/// Separable Gaussian blur, radius ⌈3σ⌉, edges clamped.
fn gaussian_blur(grey: &mut [f32], width: usize, height: usize, sigma: f64) {
    let radius = (3.0 * sigma).ceil() as isize;
    let taps: Vec<f64> = (-radius..=radius)
        .map(|i| (-((i * i) as f64) / (2.0 * sigma * sigma)).exp())
        .collect();
    let total: f64 = taps.iter().sum();
    let taps: Vec<f32> = taps.iter().map(|t| (t / total) as f32).collect();
    let pass = |src: &[f32], dst: &mut [f32], along_rows: bool| {
        for r in 0..height {
            for c in 0..width {
                let mut sum = 0f32;
                for (t, &weight) in taps.iter().enumerate() {
                    let o = t as isize - radius;
                    let (rr, cc) = if along_rows {
                        (r, (c as isize + o).clamp(0, width as isize - 1) as usize)
                    } else {
                        ((r as isize + o).clamp(0, height as isize - 1) as usize, c)
                    };
                    sum += weight * src[rr * width + cc];
                }
                dst[r * width + c] = sum;
            }
        }
    };
    let mut tmp = vec![0f32; grey.len()];
    pass(grey, &mut tmp, true);
    pass(&tmp, grey, false);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(w: usize, h: usize) -> View {
        View {
            width: w,
            height: h,
            grey: (0..w * h).map(|i| (i % 97) as f32 / 96.0).collect(),
            depth: (0..w * h).map(|i| i as u16).collect(),
            intrinsics: Intrinsics::new(500.0, 510.0, 319.5, 239.5).unwrap(),
        }
    }

    #[test]
    fn the_crop_moves_pixels_and_the_principal_point_together() {
        let aug = ImageAugmentation::default();
        for seed in 0..20 {
            let original = view(64, 48);
            let out = aug.crop(view(64, 48), &mut SplitMix64::new(seed));
            assert!(out.width <= 64 && out.width >= (64.0 / 1.2 * 0.95) as usize - 1);
            assert!(out.height <= 48 && out.height >= (48.0 / 1.2 * 0.95) as usize - 1);
            // Depth values are the flat index of the original pixel: recover the corner.
            let corner = out.depth[0] as usize;
            let (y0, x0) = (corner / 64, corner % 64);
            assert_eq!(out.intrinsics.cx(), 319.5 - x0 as f64);
            assert_eq!(out.intrinsics.cy(), 239.5 - y0 as f64);
            assert_eq!((out.intrinsics.fx(), out.intrinsics.fy()), (500.0, 510.0));
            for r in 0..out.height {
                for c in 0..out.width {
                    let from = (y0 + r) * 64 + x0 + c;
                    assert_eq!(out.depth[r * out.width + c] as usize, from);
                    assert_eq!(out.grey[r * out.width + c], original.grey[from]);
                }
            }
        }
    }

    #[test]
    fn seeded_and_within_range() {
        let aug = ImageAugmentation::default();
        let a = aug.apply(view(40, 30), &mut SplitMix64::new(3));
        let b = aug.apply(view(40, 30), &mut SplitMix64::new(3));
        assert_eq!(a.grey, b.grey);
        assert!(a.grey.iter().all(|v| (0.0..=1.0).contains(v)));
        let c = aug.apply(view(40, 30), &mut SplitMix64::new(4));
        assert_ne!(a.grey, c.grey);
    }

    #[test]
    fn blur_keeps_a_constant_image_and_its_mass() {
        let mut flat = vec![0.25f32; 20 * 10];
        gaussian_blur(&mut flat, 20, 10, 1.0);
        assert!(flat.iter().all(|v| (v - 0.25).abs() < 1e-6));
        let mut spike = vec![0f32; 21 * 21];
        spike[10 * 21 + 10] = 1.0;
        gaussian_blur(&mut spike, 21, 21, 1.0);
        let sum: f32 = spike.iter().sum();
        assert!((sum - 1.0).abs() < 1e-5, "{sum}");
        assert!(spike[10 * 21 + 10] < 0.2 && spike[10 * 21 + 11] > 0.05);
    }
}
