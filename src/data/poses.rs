//! Users' own RGB-D captures (`matr prepare --dataset poses`): an image folder, a depth folder,
//! a pose file and a K file, read into the [`Sequence`] of the other readers.
//!
//! - **Images**: the `.png`, `.jpg` and `.jpeg` files of the image folder; **depths**: the
//!   `.png` files of the depth folder (uint16, `depth_scale` units per metre). Both are taken in
//!   name order with runs of digits compared as numbers (`2.png` before `10.png`; fixed-width
//!   decimals such as TUM timestamps order correctly too).
//! - **Matching** ([`Matching`]): by file stem (`images/00003.png` ↔ `depth/00003.png`, whatever
//!   the extensions; an image without its depth is an error naming the expected file), or by
//!   rank in that order (the folders must then hold as many files).
//! - **Poses**, one per image in that order, one per non-blank line (`#` starts a comment):
//!   [`PoseFormat::Matrix`] 16 numbers (a row-major 4×4) or 12 (its top 3×4 rows);
//!   [`PoseFormat::Tum`] `timestamp tx ty tz qx qy qz qw` (the timestamp is kept as the frame's
//!   capture time, not used to match). Metres, camera-to-world unless
//!   [`PoseDirection::WorldToCamera`]. Each must pass the rigidity check and is then replaced by
//!   the nearest rotation (poses printed with few digits).
//! - **Intrinsics**: given as `[fx, fy, cx, cy]`, else the K file (a 3×3 matrix, the
//!   `camera-intrinsics.txt` format). A negative focal length mirrors that camera axis: the
//!   poses are converted to the standard camera by [`AxisMirror::apply`].
//! - **Frames** are numbered by their image stems when every stem is a plain number (distinct
//!   by construction of a folder), else by rank. The sequence is its own scene, named after the
//!   root folder.
//!
//! Colour must be registered to depth (pixel-aligned, the same size); it is used as it is.

use super::sequence::{file_name, list_dir, standard_camera, AxisMirror, Frame, Sequence};
use super::DataError;
use crate::geometry::{Intrinsics, Rigid};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::cmp::Ordering;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Depth PNG units per metre by default (millimetres).
pub const POSES_DEPTH_SCALE: f64 = 1000.0;

/// How depth files are paired with images.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Matching {
    Stem,
    Order,
}

/// The layout of one pose line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseFormat {
    /// 16 numbers (4×4) or 12 (3×4), row-major.
    Matrix,
    /// `timestamp tx ty tz qx qy qz qw`.
    Tum,
}

/// Which way the poses map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseDirection {
    CameraToWorld,
    WorldToCamera,
}

/// Where the parts of a capture are and how to read them. Relative paths are relative to the
/// root folder.
#[derive(Clone, Debug)]
pub struct PosesOptions {
    pub images: PathBuf,
    pub depths: PathBuf,
    pub poses: PathBuf,
    /// The K file, read when `intrinsics` is `None`.
    pub intrinsics_file: PathBuf,
    /// `[fx, fy, cx, cy]`, a focal length possibly negative.
    pub intrinsics: Option<[f64; 4]>,
    pub depth_scale: f64,
    pub matching: Matching,
    pub format: PoseFormat,
    pub direction: PoseDirection,
}

/// A capture read, and how.
#[derive(Clone, Debug)]
pub struct PosesSequence {
    pub sequence: Sequence,
    /// The axes a negative focal length mirrored.
    pub mirror: AxisMirror,
    /// Where the intrinsics came from (the K file, or `None` when given).
    pub intrinsics_file: Option<PathBuf>,
    /// Depth files no image was matched with (stem matching only).
    pub unmatched_depths: usize,
}

/// Name order with runs of ASCII digits compared as numbers (leading zeros ignored, then the
/// names themselves break ties).
fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    while let (Some(&p), Some(&q)) = (x.first(), y.first()) {
        let order = if p.is_ascii_digit() && q.is_ascii_digit() {
            let run = |s: &[u8]| s.iter().take_while(|c| c.is_ascii_digit()).count();
            let (n, m) = (run(x), run(y));
            let strip = |s: &[u8]| {
                let z = s.iter().take_while(|&&c| c == b'0').count();
                s[z..].to_vec()
            };
            let (u, v) = (strip(&x[..n]), strip(&y[..m]));
            let order = u.len().cmp(&v.len()).then_with(|| u.cmp(&v));
            x = &x[n..];
            y = &y[m..];
            order
        } else {
            x = &x[1..];
            y = &y[1..];
            p.cmp(&q)
        };
        if order != Ordering::Equal {
            return order;
        }
    }
    x.len().cmp(&y.len()).then_with(|| a.cmp(b))
}

