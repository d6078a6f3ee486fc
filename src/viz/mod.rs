//! The picture of one registration (`matr register --viz`, `matr demo`): one PNG, two panels side by
//! side, each the size of the image as given (so the PNG is 2W × H).
//!
//! - **Left**: the image (in colour when it is colour) with every correspondence as a dot at its
//!   pixel, green when its 3D point reprojects under the estimated pose within the RANSAC
//!   threshold of it (8 px in the image as given, where PnP ran), red otherwise (every dot
//!   red without a pose); an inlier also gets a line to where its point reprojects (its residual;
//!   an outlier's would cross the picture).
//! - **Right**: the cloud projected into the image with the estimated pose over the image dimmed
//!   to a third, coloured by depth with Turbo (blue = near, red = far, from the 2nd to the 98th
//!   percentile of the visible depths, Turbo's darkest tenth at either end left out), z-buffered, every point a square the size of its
//!   2.5 cm voxel at its depth, so a correct pose shows the cloud's surfaces lying on the image's.
//!   Without a pose the right panel is the dimmed image alone.
//! - **Links**, as in the paper's figures: up to [`MAX_LINKS`] correspondences (evenly spaced in
//!   their order) joined from their pixel on the left to their point's projection on the right,
//!   half transparent, in their inlier colour.
//! - **Banner** (when given): the verdict (docs/verdict.md) as one line of text across the top of
//!   both panels on a band, green when the pose is trusted and red when not.
//!
//! Coordinates are pixels (row, col), centres at integers (docs/conventions.md); the poses map the
//! fragment frame into the camera (`cloud_to_image`).

pub mod curves;
pub mod draw;

use crate::geometry::{Intrinsics, Rigid};
use image::{Rgb, RgbImage};
use std::path::Path;

pub const INLIER: Rgb<u8> = Rgb([40, 230, 60]);
pub const OUTLIER: Rgb<u8> = Rgb([240, 40, 40]);
/// Most correspondences joined across the panels (more hide the image).
pub const MAX_LINKS: usize = 120;
/// Brightness of the image under the projected cloud.
const DIM: f32 = 1.0 / 3.0;
/// Half the fragments' voxel: a point covers ± this many metres around itself.
const SPLAT_HALF_SIZE_M: f64 = 0.0125;
/// Largest splat half-width in pixels (a point very close to the camera).
const MAX_SPLAT_PX: f64 = 8.0;
const DOT_RADIUS: f64 = 2.0;

/// One correspondence as drawn: its pixel (row, col) in the image as given and its fragment-frame
/// point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    pub pixel: [f64; 2],
    pub point: [f32; 3],
}

/// Whether each correspondence reprojects within `threshold_px` of its pixel under `pose`, in
/// front of the camera; `pixels` (row, col) and `k` at the resolution PnP ran at. All false
/// without a pose.
pub fn reprojection_inliers(
    pixels: &[[f64; 2]],
    points: &[[f32; 3]],
    k: &Intrinsics,
    pose: Option<&Rigid>,
    threshold_px: f64,
) -> Vec<bool> {
    let Some(pose) = pose else {
        return vec![false; pixels.len()];
    };
    pixels
        .iter()
        .zip(points)
        .map(|(px, p)| {
            let p = nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let e2 = crate::pnp::sq_error_in_front(pose, &p, &k.normalise(*px), k.fx(), k.fy());
            e2 <= threshold_px * threshold_px
        })
        .collect()
}

/// The picture of a registration: the correspondences (`pixels` in the image as given, `points`
/// in `cloud`'s frame), green where they reproject within `threshold_px` under `pose`, beside
/// `cloud` projected with `pose`, under `banner`. `matr register`, `matr demo` and
/// `matr localize` draw through it.
#[allow(clippy::too_many_arguments)]
pub fn registration_picture(
    image: &image::DynamicImage,
    k: &Intrinsics,
    pixels: &[[f64; 2]],
    points: &[[f32; 3]],
    cloud: &[[f32; 3]],
    pose: Option<&Rigid>,
    threshold_px: f64,
    banner: Option<Banner>,
) -> RgbImage {
    let rgb = image.to_rgb8();
    let inliers = reprojection_inliers(pixels, points, k, pose, threshold_px);
    let matches: Vec<Match> = pixels
        .iter()
        .zip(points)
        .map(|(&pixel, &point)| Match { pixel, point })
        .collect();
    render(&Figure {
        image: &rgb,
        intrinsics: k,
        matches: &matches,
        inliers: &inliers,
        cloud,
        pose,
        banner,
    })
}

