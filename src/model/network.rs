//! The whole network on one image–cloud pair (docs/method/00-overview.md, Appendix B order):
//! both backbones, the fusion transformer, the patch pyramid, then
//! - [`forward_train`]: patches, overlaps and the two losses (no matching), on a training tape;
//! - [`forward_eval`]: coarse and fine matching on an inference tape, the correspondences with
//!   their scores, and, when a pose is given, the ground-truth overlaps;
//! - the same inference in two sides computed apart, for one image against many clouds
//!   ([`image_side`], [`point_side`], then [`coarse_sides`] or [`match_sides`] per pair): the
//!   image backbone and the point backbone, and the transformer up to its first
//!   cross-attention, each see one side only. Both paths run the same functions on the same
//!   values, so they give the same bits.
//!
//! Inputs are the model's own float32 boundary (`[fx, fy, cx, cy]`, a row-major 4×4 cloud →
//! camera transform), as in [`super::patches`].

use super::loss::{coarse_loss, fine_loss, FinePairs};
use super::matching::{coarse_matching, fine_matching, CoarsePair, FineMatch};
use super::patches::{
    back_project, patch_overlaps, project_points, ImagePatches, OverlapRadii, PatchOverlap,
};
use super::transformer::FusedTokens;
use super::{FinePixels, ImageFeatures, Model, ModelError, PointFeatures, PointGraph};
use crate::geometry::{partition_points, BackProjection, PointPatches};
use autodiff::{Tape, Tensor, Var};
use std::time::Instant;

/// Wall time of each part of one forward pass, milliseconds (benchmarks and `--verbose` users).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ModuleTimes {
    pub image_backbone: f64,
    pub point_backbone: f64,
    pub transformer: f64,
    pub patch_pyramid: f64,
    /// Image and point patches, back-projection, projection and overlaps.
    pub patches: f64,
    /// The losses (training) or coarse and fine matching (evaluation).
    pub head: f64,
}

impl ModuleTimes {
    /// Each module's name and time, in the order they run.
    pub fn parts(&self) -> [(&'static str, f64); 6] {
        [
            ("image", self.image_backbone),
            ("point", self.point_backbone),
            ("transformer", self.transformer),
            ("pyramid", self.patch_pyramid),
            ("patches", self.patches),
            ("head", self.head),
        ]
    }

    /// The whole forward pass, milliseconds.
    pub fn total(&self) -> f64 {
        self.parts().iter().map(|&(_, ms)| ms).sum()
    }
}

/// Milliseconds since `start`, restarting it.
fn lap(start: &mut Instant) -> f64 {
    let ms = start.elapsed().as_secs_f64() * 1e3;
    *start = Instant::now();
    ms
}

/// One pair as the network sees it.
#[derive(Clone, Copy, Debug)]
pub struct PairInput<'a> {
    /// Grey image minus its mean, row-major H·W at the preset's size.
    pub image: &'a [f32],
    /// Depth in millimetres, H·W, when there is one (training always has one).
    pub depth_mm: Option<&'a [f32]>,
    pub intrinsics: [f32; 4],
    /// The pyramid of the (capped) cloud, fragment frame.
    pub graph: &'a PointGraph,
    /// Ground-truth cloud → camera, row-major 4×4, when known.
    pub transform: Option<[f32; 16]>,
}

/// How much of F_img [`forward_eval`] computes. Matching reads only the patches' pixels (the
/// even rows and columns, a quarter of the image), so by default the fine head runs there only
/// ([`FinePixels`]). The two give the same sums in another order, so the matches agree up to
/// float32 rounding (on the 88 validation pairs, one correspondence of one pair differed).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FineMap {
    /// Every pixel: `img.f_img` `[1, out, H, W]`, as the reference has it (`matr features`).
    Full,
    /// The patches' pixels only, [`ImagePatches::sampled_pixels`].
    Patches,
}

