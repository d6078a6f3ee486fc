//! TUM RGB-D sequences (Sturm et al., IROS 2012), read into the [`Sequence`] of the other readers.
//!
//! The dataset's layout and conventions, as read here:
//! - `rgb.txt`, `depth.txt`: `timestamp filename` per line, seconds and a path relative to the
//!   sequence folder; `#` starts a comment line, blank lines are ignored. Timestamps must be
//!   strictly increasing (an unsorted or duplicated listing is an error, not silently reordered).
//! - `groundtruth.txt`: `timestamp tx ty tz qx qy qz qw`, the colour camera's optical frame in
//!   the motion-capture world (camera-to-world), metres, strictly increasing timestamps.
//! - Depth PNGs: uint16, metres × 5000 ([`TUM_DEPTH_SCALE`]), 0 invalid, already registered to
//!   the colour image, so colour is used as it is (no zoom).
//!
//! **Association.** Colour and depth are paired as the dataset's own `associate.py` pairs them:
//! every (colour, depth) pair less than [`MAX_ASSOCIATION_GAP`] apart is a candidate, candidates
//! are taken by increasing time difference (ties by colour, then depth timestamp) and each
//! frame is used at most once. An `associations.txt` in the sequence folder
//! (`t_colour colour_file t_depth depth_file`, the output of `associate.py`) replaces this when
//! present. Its colour and depth columns are told apart by the files: when the first listed
//! "colour" file is a 16-bit grey PNG and the first "depth" file is not, the columns were
//! written depth first (ICL-NUIM's `associations.txt`) and are swapped
//! ([`TumSequence::associations_swapped`]).
//!
//! **Poses.** The pose of a frame is the ground truth at its colour timestamp t, interpolated
//! between the samples around t: translation linearly, rotation by slerp (the shorter way).
//! A frame whose nearest sample is more than [`MAX_GROUND_TRUTH_GAP`] away is dropped and counted;
//! so is one outside the ground truth's time span: an extrapolated pose would be a guess.
//!
//! **Frames** are numbered 0, 1, … by their rank in time among the kept frames; each keeps its
//! TUM timestamp ([`Frame::timestamp`]). A sequence is its own scene (the dataset has no level
//! above sequences, and each sequence's ground truth has its own world frame).
//!
//! **Intrinsics**, by priority: given by the caller (`--intrinsics`); a `camera-intrinsics.txt`
//! in the sequence folder or its parent; else [`TUM_DEFAULT_INTRINSICS`]. Given intrinsics may
//! have a negative focal length (ICL-NUIM's published fy = −480: image rows run against the
//! poses' y axis); the poses are then converted to the standard camera by
//! [`super::sequence::AxisMirror::apply`].
//!
//! The ground-truth file is `groundtruth.txt` unless the caller names another (ICL-NUIM's
//! `livingRoom2.gt.freiburg`, the same format).

use super::sequence::{
    file_name, intrinsics_file, list_dir, read_intrinsics, standard_camera, AxisMirror, Frame,
    Sequence,
};
use super::DataError;
use crate::geometry::{Intrinsics, Rigid};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::fmt;
use std::path::{Path, PathBuf};

/// Depth PNG units per metre of the Kinect sequences of TUM RGB-D.
pub const TUM_DEPTH_SCALE: f64 = 5000.0;

/// Intrinsics used when neither the caller nor a file gives them: the dataset's recommended
/// default for its registered depth, `[fx, fy, cx, cy]` = 525, 525, 319.5, 239.5, without
/// undistortion. The depth of TUM RGB-D was registered to colour by the sensor driver's factory
/// calibration, for which the dataset recommends these values, rather than the per-camera
/// calibration it publishes (freiburg1: 517.3, 516.5, 318.6, 255.3 with distortion), which the
/// registered depth does not follow.
pub const TUM_DEFAULT_INTRINSICS: [f64; 4] = [525.0, 525.0, 319.5, 239.5];

/// Colour and depth further apart than this (seconds) are not associated (`associate.py`'s
/// default `--max_difference`); the test is strict, as there.
pub const MAX_ASSOCIATION_GAP: f64 = 0.02;

/// A frame is dropped when no ground-truth sample lies within this many seconds of it.
pub const MAX_GROUND_TRUTH_GAP: f64 = 0.05;

/// File names of a TUM RGB-D sequence folder.
pub const COLOUR_LISTING: &str = "rgb.txt";
pub const DEPTH_LISTING: &str = "depth.txt";
pub const GROUND_TRUTH: &str = "groundtruth.txt";
pub const ASSOCIATIONS: &str = "associations.txt";