fn stem(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The files of `dir` with one of `extensions` (lower-case, compared case-insensitively), in
/// [`natural_cmp`] order; an empty or missing folder is an error.
fn files_with(dir: &Path, extensions: &[&str], what: &str) -> Result<Vec<PathBuf>, DataError> {
    if !dir.is_dir() {
        return Err(DataError::format(dir, format!("not a folder ({what})")));
    }
    let mut files: Vec<PathBuf> = list_dir(dir)?
        .into_iter()
        .filter(|p| {
            p.is_file()
                && p.extension().is_some_and(|e| {
                    extensions.contains(&e.to_string_lossy().to_ascii_lowercase().as_str())
                })
        })
        .collect();
    files.sort_by(|a, b| natural_cmp(&file_name(a), &file_name(b)));
    if files.is_empty() {
        return Err(DataError::Empty {
            path: dir.to_path_buf(),
            what: format!("no {} files ({what})", extensions.join(" / ")),
        });
    }
    Ok(files)
}

/// Parses one pose line of `format` (line `line` of `path`): the transform as written, and the
/// timestamp of a TUM line.
fn parse_pose(
    text: &str,
    format: PoseFormat,
    path: &Path,
    line: usize,
) -> Result<(Rigid, Option<f64>), DataError> {
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse::<f64>().ok().filter(|v| v.is_finite()))
        .collect::<Option<_>>()
        .ok_or_else(|| DataError::format(path, format!("line {line}: not all finite numbers")))?;
    let not_rigid = |problem: String| DataError::NotRigid {
        path: path.to_path_buf(),
        problem: format!("line {line}: {problem}"),
    };
    match format {
        PoseFormat::Matrix => {
            if values.len() != 16 && values.len() != 12 {
                return Err(DataError::format(
                    path,
                    format!(
                        "line {line}: expected 16 numbers (a row-major 4x4) or 12 (3x4), found {}",
                        values.len()
                    ),
                ));
            }
            let rows: [[f64; 4]; 4] = std::array::from_fn(|r| {
                std::array::from_fn(|c| match values.get(4 * r + c) {
                    Some(&v) => v,
                    // The implied last row of a 3×4.
                    None => [0.0, 0.0, 0.0, 1.0][c],
                })
            });
            let pose = Rigid::from_rows(&rows).map_err(|e| not_rigid(e.to_string()))?;
            Ok((pose.orthonormalized(), None))
        }
        PoseFormat::Tum => {
            if values.len() != 8 {
                return Err(DataError::format(
                    path,
                    format!(
                        "line {line}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', found {}",
                        values.len()
                    ),
                ));
            }
            // nalgebra's order is (w, x, y, z); TUM's is x y z w.
            let q = Quaternion::new(values[7], values[4], values[5], values[6]);
            if (q.norm() - 1.0).abs() > 1e-3 {
                return Err(not_rigid(format!(
                    "quaternion norm {}, expected 1",
                    q.norm()
                )));
            }
            let rotation = *UnitQuaternion::from_quaternion(q)
                .to_rotation_matrix()
                .matrix();
            let pose = Rigid::from_parts(rotation, Vector3::new(values[1], values[2], values[3]))
                .map_err(|e| not_rigid(e.to_string()))?;
            Ok((pose, Some(values[0])))
        }
    }
}

/// Reads every pose of `path`.
fn read_poses(path: &Path, format: PoseFormat) -> Result<Vec<(Rigid, Option<f64>)>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
        .map(|(line, l)| parse_pose(l, format, path, line))
        .collect()
}