/// Everything the network computed for one pair before matching or losses.
pub struct Features {
    /// `image.f_img` is the full map, or the rows of `fine_pixels` when those are given.
    pub image: ImageFeatures,
    pub fine_pixels: Option<Vec<u32>>,
    pub points: PointFeatures,
    /// Image tokens and point tokens after each transformer block.
    pub blocks: Vec<(Var, Var)>,
    /// Unit image node features `[nodes, d]` and unit point node features `[N3, d]`.
    pub image_nodes: Var,
    pub point_nodes: Var,
    pub patches: ImagePatches,
    pub point_patches: PointPatches,
    pub depth: Option<BackProjection>,
    pub times: ModuleTimes,
}

/// The point blocks in order (encoder1_1, then the residual blocks).
const POINT_BLOCKS: [&str; 11] = [
    "encoder1_1",
    "encoder1_2",
    "encoder2_1",
    "encoder2_2",
    "encoder2_3",
    "encoder3_1",
    "encoder3_2",
    "encoder3_3",
    "encoder4_1",
    "encoder4_2",
    "encoder4_3",
];

impl Features {
    /// Every named output, as `matr features` and the parity fixtures name them: `img.e1` …
    /// `img.f_img` (the full map only after [`FineMap::Full`]; rows of `fine_pixels`
    /// otherwise), `pcd.encoder1_1` … `pcd.encoder4_3`, `pcd.s1` … `pcd.s4`, `pcd.decoder3` …
    /// `pcd.decoder1`, `pcd.f_pcd`, `fusion.block{b}.image` / `.points`, `image_nodes`,
    /// `point_nodes`.
    pub fn named(&self) -> Vec<(String, Var)> {
        let i = &self.image;
        let mut out: Vec<(String, Var)> = [
            ("e1", i.e1),
            ("e2", i.e2),
            ("e3", i.e3),
            ("e4", i.e4),
            ("l4", i.l4),
            ("l3", i.l3),
            ("l2", i.l2),
            ("f_img", i.f_img),
        ]
        .map(|(n, v)| (format!("img.{n}"), v))
        .into();
        let p = &self.points;
        out.extend(
            POINT_BLOCKS
                .iter()
                .zip(&p.blocks)
                .map(|(n, v)| (format!("pcd.{n}"), *v)),
        );
        out.extend(
            p.stages
                .iter()
                .enumerate()
                .map(|(s, v)| (format!("pcd.s{}", s + 1), *v)),
        );
        out.extend(
            ["decoder3", "decoder2", "decoder1"]
                .iter()
                .zip(p.decoders)
                .map(|(n, v)| (format!("pcd.{n}"), v)),
        );
        out.push(("pcd.f_pcd".into(), p.f_pcd));
        for (b, (ti, tp)) in self.blocks.iter().enumerate() {
            out.push((format!("fusion.block{b}.image"), *ti));
            out.push((format!("fusion.block{b}.points"), *tp));
        }
        out.push(("image_nodes".into(), self.image_nodes));
        out.push(("point_nodes".into(), self.point_nodes));
        out
    }
}

fn engine(e: autodiff::Error) -> ModelError {
    ModelError::Engine(e)
}

/// Runs the four networks and builds the patches of both sides; F_img everywhere, or at
/// `fine_pixels` only.
pub fn features(
    tape: &mut Tape,
    model: &Model,
    pair: &PairInput,
    fine_pixels: Option<Vec<u32>>,
) -> Result<Features, ModelError> {
    let mut times = ModuleTimes::default();
    let mut clock = Instant::now();
    let fine = match &fine_pixels {
        Some(p) => FinePixels::Only(p),
        None => FinePixels::All,
    };
    let img = image_forward(tape, model, pair.image, fine)?;
    times.image_backbone = lap(&mut clock);
    let pcd = model
        .point
        .forward(tape, &model.weights, pair.graph)
        .map_err(engine)?;
    times.point_backbone = lap(&mut clock);
    let fused = fuse(
        tape,
        model,
        img.l4,
        pcd.stages[3],
        &pair.graph.points[3],
        &mut times,
    )?;
    clock = Instant::now();
    let patches = ImagePatches::for_preset(&model.preset).map_err(ModelError::Patches)?;
    let point_patches = point_patches(model, pair.graph)?;
    let depth = back_projection(model, pair.depth_mm, pair.intrinsics)?;
    times.patches = lap(&mut clock);
    Ok(Features {
        image: img,
        fine_pixels,
        points: pcd,
        blocks: fused.blocks,
        image_nodes: fused.image_nodes,
        point_nodes: fused.point_nodes,
        patches,
        point_patches,
        depth,
        times,
    })
}

