//! The benchmark builder behind `matr prepare` (CONTRACTS.md, "Benchmark construction").
//!
//! Per sequence: fragments of 25 consecutive frames fused into the first frame's camera and
//! voxelised at 2.5 cm (the last incomplete run dropped); images every `image_stride` frames (by
//! default the first frame of every run); every image–fragment pair **of the same sequence** is
//! scored by its overlap and kept at ≥ `min_overlap`. Pairs across sequences of a scene are not
//! considered: 7-Scenes poses of different sequences share a scene frame, but the number of pairs
//! grows with the square of the scene size and the paper's counts do not say whether it did.
//!
//! The folder is built in a sibling `OUT.tmp-<pid>` and renamed onto `OUT` at the end, so an
//! interrupted run never leaves a partial `OUT` (at worst a stale `OUT.tmp-*`).

use super::colour::seven_scenes_zoom;
use super::metadata::{write_atomically, write_metadata, PairRecord};
use super::sequence::{Frame, Sequence};
use super::splits::{rgbd_v2_split, seven_scenes_split, Split};
use super::DataError;
use crate::geometry::camera::back_project;
use crate::geometry::search::dist2;
use crate::geometry::{grid_subsample, DepthImage, Intrinsics, PointIndex, Rigid, SearchError};
use crate::progress::Progress;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Which reader and which defaults.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DatasetKind {
    SevenScenes,
    RgbdV2,
}

impl DatasetKind {
    /// The paper's pair threshold: 0.5 for 7-Scenes, 0.3 for RGB-D Scenes V2.
    pub fn default_min_overlap(self) -> f64 {
        match self {
            DatasetKind::SevenScenes => 0.5,
            DatasetKind::RgbdV2 => 0.3,
        }
    }
}

/// Frames fused into one fragment.
pub const FRAMES_PER_FRAGMENT: usize = 25;
/// Voxel size of the fragments, metres.
pub const FRAGMENT_VOXEL: f32 = 0.025;
/// A pixel overlaps a fragment when a fragment point lies within this distance, metres.
pub const OVERLAP_RADIUS: f64 = 0.0375;

#[derive(Clone, Debug)]
pub struct PrepareOptions {
    pub dataset: DatasetKind,
    /// Take every N-th frame as an image; `None`: the first frame of every fragment run.
    pub image_stride: Option<usize>,
    pub min_overlap: f64,
    /// Apply the 7-Scenes 585/525 colour zoom.
    pub rescale_colour: bool,
    /// Replace an existing output folder.
    pub force: bool,
}

/// What was written.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PrepareSummary {
    pub sequences: usize,
    pub fragments: usize,
    pub images: usize,
    pub pairs_considered: usize,
    pub pairs: usize,
    pub pairs_per_split: BTreeMap<&'static str, usize>,
}

/// One fused fragment, in the camera frame of its first frame.
pub struct Fragment {
    /// Position of the run in its sequence (0, 1, …).
    pub index: usize,
    pub first_frame: u32,
    pub last_frame: u32,
    /// Camera-to-world pose of the first frame: the fragment frame.
    pub frame_to_world: Rigid,
    pub points: Vec<[f32; 3]>,
}

/// Reads a depth PNG and checks its size against the sequence's.
fn read_depth(frame: &Frame, size: Option<(u32, u32)>) -> Result<DepthImage, DataError> {
    let depth =
        DepthImage::read_png(&frame.depth).map_err(|e| DataError::about(&frame.depth, e))?;
    let found = (depth.width as u32, depth.height as u32);
    if let Some(expected) = size {
        if found != expected {
            return Err(DataError::SizeMismatch {
                path: frame.depth.clone(),
                expected,
                found,
            });
        }
    }
    Ok(depth)
}

/// Fuses frames `run` of `sequence` into a fragment (see the module doc).
pub fn fuse_fragment(
    sequence: &Sequence,
    index: usize,
    size: (u32, u32),
    progress: Option<&Progress>,
) -> Result<Fragment, DataError> {
    let run = &sequence.frames[index * FRAMES_PER_FRAGMENT..(index + 1) * FRAMES_PER_FRAGMENT];
    let frame_to_world = run[0].camera_to_world;
    let world_to_frame = frame_to_world.inverse();
    let per_frame = run
        .par_iter()
        .map(|frame| {
            let depth = read_depth(frame, Some(size))?;
            let to_fragment = world_to_frame.compose(&frame.camera_to_world);
            let points =
                to_fragment.apply_points(&back_project(&depth, &sequence.intrinsics).compact().0);
            if let Some(p) = progress {
                p.tick(1);
            }
            Ok(points)
        })
        .collect::<Result<Vec<_>, DataError>>()?;
    let fused: Vec<[f32; 3]> = per_frame.concat();
    let points = grid_subsample(&fused, FRAGMENT_VOXEL)
        .map_err(|e| DataError::format(&run[0].depth, format!("fragment fusion: {e}")))?;
    Ok(Fragment {
        index,
        first_frame: run[0].number,
        last_frame: run[FRAMES_PER_FRAGMENT - 1].number,
        frame_to_world,
        points,
    })
}