/// Reads the capture under `root` (see the module doc).
pub fn read_poses_sequence(
    root: &Path,
    options: &PosesOptions,
) -> Result<PosesSequence, DataError> {
    if !root.is_dir() {
        return Err(DataError::format(root, "not a folder"));
    }
    let images_dir = root.join(&options.images);
    let depths_dir = root.join(&options.depths);
    let images = files_with(&images_dir, &["png", "jpg", "jpeg"], "images")?;
    let depths = files_with(&depths_dir, &["png"], "depth")?;
    let (matched, unmatched_depths) = match options.matching {
        Matching::Order => {
            if images.len() != depths.len() {
                return Err(DataError::format(
                    &depths_dir,
                    format!(
                        "{} depth files for {} images in {} (matching by order needs as many)",
                        depths.len(),
                        images.len(),
                        images_dir.display()
                    ),
                ));
            }
            (depths.clone(), 0)
        }
        Matching::Stem => {
            let by_stem: BTreeMap<String, &PathBuf> = depths.iter().map(|p| (stem(p), p)).collect();
            let matched = images
                .iter()
                .map(|image| {
                    by_stem
                        .get(&stem(image))
                        .map(|p| (*p).clone())
                        .ok_or_else(|| {
                            DataError::format(
                                &depths_dir.join(format!("{}.png", stem(image))),
                                format!(
                                "missing: no depth file with the stem of {} (pass --match order \
                                 to pair the folders' files by rank)",
                                image.display()
                            ),
                            )
                        })
                })
                .collect::<Result<Vec<_>, _>>()?;
            let used: std::collections::BTreeSet<String> = images.iter().map(|p| stem(p)).collect();
            let unmatched = by_stem.keys().filter(|s| !used.contains(*s)).count();
            (matched, unmatched)
        }
    };
    let poses_path = root.join(&options.poses);
    let poses = read_poses(&poses_path, options.format)?;
    if poses.len() != images.len() {
        return Err(DataError::format(
            &poses_path,
            format!(
                "{} poses for {} images in {} (one pose per image, in name order)",
                poses.len(),
                images.len(),
                images_dir.display()
            ),
        ));
    }
    let (k, intrinsics_file) = match options.intrinsics {
        Some(k) => (k, None),
        None => {
            let path = root.join(&options.intrinsics_file);
            let k = Intrinsics::read_file_values(&path).map_err(|e| DataError::about(&path, e))?;
            (k, Some(path))
        }
    };
    let (intrinsics, mirror) = standard_camera(k).map_err(|e| match &intrinsics_file {
        Some(path) => DataError::about(path, e),
        None => DataError::InvalidOption {
            name: "intrinsics",
            problem: e.to_string(),
        },
    })?;
    let numbered = images
        .iter()
        .map(|p| stem(p).parse::<u32>().ok())
        .collect::<Option<Vec<u32>>>();
    let frames = images
        .iter()
        .zip(matched)
        .zip(poses)
        .enumerate()
        .map(|(i, ((colour, depth), (pose, timestamp)))| {
            let camera_to_world = match options.direction {
                PoseDirection::CameraToWorld => pose,
                PoseDirection::WorldToCamera => pose.inverse(),
            };
            Frame {
                number: numbered.as_ref().map_or(i as u32, |n| n[i]),
                colour: colour.clone(),
                depth,
                camera_to_world: mirror.apply(&camera_to_world),
                timestamp,
            }
        })
        .collect();
    let name = file_name(&root.canonicalize().map_err(|e| DataError::io(root, e))?);
    Ok(PosesSequence {
        sequence: Sequence {
            scene: name.clone(),
            name,
            dir: root.to_path_buf(),
            intrinsics,
            depth_scale: options.depth_scale,
            frames,
        },
        mirror,
        intrinsics_file,
        unmatched_depths,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order_compares_digit_runs_as_numbers() {
        let mut names = vec![
            "10.png",
            "2.png",
            "0001_rgb.jpg",
            "1.png",
            "01.png",
            "a9",
            "a10",
            "1341841278.842700.png",
            "1341841278.095000.png",
        ];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            names,
            [
                "01.png",
                "1.png",
                "0001_rgb.jpg",
                "2.png",
                "10.png",
                "1341841278.095000.png",
                "1341841278.842700.png",
                "a9",
                "a10"
            ]
        );
    }
}