/// The image backbone on `image` (grey, mean-removed, the preset's H·W), F_img at `fine`.
fn image_forward(
    tape: &mut Tape,
    model: &Model,
    image: &[f32],
    fine: FinePixels,
) -> Result<ImageFeatures, ModelError> {
    let (h, w) = (model.preset.image.height, model.preset.image.width);
    if image.len() != h * w {
        return Err(ModelError::Input(format!(
            "image of {} pixels for a {h}×{w} preset",
            image.len()
        )));
    }
    let x = tape.constant(Tensor::new(&[1, 1, h, w], image.to_vec()).map_err(engine)?);
    model
        .image
        .forward(tape, &model.weights, x, fine)
        .map_err(engine)
}

/// The point patches of `graph`'s level-3 nodes.
fn point_patches(model: &Model, graph: &PointGraph) -> Result<PointPatches, ModelError> {
    partition_points(
        &graph.points[0],
        &graph.points[3],
        model.preset.point.patch_points,
    )
    .map_err(|e| ModelError::Input(format!("point patches: {e}")))
}

/// The depth map (mm, the preset's H·W) back-projected, when there is one.
fn back_projection(
    model: &Model,
    depth_mm: Option<&[f32]>,
    intrinsics: [f32; 4],
) -> Result<Option<BackProjection>, ModelError> {
    let (h, w) = (model.preset.image.height, model.preset.image.width);
    depth_mm
        .map(|d| back_project(d, h, w, intrinsics).map_err(ModelError::Patches))
        .transpose()
}

/// What the fusion of both sides gives.
struct Fused {
    blocks: Vec<(Var, Var)>,
    image_nodes: Var,
    point_nodes: Var,
}

/// The transformer on the coarse image map `l4` and the coarse point features `s4` of the
/// level-3 `nodes`, then the patch pyramid: the unit node features of both sides; adds the
/// transformer's and the pyramid's time to `times`.
fn fuse(
    tape: &mut Tape,
    model: &Model,
    l4: Var,
    s4: Var,
    nodes: &[[f32; 3]],
    times: &mut ModuleTimes,
) -> Result<Fused, ModelError> {
    let clock = Instant::now();
    let fused = model
        .transformer
        .forward(tape, &model.weights, l4, s4, nodes)
        .map_err(engine)?;
    node_features(tape, model, fused, clock, times)
}

/// [`fuse`] from the tokens of each side after the transformer's leading self-attention blocks
/// ([`FusionTransformer::image_tokens`](super::FusionTransformer::image_tokens),
/// [`FusionTransformer::point_tokens`](super::FusionTransformer::point_tokens)).
fn fuse_tokens(
    tape: &mut Tape,
    model: &Model,
    image: Var,
    points: Var,
    times: &mut ModuleTimes,
) -> Result<Fused, ModelError> {
    let clock = Instant::now();
    let fused = model
        .transformer
        .fuse(tape, &model.weights, image, points)
        .map_err(engine)?;
    node_features(tape, model, fused, clock, times)
}

/// The unit point node features and the patch pyramid's unit image node features of the
/// transformer's output; the transformer's time (since `start`) and the pyramid's go to `times`.
fn node_features(
    tape: &mut Tape,
    model: &Model,
    fused: FusedTokens,
    start: Instant,
    times: &mut ModuleTimes,
) -> Result<Fused, ModelError> {
    let mut clock = start;
    let point_nodes = tape.l2_normalize(fused.points, 1, 1e-12).map_err(engine)?;
    times.transformer += lap(&mut clock);
    let image_nodes = model
        .pyramid
        .forward(tape, &model.weights, fused.image)
        .map_err(engine)?;
    times.patch_pyramid += lap(&mut clock);
    Ok(Fused {
        blocks: fused.blocks,
        image_nodes,
        point_nodes,
    })
}

