//! Ray-cast rendering of colour and depth, a Kinect-like sensor noise model, and the per-frame
//! exposure and motion blur of the varied rooms ([`FrameEffects`]).

use image::RgbImage;
use rayon::prelude::*;

use super::scene::Scene;
use super::shapes::{Ray, V3};
use crate::geometry::{DepthImage, Intrinsics, Rigid};
use crate::rng::{approx_normal_from_hash, hash2, unit_f64, SplitMix64};

/// Kinect-v1-like degradations applied by [`Scene::render_noisy`]. All randomness is a hash of
/// (seed, pixel), so the result does not depend on thread scheduling.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorNoise {
    /// Axial depth noise σ = `depth_sigma_per_m2`·Z² metres (Khoshelham & Elberink 2012 measured
    /// ≈ 1.4e-3·Z² for the Kinect v1).
    pub depth_sigma_per_m2: f64,
    /// Depth comes from disparity quantised in 1/8 pixel: Z = c / round(c / Z) with
    /// c = focal·baseline·8 ≈ 585 px · 0.075 m · 8 = 351 m. `None` leaves depth continuous.
    pub disparity_constant: Option<f64>,
    /// Below this |cos(incidence)| depth drops out, with certainty below half of it.
    pub grazing_cos: f64,
    /// Probability that a pixel on the far side of a depth discontinuity is lost.
    pub edge_hole_probability: f64,
    /// Mean number of small elliptic dropout blobs per 640×480 frame.
    pub blobs_per_frame: f64,
    /// Colour noise σ in 8-bit levels.
    pub colour_sigma: f64,
}

impl Default for SensorNoise {
    fn default() -> Self {
        SensorNoise {
            depth_sigma_per_m2: 1.5e-3,
            disparity_constant: Some(351.0),
            grazing_cos: 0.2,
            edge_hole_probability: 0.6,
            blobs_per_frame: 6.0,
            colour_sigma: 2.0,
        }
    }
}

/// What a frame's camera adds besides the sensor noise: an exposure gain on the light, and motion
/// blur. [`Scene::frame_effects`] gives them per frame; [`FrameEffects::NONE`] is a still camera.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameEffects {
    /// Multiplies the shaded colour before the tone curve (1 = the room's nominal exposure).
    pub exposure: f32,
    pub blur: Option<Blur>,
}

impl FrameEffects {
    pub const NONE: FrameEffects = FrameEffects {
        exposure: 1.0,
        blur: None,
    };
}

/// Motion blur: each pixel averages the sharp image along the path its surface point takes on the
/// image while the shutter is open, the last `shutter` share of the motion from `previous` (the
/// pose of the frame before). Depth is left sharp (the sensor's depth is not integrated alike).
#[derive(Clone, Debug, PartialEq)]
pub struct Blur {
    pub previous: Rigid,
    pub shutter: f64,
}

/// At most this many samples along a pixel's blur streak.
const BLUR_TAPS: usize = 8;

/// Per-pixel render result before quantisation.
struct RawFrame {
    width: usize,
    height: usize,
    /// Linear colour in [0, 1].
    colour: Vec<[f32; 3]>,
    /// Depth along the optical axis in metres.
    z: Vec<f64>,
    /// |cos| of the angle between the viewing ray and the surface normal.
    cos_incidence: Vec<f32>,
}

/// An object that may be visible in a tile.
#[derive(Clone)]
struct Candidate {
    /// A lower bound on the depth of its points.
    near: f64,
    index: u32,
    /// The pixels its projection may cover (a tile's share of them is often small).
    pixels: Rect,
}

/// Inclusive pixel ranges.
#[derive(Clone, Copy)]
struct Rect {
    cols: [usize; 2],
    rows: [usize; 2],
}

impl Rect {
    #[inline]
    fn contains(&self, row: usize, col: usize) -> bool {
        (self.rows[0]..=self.rows[1]).contains(&row) && (self.cols[0]..=self.cols[1]).contains(&col)
    }
}

