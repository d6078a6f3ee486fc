//! One's own pair in the form the network takes (docs/method/01-data.md §1.2): the grey,
//! mean-removed image and the depth at the preset's size (resized when they differ, with the
//! intrinsics scaled to match), and the cloud's graph pyramid with the model's neighbour limits.
//! `matr features` and `matr register` share it, and [`screen`], which refuses degenerate inputs
//! before the network runs (`matr demo` too).

use super::network::PairInput;
use super::point_backbone::PointGraph;
use super::preset::Preset;
use super::ModelError;
use crate::data::colour::{grayscale, remove_mean};
use crate::geometry::{
    build_encoder_pyramid, build_pyramid, ground_truth_correspondences, DepthImage, Intrinsics,
    Pyramid, PyramidConfig, PyramidError, Rigid,
};
use crate::rng::SplitMix64;
use image::imageops::{resize, FilterType};
use image::{DynamicImage, ImageBuffer, Luma};

/// Images must not be flatter than this grey standard deviation (grey in [0, 1]; about 1.3 of
/// 255 levels): a constant image has nothing to match, and its mean-removed input is zero.
pub const MIN_GREY_STD: f64 = 0.005;
/// A cloud whose covariance has its second largest eigenvalue below this square (metres) lies
/// on one line or at one point: no pose can be found from it (a plane is fine: PnP handles it).
pub const MIN_CLOUD_SPREAD_M: f64 = 0.001;

/// The smallest image as given (width, height) for `preset`: two pixels per cell of its coarse
/// grid each way, so that every cell of the finest patch level holds pixels of its own instead of
/// one pixel's interpolation (64×48 for a 24×32 grid).
pub fn min_image_size(preset: &Preset) -> (u32, u32) {
    let [gh, gw] = preset.image.coarse_grid;
    (2 * gw as u32, 2 * gh as u32)
}

/// The fewest cloud points for `preset`: one point patch's worth (`patch_points`), since every
/// coarse node gathers that many nearest points and with fewer each patch is the whole cloud.
pub fn min_cloud_points(preset: &Preset) -> usize {
    preset.point.patch_points
}

/// A degenerate input, refused before the network runs ([`screen`]): which input, and why.
#[derive(Clone, Debug, PartialEq)]
pub enum Degenerate {
    Image(String),
    Cloud(String),
    Intrinsics(String),
}

impl std::fmt::Display for Degenerate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Degenerate::Image(why) | Degenerate::Cloud(why) | Degenerate::Intrinsics(why) => {
                f.write_str(why)
            }
        }
    }
}

