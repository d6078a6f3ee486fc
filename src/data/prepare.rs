//! The benchmark builder behind `matr prepare` (docs/method/14-dataset-preparation.md §14.3).
//!
//! Per sequence: fragments of 25 consecutive frames fused into the first frame's camera and
//! voxelised at 2.5 cm (the last incomplete run dropped); images every `image_stride` frames (by
//! default the first frame of every run); every image–fragment pair **of the same sequence** is
//! scored by its overlap and kept at ≥ `min_overlap`. Pairs across sequences of a scene are not
//! considered: 7-Scenes poses of different sequences share a scene frame, but the number of pairs
//! grows with the square of the scene size and the paper's counts do not say whether it did.
//!
//! Depth PNGs in other units than millimetres (TUM RGB-D: metres × 5000) are converted to
//! millimetres when read, value·1000/scale rounded (0 stays invalid), so fragments, overlaps and
//! the written `depth` files all see the same millimetre depth.
//!
//! The folder is built in a sibling `OUT.tmp-<pid>` and renamed onto `OUT` at the end, so an
//! interrupted run never leaves a partial `OUT` (at worst a stale `OUT.tmp-*`).

use super::colour::seven_scenes_zoom;
use super::metadata::{write_atomically, write_metadata, PairRecord};
use super::sequence::{Frame, Sequence, MILLIMETRES};
use super::splits::{rgbd_v2_split, seven_scenes_split, tum_split, Split};
use super::DataError;
use crate::geometry::camera::{back_project, depth_is_valid};
use crate::geometry::search::dist2;
use crate::geometry::{
    grid_subsample, DepthImage, GridError, Intrinsics, PointIndex, Rigid, SearchError,
};
use crate::progress::Progress;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Which reader and which defaults.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DatasetKind {
    SevenScenes,
    RgbdV2,
    Tum,
}

