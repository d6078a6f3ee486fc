//! Localising images in a map (`matr localize`, `matr eval-localize`) with a [`Localizer`]:
//!
//! 1. candidates: with a prior pose (a tracker's last camera-to-world), the crops inside its
//!    frustum ([`frustum_crops`]); without one, every crop ranked by the network's coarse
//!    matching against the image (the coarse stage is a fraction of a full registration);
//! 2. registration against the best few candidates (fine matching and PnP-RANSAC, what
//!    [`crate::eval::register::register_pair`] gives on the crop's cloud), the winner by PnP
//!    inliers (the lower crop index on a tie);
//! 3. the winner's crop → camera pose composed into the map's frame (module doc of [`super`]).
//!
//! The network's image side and point side are independent until the transformer's first
//! cross-attention ([`crate::model::network::ImageSide`], [`PointSide`]): per image the image
//! side runs once,
//! shared by the ranking and the registrations; per crop each point side (the ranking's, of a
//! `rank_points` subsample, encoder only; the registration's, of the cloud as `register_pair`
//! caps it) is built at its first use, pyramid and backbone, and kept for every later image.
//!
//! The registration is a closure in [`localize_with`], so tests can feed an exact one and check
//! every other step against the truth.

use super::{Map, MapError};
use crate::eval::register::{capped, register_sides, Registration};
use crate::geometry::{DepthImage, Intrinsics, Rigid};
use crate::model::input::{prepare_cloud, prepare_encoder_cloud, prepare_image, PreparedImage};
use crate::model::network::{
    coarse_sides, image_side, point_side, ImageSide, ModuleTimes, PointSide,
};
use crate::model::Model;
use crate::pnp::RansacParams;
use crate::viz;
use image::DynamicImage;
use std::time::Instant;

/// Nearest depth at which a map point counts as in the prior's frustum, metres.
const FRUSTUM_NEAR: f64 = 0.1;
/// Farthest: the depth limit of docs/conventions.md (6 m).
const FRUSTUM_FAR: f64 = 6.0;
/// A crop is inside the prior's frustum when at least this share of its points are.
const MIN_FRUSTUM_SHARE: f64 = 0.1;

/// The image to localise.
pub struct Query<'a> {
    pub image: &'a DynamicImage,
    /// Same size as the image, when there is one (masks image patches without depth).
    pub depth: Option<&'a DepthImage>,
    /// Of the image as given.
    pub intrinsics: &'a Intrinsics,
    /// A tracker's last known pose, when there is one: only the crops in its frustum are tried.
    pub prior: Option<Prior>,
}

/// A tracker's last known pose.
#[derive(Clone, Copy, Debug)]
pub struct Prior {
    pub camera_to_world: Rigid,
    /// Crops whose centre lies farther from the prior's camera are not candidates, metres.
    pub radius: f64,
}

#[derive(Clone, Debug)]
pub struct LocalizeOptions {
    /// Candidates registered (the best by frustum share or by coarse score).
    pub top: usize,
    /// Points per crop in the coarse ranking (a seeded subsample; the training cap's density).
    pub rank_points: usize,
    /// A registration with fewer PnP inliers is no localisation.
    pub min_inliers: usize,
    pub ransac: RansacParams,
}

/// A candidate crop and why: its share of points in the prior's frustum, or its coarse score
/// (the sum over its coarse pairs of the cosine similarity 1 − d²/2 of their node features).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Candidate {
    pub crop: usize,
    pub score: f64,
}

/// What registering the image against one crop gave.
#[derive(Clone, Debug, Default)]
pub struct CropRegistration {
    /// Crop (local frame) → camera, when PnP found one.
    pub transform: Option<Rigid>,
    pub inliers: usize,
    /// The correspondences: pixels (row, col) in the image as given, crop-frame points.
    pub pixels: Vec<[f64; 2]>,
    pub points: Vec<[f32; 3]>,
    /// The network's part: the crop's point side when built for it, and the matching.
    pub network_ms: f64,
    pub pnp_ms: f64,
}