const TILE: usize = 16;

impl Scene {
    /// Renders colour and depth (mm along the optical axis, rounded; 0 = no measurement) from
    /// `camera_to_world`, with no sensor noise. Pixel (row, col) shows the ray through image
    /// point (col, row) exactly.
    pub fn render(
        &self,
        camera_to_world: &Rigid,
        intrinsics: &Intrinsics,
        width: u32,
        height: u32,
    ) -> (RgbImage, DepthImage) {
        self.render_frame(
            camera_to_world,
            intrinsics,
            width,
            height,
            None,
            &FrameEffects::NONE,
            0,
        )
    }

    /// As [`Scene::render`], then degraded by `noise`; `seed` picks the noise realisation.
    pub fn render_noisy(
        &self,
        camera_to_world: &Rigid,
        intrinsics: &Intrinsics,
        width: u32,
        height: u32,
        noise: &SensorNoise,
        seed: u64,
    ) -> (RgbImage, DepthImage) {
        self.render_frame(
            camera_to_world,
            intrinsics,
            width,
            height,
            Some(noise),
            &FrameEffects::NONE,
            seed,
        )
    }

    /// Renders one frame with `effects` (exposure, motion blur) and, if given, sensor `noise`
    /// (realisation `seed`, unused without noise). [`Scene::render`] and [`Scene::render_noisy`]
    /// are this with [`FrameEffects::NONE`].
    #[allow(clippy::too_many_arguments)] // the view, the image size and the three degradations
    pub fn render_frame(
        &self,
        camera_to_world: &Rigid,
        intrinsics: &Intrinsics,
        width: u32,
        height: u32,
        noise: Option<&SensorNoise>,
        effects: &FrameEffects,
        seed: u64,
    ) -> (RgbImage, DepthImage) {
        let mut raw = self.trace(
            camera_to_world,
            intrinsics,
            width as usize,
            height as usize,
            effects.exposure,
        );
        if let Some(blur) = &effects.blur {
            raw.colour = motion_blur(&raw, camera_to_world, intrinsics, blur);
        }
        let Some(noise) = noise else {
            let rgb: Vec<u8> = raw
                .colour
                .par_iter()
                .flat_map_iter(|p| p.map(to_u8))
                .collect();
            let depth: Vec<u16> = raw.z.par_iter().map(|&z| metres_to_mm(z)).collect();
            return images(width, height, rgb, depth);
        };
        let (w, h) = (raw.width, raw.height);
        let holes = hole_mask(&raw, noise, seed);
        let depth: Vec<u16> = (0..w * h)
            .into_par_iter()
            .map(|i| {
                if holes[i] {
                    return 0;
                }
                let z = raw.z[i];
                let sigma = noise.depth_sigma_per_m2 * z * z;
                let mut noisy = z + sigma * approx_normal_from_hash(hash2(seed, 4 * i as u64));
                if let Some(c) = noise.disparity_constant {
                    noisy = c / (c / noisy).round();
                }
                metres_to_mm(noisy)
            })
            .collect();
        let mut rgb = vec![0u8; 3 * w * h];
        rgb.par_chunks_mut(3 * w.max(1))
            .enumerate()
            .for_each(|(row, out)| {
                for (col, channels) in out.chunks_exact_mut(3).enumerate() {
                    let i = row * w + col;
                    for (k, channel) in channels.iter_mut().enumerate() {
                        let n = noise.colour_sigma
                            * approx_normal_from_hash(hash2(seed, 4 * i as u64 + 1 + k as u64));
                        *channel = to_u8(raw.colour[i][k] + (n / 255.0) as f32);
                    }
                }
            });
        images(width, height, rgb, depth)
    }