/// How to read TUM sequences.
#[derive(Clone, Debug)]
pub struct TumOptions {
    /// Intrinsics `[fx, fy, cx, cy]` for every sequence, overriding files and the default; a
    /// focal length may be negative (see the module doc).
    pub intrinsics: Option<[f64; 4]>,
    /// Depth PNG units per metre.
    pub depth_scale: f64,
    /// The ground-truth file's name in each sequence folder.
    pub ground_truth: String,
}

impl Default for TumOptions {
    fn default() -> Self {
        TumOptions {
            intrinsics: None,
            depth_scale: TUM_DEPTH_SCALE,
            ground_truth: GROUND_TRUTH.to_string(),
        }
    }
}

/// Where a sequence's intrinsics came from.
#[derive(Clone, Debug, PartialEq)]
pub enum IntrinsicsSource {
    /// Given by the caller (`--intrinsics`).
    Given,
    /// Read from this `camera-intrinsics.txt`.
    File(PathBuf),
    /// [`TUM_DEFAULT_INTRINSICS`].
    Default,
}

impl fmt::Display for IntrinsicsSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IntrinsicsSource::Given => write!(f, "from --intrinsics"),
            IntrinsicsSource::File(path) => write!(f, "from {}", path.display()),
            IntrinsicsSource::Default => write!(
                f,
                "the TUM RGB-D default for registered depth, no undistortion"
            ),
        }
    }
}

/// A TUM sequence and how its frames were found.
#[derive(Clone, Debug)]
pub struct TumSequence {
    pub sequence: Sequence,
    pub intrinsics_source: IntrinsicsSource,
    /// Colour and depth images listed (both counts are the associations' when `associations.txt`
    /// was read).
    pub colour_listed: usize,
    pub depth_listed: usize,
    /// Colour–depth pairs, before the ground-truth test.
    pub associated: usize,
    /// Whether the pairs came from `associations.txt` rather than the timestamp association.
    pub from_associations_file: bool,
    /// Associated frames dropped for want of ground truth within [`MAX_GROUND_TRUTH_GAP`].
    pub dropped: usize,
    /// Whether `associations.txt` listed depth first (its columns were swapped).
    pub associations_swapped: bool,
    /// The axes a negative focal length of the given intrinsics mirrored.
    pub mirror: AxisMirror,
}

/// One line of a listing: a timestamp and a file, with the line it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Stamped {
    pub time: f64,
    pub file: String,
    /// 1-based line number in the listing.
    pub line: usize,
}

/// The non-comment, non-blank lines of a listing with their 1-based numbers, split on whitespace.
/// A missing file is reported as a missing part of the sequence.
fn data_lines(path: &Path) -> Result<Vec<(usize, Vec<String>)>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            DataError::format(
                path,
                format!(
                    "missing (a TUM RGB-D sequence needs {COLOUR_LISTING}, {DEPTH_LISTING} and \
                     {GROUND_TRUTH}, or {ASSOCIATIONS} and {GROUND_TRUTH})"
                ),
            )
        } else {
            DataError::io(path, e)
        }
    })?;
    Ok(text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
        .map(|(n, l)| (n, l.split_whitespace().map(String::from).collect()))
        .collect())
}

fn parse_time(token: &str, path: &Path, line: usize) -> Result<f64, DataError> {
    token
        .parse::<f64>()
        .ok()
        .filter(|t| t.is_finite())
        .ok_or_else(|| {
            DataError::format(path, format!("line {line}: '{token}' is not a timestamp"))
        })
}

/// Checks that `times` (with their line numbers) strictly increase.
fn check_increasing(
    times: impl Iterator<Item = (f64, usize)>,
    path: &Path,
) -> Result<(), DataError> {
    let mut previous: Option<(f64, usize)> = None;
    for (time, line) in times {
        if let Some((before, before_line)) = previous {
            if time == before {
                return Err(DataError::format(
                    path,
                    format!("line {line}: timestamp {time} repeats line {before_line}"),
                ));
            }
            if time < before {
                return Err(DataError::format(
                    path,
                    format!(
                        "line {line}: timestamp {time} is before line {before_line}'s {before} \
                         (timestamps must increase)"
                    ),
                ));
            }
        }
        previous = Some((time, line));
    }
    Ok(())
}