/// A fragment prepared for overlap queries: its k-d tree and a dilated occupancy grid.
pub struct FragmentIndex {
    pub tree: PointIndex,
    near: NearGrid,
}

impl FragmentIndex {
    pub fn new(points: &[[f32; 3]]) -> Result<Self, SearchError> {
        Ok(FragmentIndex {
            tree: PointIndex::new(points)?,
            near: NearGrid::new(points),
        })
    }
}

/// Cells of side slightly more than [`OVERLAP_RADIUS`] over the fragment's bounding box, each
/// flagged when it or one of its 26 neighbours holds a fragment point. A point within the radius
/// of a query differs from it by less than one cell per axis, so it lies in the query's cell or a
/// neighbour: an unflagged cell (or one outside the box) proves that no point is near.
struct NearGrid {
    origin: [f64; 3],
    dims: [usize; 3],
    flags: Vec<bool>,
}

/// Cells beyond which the grid is not built (a huge fragment then goes to the tree only).
const MAX_GRID_CELLS: usize = 1 << 26;

impl NearGrid {
    const CELL: f64 = OVERLAP_RADIUS * (1.0 + 1e-6);

    fn new(points: &[[f32; 3]]) -> NearGrid {
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                min[a] = min[a].min(p[a] as f64);
                max[a] = max[a].max(p[a] as f64);
            }
        }
        // Two cells of padding on each side: room for the dilation whatever the rounding.
        let origin = min.map(|m| m - 2.0 * Self::CELL);
        let dims: [usize; 3] =
            std::array::from_fn(|a| ((max[a] - origin[a]) / Self::CELL).floor() as usize + 3);
        let cells = dims.iter().product::<usize>();
        if points.is_empty() || cells > MAX_GRID_CELLS {
            return NearGrid {
                origin,
                dims: [0; 3],
                flags: Vec::new(),
            };
        }
        let mut flags = vec![false; cells];
        let mut grid = NearGrid {
            origin,
            dims,
            flags: Vec::new(),
        };
        for p in points {
            let c = grid.cell(p).expect("inside the padded box");
            for dz in 0..3 {
                for dy in 0..3 {
                    for dx in 0..3 {
                        flags[grid.flat([c[0] + dx - 1, c[1] + dy - 1, c[2] + dz - 1])] = true;
                    }
                }
            }
        }
        grid.flags = flags;
        grid
    }

    fn cell(&self, p: &[f32; 3]) -> Option<[usize; 3]> {
        let mut c = [0usize; 3];
        for a in 0..3 {
            let x = ((p[a] as f64 - self.origin[a]) / Self::CELL).floor();
            if !(x >= 0.0 && x < self.dims[a] as f64) {
                return None;
            }
            c[a] = x as usize;
        }
        Some(c)
    }

    fn flat(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    /// False only when no fragment point can lie within the radius of `q`.
    fn maybe_near(&self, q: &[f32; 3]) -> bool {
        if self.flags.is_empty() {
            return true;
        }
        self.cell(q).is_some_and(|c| self.flags[self.flat(c)])
    }
}

/// The valid-depth pixels of an image as camera-frame points, row-major, with their columns.
pub struct ImagePoints {
    pub points: Vec<[f32; 3]>,
    pub cols: Vec<u32>,
    pub width: usize,
}

impl ImagePoints {
    pub fn from_depth(depth: &DepthImage, k: &Intrinsics) -> ImagePoints {
        let (points, pixels) = back_project(depth, k).compact();
        ImagePoints {
            points,
            cols: pixels.iter().map(|p| p[1]).collect(),
            width: depth.width,
        }
    }
}