    /// Screen-space culling: for each `TILE`×`TILE` tile, the objects whose projected corners may
    /// cover it, sorted by a lower bound on their depth so a pixel can stop at the first object
    /// that starts behind its current hit. Much cheaper than a BVH here: most primitives are small
    /// and a pixel's list is short.
    fn tile_lists(
        &self,
        pose: &Rigid,
        k: &Intrinsics,
        width: usize,
        height: usize,
    ) -> Vec<Vec<Candidate>> {
        let (tiles_x, tiles_y) = (width.div_ceil(TILE), height.div_ceil(TILE));
        let mut lists = vec![Vec::new(); tiles_x * tiles_y];
        let world_to_camera = pose.inverse();
        for (index, prim) in self.objects.iter().enumerate() {
            let corners = prim.corners().map(|c| world_to_camera.apply_vector(&c));
            let near = corners.iter().map(|c| c.z).fold(f64::INFINITY, f64::min);
            let far = corners
                .iter()
                .map(|c| c.z)
                .fold(f64::NEG_INFINITY, f64::max);
            if far <= 0.0 {
                continue; // entirely behind the camera
            }
            // The projection of the hull of the points bounds the projection of the shape; an
            // object reaching behind the camera is first clipped to the part that rays can hit.
            let clipped;
            let (visible, margin) = if near > 1e-6 {
                (&corners[..], 0.0)
            } else {
                clipped = clip_to_front(&corners);
                // Points at the clip plane project far out: a pixel of margin for the rounding.
                (&clipped[..], 1.0)
            };
            let (mut u_lo, mut u_hi, mut v_lo, mut v_hi) = (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            );
            for c in visible {
                let (u, v) = (k.fx() * c.x / c.z + k.cx(), k.fy() * c.y / c.z + k.cy());
                (u_lo, u_hi, v_lo, v_hi) = (u_lo.min(u), u_hi.max(u), v_lo.min(v), v_hi.max(v));
            }
            if visible.is_empty()
                || u_hi < -margin
                || v_hi < -margin
                || u_lo > (width - 1) as f64 + margin
                || v_lo > (height - 1) as f64 + margin
            {
                continue;
            }
            let c0 = (u_lo - margin).floor().max(0.0) as usize;
            let c1 = ((u_hi + margin).ceil() as usize).min(width - 1);
            let r0 = (v_lo - margin).floor().max(0.0) as usize;
            let r1 = ((v_hi + margin).ceil() as usize).min(height - 1);
            // One pixel of margin covers any rounding between a ray and its projection.
            let pixels = Rect {
                cols: [c0.saturating_sub(1), (c1 + 1).min(width - 1)],
                rows: [r0.saturating_sub(1), (r1 + 1).min(height - 1)],
            };
            for ty in r0 / TILE..=r1 / TILE {
                for tx in c0 / TILE..=c1 / TILE {
                    lists[ty * tiles_x + tx].push(Candidate {
                        near: near.max(0.0),
                        index: index as u32,
                        pixels,
                    });
                }
            }
        }
        for list in &mut lists {
            list.sort_by(|a, b| a.near.total_cmp(&b.near).then(a.index.cmp(&b.index)));
        }
        lists
    }