/// Reads `rgb.txt` or `depth.txt` (see the module doc). An empty listing is an error.
pub fn read_listing(path: &Path) -> Result<Vec<Stamped>, DataError> {
    let mut entries = Vec::new();
    for (line, tokens) in data_lines(path)? {
        let [time, file] = &tokens[..] else {
            return Err(DataError::format(
                path,
                format!(
                    "line {line}: expected 'timestamp filename', found {} fields",
                    tokens.len()
                ),
            ));
        };
        entries.push(Stamped {
            time: parse_time(time, path, line)?,
            file: file.clone(),
            line,
        });
    }
    check_increasing(entries.iter().map(|e| (e.time, e.line)), path)?;
    if entries.is_empty() {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
            what: "lists no images".into(),
        });
    }
    Ok(entries)
}

/// Reads `associations.txt`: `t_colour colour_file t_depth depth_file` per line, colour timestamps
/// strictly increasing, no depth image used twice. Returns the colour and depth columns.
pub fn read_associations(path: &Path) -> Result<(Vec<Stamped>, Vec<Stamped>), DataError> {
    let (mut colour, mut depth) = (Vec::new(), Vec::new());
    for (line, tokens) in data_lines(path)? {
        let [tc, fc, td, fd] = &tokens[..] else {
            return Err(DataError::format(
                path,
                format!(
                    "line {line}: expected 'timestamp colour_file timestamp depth_file', found {} \
                     fields",
                    tokens.len()
                ),
            ));
        };
        colour.push(Stamped {
            time: parse_time(tc, path, line)?,
            file: fc.clone(),
            line,
        });
        depth.push(Stamped {
            time: parse_time(td, path, line)?,
            file: fd.clone(),
            line,
        });
    }
    check_increasing(colour.iter().map(|e| (e.time, e.line)), path)?;
    let mut by_time: Vec<&Stamped> = depth.iter().collect();
    by_time.sort_by(|a, b| a.time.total_cmp(&b.time));
    if let Some(pair) = by_time.windows(2).find(|w| w[0].time == w[1].time) {
        return Err(DataError::format(
            path,
            format!(
                "line {}: depth timestamp {} is also on line {} (each depth image is used once)",
                pair[0].line.max(pair[1].line),
                pair[0].time,
                pair[0].line.min(pair[1].line)
            ),
        ));
    }
    if colour.is_empty() {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
            what: "lists no associations".into(),
        });
    }
    Ok((colour, depth))
}

/// The pairs `(i, j)` of colour `i` and depth `j` that `associate.py` forms (see the module doc),
/// in increasing `i`. `colour` and `depth` are timestamps in increasing order.
pub fn associate(colour: &[f64], depth: &[f64], max_gap: f64) -> Vec<(usize, usize)> {
    // Both lists are sorted, so the depths within the gap of each colour are one sliding window.
    // (IEEE subtraction is sign-symmetric, so `c - d < gap && d - c < gap` is `|c - d| < gap`.)
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    let mut start = 0;
    for (i, &c) in colour.iter().enumerate() {
        while start < depth.len() && c - depth[start] >= max_gap {
            start += 1;
        }
        for (j, &d) in depth.iter().enumerate().skip(start) {
            if d - c >= max_gap {
                break;
            }
            candidates.push(((c - d).abs(), i, j));
        }
    }
    // The indices order like the timestamps, so (difference, i, j) is associate.py's sort key.
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut colour_used = vec![false; colour.len()];
    let mut depth_used = vec![false; depth.len()];
    let mut pairs = Vec::new();
    for (_, i, j) in candidates {
        if !colour_used[i] && !depth_used[j] {
            colour_used[i] = true;
            depth_used[j] = true;
            pairs.push((i, j));
        }
    }
    pairs.sort_unstable();
    pairs
}

/// A camera-to-world trajectory sampled at increasing timestamps.
#[derive(Clone, Debug)]
pub struct GroundTruth {
    pub times: Vec<f64>,
    pub translations: Vec<Vector3<f64>>,
    pub rotations: Vec<UnitQuaternion<f64>>,
}