/// Fraction of the image's points within [`OVERLAP_RADIUS`] of a fragment point (inclusive, f64
/// distances of the f32 points, the rule of [`PointIndex`]), the points being moved into the
/// fragment frame by `image_to_fragment` first; 0 for an image without valid depth.
///
/// Exact, but most pixels need no tree query: neighbouring pixels are neighbours in 3D, so a
/// fragment point that made the pixel on the left or the one above a hit usually settles this one
/// too, and pixels far from the fragment are rejected by its occupancy grid. Only the rest ask
/// the k-d tree.
pub fn overlap(
    image: &ImagePoints,
    image_to_fragment: &Rigid,
    fragment: &FragmentIndex,
) -> Result<f64, SearchError> {
    if image.points.is_empty() {
        return Ok(0.0);
    }
    let hits = count_overlapping(
        image.points.iter().zip(&image.cols),
        image.width,
        image_to_fragment,
        fragment,
    )?;
    Ok(hits as f64 / image.points.len() as f64)
}

fn count_overlapping<'a>(
    pixels: impl Iterator<Item = (&'a [f32; 3], &'a u32)>,
    width: usize,
    image_to_fragment: &Rigid,
    fragment: &FragmentIndex,
) -> Result<usize, SearchError> {
    let r2 = OVERLAP_RADIUS * OVERLAP_RADIUS;
    let supports = fragment.tree.points();
    let near = |q: &[f32; 3], f: &Option<[f32; 3]>| f.is_some_and(|f| dist2(q, &f) <= r2);
    // The support that settled the last hit, and the last hit's support in every column.
    let mut left: Option<[f32; 3]> = None;
    let mut above: Vec<Option<[f32; 3]>> = vec![None; width];
    let mut hits = 0;
    for (p, &col) in pixels {
        let col = col as usize;
        let q = image_to_fragment.apply_f32(p);
        let support = if near(&q, &left) {
            left
        } else if near(&q, &above[col]) {
            above[col]
        } else if fragment.near.maybe_near(&q) {
            fragment
                .tree
                .some_within(&q, OVERLAP_RADIUS)?
                .map(|i| supports[i as usize])
        } else {
            None
        };
        if support.is_some() {
            hits += 1;
            left = support;
            above[col] = support;
        }
    }
    Ok(hits)
}

/// Every how many valid pixels the screening pass of [`screened_overlap`] tests.
const SCREEN_STEP: usize = 16;
/// A pair is screened out when its estimated overlap is this far below the threshold.
const SCREEN_MARGIN: f64 = 0.1;
/// Below this many valid pixels the screening pass is skipped (its estimate would be noisy).
const SCREEN_MIN_POINTS: usize = 20_000;

/// The overlap if it may reach `min_overlap`, else `None`. Speed-up of [`overlap`]: most pairs of
/// a sequence barely overlap, so they are first scored on every 16th valid pixel (a regular
/// subsample of a smooth depth map, whose estimate is far more accurate than the 0.1 margin) and
/// only the promising ones are scored exactly. Images with few valid pixels are scored exactly.
pub fn screened_overlap(
    image: &ImagePoints,
    image_to_fragment: &Rigid,
    fragment: &FragmentIndex,
    min_overlap: f64,
) -> Result<Option<f64>, SearchError> {
    let n = image.points.len();
    if n >= SCREEN_MIN_POINTS {
        let sample = image.points.iter().zip(&image.cols).step_by(SCREEN_STEP);
        let hits = count_overlapping(sample, image.width, image_to_fragment, fragment)?;
        if (hits as f64 / n.div_ceil(SCREEN_STEP) as f64) < min_overlap - SCREEN_MARGIN {
            return Ok(None);
        }
    }
    let value = overlap(image, image_to_fragment, fragment)?;
    Ok((value >= min_overlap && value > 0.0).then_some(value))
}

/// Frame indices (into `sequence.frames`) used as images.
fn image_indices(frame_count: usize, fragment_count: usize, stride: Option<usize>) -> Vec<usize> {
    match stride {
        Some(n) => (0..frame_count).step_by(n.max(1)).collect(),
        None => (0..fragment_count)
            .map(|i| i * FRAMES_PER_FRAGMENT)
            .collect(),
    }
}

/// Output folder layout, relative to OUT.
fn image_file(seq: &Sequence, frame: u32) -> String {
    format!("{}/{}/frame-{frame:06}.color.png", seq.scene, seq.name)
}
fn depth_file(seq: &Sequence, frame: u32) -> String {
    format!("{}/{}/frame-{frame:06}.depth.png", seq.scene, seq.name)
}
fn cloud_file(seq: &Sequence, fragment: &Fragment) -> String {
    format!(
        "{}/{}/cloud-{:06}-{:06}.npy",
        seq.scene, seq.name, fragment.first_frame, fragment.last_frame
    )
}