    fn trace(
        &self,
        pose: &Rigid,
        k: &Intrinsics,
        width: usize,
        height: usize,
        exposure: f32,
    ) -> RawFrame {
        let n = width * height;
        let tiles_x = width.div_ceil(TILE);
        let lists = if n == 0 {
            Vec::new()
        } else {
            self.tile_lists(pose, k, width, height)
        };
        let mut colour = vec![[0.0f32; 3]; n];
        let mut z = vec![0.0f64; n];
        let mut cos_incidence = vec![0.0f32; n];
        let (rotation, origin) = (pose.rotation, pose.translation);
        let (fx, fy, cx, cy) = (k.fx(), k.fy(), k.cx(), k.cy());
        colour
            .par_chunks_mut(width.max(1))
            .zip(z.par_chunks_mut(width.max(1)))
            .zip(cos_incidence.par_chunks_mut(width.max(1)))
            .enumerate()
            .for_each(|(row, ((colour_row, z_row), cos_row))| {
                for col in 0..width {
                    // Camera ray with unit Z component: the hit parameter is the axial depth.
                    let d_cam = V3::new((col as f64 - cx) / fx, (row as f64 - cy) / fy, 1.0);
                    let ray = Ray {
                        origin,
                        dir: rotation * d_cam,
                    };
                    let mut hit = self.room.intersect(&ray);
                    for candidate in &lists[(row / TILE) * tiles_x + col / TILE] {
                        if candidate.near >= hit.t {
                            break;
                        }
                        if !candidate.pixels.contains(row, col) {
                            continue;
                        }
                        let object = &self.objects[candidate.index as usize];
                        if let Some(h) = object.intersect(&ray, 1e-9) {
                            if h.t < hit.t {
                                hit = h;
                            }
                        }
                    }
                    let p = ray.origin + ray.dir * hit.t;
                    let cos = (hit.normal.dot(&ray.dir) / ray.dir.norm()).abs();
                    // Metres of surface under one pixel, stretched at oblique incidence.
                    let footprint = (hit.t / fx) / cos.max(0.25);
                    let albedo = self.materials[hit.material as usize].albedo(
                        hit.uv,
                        hit.face,
                        footprint as f32,
                    );
                    let to_light = self.light - p;
                    let dist2 = to_light.norm_squared();
                    let lambert = (hit.normal.dot(&to_light) / dist2.sqrt()).max(0.0);
                    // Soft sky term (surfaces facing up are brighter) plus one point light.
                    let shade = self.ambient * (0.85 + 0.15 * hit.normal.z as f32)
                        + (lambert * self.light_power / (3.0 + dist2)) as f32;
                    // A cheap gamma-like tone curve (between x and √x) brightens the shadows.
                    colour_row[col] = albedo.map(|a| {
                        let x = (a * shade * exposure).min(1.0);
                        0.5 * (x + x.sqrt())
                    });
                    z_row[col] = hit.t;
                    cos_row[col] = cos as f32;
                }
            });
        RawFrame {
            width,
            height,
            colour,
            z,
            cos_incidence,
        }
    }
}

/// Rays meet surfaces at camera depth t > 1e-9 (the renderer's `t_min`); clipping a little in
/// front of that keeps every hittable point.
const CLIP_Z: f64 = 1e-10;

/// The vertices of the part of the box spanned by `corners` (bit b of the index selects the side
/// along the box's axis b, as [`super::shapes::Primitive::corners`] numbers them) at camera depth ≥ [`CLIP_Z`]:
/// the corners there and the crossings of the twelve edges with that plane.
fn clip_to_front(corners: &[V3; 8]) -> Vec<V3> {
    let mut points: Vec<_> = corners.iter().filter(|c| c.z >= CLIP_Z).copied().collect();
    for a in 0..8 {
        for bit in 0..3 {
            let b = a | 1 << bit;
            let (za, zb) = (corners[a].z, corners[b].z);
            if b != a && (za < CLIP_Z) != (zb < CLIP_Z) {
                let mut p = corners[a] + (corners[b] - corners[a]) * ((CLIP_Z - za) / (zb - za));
                p.z = CLIP_Z;
                points.push(p);
            }
        }
    }
    points
}

fn images(width: u32, height: u32, rgb: Vec<u8>, depth: Vec<u16>) -> (RgbImage, DepthImage) {
    let rgb = RgbImage::from_raw(width, height, rgb).expect("one RGB triple per pixel");
    let depth =
        DepthImage::new(width as usize, height as usize, depth).expect("one depth per pixel");
    (rgb, depth)
}

/// [0, 1] → 0..=255, rounding to nearest (`as` saturates; avoids a libm `round` call per channel).
#[inline]
fn to_u8(x: f32) -> u8 {
    (x * 255.0 + 0.5).max(0.0) as u8
}