/// Coarse matching (§7.1) of unit node features.
fn coarse_pairs(
    model: &Model,
    image_nodes: &Tensor,
    point_nodes: &Tensor,
    image_valid: &[bool],
    point_patches: &PointPatches,
) -> Result<Vec<CoarsePair>, ModelError> {
    coarse_matching(
        image_nodes,
        point_nodes,
        image_valid,
        &point_patches.node_valid,
        &model.preset.matching,
    )
    .map_err(ModelError::Matching)
}

/// Fine matching (§8) in the `coarse` pairs' patches from the unit fine features of the
/// patches' sampled pixels (`pixels`, `[P, c]`) and of the level-0 points (`points`,
/// `[N_0, c]`), and the correspondences with their geometry (`cloud` the level-0 points).
#[allow(clippy::too_many_arguments)]
fn fine_correspondences(
    model: &Model,
    coarse: &[CoarsePair],
    patches: &ImagePatches,
    point_patches: &PointPatches,
    pixels: &Tensor,
    points: &Tensor,
    depth: Option<&BackProjection>,
    cloud: &[[f32; 3]],
) -> Result<(Vec<FineMatch>, Vec<Correspondence>), ModelError> {
    let fine = fine_matching(
        coarse,
        patches,
        point_patches,
        pixels,
        points,
        &model.preset.matching,
    )
    .map_err(ModelError::Matching)?;
    let width = model.preset.image.width;
    let correspondences = fine
        .iter()
        .map(|c| {
            let flat = c.pixel[0] as usize * width + c.pixel[1] as usize;
            Correspondence {
                pixel: c.pixel,
                point: c.point,
                pixel_point: depth.map_or([0.0; 3], |d| d.points[flat]),
                cloud_point: cloud[c.point as usize],
                score: c.score,
            }
        })
        .collect();
    Ok((fine, correspondences))
}

/// Unit fine features `[P, c]` of `pixels` (flat indices): F_img's rows when the forward
/// computed exactly these, else gathered from the full map `[1, c, H, W]`.
fn pixel_features(tape: &mut Tape, f: &Features, pixels: &[u32]) -> Result<Var, autodiff::Error> {
    let rows = if f.fine_pixels.as_deref() == Some(pixels) {
        f.image.f_img
    } else {
        let shape = tape.get(f.image.f_img, "pixel_features")?.shape().to_vec();
        if shape.len() != 4 {
            return Err(autodiff::Error::Shape {
                op: "pixel_features",
                detail: format!("F_img {shape:?} holds other pixels than the ones asked for"),
            });
        }
        let (c, hw) = (shape[1], shape[2] * shape[3]);
        let flat = tape.reshape(f.image.f_img, &[c, hw])?;
        let rows = tape.transpose(flat, 0, 1)?;
        tape.index_select(rows, pixels)?
    };
    tape.l2_normalize(rows, 1, 1e-12)
}

/// The losses of one training step.
pub struct TrainStep {
    /// weight·coarse + weight·fine, a scalar on the tape.
    pub loss: Var,
    pub times: ModuleTimes,
    pub coarse: f32,
    pub fine: f32,
    pub overlaps: Vec<PatchOverlap>,
}

/// The ground-truth pixel–point pairs the fine loss samples (docs/method/09-losses.md §9.3):
/// flat pixel index and level-0 point index, already sampled (at most `fine_max_correspondences`).
pub type FineSamples = [(u32, u32)];