impl CropRegistration {
    fn of(r: Registration, network_ms: f64) -> Self {
        CropRegistration {
            transform: r.outcome.transform().copied(),
            inliers: r.outcome.inlier_count(),
            points: r.points(),
            pixels: r.pixels,
            network_ms,
            pnp_ms: r.pnp_ms,
        }
    }
}

/// One crop tried: its index, the inliers and correspondences it gave.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Attempt {
    pub crop: usize,
    pub inliers: usize,
    pub correspondences: usize,
}

/// Where the time went, milliseconds: `total_ms` is `image_ms` + `select_ms` + `network_ms` +
/// `pnp_ms` and the bookkeeping; `pyramids_ms`, `points_ms` and `fusion_ms` split the network's
/// share of the selection and the registrations by kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Timings {
    /// Preparing the image and its side of the network (once per image).
    pub image_ms: f64,
    /// Choosing the candidates (frustum test, or the coarse ranking of every crop).
    pub select_ms: f64,
    /// The registrations' network (the point sides built for them and the matching).
    pub network_ms: f64,
    pub pnp_ms: f64,
    pub total_ms: f64,
    /// Point pyramids built for this image (none when every point side was kept from before).
    pub pyramids_ms: f64,
    /// Point backbones run for this image.
    pub points_ms: f64,
    /// The transformer, the patch pyramid and matching, over every crop matched.
    pub fusion_ms: f64,
    /// Point sides built for this image (ranking and registration).
    pub point_sides_built: usize,
}

/// A localised image.
#[derive(Clone, Debug)]
pub struct Localization {
    pub camera_to_world: Rigid,
    pub world_to_camera: Rigid,
    /// The crop whose registration won.
    pub crop: usize,
    pub registration: CropRegistration,
    pub candidates: Vec<Candidate>,
    pub attempts: Vec<Attempt>,
    pub timings: Timings,
}

impl Localization {
    /// The picture ([`crate::viz`]) on `image` as given (intrinsics `k`): the correspondences
    /// (green inliers within `threshold_px`), and the whole map projected with the pose.
    pub fn picture(
        &self,
        map: &Map,
        image: &DynamicImage,
        k: &Intrinsics,
        threshold_px: f64,
    ) -> image::RgbImage {
        let crop_to_world = map.crops[self.crop].crop_to_world;
        let points: Vec<[f32; 3]> = self
            .registration
            .points
            .iter()
            .map(|p| crop_to_world.apply_f32(p))
            .collect();
        // Localisation has no verdict yet: the inlier gate decides.
        viz::registration_picture(
            image,
            k,
            &self.registration.pixels,
            &points,
            &map.points,
            Some(&self.world_to_camera),
            threshold_px,
            None,
        )
    }
}

/// The crops inside `prior`'s frustum for an image of `size` (width, height) with intrinsics
/// `k`: centre within the prior's radius of its camera, and at least [`MIN_FRUSTUM_SHARE`] of
/// the points in front of it at 0.1–6 m and inside the image. Best share first (lower index on a
/// tie); [`MapError::NoCropInFrustum`] when there is none.
pub fn frustum_crops(
    map: &Map,
    prior: &Prior,
    k: &Intrinsics,
    size: (u32, u32),
) -> Result<Vec<Candidate>, MapError> {
    let world_to_camera = prior.camera_to_world.inverse();
    let centre = prior.camera_to_world.translation;
    let (w, h) = (size.0 as f64, size.1 as f64);
    let mut out: Vec<Candidate> = map
        .crops
        .iter()
        .enumerate()
        .filter(|(_, c)| (nalgebra::Vector3::from(c.centre) - centre).norm() <= prior.radius)
        .filter_map(|(i, c)| {
            let inside = c
                .points
                .iter()
                .filter(|&&p| {
                    let q = map.points[p as usize];
                    let x = world_to_camera.apply(&q.map(f64::from));
                    if !(FRUSTUM_NEAR..=FRUSTUM_FAR).contains(&x[2]) {
                        return false;
                    }
                    let [row, col] = k.project(&x);
                    (-0.5..h - 0.5).contains(&row) && (-0.5..w - 0.5).contains(&col)
                })
                .count();
            let share = inside as f64 / c.points.len() as f64;
            (share >= MIN_FRUSTUM_SHARE).then_some(Candidate {
                crop: i,
                score: share,
            })
        })
        .collect();
    if out.is_empty() {
        return Err(MapError::NoCropInFrustum {
            radius: prior.radius,
        });
    }
    sort_candidates(&mut out);
    Ok(out)
}