/// Metres → rounded millimetres; 0 (invalid) outside 1..=65534 mm.
fn metres_to_mm(z: f64) -> u16 {
    let mm = z * 1000.0 + 0.5; // `as` truncates: round half up for positive values
    if (1.0..65535.0).contains(&mm) {
        mm as u16
    } else {
        0
    }
}

/// The colour of `raw` blurred along each pixel's image motion (see [`Blur`]): the pixel's
/// surface point (from its depth) is projected into the previous view, and the sharp image is
/// sampled bilinearly at up to [`BLUR_TAPS`] points from the pixel back along the shutter's share
/// of that displacement. Streaks under half a pixel are left sharp.
fn motion_blur(raw: &RawFrame, pose: &Rigid, k: &Intrinsics, blur: &Blur) -> Vec<[f32; 3]> {
    let (w, h) = (raw.width, raw.height);
    let to_previous = blur.previous.inverse() * *pose;
    let sample = |x: f64, y: f64| -> [f32; 3] {
        let (x, y) = (x.clamp(0.0, (w - 1) as f64), y.clamp(0.0, (h - 1) as f64));
        let (c0, r0) = (x.floor() as usize, y.floor() as usize);
        let (c1, r1) = ((c0 + 1).min(w - 1), (r0 + 1).min(h - 1));
        let (fx, fy) = ((x - c0 as f64) as f32, (y - r0 as f64) as f32);
        let at = |r: usize, c: usize| raw.colour[r * w + c];
        let (a, b, c, d) = (at(r0, c0), at(r0, c1), at(r1, c0), at(r1, c1));
        std::array::from_fn(|q| {
            let top = a[q] + (b[q] - a[q]) * fx;
            let bottom = c[q] + (d[q] - c[q]) * fx;
            top + (bottom - top) * fy
        })
    };
    (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (row, col) = ((i / w) as f64, (i % w) as f64);
            let z = raw.z[i];
            let p = V3::new((col - k.cx()) * z / k.fx(), (row - k.cy()) * z / k.fy(), z);
            let q = to_previous.apply_vector(&p);
            if q.z <= 1e-3 {
                return raw.colour[i];
            }
            let (du, dv) = (
                (k.fx() * q.x / q.z + k.cx() - col) * blur.shutter,
                (k.fy() * q.y / q.z + k.cy() - row) * blur.shutter,
            );
            let length = du.hypot(dv);
            if length < 0.5 {
                return raw.colour[i];
            }
            let taps = (length.ceil() as usize + 1).min(BLUR_TAPS);
            let mut sum = [0.0f32; 3];
            for t in 0..taps {
                let s = t as f64 / (taps - 1) as f64;
                let c = sample(col + du * s, row + dv * s);
                for q in 0..3 {
                    sum[q] += c[q];
                }
            }
            sum.map(|x| x / taps as f32)
        })
        .collect()
}