/// Refuses inputs no registration can come from: an image smaller than [`min_image_size`] or
/// flatter than [`MIN_GREY_STD`], a cloud with fewer than [`min_cloud_points`] points or on one
/// line or point ([`MIN_CLOUD_SPREAD_M`]), or intrinsics whose principal point lies more than one
/// image size beyond the image's border.
pub fn screen(
    preset: &Preset,
    image: &DynamicImage,
    k: &Intrinsics,
    cloud: &[[f32; 3]],
) -> Result<(), Degenerate> {
    let (w, h) = (image.width(), image.height());
    let (min_w, min_h) = min_image_size(preset);
    if w < min_w || h < min_h {
        return Err(Degenerate::Image(format!(
            "the image is {w}×{h} pixels, smaller than the {min_w}×{min_h} the preset {} needs \
             (two pixels per cell of its {}×{} coarse grid)",
            preset.name, preset.image.coarse_grid[0], preset.image.coarse_grid[1]
        )));
    }
    let grey = grayscale(image);
    let n = grey.len() as f64;
    let mean = grey.iter().map(|&v| v as f64).sum::<f64>() / n;
    let std = (grey.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
    if std < MIN_GREY_STD {
        return Err(Degenerate::Image(format!(
            "the image has no texture (grey standard deviation {:.2} of 255 levels, below {:.2})",
            255.0 * std,
            255.0 * MIN_GREY_STD
        )));
    }
    let (cx, cy) = (k.cx(), k.cy());
    let (wf, hf) = (w as f64, h as f64);
    if !(-wf..=2.0 * wf).contains(&cx) || !(-hf..=2.0 * hf).contains(&cy) {
        return Err(Degenerate::Intrinsics(format!(
            "the principal point ({cx}, {cy}) lies more than one image size outside the {w}×{h} \
             image"
        )));
    }
    let need = min_cloud_points(preset);
    if cloud.len() < need {
        return Err(Degenerate::Cloud(format!(
            "the cloud has {} points, fewer than the {need} of one point patch of the preset {}",
            cloud.len(),
            preset.name
        )));
    }
    let points: Vec<nalgebra::Vector3<f64>> = cloud
        .iter()
        .map(|p| nalgebra::Vector3::from(p.map(f64::from)))
        .collect();
    let e = crate::geometry::covariance_eigenvalues(&points);
    let floor = MIN_CLOUD_SPREAD_M * MIN_CLOUD_SPREAD_M;
    if e[1] < floor {
        let shape = if e[0] < floor {
            "at one point"
        } else {
            "on one line"
        };
        return Err(Degenerate::Cloud(format!(
            "the cloud's points all lie {shape} (within {} mm): no pose can be found from it",
            MIN_CLOUD_SPREAD_M * 1e3
        )));
    }
    Ok(())
}

/// The image side of a prepared pair, at the preset's size.
#[derive(Clone, Debug)]
pub struct PreparedImage {
    /// Grey, mean-removed, row-major H·W.
    pub grey: Vec<f32>,
    pub depth_mm: Option<Vec<f32>>,
    pub intrinsics: [f32; 4],
    /// `Some((from, to))` (width, height) when the image was resized.
    pub resized: Option<((u32, u32), (u32, u32))>,
}

impl PreparedImage {
    /// One line for the user when the image was resized: from what, to what, with which
    /// intrinsics.
    pub fn resize_note(&self) -> Option<String> {
        self.resized.map(|(from, to)| {
            format!(
                "resized the image from {}×{} to the preset's {}×{} (intrinsics scaled to {:?})",
                from.0, from.1, to.0, to.1, self.intrinsics
            )
        })
    }
}

/// A prepared pair; borrow it as a [`PairInput`] with [`Prepared::pair`].
pub struct Prepared {
    pub image: PreparedImage,
    pub graph: PointGraph,
}

impl Prepared {
    pub fn pair(&self, transform: Option<[f32; 16]>) -> PairInput<'_> {
        PairInput {
            image: &self.image.grey,
            depth_mm: self.image.depth_mm.as_deref(),
            intrinsics: self.image.intrinsics,
            graph: &self.graph,
            transform,
        }
    }
}

/// Intrinsics of an image resized from `from` to `to` pixels (width, height): focal lengths scale
/// with the size; principal points keep their place relative to pixel centres.
pub fn scale_intrinsics(k: &Intrinsics, from: (u32, u32), to: (u32, u32)) -> [f32; 4] {
    let (sx, sy) = (to.0 as f64 / from.0 as f64, to.1 as f64 / from.1 as f64);
    [
        (k.fx() * sx) as f32,
        (k.fy() * sy) as f32,
        ((k.cx() + 0.5) * sx - 0.5) as f32,
        ((k.cy() + 0.5) * sy - 0.5) as f32,
    ]
}

/// (row, col) of a pixel of the network's input in the frame of the image as given, for a
/// `resized` ((from, to), width × height) as [`Prepared::resized`] holds it: the inverse of
/// [`scale_intrinsics`]'s mapping, (v + 0.5)·from/to − 0.5; the identity without a resize.
pub fn original_pixel(resized: Option<((u32, u32), (u32, u32))>, [row, col]: [u32; 2]) -> [f64; 2] {
    match resized {
        None => [row as f64, col as f64],
        Some((from, to)) => {
            let back =
                |v: u32, from: u32, to: u32| (v as f64 + 0.5) * from as f64 / to as f64 - 0.5;
            [back(row, from.1, to.1), back(col, from.0, to.0)]
        }
    }
}

/// Resizes grey values of any range with the image crate's triangle filter. Its float resize
/// clamps every output to [0, 1], which would flatten the negative half of a mean-removed image,
/// so the values are shifted (and, beyond a unit range, scaled) into [0, 1] around it: the filter
/// is linear with weights summing to one, so this is the unclamped resize; values already in
/// [0, 1] pass through bit for bit.
fn resize_grey(grey: Vec<f32>, (w, h): (u32, u32), to: (u32, u32)) -> Vec<f32> {
    let lo = grey.iter().copied().fold(0.0f32, f32::min);
    let hi = grey.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let span = (hi - lo).max(1.0);
    let unit = grey.into_iter().map(|v| (v - lo) / span).collect();
    let buf: ImageBuffer<Luma<f32>, Vec<f32>> =
        ImageBuffer::from_raw(w, h, unit).expect("one value per pixel");
    resize(&buf, to.0, to.1, FilterType::Triangle)
        .into_raw()
        .into_iter()
        .map(|v| v * span + lo)
        .collect()
}