fn split_of(dataset: DatasetKind, seq: &Sequence, fragment_index: usize) -> Split {
    match dataset {
        DatasetKind::SevenScenes => seven_scenes_split(&seq.scene, &seq.name, fragment_index),
        DatasetKind::RgbdV2 => rgbd_v2_split(&seq.scene),
    }
}

/// Reads, zooms and writes the image of `frame`, and copies its depth.
fn write_image(
    seq: &Sequence,
    frame: &Frame,
    size: (u32, u32),
    options: &PrepareOptions,
    tmp: &Path,
) -> Result<(), DataError> {
    let colour = image::open(&frame.colour)
        .map_err(|e| DataError::format(&frame.colour, format!("cannot read image: {e}")))?
        .to_rgb8();
    if colour.dimensions() != size {
        return Err(DataError::SizeMismatch {
            path: frame.colour.clone(),
            expected: size,
            found: colour.dimensions(),
        });
    }
    let colour = if options.rescale_colour {
        seven_scenes_zoom(&colour, seq.intrinsics.cx, seq.intrinsics.cy)
    } else {
        colour
    };
    let image_path = tmp.join(image_file(seq, frame.number));
    colour
        .save(&image_path)
        .map_err(|e| DataError::format(&image_path, format!("cannot write: {e}")))?;
    let depth_path = tmp.join(depth_file(seq, frame.number));
    // The depth was decoded and checked (16-bit, right size) when its overlaps were computed.
    std::fs::copy(&frame.depth, &depth_path).map_err(|e| DataError::io(&depth_path, e))?;
    Ok(())
}

fn write_npy(path: &Path, points: &[[f32; 3]]) -> Result<(), DataError> {
    crate::geometry::cloud_io::write_npy(path, points).map_err(|e| DataError::about(path, e))
}

/// The pairs of one sequence, its fragments written under `tmp`.
fn prepare_sequence(
    seq: &Sequence,
    options: &PrepareOptions,
    tmp: &Path,
    summary: &mut PrepareSummary,
) -> Result<Vec<(Split, PairRecord)>, DataError> {
    let fragment_count = seq.frames.len() / FRAMES_PER_FRAGMENT;
    if fragment_count == 0 {
        return Err(DataError::Empty {
            path: seq.dir.clone(),
            what: format!(
                "{} frames, fewer than the {FRAMES_PER_FRAGMENT} of one fragment",
                seq.frames.len()
            ),
        });
    }
    let first = &seq.frames[0];
    let size = {
        let d = read_depth(first, None)?;
        (d.width as u32, d.height as u32)
    };
    let label = format!("{}/{} frames", seq.scene, seq.name);
    let progress = Progress::new(label, fragment_count * FRAMES_PER_FRAGMENT);
    let fragments = (0..fragment_count)
        .into_par_iter()
        .map(|i| fuse_fragment(seq, i, size, Some(&progress)))
        .collect::<Result<Vec<_>, _>>()?;
    progress.finish();
    let indexes = fragments
        .par_iter()
        .map(|f| {
            FragmentIndex::new(&f.points).map_err(|e| {
                DataError::format(
                    &seq.frames[f.index * FRAMES_PER_FRAGMENT].depth,
                    format!("fragment {}: {e}", f.first_frame),
                )
            })
        })
        .collect::<Result<Vec<_>, _>>()?;

    let images = image_indices(seq.frames.len(), fragment_count, options.image_stride);
    let progress = Progress::new(
        format!("{}/{} pairs", seq.scene, seq.name),
        images.len() * fragment_count,
    );
    std::fs::create_dir_all(tmp.join(&seq.scene).join(&seq.name))
        .map_err(|e| DataError::io(&tmp.join(&seq.scene), e))?;
    let per_image = images
        .par_iter()
        .map(|&i| {
            let frame = &seq.frames[i];
            let depth = read_depth(frame, Some(size))?;
            let points = ImagePoints::from_depth(&depth, &seq.intrinsics);
            let world_to_camera = frame.camera_to_world.inverse();
            let mut pairs = Vec::new();
            for (fragment, index) in fragments.iter().zip(&indexes) {
                let cloud_to_image = world_to_camera.compose(&fragment.frame_to_world);
                let screened = screened_overlap(
                    &points,
                    &cloud_to_image.inverse(),
                    index,
                    options.min_overlap,
                )
                .map_err(|e| {
                    DataError::format(
                        &frame.depth,
                        format!("overlap with fragment {}: {e}", fragment.first_frame),
                    )
                })?;
                if let Some(value) = screened {
                    pairs.push((fragment.index, cloud_to_image, value));
                }
                progress.tick(1);
            }
            if !pairs.is_empty() {
                write_image(seq, frame, size, options, tmp)?;
            }
            Ok((frame, pairs))
        })
        .collect::<Result<Vec<_>, DataError>>()?;
    progress.finish();

    let mut used = vec![false; fragment_count];
    let mut records = Vec::new();
    for (frame, pairs) in &per_image {
        for &(fragment_index, cloud_to_image, value) in pairs {
            let fragment = &fragments[fragment_index];
            used[fragment_index] = true;
            let record = PairRecord {
                id: PairRecord::make_id(&seq.scene, &seq.name, frame.number, fragment.first_frame),
                scene: seq.scene.clone(),
                sequence: seq.name.clone(),
                image_frame: frame.number,
                fragment_first_frame: fragment.first_frame,
                fragment_last_frame: fragment.last_frame,
                image: image_file(seq, frame.number),
                depth: depth_file(seq, frame.number),
                cloud: cloud_file(seq, fragment),
                intrinsics: seq.intrinsics.to_array(),
                cloud_to_image: cloud_to_image.to_rows(),
                overlap: value,
            };
            records.push((split_of(options.dataset, seq, fragment_index), record));
        }
    }
    fragments
        .par_iter()
        .filter(|f| used[f.index])
        .try_for_each(|f| write_npy(&tmp.join(cloud_file(seq, f)), &f.points))?;
    summary.sequences += 1;
    summary.fragments += fragment_count;
    summary.images += per_image.iter().filter(|(_, p)| !p.is_empty()).count();
    summary.pairs_considered += images.len() * fragment_count;
    Ok(records)
}