fn sort_candidates(c: &mut [Candidate]) {
    c.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.crop.cmp(&b.crop)));
}

/// A crop's two point sides (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum SideKind {
    /// A `rank_points` subsample, encoder only.
    Ranking,
    /// The cloud as `register_pair` caps it, decoded.
    Registration,
}

/// A model and a map, with each crop's point sides built at their first use and kept for every
/// later image (see the module doc). The options are fixed: the sides depend on the seed and
/// on `rank_points`.
pub struct Localizer<'a> {
    model: &'a Model,
    map: &'a Map,
    options: LocalizeOptions,
    ranking: Vec<Option<PointSide>>,
    registration: Vec<Option<PointSide>>,
}

impl<'a> Localizer<'a> {
    pub fn new(
        model: &'a Model,
        map: &'a Map,
        options: LocalizeOptions,
    ) -> Result<Localizer<'a>, MapError> {
        if map.crops.is_empty() {
            return Err(MapError::Invalid("the map has no crop".into()));
        }
        let n = map.crops.len();
        Ok(Localizer {
            model,
            map,
            options,
            ranking: (0..n).map(|_| None).collect(),
            registration: (0..n).map(|_| None).collect(),
        })
    }

    pub fn options(&self) -> &LocalizeOptions {
        &self.options
    }

    /// Localises `query` (see the module doc).
    pub fn localize(&mut self, query: &Query) -> Result<Localization, MapError> {
        let clock = Instant::now();
        let model = self.model;
        let mut t = Timings::default();
        let image = prepare_image(&model.preset, query.image, query.depth, query.intrinsics)
            .map_err(crate::eval::EvalError::from)?;
        let side = image_side(
            model,
            &image.grey,
            image.depth_mm.as_deref(),
            image.intrinsics,
        )
        .map_err(crate::eval::EvalError::from)?;
        t.image_ms = clock.elapsed().as_secs_f64() * 1e3;
        let selecting = Instant::now();
        let candidates = match &query.prior {
            Some(prior) => {
                let size = (query.image.width(), query.image.height());
                frustum_crops(self.map, prior, query.intrinsics, size)?
            }
            None => self.rank(&side, &mut t)?,
        };
        t.select_ms = selecting.elapsed().as_secs_f64() * 1e3;
        let (map, options) = (self.map, self.options.clone());
        let mut loc = localize_with(map, candidates, &options, |crop| {
            self.register(crop, &image, &side, query.intrinsics, &mut t)
        })?;
        t.network_ms = loc.timings.network_ms;
        t.pnp_ms = loc.timings.pnp_ms;
        t.total_ms = clock.elapsed().as_secs_f64() * 1e3;
        loc.timings = t;
        Ok(loc)
    }

    /// Every crop ranked by the network's coarse matching against the image side: the score
    /// of a crop is the sum over its coarse pairs of the cosine similarity 1 − d²/2 of their node
    /// features; best first.
    fn rank(&mut self, side: &ImageSide, t: &mut Timings) -> Result<Vec<Candidate>, MapError> {
        let mut out = Vec::with_capacity(self.map.crops.len());
        for crop in 0..self.map.crops.len() {
            let model = self.model;
            let points = self.point_side(SideKind::Ranking, crop, t)?;
            let mut times = ModuleTimes::default();
            let pairs = coarse_sides(model, side, points, &mut times)
                .map_err(crate::eval::EvalError::from)?;
            t.fusion_ms += times.total();
            out.push(Candidate {
                crop,
                score: pairs
                    .iter()
                    .map(|p| 1.0 - (p.distance as f64).powi(2) / 2.0)
                    .sum(),
            });
        }
        sort_candidates(&mut out);
        Ok(out)
    }

    /// The registration of the image against `crop`.
    fn register(
        &mut self,
        crop: usize,
        image: &PreparedImage,
        side: &ImageSide,
        k: &Intrinsics,
        t: &mut Timings,
    ) -> Result<CropRegistration, MapError> {
        let (model, ransac) = (self.model, self.options.ransac);
        let cloud = self.cloud(crop, SideKind::Registration, ransac.seed);
        let built = t.pyramids_ms + t.points_ms;
        let points = self.point_side(SideKind::Registration, crop, t)?;
        let built = t.pyramids_ms + t.points_ms - built;
        let r = register_sides(model, image, side, points, cloud, k, &ransac)?;
        t.fusion_ms += r.times.total();
        let network_ms = built + r.times.total();
        Ok(CropRegistration::of(r, network_ms))
    }

    /// The cloud of `crop`'s point side of `kind` (seeded by `seed`), crop frame.
    fn cloud(&self, crop: usize, kind: SideKind, seed: u64) -> Vec<[f32; 3]> {
        let cap = match kind {
            SideKind::Ranking => Some(self.options.rank_points),
            SideKind::Registration => self.model.preset.point.max_points_test,
        };
        capped(self.map.crop_cloud(&self.map.crops[crop]), cap, seed)
    }

    /// `crop`'s point side of `kind`, built now unless kept from before.
    fn point_side(
        &mut self,
        kind: SideKind,
        crop: usize,
        t: &mut Timings,
    ) -> Result<&PointSide, MapError> {
        let present = match kind {
            SideKind::Ranking => self.ranking[crop].is_some(),
            SideKind::Registration => self.registration[crop].is_some(),
        };
        if !present {
            let cloud = self.cloud(crop, kind, self.options.ransac.seed);
            let clock = Instant::now();
            let about =
                |e: crate::model::ModelError| MapError::Invalid(format!("crop {crop}: {e}"));
            let graph = match kind {
                SideKind::Ranking => prepare_encoder_cloud(&cloud, self.model.limits()),
                SideKind::Registration => prepare_cloud(&cloud, self.model.limits()),
            }
            .map_err(about)?;
            t.pyramids_ms += clock.elapsed().as_secs_f64() * 1e3;
            let side =
                point_side(self.model, graph, kind == SideKind::Registration).map_err(about)?;
            t.points_ms += side.ms;
            t.point_sides_built += 1;
            match kind {
                SideKind::Ranking => self.ranking[crop] = Some(side),
                SideKind::Registration => self.registration[crop] = Some(side),
            }
        }
        let slot = match kind {
            SideKind::Ranking => &self.ranking[crop],
            SideKind::Registration => &self.registration[crop],
        };
        Ok(slot.as_ref().expect("built above"))
    }
}