/// What one picture shows.
pub struct Figure<'a> {
    /// The image as given.
    pub image: &'a RgbImage,
    /// Its intrinsics (at its own size).
    pub intrinsics: &'a Intrinsics,
    pub matches: &'a [Match],
    /// One per match (see [`reprojection_inliers`]).
    pub inliers: &'a [bool],
    /// The cloud, fragment frame.
    pub cloud: &'a [[f32; 3]],
    /// The estimated cloud → camera transform, if PnP found one.
    pub pose: Option<&'a Rigid>,
    pub banner: Option<Banner<'a>>,
}

/// A line of text over the top of the picture on a band of its verdict's colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Banner<'a> {
    pub text: &'a str,
    pub trusted: bool,
}

/// The band's colours: a darker green and red than the dots', so white text reads on them.
const TRUSTED_BAND: Rgb<u8> = Rgb([20, 130, 40]);
const DISTRUSTED_BAND: Rgb<u8> = Rgb([170, 25, 25]);

/// Draws `banner` across the top of `out`: the font at one pixel per font pixel per 640 pixels
/// of width (1 to 3), smaller when the text would not fit, on a band 0.85 opaque.
fn draw_banner(out: &mut RgbImage, banner: &Banner) {
    let width = out.width() as i64;
    let fits = width / (banner.text.chars().count() as i64 * draw::GLYPH_ADVANCE).max(1);
    let scale = (width / 640).min(fits).clamp(1, 3);
    let pad = 2 * scale;
    let band = if banner.trusted {
        TRUSTED_BAND
    } else {
        DISTRUSTED_BAND
    };
    for row in 0..draw::GLYPH_HEIGHT * scale + 2 * pad {
        for col in 0..out.width() as i64 {
            draw::blend(out, row, col, band, 0.85);
        }
    }
    draw::text(out, [pad, pad], banner.text, Rgb([255, 255, 255]), scale);
}

/// A camera-frame point's pixel (row, col) and depth, when in front of the camera.
fn project(k: &Intrinsics, pose: &Rigid, p: &[f32; 3]) -> Option<([f64; 2], f64)> {
    let c = pose.apply(&[p[0] as f64, p[1] as f64, p[2] as f64]);
    (c[2] > 1e-6).then(|| (k.project(&c), c[2]))
}

/// The picture described in the module doc.
pub fn render(fig: &Figure) -> RgbImage {
    let (w, h) = fig.image.dimensions();
    let mut out = RgbImage::new(2 * w, h);
    for (x, y, p) in fig.image.enumerate_pixels() {
        out.put_pixel(x, y, *p);
        out.put_pixel(x + w, y, Rgb(p.0.map(|v| (v as f32 * DIM).round() as u8)));
    }
    let Some(pose) = fig.pose else {
        for m in fig.matches {
            draw::disc(&mut out, m.pixel, DOT_RADIUS, OUTLIER, 1.0);
        }
        if let Some(b) = &fig.banner {
            draw_banner(&mut out, b);
        }
        return out;
    };
    draw_cloud(&mut out, fig, pose);
    let k = fig.intrinsics;
    let colour = |i: usize| if fig.inliers[i] { INLIER } else { OUTLIER };
    let projected: Vec<Option<([f64; 2], f64)>> = fig
        .matches
        .iter()
        .map(|m| project(k, pose, &m.point))
        .collect();
    let inside = |px: &[f64; 2]| {
        (-0.5..w as f64 - 0.5).contains(&px[1]) && (-0.5..h as f64 - 0.5).contains(&px[0])
    };
    let stride = fig.matches.len().div_ceil(MAX_LINKS).max(1);
    for (i, m) in fig.matches.iter().enumerate().step_by(stride) {
        if let Some((px, _)) = projected[i].filter(|(px, _)| inside(px)) {
            let to = [px[0], px[1] + w as f64];
            draw::line(&mut out, m.pixel, to, colour(i), 0.5);
        }
    }
    for (i, m) in fig.matches.iter().enumerate() {
        if let (Some((px, _)), true) = (projected[i], fig.inliers[i]) {
            draw::line(&mut out, m.pixel, px, INLIER, 0.8);
        }
    }
    for (i, m) in fig.matches.iter().enumerate() {
        draw::disc(&mut out, m.pixel, DOT_RADIUS, colour(i), 1.0);
    }
    if let Some(b) = &fig.banner {
        draw_banner(&mut out, b);
    }
    out
}