impl DatasetKind {
    /// The paper's pair threshold: 0.5 for 7-Scenes, 0.3 for RGB-D Scenes V2; TUM RGB-D (Kinect
    /// v1 indoors, like 7-Scenes) takes 7-Scenes'.
    pub fn default_min_overlap(self) -> f64 {
        match self {
            DatasetKind::SevenScenes | DatasetKind::Tum => 0.5,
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

/// Reads a depth PNG in millimetres (converted from `depth_scale` units per metre) and checks its
/// size against the sequence's.
fn read_depth(
    frame: &Frame,
    size: Option<(u32, u32)>,
    depth_scale: f64,
) -> Result<DepthImage, DataError> {
    let mut depth =
        DepthImage::read_png(&frame.depth).map_err(|e| DataError::about(&frame.depth, e))?;
    to_millimetres(&mut depth.mm, depth_scale);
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

/// Converts depth values from `depth_scale` units per metre to millimetres, rounded; values past
/// the 16-bit range saturate to 65535, which is invalid (and beyond 6 m) anyway.
pub fn to_millimetres(values: &mut [u16], depth_scale: f64) {
    if depth_scale == MILLIMETRES {
        return;
    }
    let factor = MILLIMETRES / depth_scale;
    for v in values {
        *v = (*v as f64 * factor).round().min(u16::MAX as f64) as u16;
    }
}

/// The valid points of `back_project(depth, k).compact()` moved by `to_fragment`, in one pass
/// without the full-frame buffers (the same arithmetic, so the same bits).
fn moved_valid_points(depth: &DepthImage, k: &Intrinsics, to_fragment: &Rigid) -> Vec<[f32; 3]> {
    let mut points = Vec::with_capacity(depth.mm.len());
    for (i, &mm) in depth.mm.iter().enumerate() {
        if depth_is_valid(mm) {
            let (row, col) = (i / depth.width, i % depth.width);
            let p = k.unproject(row as f64, col as f64, mm as f64 / 1000.0);
            points.push(to_fragment.apply_f32(&[p[0] as f32, p[1] as f32, p[2] as f32]));
        }
    }
    points
}

/// Fuses depth views (depth in mm, camera-to-world pose) into one cloud in the first view's
/// camera frame: every valid pixel back-projected and moved there, then voxelised at
/// [`FRAGMENT_VOXEL`]. [`fuse_fragment`] uses it on a run read from disk, `matr demo` on frames
/// rendered in memory. An empty `views` gives an empty cloud.
pub fn fuse_views(
    views: &[(DepthImage, Rigid)],
    k: &Intrinsics,
) -> Result<Vec<[f32; 3]>, GridError> {
    let Some((_, first_to_world)) = views.first() else {
        return Ok(Vec::new());
    };
    let world_to_first = first_to_world.inverse();
    let per_view: Vec<Vec<[f32; 3]>> = views
        .par_iter()
        .map(|(depth, camera_to_world)| {
            moved_valid_points(depth, k, &world_to_first.compose(camera_to_world))
        })
        .collect();
    grid_subsample(&per_view.concat(), FRAGMENT_VOXEL)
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
    let views = run
        .par_iter()
        .map(|frame| {
            let depth = read_depth(frame, Some(size), sequence.depth_scale)?;
            if let Some(p) = progress {
                p.tick(1);
            }
            Ok((depth, frame.camera_to_world))
        })
        .collect::<Result<Vec<_>, DataError>>()?;
    let points = fuse_views(&views, &sequence.intrinsics)
        .map_err(|e| DataError::format(&run[0].depth, format!("fragment fusion: {e}")))?;
    Ok(Fragment {
        index,
        first_frame: run[0].number,
        last_frame: run[FRAMES_PER_FRAGMENT - 1].number,
        frame_to_world,
        points,
    })
}

/// A fragment prepared for overlap queries: a cell grid over its points, or (for a fragment too
/// large for the grid) a k-d tree.
pub struct FragmentIndex {
    lookup: Lookup,
}

enum Lookup {
    Cells(NearGrid),
    Tree(PointIndex),
}

impl FragmentIndex {
    pub fn new(points: &[[f32; 3]]) -> Result<Self, SearchError> {
        if points.is_empty() {
            return Err(SearchError::NoSupports);
        }
        if let Some(index) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
            return Err(SearchError::NonFiniteSupport { index });
        }
        let lookup = match NearGrid::new(points) {
            Some(grid) => Lookup::Cells(grid),
            None => Lookup::Tree(PointIndex::new(points)?),
        };
        Ok(FragmentIndex { lookup })
    }

    /// Some fragment point within [`OVERLAP_RADIUS`] of `q` (inclusive, [`dist2`]), which one
    /// unspecified.
    fn some_near(&self, q: &[f32; 3]) -> Result<Option<[f32; 3]>, SearchError> {
        match &self.lookup {
            Lookup::Cells(grid) => Ok(grid.some_near(q)),
            Lookup::Tree(tree) => Ok(tree
                .some_within(q, OVERLAP_RADIUS)?
                .map(|i| tree.points()[i as usize])),
        }
    }
}

/// The fragment's points bucketed into cells of side slightly more than [`OVERLAP_RADIUS`] over
/// its bounding box. A point within the radius of a query differs from it by less than one cell
/// per axis, so it lies in the query's cell or one of the 26 neighbours: scanning those 27 cells
/// is an exact radius test, much cheaper than a k-d tree query at this small radius. Each cell
/// is also flagged when it or a neighbour holds a point, so most far queries stop at one lookup.
struct NearGrid {
    origin: [f64; 3],
    dims: [usize; 3],
    near: Vec<bool>,
    /// The points of cell `c` are `points[starts[c]..starts[c + 1]]` (cells in flat order).
    starts: Vec<u32>,
    points: Vec<[f32; 3]>,
}

/// Cells beyond which the grid is not built (a huge fragment then goes to the k-d tree).
const MAX_GRID_CELLS: usize = 1 << 24;

impl NearGrid {
    const CELL: f64 = OVERLAP_RADIUS * (1.0 + 1e-6);
    /// Multiplying is cheaper than dividing; rounding only blurs cell borders by an ulp, far
    /// inside the 1e-6 margin of [`Self::CELL`] over the radius.
    const PER_CELL: f64 = 1.0 / Self::CELL;

    /// `None` when the grid would exceed [`MAX_GRID_CELLS`]. `points` are finite and non-empty.
    fn new(points: &[[f32; 3]]) -> Option<NearGrid> {
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                min[a] = min[a].min(p[a] as f64);
                max[a] = max[a].max(p[a] as f64);
            }
        }
        // Padding: every point's cell is ≥ 2 and ≤ dims − 4 per axis whatever the rounding, so
        // the flagged cells (a point's 27) and their own neighbours all exist.
        let origin = min.map(|m| m - 3.0 * Self::CELL);
        let dims: [usize; 3] =
            std::array::from_fn(|a| ((max[a] - origin[a]) * Self::PER_CELL) as usize + 4);
        let cells = dims.iter().product::<usize>();
        if cells > MAX_GRID_CELLS || points.len() >= u32::MAX as usize {
            return None;
        }
        let mut grid = NearGrid {
            origin,
            dims,
            near: vec![false; cells],
            starts: vec![0; cells + 1],
            points: vec![[0.0; 3]; points.len()],
        };
        let flat: Vec<usize> = points
            .iter()
            .map(|p| grid.flat(grid.cell(p).expect("inside the padded box")))
            .collect();
        // Counting sort by cell.
        for &c in &flat {
            grid.starts[c + 1] += 1;
        }
        for c in 0..cells {
            grid.starts[c + 1] += grid.starts[c];
        }
        let mut next = grid.starts.clone();
        for (p, &c) in points.iter().zip(&flat) {
            grid.points[next[c] as usize] = *p;
            next[c] += 1;
        }
        let row = dims[0];
        let slab = dims[0] * dims[1];
        for &c in &flat {
            for dz in [-1isize, 0, 1] {
                for dy in [-1isize, 0, 1] {
                    let centre = c.wrapping_add_signed(dz * slab as isize + dy * row as isize);
                    grid.near[centre - 1..=centre + 1].fill(true);
                }
            }
        }
        Some(grid)
    }

    fn cell(&self, p: &[f32; 3]) -> Option<[usize; 3]> {
        let mut c = [0usize; 3];
        for a in 0..3 {
            let x = (p[a] as f64 - self.origin[a]) * Self::PER_CELL;
            if !(x >= 0.0 && x < self.dims[a] as f64) {
                return None;
            }
            // x ≥ 0, so truncation is the floor.
            c[a] = x as usize;
        }
        Some(c)
    }

    fn flat(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    fn some_near(&self, q: &[f32; 3]) -> Option<[f32; 3]> {
        let r2 = OVERLAP_RADIUS * OVERLAP_RADIUS;
        let c = self.cell(q)?;
        let centre = self.flat(c);
        if !self.near[centre] {
            return None;
        }
        // A flagged cell is not on the padding's outer layer, so all its neighbours exist. Each
        // (dy, dz) row of three cells is one contiguous run of points; the query's own row first,
        // where a hit is likeliest.
        let (row, slab) = (
            self.dims[0] as isize,
            (self.dims[0] * self.dims[1]) as isize,
        );
        const ROWS: [(isize, isize); 9] = [
            (0, 0),
            (-1, 0),
            (1, 0),
            (0, -1),
            (0, 1),
            (-1, -1),
            (1, -1),
            (-1, 1),
            (1, 1),
        ];
        ROWS.iter().find_map(|&(dy, dz)| {
            let mid = centre.wrapping_add_signed(dz * slab + dy * row);
            let run = self.starts[mid - 1] as usize..self.starts[mid + 2] as usize;
            self.points[run].iter().find(|p| dist2(q, p) <= r2).copied()
        })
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
/// too. Only the rest ask the fragment's cell grid.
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
        } else {
            fragment.some_near(&q)?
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
pub const SCREEN_MIN_POINTS: usize = 20_000;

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
    if screened_out(image, image_to_fragment, fragment, min_overlap)? {
        return Ok(None);
    }
    let value = overlap(image, image_to_fragment, fragment)?;
    Ok((value >= min_overlap && value > 0.0).then_some(value))
}

/// Whether [`screened_overlap`]'s screening pass drops the pair without an exact score: the image
/// has at least [`SCREEN_MIN_POINTS`] valid pixels and the estimate from every 16th of them is
/// more than the margin below `min_overlap`. Public so that tests can check the shortcut alone.
pub fn screened_out(
    image: &ImagePoints,
    image_to_fragment: &Rigid,
    fragment: &FragmentIndex,
    min_overlap: f64,
) -> Result<bool, SearchError> {
    let n = image.points.len();
    if n < SCREEN_MIN_POINTS {
        return Ok(false);
    }
    let sample = image.points.iter().zip(&image.cols).step_by(SCREEN_STEP);
    let hits = count_overlapping(sample, image.width, image_to_fragment, fragment)?;
    Ok((hits as f64 / n.div_ceil(SCREEN_STEP) as f64) < min_overlap - SCREEN_MARGIN)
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
        DatasetKind::Tum => tum_split(fragment_index),
    }
}

/// Reads, zooms and writes the image of `frame`, and writes its depth (`depth`, in millimetres).
fn write_image(
    seq: &Sequence,
    frame: &Frame,
    depth: &DepthImage,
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
        seven_scenes_zoom(&colour, seq.intrinsics.cx(), seq.intrinsics.cy())
    } else {
        colour
    };
    let image_path = tmp.join(image_file(seq, frame.number));
    colour
        .save(&image_path)
        .map_err(|e| DataError::format(&image_path, format!("cannot write: {e}")))?;
    let depth_path = tmp.join(depth_file(seq, frame.number));
    if seq.depth_scale == MILLIMETRES {
        // The depth was decoded and checked (16-bit, right size) when its overlaps were computed;
        // a copy keeps the file byte for byte.
        std::fs::copy(&frame.depth, &depth_path).map_err(|e| DataError::io(&depth_path, e))?;
    } else {
        depth
            .write_png(&depth_path)
            .map_err(|e| DataError::about(&depth_path, e))?;
    }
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
        let d = read_depth(first, None, seq.depth_scale)?;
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
            let depth = read_depth(frame, Some(size), seq.depth_scale)?;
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
                write_image(seq, frame, &depth, size, options, tmp)?;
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
            let run = &seq.frames[fragment_index * FRAMES_PER_FRAGMENT..];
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
                image_timestamp: frame.timestamp,
                fragment_first_timestamp: run[0].timestamp,
                fragment_last_timestamp: run[FRAMES_PER_FRAGMENT - 1].timestamp,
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

/// Builds the prepared folder `out` from `sequences` (see the module doc and docs/conventions.md).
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
        return Err(DataError::InvalidOption {
            name: "min_overlap",
            problem: format!("{} is not in [0, 1]", options.min_overlap),
        });
    }
    if options.rescale_colour {
        refuse_zoom_of_registered_colour(sequences)?;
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

/// A scene written by `matr synth` has its colour registered to its depth: the 7-Scenes zoom
/// would shift every pixel's label by up to about 40 px at the borders, silently.
pub(crate) fn refuse_zoom_of_registered_colour(sequences: &[Sequence]) -> Result<(), DataError> {
    let marker = sequences
        .iter()
        .filter_map(|seq| seq.dir.parent())
        .map(|scene| scene.join(crate::synth::REGISTERED_COLOUR_MARKER))
        .find(|marker| marker.exists());
    match marker {
        Some(marker) => Err(DataError::format(
            &marker,
            "this scene was generated by `matr synth`, whose colour is registered to its depth: \
             pass --no-rescale (the 7-Scenes 585/525 colour zoom would misplace every label)",
        )),
        None => Ok(()),
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// Image points scattered around `fragment`'s points at distances straddling the radius.
    fn queries_around(fragment: &[[f32; 3]], rng: &mut SplitMix64) -> ImagePoints {
        let points: Vec<[f32; 3]> = (0..4000)
            .map(|i| {
                let f = fragment[i % fragment.len()];
                let dir: [f64; 3] = std::array::from_fn(|_| rng.range(-1.0, 1.0));
                let norm = dir.iter().map(|d| d * d).sum::<f64>().sqrt().max(1e-9);
                let d = rng.range(0.0, 2.0 * OVERLAP_RADIUS);
                std::array::from_fn(|a| (f[a] as f64 + dir[a] / norm * d) as f32)
            })
            .collect();
        ImagePoints {
            cols: (0..points.len() as u32).map(|i| i % 64).collect(),
            width: 64,
            points,
        }
    }

    fn brute_force_overlap(image: &ImagePoints, fragment: &[[f32; 3]]) -> f64 {
        let r2 = OVERLAP_RADIUS * OVERLAP_RADIUS;
        let hits = image
            .points
            .iter()
            .filter(|q| fragment.iter().any(|f| dist2(q, f) <= r2))
            .count();
        hits as f64 / image.points.len() as f64
    }

    #[test]
    fn overlap_equals_brute_force_with_the_grid_and_the_tree() {
        let mut rng = SplitMix64::new(11);
        // A surface-like patch on a 2.5 cm lattice, jittered.
        let patch: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                let (x, y) = ((i % 20) as f64 * 0.025, (i / 20) as f64 * 0.025);
                [x, y, 0.3 * x + rng.range(-0.01, 0.01)].map(|c| (c + 1.0) as f32)
            })
            .collect();
        // A point 100 m away makes the grid too large: that fragment goes to the k-d tree.
        let mut spread = patch.clone();
        spread.push([101.0, -99.0, 100.0]);
        for fragment in [&patch, &spread] {
            let index = FragmentIndex::new(fragment).unwrap();
            let is_grid = matches!(index.lookup, Lookup::Cells(_));
            assert_eq!(is_grid, fragment.len() == patch.len());
            let image = queries_around(&patch, &mut rng);
            let expected = brute_force_overlap(&image, fragment);
            assert!((0.3..0.9).contains(&expected), "{expected}");
            let found = overlap(&image, &Rigid::identity(), &index).unwrap();
            assert_eq!(found, expected, "grid: {is_grid}");
        }
    }

    #[test]
    fn moved_valid_points_equal_back_project_compact_apply() {
        let (width, height) = (37, 23);
        // Valid depths, zeros, the 65535 marker and out-of-range values, pseudo-randomly mixed.
        let mm: Vec<u16> = (0..width * height)
            .map(|i| match (i * 7919) % 11 {
                0 => 0,
                1 => u16::MAX,
                2 => 60_000,
                r => 400 + (r as u16) * 317 + (i as u16 % 13),
            })
            .collect();
        let depth = DepthImage::new(width, height, mm).unwrap();
        let k = Intrinsics::from_array([585.0, 585.0, 18.3, 11.7]).unwrap();
        let pose = Rigid::from_rows(&[
            [0.36, 0.48, -0.8, 0.1],
            [-0.8, 0.6, 0.0, -2.3],
            [0.48, 0.64, 0.6, 0.7],
            [0.0, 0.0, 0.0, 1.0],
        ])
        .unwrap();
        let expected = pose.apply_points(&back_project(&depth, &k).compact().0);
        assert!(expected.len() > width * height / 2);
        assert_eq!(moved_valid_points(&depth, &k, &pose), expected);
    }
}