/// Quaternions printed with few digits are renormalised; a norm off by more than this is
/// rejected as not a rotation.
const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Reads `groundtruth.txt` (see the module doc). An empty trajectory is an error.
pub fn read_ground_truth(path: &Path) -> Result<GroundTruth, DataError> {
    let mut gt = GroundTruth {
        times: Vec::new(),
        translations: Vec::new(),
        rotations: Vec::new(),
    };
    let mut lines = Vec::new();
    for (line, tokens) in data_lines(path)? {
        let values: Vec<f64> = tokens
            .iter()
            .map(|t| t.parse::<f64>().ok().filter(|v| v.is_finite()))
            .collect::<Option<_>>()
            .filter(|v: &Vec<f64>| v.len() == 8)
            .ok_or_else(|| {
                DataError::format(
                    path,
                    format!("line {line}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw'"),
                )
            })?;
        // nalgebra's order is (w, x, y, z); TUM's is x y z w.
        let q = Quaternion::new(values[7], values[4], values[5], values[6]);
        let norm = q.norm();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(DataError::NotRigid {
                path: path.to_path_buf(),
                problem: format!("line {line}: quaternion norm {norm}, expected 1"),
            });
        }
        gt.times.push(values[0]);
        gt.translations
            .push(Vector3::new(values[1], values[2], values[3]));
        gt.rotations.push(UnitQuaternion::from_quaternion(q));
        lines.push(line);
    }
    check_increasing(gt.times.iter().copied().zip(lines), path)?;
    if gt.times.is_empty() {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
            what: "holds no ground-truth samples".into(),
        });
    }
    Ok(gt)
}

impl GroundTruth {
    /// The pose at time `t`, interpolated between the samples around it (see the module doc);
    /// `None` when `t` is outside the samples' span or its nearest sample is more than `max_gap`
    /// away.
    pub fn pose_at(&self, t: f64, max_gap: f64) -> Option<Rigid> {
        // The first sample after t; t must have a sample at or before it and one at or after it.
        let after = self.times.partition_point(|&s| s <= t);
        let (i, j) = if after > 0 && self.times[after - 1] == t {
            (after - 1, after - 1)
        } else if after == 0 || after == self.times.len() {
            return None;
        } else {
            (after - 1, after)
        };
        let (t0, t1) = (self.times[i], self.times[j]);
        if (t - t0).min(t1 - t) > max_gap {
            return None;
        }
        if i == j {
            return Some(self.pose_of(i));
        }
        let s = (t - t0) / (t1 - t0);
        let translation = self.translations[i] * (1.0 - s) + self.translations[j] * s;
        // Slerp as q0 turned by a fraction s of the way to q1. `powf` takes the angle with atan2,
        // well conditioned for the small steps between samples (`slerp`'s acos is not), and the
        // shorter way round (q and −q are one rotation).
        let (q0, q1) = (self.rotations[i], self.rotations[j]);
        let rotation = q0.rotation_to(&q1).powf(s) * q0;
        Some(Rigid {
            rotation: *rotation.to_rotation_matrix().matrix(),
            translation,
        })
    }

    /// The pose of sample `i`.
    pub fn pose_of(&self, i: usize) -> Rigid {
        Rigid {
            rotation: *self.rotations[i].to_rotation_matrix().matrix(),
            translation: self.translations[i],
        }
    }
}

/// `dir/file` after checking it exists; a missing file is an error naming it and its listing line.
fn listed_file(dir: &Path, entry: &Stamped, listing: &Path) -> Result<PathBuf, DataError> {
    let path = dir.join(&entry.file);
    if path.is_file() {
        Ok(path)
    } else {
        Err(DataError::format(
            &path,
            format!(
                "missing (listed on line {} of {})",
                entry.line,
                listing.display()
            ),
        ))
    }
}

/// True iff `dir` holds any file of a TUM RGB-D sequence (then the others are required).
pub fn is_tum_sequence(dir: &Path, ground_truth: &str) -> bool {
    [COLOUR_LISTING, DEPTH_LISTING, ground_truth, ASSOCIATIONS]
        .iter()
        .any(|f| dir.join(f).is_file())
}

/// Whether `path` is a 16-bit grey PNG (a depth image), from its header alone.
fn is_depth_png(path: &Path) -> bool {
    use image::ImageDecoder;
    image::ImageReader::open(path)
        .ok()
        .and_then(|r| r.with_guessed_format().ok())
        .and_then(|r| r.into_decoder().ok())
        .is_some_and(|d| d.color_type() == image::ColorType::L16)
}