/// `OUT.<suffix>-<pid>`, a sibling of `out`.
fn sibling(out: &Path, suffix: &str) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_owned();
    name.push(format!(".{suffix}-{}", std::process::id()));
    out.with_file_name(name)
}

/// Builds the prepared folder `out` from `sequences` (see the module doc and CONTRACTS.md).
pub fn prepare(
    sequences: &[Sequence],
    out: &Path,
    options: &PrepareOptions,
) -> Result<PrepareSummary, DataError> {
    if out.exists() && !options.force {
        return Err(DataError::OutputExists {
            path: out.to_path_buf(),
        });
    }
    if !(0.0..=1.0).contains(&options.min_overlap) {
        return Err(DataError::format(
            out,
            format!("--min-overlap {} is not in [0, 1]", options.min_overlap),
        ));
    }
    let tmp = sibling(out, "tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    let result = build(sequences, out, &tmp, options);
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

fn build(
    sequences: &[Sequence],
    out: &Path,
    tmp: &Path,
    options: &PrepareOptions,
) -> Result<PrepareSummary, DataError> {
    let mut summary = PrepareSummary::default();
    let mut records = Vec::new();
    for seq in sequences {
        records.extend(prepare_sequence(seq, options, tmp, &mut summary)?);
    }
    records.sort_by(|a, b| a.1.id.cmp(&b.1.id));
    let splits_dir = tmp.join("splits");
    std::fs::create_dir_all(&splits_dir).map_err(|e| DataError::io(&splits_dir, e))?;
    for split in Split::ALL {
        let ids: String = records
            .iter()
            .filter(|(s, _)| *s == split)
            .map(|(_, r)| format!("{}\n", r.id))
            .collect();
        let count = ids.lines().count();
        summary.pairs_per_split.insert(split.name(), count);
        write_atomically(
            &splits_dir.join(format!("{}.txt", split.name())),
            ids.as_bytes(),
        )?;
    }
    let records: Vec<PairRecord> = records.into_iter().map(|(_, r)| r).collect();
    summary.pairs = records.len();
    write_metadata(&tmp.join("metadata.jsonl"), &records)?;

    if out.exists() {
        // --force: move the old folder aside first, so a failure here still leaves one complete folder.
        let old = sibling(out, "old");
        std::fs::rename(out, &old).map_err(|e| DataError::io(out, e))?;
        std::fs::rename(tmp, out).map_err(|e| DataError::io(out, e))?;
        std::fs::remove_dir_all(&old).map_err(|e| DataError::io(&old, e))?;
    } else {
        std::fs::rename(tmp, out).map_err(|e| DataError::io(out, e))?;
    }
    Ok(summary)
}