/// Prepares `image` (any colour type), `depth` (same size as the image) and `cloud` (fragment
/// frame) for `preset`, with the pyramid at `limits`.
pub fn prepare(
    preset: &Preset,
    image: &DynamicImage,
    depth: Option<&DepthImage>,
    k: &Intrinsics,
    cloud: &[[f32; 3]],
    limits: &[usize],
) -> Result<Prepared, ModelError> {
    Ok(Prepared {
        image: prepare_image(preset, image, depth, k)?,
        graph: prepare_cloud(cloud, limits)?,
    })
}

/// The image side of [`prepare`].
pub fn prepare_image(
    preset: &Preset,
    image: &DynamicImage,
    depth: Option<&DepthImage>,
    k: &Intrinsics,
) -> Result<PreparedImage, ModelError> {
    let size = (image.width(), image.height());
    prepare_grey_image(preset, grayscale(image), size, depth, k)
}

/// The cloud side of [`prepare`]: the graph pyramid of `cloud` at `limits`.
pub fn prepare_cloud(cloud: &[[f32; 3]], limits: &[usize]) -> Result<PointGraph, ModelError> {
    graph(cloud, limits, build_pyramid)
}

/// [`prepare_cloud`] for the point encoder alone (no upsampling tables: the decoder refuses
/// it), for a coarse stage that does not decode.
pub fn prepare_encoder_cloud(
    cloud: &[[f32; 3]],
    limits: &[usize],
) -> Result<PointGraph, ModelError> {
    graph(cloud, limits, build_encoder_pyramid)
}

fn graph(
    cloud: &[[f32; 3]],
    limits: &[usize],
    build: fn(&[[f32; 3]], &PyramidConfig) -> Result<Pyramid, PyramidError>,
) -> Result<PointGraph, ModelError> {
    if cloud.is_empty() {
        return Err(ModelError::Input("the cloud is empty".into()));
    }
    let config = PyramidConfig::with_limits(limits.to_vec());
    let pyramid =
        build(cloud, &config).map_err(|e| ModelError::Input(format!("point pyramid: {e}")))?;
    Ok(PointGraph::from(&pyramid))
}

/// [`prepare`] from a grey image already converted (`width × height` values; a mean-removed
/// one is fine: the mean is removed again after any resize).
pub fn prepare_grey(
    preset: &Preset,
    grey: Vec<f32>,
    size: (u32, u32),
    depth: Option<&DepthImage>,
    k: &Intrinsics,
    cloud: &[[f32; 3]],
    limits: &[usize],
) -> Result<Prepared, ModelError> {
    Ok(Prepared {
        image: prepare_grey_image(preset, grey, size, depth, k)?,
        graph: prepare_cloud(cloud, limits)?,
    })
}

/// The image side of [`prepare_grey`].
fn prepare_grey_image(
    preset: &Preset,
    grey: Vec<f32>,
    (w, h): (u32, u32),
    depth: Option<&DepthImage>,
    k: &Intrinsics,
) -> Result<PreparedImage, ModelError> {
    if grey.len() != (w * h) as usize {
        return Err(ModelError::Input(format!(
            "a {w}×{h} image needs {} values, got {}",
            w * h,
            grey.len()
        )));
    }
    if let Some(d) = depth {
        if (d.width as u32, d.height as u32) != (w, h) {
            return Err(ModelError::Input(format!(
                "the depth image is {}×{} but the colour image {w}×{h}",
                d.width, d.height
            )));
        }
    }
    let target = (preset.image.width as u32, preset.image.height as u32);
    let resized = ((w, h) != target).then_some(((w, h), target));
    let mut grey = match resized {
        None => grey,
        Some(_) => resize_grey(grey, (w, h), target),
    };
    remove_mean(&mut grey);
    // Depth is resampled by nearest neighbour: averaging across an edge would invent depths.
    let depth_mm = depth.map(|d| match resized {
        None => d.mm.iter().map(|&v| v as f32).collect(),
        Some(_) => {
            let buf: ImageBuffer<Luma<u16>, Vec<u16>> =
                ImageBuffer::from_raw(w, h, d.mm.clone()).expect("one value per pixel");
            resize(&buf, target.0, target.1, FilterType::Nearest)
                .into_raw()
                .into_iter()
                .map(|v| v as f32)
                .collect()
        }
    });
    Ok(PreparedImage {
        grey,
        depth_mm,
        intrinsics: scale_intrinsics(k, (w, h), resized.map_or((w, h), |r| r.1)),
        resized,
    })
}

impl Prepared {
    /// The depth at the network's input size as a depth image (for ground truth at that size).
    pub fn depth_image(&self, preset: &Preset) -> Option<DepthImage> {
        let mm = self.image.depth_mm.as_ref()?;
        let (w, h) = (preset.image.width, preset.image.height);
        DepthImage::new(w, h, mm.iter().map(|&v| v as u16).collect()).ok()
    }