/// Steps 2 and 3 of the module doc on `candidates` (best first), with `register` giving the
/// registration of the image against a crop (by its index).
pub fn localize_with(
    map: &Map,
    candidates: Vec<Candidate>,
    options: &LocalizeOptions,
    mut register: impl FnMut(usize) -> Result<CropRegistration, MapError>,
) -> Result<Localization, MapError> {
    let mut timings = Timings::default();
    let mut attempts = Vec::new();
    let mut best: Option<(usize, CropRegistration)> = None;
    for c in candidates.iter().take(options.top.max(1)) {
        let r = register(c.crop)?;
        timings.network_ms += r.network_ms;
        timings.pnp_ms += r.pnp_ms;
        attempts.push(Attempt {
            crop: c.crop,
            inliers: r.inliers,
            correspondences: r.pixels.len(),
        });
        let better = r.transform.is_some()
            && best.as_ref().is_none_or(|(crop, b)| {
                (r.inliers, usize::MAX - c.crop) > (b.inliers, usize::MAX - crop)
            });
        if better {
            best = Some((c.crop, r));
        }
    }
    let Some((crop, registration)) = best.filter(|(_, r)| r.inliers >= options.min_inliers) else {
        let tried: Vec<String> = attempts
            .iter()
            .map(|a| format!("crop {}: {} inliers", a.crop, a.inliers))
            .collect();
        return Err(MapError::NotLocalised(format!(
            "no crop registers the image with at least {} PnP inliers ({})",
            options.min_inliers,
            tried.join(", ")
        )));
    };
    let crop_to_camera = registration.transform.expect("the winner has a pose");
    let world_to_camera = crop_to_camera.compose(&map.crops[crop].crop_to_world.inverse());
    Ok(Localization {
        camera_to_world: world_to_camera.inverse(),
        world_to_camera,
        crop,
        registration,
        candidates,
        attempts,
        timings,
    })
}