/// Forward pass with both losses (§9). `None` when either loss has no valid row or column (the
/// reference would produce NaN): the caller skips the sample.
pub fn forward_train(
    tape: &mut Tape,
    model: &Model,
    pair: &PairInput,
    samples: &FineSamples,
) -> Result<Option<TrainStep>, ModelError> {
    let transform = pair
        .transform
        .ok_or_else(|| ModelError::Input("training needs the ground-truth transform".into()))?;
    let n0 = pair.graph.points[0].len();
    let hw = pair.image.len();
    if let Some(bad) = samples
        .iter()
        .find(|s| s.0 as usize >= hw || s.1 as usize >= n0)
    {
        return Err(ModelError::Input(format!(
            "ground-truth pair (pixel {}, point {}) outside {hw} pixels / {n0} points",
            bad.0, bad.1
        )));
    }
    let pixels: Vec<u32> = samples.iter().map(|s| s.0).collect();
    let f = features(tape, model, pair, Some(pixels.clone()))?;
    let mut times = f.times;
    let mut clock = Instant::now();
    let depth = f
        .depth
        .as_ref()
        .ok_or_else(|| ModelError::Input("training needs the depth map".into()))?;
    let cfg = &model.preset.loss;
    let camera = project_points(&pair.graph.points[0], &transform, pair.intrinsics)
        .map_err(ModelError::Patches)?;
    let radii = OverlapRadii::for_preset(&model.preset);
    let overlaps = patch_overlaps(&f.patches, depth, &f.point_patches, &camera, radii)
        .map_err(ModelError::Patches)?;
    let Some(coarse) =
        coarse_loss(tape, f.image_nodes, f.point_nodes, &overlaps, cfg).map_err(engine)?
    else {
        return Ok(None);
    };
    let width = model.preset.image.width;
    let pairs = FinePairs {
        pixel_points: samples.iter().map(|s| depth.points[s.0 as usize]).collect(),
        pixels: samples
            .iter()
            .map(|s| [(s.0 as usize / width) as f32, (s.0 as usize % width) as f32])
            .collect(),
        points: samples
            .iter()
            .map(|s| camera.points[s.1 as usize])
            .collect(),
        projections: samples
            .iter()
            .map(|s| camera.pixels[s.1 as usize])
            .collect(),
    };
    let points: Vec<u32> = samples.iter().map(|s| s.1).collect();
    let fi = pixel_features(tape, &f, &pixels).map_err(engine)?;
    let fp = tape
        .index_select(f.points.f_pcd, points.as_slice())
        .map_err(engine)?;
    let fp = tape.l2_normalize(fp, 1, 1e-12).map_err(engine)?;
    let Some(fine) = fine_loss(tape, fi, fp, &pairs, cfg).map_err(engine)? else {
        return Ok(None);
    };
    let (coarse_value, fine_value) = (tape.value(coarse).data()[0], tape.value(fine).data()[0]);
    let c = tape.scale(coarse, cfg.coarse_weight).map_err(engine)?;
    let fw = tape.scale(fine, cfg.fine_weight).map_err(engine)?;
    let loss = tape.add(c, fw).map_err(engine)?;
    times.head = lap(&mut clock);
    Ok(Some(TrainStep {
        loss,
        times,
        coarse: coarse_value,
        fine: fine_value,
        overlaps,
    }))
}

/// One fine correspondence with its geometry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Correspondence {
    pub pixel: [u32; 2],
    pub point: u32,
    /// The pixel's back-projected point (camera frame), zeros without depth.
    pub pixel_point: [f32; 3],
    /// The fragment-frame point.
    pub cloud_point: [f32; 3],
    /// ⟨f, g⟩ of the unit fine features.
    pub score: f32,
}

/// What evaluation gives for one pair.
pub struct EvalOutput {
    /// The network's outputs, whose values stay on the caller's tape.
    pub features: Features,
    pub coarse: Vec<CoarsePair>,
    pub fine: Vec<FineMatch>,
    pub correspondences: Vec<Correspondence>,
    /// Ground-truth overlaps, when a pose and a depth map were given.
    pub overlaps: Option<Vec<PatchOverlap>>,
    pub times: ModuleTimes,
}