/// The right panel's cloud: z-buffered squares coloured by depth.
fn draw_cloud(out: &mut RgbImage, fig: &Figure, pose: &Rigid) {
    let (w, h) = fig.image.dimensions();
    let k = fig.intrinsics;
    let visible: Vec<([f64; 2], f64)> = fig
        .cloud
        .iter()
        .filter_map(|p| project(k, pose, p))
        .filter(|(px, _)| {
            px[0] > -MAX_SPLAT_PX
                && px[1] > -MAX_SPLAT_PX
                && px[0] < h as f64 + MAX_SPLAT_PX
                && px[1] < w as f64 + MAX_SPLAT_PX
        })
        .collect();
    if visible.is_empty() {
        return;
    }
    let mut depths: Vec<f64> = visible.iter().map(|v| v.1).collect();
    depths.sort_by(f64::total_cmp);
    let at = |q: f64| depths[((depths.len() - 1) as f64 * q).round() as usize];
    let (near, far) = (at(0.02), at(0.98));
    let span = (far - near).max(1e-6);
    let mut zbuf = vec![f64::INFINITY; (w * h) as usize];
    for &([row, col], z) in &visible {
        let half = (k.fx() * SPLAT_HALF_SIZE_M / z).clamp(0.5, MAX_SPLAT_PX);
        // Turbo's darkest 10 % at either end would read as "no point" over the dimmed image.
        let colour = draw::turbo(0.1 + 0.8 * ((z - near) / span).clamp(0.0, 1.0));
        let (r0, r1) = ((row - half).round() as i64, (row + half).round() as i64);
        let (c0, c1) = ((col - half).round() as i64, (col + half).round() as i64);
        for r in r0.max(0)..=r1.min(h as i64 - 1) {
            for c in c0.max(0)..=c1.min(w as i64 - 1) {
                let i = (r * w as i64 + c) as usize;
                if z < zbuf[i] {
                    zbuf[i] = z;
                    out.put_pixel(c as u32 + w, r as u32, colour);
                }
            }
        }
    }
}