/// Errors of an estimated camera pose against the truth (both camera-to-world): the distance
/// between the camera centres (metres) and the angle of R_estᵀ·R_true (degrees).
pub fn pose_errors(estimate: &Rigid, truth: &Rigid) -> (f64, f64) {
    let t = (estimate.translation - truth.translation).norm();
    let relative = estimate.inverse().compose(truth);
    (t, relative.rotation_angle().to_degrees())
}

/// The relocalisation metrics of a set of images (failures count as infinitely wrong): the
/// median translation and rotation errors, and the shares within 5 cm / 5° and 10 cm / 10°.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct RelocSummary {
    pub images: usize,
    pub localised: usize,
    /// `None` when half the images or more failed (the median is a failure).
    pub median_translation_m: Option<f64>,
    pub median_rotation_deg: Option<f64>,
    pub within_5cm_5deg: f64,
    pub within_10cm_10deg: f64,
}

/// [`RelocSummary`] of per-image errors (`None`: not localised).
pub fn summarise(errors: &[Option<(f64, f64)>]) -> RelocSummary {
    let n = errors.len();
    let median = |pick: fn(&(f64, f64)) -> f64| {
        let mut v: Vec<f64> = errors
            .iter()
            .map(|e| e.as_ref().map_or(f64::INFINITY, pick))
            .collect();
        v.sort_by(f64::total_cmp);
        let m = match n {
            0 => f64::INFINITY,
            _ if n % 2 == 1 => v[n / 2],
            _ => (v[n / 2 - 1] + v[n / 2]) / 2.0,
        };
        m.is_finite().then_some(m)
    };
    let share = |t: f64, r: f64| {
        let hits = errors
            .iter()
            .filter(|e| e.is_some_and(|(et, er)| et <= t && er <= r))
            .count();
        if n == 0 {
            0.0
        } else {
            hits as f64 / n as f64
        }
    };
    RelocSummary {
        images: n,
        localised: errors.iter().filter(|e| e.is_some()).count(),
        median_translation_m: median(|e| e.0),
        median_rotation_deg: median(|e| e.1),
        within_5cm_5deg: share(0.05, 5.0),
        within_10cm_10deg: share(0.10, 10.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{Crop, MapFrame};
    use crate::pnp::solve_pnp_ransac;
    use nalgebra::{Rotation3, Vector3};

    fn rigid(axis: Vector3<f64>, angle: f64, t: [f64; 3]) -> Rigid {
        let r = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle);
        Rigid::from_parts(*r.matrix(), t.into()).unwrap()
    }

    /// Two walls 3 m apart (x = ±1.5 around the origin), one crop each, the crops in the frames
    /// of two different cameras.
    fn two_wall_map() -> Map {
        let mut points = Vec::new();
        for x in [-1.5f32, 1.5] {
            for i in 0..40 {
                for j in 0..40 {
                    let (y, z) = (i as f32 * 0.05 - 1.0, j as f32 * 0.05 - 1.0);
                    points.push([x, y, z + 0.1 * (i as f32 * 0.3).sin()]);
                }
            }
        }
        let cam_a = rigid(Vector3::new(0.2, 1.0, 0.1), -1.4, [0.3, 0.1, -0.2]);
        let cam_b = rigid(Vector3::new(-0.1, 1.0, 0.3), 1.7, [-0.2, 0.0, 0.4]);
        let frames = [cam_a, cam_b]
            .iter()
            .enumerate()
            .map(|(i, &camera_to_world)| MapFrame {
                scene: "s".into(),
                sequence: "seq-01".into(),
                number: i as u32,
                camera_to_world,
            })
            .collect();
        let crops = [(-1.5, 0u32, cam_a), (1.5, 1, cam_b)]
            .into_iter()
            .enumerate()
            .map(|(c, (x, frame, crop_to_world))| Crop {
                centre: [x, 0.0, 0.0],
                half_size: 1.0,
                points: (c as u32 * 1600..(c as u32 + 1) * 1600).collect(),
                cameras: vec![(frame, 1600)],
                crop_to_world,
            })
            .collect();
        Map {
            voxel: 0.05,
            crop_size: 2.0,
            frames,
            colours: vec![[0; 3]; points.len()],
            points,
            crops,
        }
    }

    fn options() -> LocalizeOptions {
        LocalizeOptions {
            top: 2,
            rank_points: 10_000,
            min_inliers: 12,
            ransac: RansacParams::default(),
        }
    }

    /// The image's exact correspondences with a crop under `truth` (camera-to-world): the
    /// crop's points projected, those in front and inside a 640×480 image kept; then PnP.
    fn exact_registration(
        map: &Map,
        crop: usize,
        truth: &Rigid,
        k: &Intrinsics,
    ) -> CropRegistration {
        let crop_to_camera = truth.inverse().compose(&map.crops[crop].crop_to_world);
        let mut pixels = Vec::new();
        let mut points = Vec::new();
        for p in &map.crop_cloud(&map.crops[crop]) {
            let c = crop_to_camera.apply(&p.map(f64::from));
            let [row, col] = k.project(&c);
            if c[2] > 0.1 && (0.0..480.0).contains(&row) && (0.0..640.0).contains(&col) {
                pixels.push([row, col]);
                points.push(*p);
            }
        }
        let p3: Vec<Vector3<f64>> = points
            .iter()
            .map(|p| Vector3::from(p.map(f64::from)))
            .collect();
        let outcome = if p3.len() >= 4 {
            solve_pnp_ransac(&p3, &pixels, k, &RansacParams::default()).unwrap()
        } else {
            return CropRegistration::default();
        };
        CropRegistration {
            transform: outcome.transform().copied(),
            inliers: outcome.inlier_count(),
            pixels,
            points,
            network_ms: 0.0,
            pnp_ms: 0.0,
        }
    }

    #[test]
    fn the_prior_selects_the_crop_it_looks_at_and_the_pose_composes_to_the_truth() {
        let map = two_wall_map();
        let k = Intrinsics::new(500.0, 500.0, 320.0, 240.0).unwrap();
        // A camera 0.2 m from the origin looking along +x, at the x = 1.5 wall (camera z = +x).
        let truth = Rigid::from_parts(
            nalgebra::Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0),
            [0.2, 0.05, -0.1].into(),
        )
        .unwrap();
        let prior = Prior {
            camera_to_world: truth,
            radius: 3.0,
        };
        let candidates = frustum_crops(&map, &prior, &k, (640, 480)).unwrap();
        assert_eq!(candidates.len(), 1, "{candidates:?}");
        assert_eq!(candidates[0].crop, 1);
        let loc = localize_with(&map, candidates, &options(), |crop| {
            Ok(exact_registration(&map, crop, &truth, &k))
        })
        .unwrap();
        assert_eq!(loc.crop, 1);
        let (t, r) = pose_errors(&loc.camera_to_world, &truth);
        assert!(t < 1e-6 && r < 1e-6, "{t} m, {r}°");
        let product = loc.camera_to_world.compose(&loc.world_to_camera);
        assert!((product.to_matrix() - nalgebra::Matrix4::identity()).amax() < 1e-9);
        // Turned around, the same camera sees the other wall only; 10 m away, nothing.
        let back = Rigid::from_parts(
            -truth.rotation * nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0)),
            truth.translation,
        );
        let back = back.unwrap();
        let c = frustum_crops(
            &map,
            &Prior {
                camera_to_world: back,
                radius: 3.0,
            },
            &k,
            (640, 480),
        )
        .unwrap();
        assert_eq!(c.iter().map(|c| c.crop).collect::<Vec<_>>(), vec![0]);
        let mut far = truth;
        far.translation.x -= 10.0;
        let e = frustum_crops(
            &map,
            &Prior {
                camera_to_world: far,
                radius: 3.0,
            },
            &k,
            (640, 480),
        )
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("no crop overlaps the prior's frustum"),
            "{e}"
        );
    }

    #[test]
    fn the_registration_with_most_inliers_wins_and_too_few_is_no_localisation() {
        let map = two_wall_map();
        let k = Intrinsics::new(500.0, 500.0, 320.0, 240.0).unwrap();
        let truth = Rigid::from_parts(
            nalgebra::Matrix3::new(0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0),
            [-0.1, 0.0, 0.2].into(),
        )
        .unwrap();
        // Both crops are tried (as after a ranking); only crop 0 is in view, so it wins.
        let both = vec![
            Candidate {
                crop: 1,
                score: 2.0,
            },
            Candidate {
                crop: 0,
                score: 1.0,
            },
        ];
        let loc = localize_with(&map, both.clone(), &options(), |crop| {
            Ok(exact_registration(&map, crop, &truth, &k))
        })
        .unwrap();
        assert_eq!(loc.crop, 0);
        assert_eq!(loc.attempts.len(), 2);
        let (t, r) = pose_errors(&loc.camera_to_world, &truth);
        assert!(t < 1e-6 && r < 1e-6, "{t} m, {r}°");
        let e = localize_with(&map, both, &options(), |_| {
            Ok(CropRegistration {
                transform: Some(Rigid::identity()),
                inliers: 11,
                ..CropRegistration::default()
            })
        })
        .unwrap_err();
        assert!(e.to_string().contains("no crop registers the image"), "{e}");
    }

    #[test]
    fn relocalisation_metrics_count_failures_as_infinitely_wrong() {
        let s = summarise(&[
            Some((0.02, 1.0)),
            Some((0.08, 3.0)),
            None,
            Some((0.5, 20.0)),
        ]);
        assert_eq!(s.images, 4);
        assert_eq!(s.localised, 3);
        assert_eq!(s.median_translation_m, Some((0.08 + 0.5) / 2.0));
        assert_eq!(s.median_rotation_deg, Some((3.0 + 20.0) / 2.0));
        assert_eq!(s.within_5cm_5deg, 0.25);
        assert_eq!(s.within_10cm_10deg, 0.5);
        let failed = summarise(&[None, None, Some((0.0, 0.0))]);
        assert_eq!(failed.median_translation_m, None);
    }
}