/// Inference with matching (§7.1, §8) on `tape` (an inference tape frees what it can on the
/// way): image-node validity from the depth map when there is one, every node valid otherwise (a
/// deployment choice; the reference always has the depth). `fine` says how much of F_img to
/// compute (the matches agree up to float32 rounding, see [`FineMap`]).
pub fn forward_eval(
    tape: &mut Tape,
    model: &Model,
    pair: &PairInput,
    fine: FineMap,
) -> Result<EvalOutput, ModelError> {
    let sampled = ImagePatches::for_preset(&model.preset)
        .map_err(ModelError::Patches)?
        .sampled_pixels();
    let f = match fine {
        FineMap::Full => features(tape, model, pair, None)?,
        FineMap::Patches => features(tape, model, pair, Some(sampled.clone()))?,
    };
    let mut times = f.times;
    let mut clock = Instant::now();
    let image_valid = f
        .patches
        .node_validity(f.depth.as_ref())
        .map_err(ModelError::Patches)?;
    let coarse = coarse_pairs(
        model,
        tape.value(f.image_nodes),
        tape.value(f.point_nodes),
        &image_valid,
        &f.point_patches,
    )?;
    let fi = pixel_features(tape, &f, &sampled).map_err(engine)?;
    let fp = tape
        .l2_normalize(f.points.f_pcd, 1, 1e-12)
        .map_err(engine)?;
    let (fine, correspondences) = fine_correspondences(
        model,
        &coarse,
        &f.patches,
        &f.point_patches,
        tape.value(fi),
        tape.value(fp),
        f.depth.as_ref(),
        &pair.graph.points[0],
    )?;
    times.head = lap(&mut clock);
    let overlaps = match (pair.transform, f.depth.as_ref()) {
        (Some(t), Some(depth)) => {
            let camera = project_points(&pair.graph.points[0], &t, pair.intrinsics)
                .map_err(ModelError::Patches)?;
            let radii = OverlapRadii::for_preset(&model.preset);
            Some(
                patch_overlaps(&f.patches, depth, &f.point_patches, &camera, radii)
                    .map_err(ModelError::Patches)?,
            )
        }
        _ => None,
    };
    times.patches += lap(&mut clock);
    Ok(EvalOutput {
        times,
        features: f,
        coarse,
        fine,
        correspondences,
        overlaps,
    })
}

/// The image side of inference as values, for matching one image against many clouds
/// ([`crate::map::localize`]): everything before the transformer's first cross-attention
/// depends on the image alone, so it runs once per image. The fine features are those [`forward_eval`] reads
/// ([`FineMap::Patches`]).
pub struct ImageSide {
    /// The image tokens after the transformer's leading self-attention blocks `[gh·gw, d]`.
    pub tokens: Tensor,
    /// Unit fine features of the patches' sampled pixels `[P, c]`.
    pub fine: Tensor,
    pub patches: ImagePatches,
    pub depth: Option<BackProjection>,
    /// Image-node validity (from the depth when there is one, as [`forward_eval`]'s).
    pub node_valid: Vec<bool>,
    /// Wall time, milliseconds.
    pub ms: f64,
}

/// The point side of inference as values for one cloud's `graph`: everything before the
/// transformer's first cross-attention depends on the cloud alone, so it runs once per cloud,
/// whatever the image.
pub struct PointSide {
    pub graph: PointGraph,
    /// The point tokens after the transformer's leading self-attention blocks `[N_3, d]`.
    pub tokens: Tensor,
    /// Unit fine features F_pcd `[N_0, c]`, when decoded (fine matching reads them; the
    /// coarse stage does not).
    pub fine: Option<Tensor>,
    pub patches: PointPatches,
    /// Wall time, milliseconds.
    pub ms: f64,
}

/// The [`ImageSide`] of `image` and `depth_mm` (at the preset's size, as [`PairInput`]'s) with
/// `intrinsics` at that size.
pub fn image_side(
    model: &Model,
    image: &[f32],
    depth_mm: Option<&[f32]>,
    intrinsics: [f32; 4],
) -> Result<ImageSide, ModelError> {
    let clock = Instant::now();
    let patches = ImagePatches::for_preset(&model.preset).map_err(ModelError::Patches)?;
    let sampled = patches.sampled_pixels();
    let mut tape = Tape::inference();
    let img = image_forward(&mut tape, model, image, FinePixels::Only(&sampled))?;
    let fine = tape.l2_normalize(img.f_img, 1, 1e-12).map_err(engine)?;
    let tokens = model
        .transformer
        .image_tokens(&mut tape, &model.weights, img.l4)
        .map_err(engine)?;
    let depth = back_projection(model, depth_mm, intrinsics)?;
    let node_valid = patches
        .node_validity(depth.as_ref())
        .map_err(ModelError::Patches)?;
    Ok(ImageSide {
        tokens: tape.value(*tokens.last().expect("tokens")).clone(),
        fine: tape.value(fine).clone(),
        patches,
        depth,
        node_valid,
        ms: clock.elapsed().as_secs_f64() * 1e3,
    })
}