    /// The fine loss's ground-truth pairs (docs/method/01-data.md §6.6 rule, at the network's
    /// input size): mutual nearest pixel–point pairs of the level-0 points moved by
    /// `cloud_to_camera`, at most `fine_max_correspondences` of them drawn by `rng`; as (flat
    /// pixel, point). Empty without depth.
    pub fn fine_samples(
        &self,
        preset: &Preset,
        cloud_to_camera: &Rigid,
        rng: &mut SplitMix64,
    ) -> Result<Vec<(u32, u32)>, ModelError> {
        let Some(depth) = self.depth_image(preset) else {
            return Ok(Vec::new());
        };
        let cfg = &preset.loss;
        let gt = ground_truth_correspondences(
            &depth,
            &self.input_intrinsics()?,
            &self.graph.points[0],
            cloud_to_camera,
            cfg.matching_radius_3d as f64,
            cfg.matching_radius_2d as f64,
        )
        .map_err(|e| ModelError::Input(format!("ground truth: {e}")))?;
        let mut order = rng.permutation(gt.point_indices.len());
        order.truncate(cfg.fine_max_correspondences);
        Ok(order
            .iter()
            .map(|&i| (gt.flat_pixels[i], gt.point_indices[i]))
            .collect())
    }

    /// The intrinsics at the network's input size.
    pub fn input_intrinsics(&self) -> Result<Intrinsics, ModelError> {
        let [fx, fy, cx, cy] = self.image.intrinsics.map(f64::from);
        Intrinsics::new(fx, fy, cx, cy).map_err(|e| ModelError::Input(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resizing_keeps_negative_values_and_unit_ones_bit_for_bit() {
        // A mean-removed image: the clamping float resize would set every negative output to 0.
        let (w, h) = (16u32, 12u32);
        let unit: Vec<f32> = (0..w * h)
            .map(|i| ((i * 37) % 101) as f32 / 100.0)
            .collect();
        let mean = unit.iter().sum::<f32>() / unit.len() as f32;
        let centred: Vec<f32> = unit.iter().map(|v| v - mean).collect();
        let a = resize_grey(unit.clone(), (w, h), (8, 6));
        let b = resize_grey(centred, (w, h), (8, 6));
        assert!(
            b.iter().any(|&v| v < -0.05),
            "negative values survive: {b:?}"
        );
        for (x, y) in a.iter().zip(&b) {
            assert!((x - mean - y).abs() < 1e-5, "{x} - {mean} vs {y}");
        }
        // Values in [0, 1] go through the filter unchanged.
        let buf: ImageBuffer<Luma<f32>, Vec<f32>> = ImageBuffer::from_raw(w, h, unit).unwrap();
        let direct = resize(&buf, 8, 6, FilterType::Triangle).into_raw();
        assert_eq!(a, direct);
    }

    #[test]
    fn halving_keeps_pixel_centres() {
        let k = Intrinsics::new(585.0, 585.0, 319.5, 239.5).unwrap();
        let s = scale_intrinsics(&k, (640, 480), (320, 240));
        assert_eq!(s, [292.5, 292.5, 159.5, 119.5]);
        let same = scale_intrinsics(&k, (640, 480), (640, 480));
        assert_eq!(same, [585.0, 585.0, 319.5, 239.5]);
    }

    #[test]
    fn original_pixel_inverts_the_intrinsics_scaling() {
        // A point projecting to pixel v at the input size projects to (v + 0.5)·2 − 0.5 at the
        // original size (exactly, up to f64 rounding: the halved intrinsics are exact in f32).
        let k = Intrinsics::new(585.0, 585.0, 319.5, 239.5).unwrap();
        let small =
            Intrinsics::from_array(scale_intrinsics(&k, (640, 480), (320, 240)).map(f64::from))
                .unwrap();
        let p = [0.3, -0.2, 2.0];
        let (at_input, at_original) = (small.project(&p), k.project(&p));
        let resized = Some(((640, 480), (320, 240)));
        let [row, col] = original_pixel(resized, [7, 11]);
        assert_eq!([row, col], [14.5, 22.5]);
        let back = |v: f64| (v + 0.5) * 2.0 - 0.5;
        assert!((back(at_input[0]) - at_original[0]).abs() < 1e-9);
        assert!((back(at_input[1]) - at_original[1]).abs() < 1e-9);
        assert_eq!(original_pixel(None, [7, 11]), [7.0, 11.0]);
    }
}