/// Which pixels lose their depth: grazing incidence, the far side of depth discontinuities
/// (where the Kinect's projector and camera do not both see the surface), and random blobs.
fn hole_mask(raw: &RawFrame, noise: &SensorNoise, seed: u64) -> Vec<bool> {
    let (w, h) = (raw.width, raw.height);
    let mut holes: Vec<bool> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            let cos = raw.cos_incidence[i] as f64;
            let g = noise.grazing_cos;
            if g > 0.0 && cos < g {
                let u = unit_f64(hash2(seed, 4 * i as u64 + 3));
                if u < ((g - cos) / (0.5 * g)).min(1.0) {
                    return true;
                }
            }
            let (r, c) = ((i / w) as isize, (i % w) as isize);
            let z = raw.z[i];
            // Two pixels sideways (the projector baseline is horizontal), one vertically.
            let far_side = [(0, -2), (0, -1), (0, 1), (0, 2), (-1, 0), (1, 0)]
                .iter()
                .any(|&(dr, dc)| {
                    let (rr, cc) = (r + dr, c + dc);
                    rr >= 0
                        && cc >= 0
                        && (rr as usize) < h
                        && (cc as usize) < w
                        && raw.z[rr as usize * w + cc as usize] < 0.97 * z - 0.02
                });
            far_side && unit_f64(hash2(seed ^ 0xED6E, i as u64)) < noise.edge_hole_probability
        })
        .collect();
    let mut rng = SplitMix64::new(seed ^ 0xB10B);
    let scale = w as f64 / 640.0;
    let expected = noise.blobs_per_frame * (w * h) as f64 / (640.0 * 480.0);
    let count = (expected + rng.next_f64()).floor() as usize;
    for _ in 0..count {
        let (cr, cc) = (rng.range(0.0, h as f64), rng.range(0.0, w as f64));
        let (ar, ac) = (rng.range(1.5, 6.0) * scale, rng.range(1.5, 6.0) * scale);
        let (r0, r1) = (
            (cr - ar).floor().max(0.0) as usize,
            ((cr + ar).ceil() as usize).min(h),
        );
        let (c0, c1) = (
            (cc - ac).floor().max(0.0) as usize,
            ((cc + ac).ceil() as usize).min(w),
        );
        for r in r0..r1 {
            for c in c0..c1 {
                let (dr, dc) = ((r as f64 - cr) / ar, (c as f64 - cc) / ac);
                if dr * dr + dc * dc <= 1.0 {
                    holes[r * w + c] = true;
                }
            }
        }
    }
    holes
}

#[cfg(test)]
mod tests {
    use super::super::scene::look_at;
    use super::*;

    /// The culled trace finds the same depth as testing the room and every object at every
    /// pixel: along the camera path, and from beside objects, looking along a face, where the
    /// object reaches behind the camera (the clipped case).
    #[test]
    fn culled_trace_matches_testing_every_object() {
        let scene = Scene::generate(3);
        let (width, height) = (160, 120);
        let k = Intrinsics::for_size(width as u32, height as u32).unwrap();
        let beside = scene.objects.iter().take(40).filter_map(|o| {
            let c = o.corners();
            // 4 cm out from the middle of the face through corners 0, 2, 4, 6 (one side of the
            // box's first axis), looking along that face towards corners 2 and 6.
            let face = (c[0] + c[2] + c[4] + c[6]) / 4.0;
            let out = (c[0] - c[1]).normalize();
            let eye = face + out * 0.04;
            let along = c[2] - c[0];
            (along.norm() > 0.1).then(|| look_at(&eye, &along, 0.0))
        });
        let poses: Vec<Rigid> = scene
            .camera_path(40)
            .into_iter()
            .step_by(8)
            .chain(beside)
            .collect();
        let mut straddling = 0;
        for pose in &poses {
            let world_to_camera = pose.inverse();
            straddling += scene
                .objects
                .iter()
                .filter(|o| {
                    let z = o.corners().map(|c| world_to_camera.apply_vector(&c).z);
                    z.iter().any(|&z| z <= 1e-6) && z.iter().any(|&z| z > 0.0)
                })
                .count();
            let raw = scene.trace(pose, &k, width, height, 1.0);
            for row in 0..height {
                for col in 0..width {
                    let d_cam = V3::new(
                        (col as f64 - k.cx()) / k.fx(),
                        (row as f64 - k.cy()) / k.fy(),
                        1.0,
                    );
                    let ray = Ray {
                        origin: pose.translation,
                        dir: pose.rotation * d_cam,
                    };
                    let t = scene
                        .objects
                        .iter()
                        .filter_map(|o| o.intersect(&ray, 1e-9))
                        .map(|h| h.t)
                        .fold(scene.room.intersect(&ray).t, f64::min);
                    assert_eq!(raw.z[row * width + col], t, "pixel ({row}, {col})");
                }
            }
        }
        assert!(
            straddling > 20,
            "only {straddling} views exercise the clipping"
        );
    }
}