/// Writes `img` as a PNG at `path` atomically (encoded in memory, written beside, renamed).
pub fn write_png(path: &Path, img: &RgbImage) -> std::io::Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(std::io::Error::other)?;
    crate::geometry::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics::new(100.0, 100.0, 20.0, 15.0).unwrap()
    }

    #[test]
    fn a_known_pose_puts_the_point_where_expected() {
        // Camera 2 m behind the fragment frame's origin along z: the point (0.1, −0.05, 0) sits at
        // depth 2, col = 100·0.1/2 + 20 = 25, row = 100·(−0.05)/2 + 15 = 12.5 → drawn around row 12–13.
        let pose = Rigid::from_rows(&[
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 2.0],
            [0.0, 0.0, 0.0, 1.0],
        ])
        .unwrap();
        let image = RgbImage::from_pixel(40, 30, Rgb([90, 90, 90]));
        let cloud = [[0.1, -0.05, 0.0]];
        let fig = Figure {
            image: &image,
            intrinsics: &k(),
            matches: &[],
            inliers: &[],
            cloud: &cloud,
            pose: Some(&pose),
            banner: None,
        };
        let out = render(&fig);
        assert_eq!(out.dimensions(), (80, 30));
        let dimmed = Rgb([30, 30, 30]);
        let coloured: Vec<(u32, u32)> = out
            .enumerate_pixels()
            .filter(|(x, _, p)| *x >= 40 && **p != dimmed)
            .map(|(x, y, _)| (y, x - 40))
            .collect();
        // Half-size 100·0.0125/2 = 0.625 px: rows round(11.875)..=round(13.125), cols 24..=26
        // (round(24.375) = 24, round(25.625) = 26).
        let mut expected = Vec::new();
        for r in 12..=13 {
            for c in 24..=26 {
                expected.push((r, c));
            }
        }
        let mut got = coloured.clone();
        got.sort();
        assert_eq!(got, expected);
        // The left panel is the image untouched.
        assert!(out
            .enumerate_pixels()
            .all(|(x, _, p)| x >= 40 || p.0 == [90; 3]));
    }

    #[test]
    fn the_nearer_point_wins_the_z_buffer() {
        let pose = Rigid::identity();
        let image = RgbImage::new(40, 30);
        // Two points on the ray through (row 15, col 20) at 1 m and 3 m; 3 m drawn last.
        let cloud = [[0.0, 0.0, 1.0], [0.0, 0.0, 3.0]];
        let fig = Figure {
            image: &image,
            intrinsics: &k(),
            matches: &[],
            inliers: &[],
            cloud: &cloud,
            pose: Some(&pose),
            banner: None,
        };
        let out = render(&fig);
        // The near point is the 2nd percentile: the blue end of the colours used.
        assert_eq!(*out.get_pixel(40 + 20, 15), draw::turbo(0.1));
    }

    #[test]
    fn inliers_are_within_the_threshold() {
        let pose = Rigid::identity();
        // Point (0, 0, 1) projects to (row 15, col 20); pixels 7.9 and 8.1 px away in col, one
        // exactly on the pixel, one behind the camera.
        let points = [[0.0, 0.0, 1.0]; 3]
            .into_iter()
            .chain([[0.0, 0.0, -1.0]])
            .collect::<Vec<[f32; 3]>>();
        let pixels = [[15.0, 27.9], [15.0, 28.1], [15.0, 20.0], [15.0, 20.0]];
        let inl = reprojection_inliers(&pixels, &points, &k(), Some(&pose), 8.0);
        assert_eq!(inl, vec![true, false, true, false]);
        assert_eq!(
            reprojection_inliers(&pixels, &points, &k(), None, 8.0),
            vec![false; 4]
        );
        // Drawn green and red at their pixels: the inlier above at (15, 28), and an outlier at
        // (5, 5), 18 px from where its point projects.
        let image = RgbImage::new(40, 30);
        let matches = [
            Match {
                pixel: pixels[0],
                point: points[0],
            },
            Match {
                pixel: [5.0, 5.0],
                point: points[0],
            },
        ];
        let fig = Figure {
            image: &image,
            intrinsics: &k(),
            matches: &matches,
            inliers: &[true, false],
            cloud: &[],
            pose: Some(&pose),
            banner: None,
        };
        let out = render(&fig);
        assert_eq!(*out.get_pixel(28, 15), INLIER);
        assert_eq!(*out.get_pixel(5, 5), OUTLIER);
    }

    #[test]
    fn the_banner_takes_its_verdict_colour_and_carries_text() {
        let image = RgbImage::from_pixel(40, 30, Rgb([90, 90, 90]));
        let draw = |trusted| {
            render(&Figure {
                image: &image,
                intrinsics: &k(),
                matches: &[],
                inliers: &[],
                cloud: &[],
                pose: None,
                banner: Some(Banner {
                    text: "NOT TRUSTED",
                    trusted,
                }),
            })
        };
        let (good, bad) = (draw(true), draw(false));
        // Row 0 is band only (the text starts at row 2); below the band the picture is as before.
        assert!(good.get_pixel(79, 0).0[1] > good.get_pixel(79, 0).0[0]);
        assert!(bad.get_pixel(79, 0).0[0] > bad.get_pixel(79, 0).0[1]);
        let white = (0..11)
            .flat_map(|r| (0..80).map(move |c| (c, r)))
            .filter(|&(c, r)| bad.get_pixel(c, r).0 == [255; 3])
            .count();
        assert!(white > 20, "{white} text pixels");
        assert_eq!(bad.get_pixel(10, 20).0, [90; 3]);
    }
}