/// The [`PointSide`] of `graph`: the point encoder, and the decoder too when `decode`.
pub fn point_side(model: &Model, graph: PointGraph, decode: bool) -> Result<PointSide, ModelError> {
    let clock = Instant::now();
    let mut tape = Tape::inference();
    let encoding = model
        .point
        .encode(&mut tape, &model.weights, &graph)
        .map_err(engine)?;
    let fine = if decode {
        let (_, f_pcd) = model
            .point
            .decode(&mut tape, &model.weights, &graph, &encoding.stages)
            .map_err(engine)?;
        let unit = tape.l2_normalize(f_pcd, 1, 1e-12).map_err(engine)?;
        Some(tape.value(unit).clone())
    } else {
        None
    };
    let tokens = model
        .transformer
        .point_tokens(
            &mut tape,
            &model.weights,
            encoding.stages[3],
            &graph.points[3],
        )
        .map_err(engine)?;
    let patches = point_patches(model, &graph)?;
    Ok(PointSide {
        tokens: tape.value(*tokens.last().expect("tokens")).clone(),
        fine,
        patches,
        graph,
        ms: clock.elapsed().as_secs_f64() * 1e3,
    })
}

/// The coarse stage (§7.1) of one image side against one point side: the transformer from its
/// first cross-attention on, the patch pyramid and coarse matching, on an inference tape; the pairs [`forward_eval`] gives on
/// the same image and cloud (the same operations on the same values). Adds the time of each
/// part to `times`.
pub fn coarse_sides(
    model: &Model,
    image: &ImageSide,
    points: &PointSide,
    times: &mut ModuleTimes,
) -> Result<Vec<CoarsePair>, ModelError> {
    let mut tape = Tape::inference();
    let ti = tape.constant(image.tokens.clone());
    let tp = tape.constant(points.tokens.clone());
    let fused = fuse_tokens(&mut tape, model, ti, tp, times)?;
    let clock = Instant::now();
    let coarse = coarse_pairs(
        model,
        tape.value(fused.image_nodes),
        tape.value(fused.point_nodes),
        &image.node_valid,
        &points.patches,
    )?;
    times.head += clock.elapsed().as_secs_f64() * 1e3;
    Ok(coarse)
}

/// What matching one image side against one point side gives ([`match_sides`]).
pub struct SideMatches {
    pub coarse: Vec<CoarsePair>,
    pub fine: Vec<FineMatch>,
    pub correspondences: Vec<Correspondence>,
    /// The transformer, the patch pyramid and matching (the sides' own times are theirs).
    pub times: ModuleTimes,
}

/// [`coarse_sides`], then fine matching: the correspondences [`forward_eval`] gives on the same
/// image and cloud. The point side must be decoded.
pub fn match_sides(
    model: &Model,
    image: &ImageSide,
    points: &PointSide,
) -> Result<SideMatches, ModelError> {
    let fine_points = points.fine.as_ref().ok_or_else(|| {
        ModelError::Input("fine matching needs the decoded point side (F_pcd)".into())
    })?;
    let mut times = ModuleTimes::default();
    let coarse = coarse_sides(model, image, points, &mut times)?;
    let clock = Instant::now();
    let (fine, correspondences) = fine_correspondences(
        model,
        &coarse,
        &image.patches,
        &points.patches,
        &image.fine,
        fine_points,
        image.depth.as_ref(),
        &points.graph.points[0],
    )?;
    times.head += clock.elapsed().as_secs_f64() * 1e3;
    Ok(SideMatches {
        coarse,
        fine,
        correspondences,
        times,
    })
}