/// Reads one TUM RGB-D sequence folder (see the module doc). Every listed file must exist, and
/// at least one frame must have ground truth.
pub fn read_tum_sequence(dir: &Path, options: &TumOptions) -> Result<TumSequence, DataError> {
    let associations = dir.join(ASSOCIATIONS);
    let from_associations_file = associations.is_file();
    let mut associations_swapped = false;
    let (colour, depth, pairs, colour_listing, depth_listing) = if from_associations_file {
        let (mut colour, mut depth) = read_associations(&associations)?;
        if is_depth_png(&dir.join(&colour[0].file)) && !is_depth_png(&dir.join(&depth[0].file)) {
            std::mem::swap(&mut colour, &mut depth);
            associations_swapped = true;
            // The first column was checked to increase, so the new depth column is used once;
            // the new colour column was checked for repeats only.
            check_increasing(colour.iter().map(|e| (e.time, e.line)), &associations)?;
        }
        let pairs = (0..colour.len()).map(|i| (i, i)).collect();
        (colour, depth, pairs, associations.clone(), associations)
    } else {
        let colour_listing = dir.join(COLOUR_LISTING);
        let depth_listing = dir.join(DEPTH_LISTING);
        let colour = read_listing(&colour_listing)?;
        let depth = read_listing(&depth_listing)?;
        let times = |l: &[Stamped]| l.iter().map(|e| e.time).collect::<Vec<_>>();
        let pairs = associate(&times(&colour), &times(&depth), MAX_ASSOCIATION_GAP);
        (colour, depth, pairs, colour_listing, depth_listing)
    };
    let colour_files = colour
        .iter()
        .map(|e| listed_file(dir, e, &colour_listing))
        .collect::<Result<Vec<_>, _>>()?;
    let depth_files = depth
        .iter()
        .map(|e| listed_file(dir, e, &depth_listing))
        .collect::<Result<Vec<_>, _>>()?;
    if pairs.is_empty() {
        return Err(DataError::Empty {
            path: colour_listing,
            what: format!(
                "no colour image has a depth image within {} ms in {}",
                MAX_ASSOCIATION_GAP * 1000.0,
                depth_listing.display()
            ),
        });
    }
    let gt_path = dir.join(&options.ground_truth);
    let gt = read_ground_truth(&gt_path)?;
    let (intrinsics, mirror, intrinsics_source) = match (options.intrinsics, intrinsics_file(dir)) {
        (Some(k), _) => {
            let (k, mirror) = standard_camera(k).map_err(|e| DataError::InvalidOption {
                name: "intrinsics",
                problem: e.to_string(),
            })?;
            (k, mirror, IntrinsicsSource::Given)
        }
        (None, Some(path)) => (
            read_intrinsics(&path)?,
            AxisMirror::default(),
            IntrinsicsSource::File(path),
        ),
        (None, None) => (
            Intrinsics::from_array(TUM_DEFAULT_INTRINSICS).expect("valid constant"),
            AxisMirror::default(),
            IntrinsicsSource::Default,
        ),
    };
    let mut frames = Vec::with_capacity(pairs.len());
    for &(i, j) in &pairs {
        let Some(camera_to_world) = gt.pose_at(colour[i].time, MAX_GROUND_TRUTH_GAP) else {
            continue;
        };
        let camera_to_world = mirror.apply(&camera_to_world);
        frames.push(Frame {
            number: frames.len() as u32,
            colour: colour_files[i].clone(),
            depth: depth_files[j].clone(),
            camera_to_world,
            timestamp: Some(colour[i].time),
        });
    }
    if frames.is_empty() {
        return Err(DataError::Empty {
            path: gt_path,
            what: format!(
                "no sample within {} ms of any of the {} frames (or all outside its time span)",
                MAX_GROUND_TRUTH_GAP * 1000.0,
                pairs.len()
            ),
        });
    }
    let name = file_name(dir);
    Ok(TumSequence {
        dropped: pairs.len() - frames.len(),
        associated: pairs.len(),
        colour_listed: colour.len(),
        depth_listed: depth.len(),
        from_associations_file,
        associations_swapped,
        mirror,
        intrinsics_source,
        sequence: Sequence {
            scene: name.clone(),
            name,
            dir: dir.to_path_buf(),
            intrinsics,
            depth_scale: options.depth_scale,
            frames,
        },
    })
}

/// Reads `root` as one TUM sequence folder, or as a folder of them (its sub-folders holding
/// TUM files, in name order).
pub fn find_tum_sequences(
    root: &Path,
    options: &TumOptions,
) -> Result<Vec<TumSequence>, DataError> {
    if !root.is_dir() {
        return Err(DataError::format(root, "not a folder"));
    }
    if is_tum_sequence(root, &options.ground_truth) {
        return Ok(vec![read_tum_sequence(root, options)?]);
    }
    let sequences = list_dir(root)?
        .into_iter()
        .filter(|p| p.is_dir() && is_tum_sequence(p, &options.ground_truth))
        .map(|p| read_tum_sequence(&p, options))
        .collect::<Result<Vec<_>, _>>()?;
    if sequences.is_empty() {
        return Err(DataError::Empty {
            path: root.to_path_buf(),
            what: format!(
                "no TUM RGB-D sequence (folder with {COLOUR_LISTING}, {DEPTH_LISTING} and \
                 {GROUND_TRUTH}) found"
            ),
        });
    }
    Ok(sequences)
}
