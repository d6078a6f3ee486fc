//! RGB-D sequences on disk: frame listing, poses and intrinsics.
//!
//! Two layouts are read into the same [`Sequence`]:
//! - **7-Scenes style** (also SUN3D / 3DMatch RGB-D frames): a folder of
//!   `frame-XXXXXX.{color.png|color.jpg, depth.png, pose.txt}`, `pose.txt` a 4×4 camera-to-world
//!   matrix in metres, and a `camera-intrinsics.txt` in the folder or its parent (default: the
//!   7-Scenes depth camera 585, 585, 320, 240).
//! - **RGB-D Scenes V2**: `imgs/scene_XX/NNNNN-color.png`, `NNNNN-depth.png` and `pc/XX.pose`.
//!
//! (TUM RGB-D sequences, listed by timestamp, are read by [`super::tum`] into the same types.)

use super::DataError;
use crate::geometry::{Intrinsics, Rigid};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The file beside `camera-intrinsics.txt` that marks a generated scene: its colour is rendered
/// with the depth's intrinsics, so `matr prepare` must not apply the 7-Scenes 585/525 colour zoom
/// to it (and refuses to, naming this file).
pub const REGISTERED_COLOUR_MARKER: &str = "synth.json";

/// One RGB-D frame: its files and its camera-to-world pose.
#[derive(Clone, Debug)]
pub struct Frame {
    pub number: u32,
    pub colour: PathBuf,
    pub depth: PathBuf,
    pub camera_to_world: Rigid,
    /// Capture time in seconds, for datasets that list frames by time (TUM RGB-D: the colour
    /// image's timestamp); `None` for datasets numbered by file name.
    pub timestamp: Option<f64>,
}

/// The frames of one sequence in increasing frame number, all seen by one camera.
#[derive(Clone, Debug)]
pub struct Sequence {
    pub scene: String,
    pub name: String,
    pub dir: PathBuf,
    pub intrinsics: Intrinsics,
    /// Depth PNG units per metre: [`MILLIMETRES`] for 7-Scenes and RGB-D Scenes V2, 5000 for TUM
    /// RGB-D. `matr prepare` converts other scales to the millimetres of docs/conventions.md.
    pub depth_scale: f64,
    pub frames: Vec<Frame>,
}

/// Depth units per metre of millimetre depth PNGs (the prepared folder's unit).
pub const MILLIMETRES: f64 = 1000.0;

/// Name of the intrinsics file of 7-Scenes-style sequences.
pub const INTRINSICS_FILE: &str = "camera-intrinsics.txt";

/// Intrinsics commonly used for RGB-D Scenes V2 (docs/method/14-dataset-preparation.md §14.1)
/// **[UNVERIFIED]**: the dataset ships registered Kinect frames without a calibration file; a
/// `camera-intrinsics.txt` in the root overrides these.
pub const RGBD_V2_INTRINSICS: [f64; 4] = [570.3, 570.3, 320.0, 240.0];

/// Reads a 7-Scenes `pose.txt`: 16 numbers, a row-major 4×4 camera-to-world transform. The
/// rotation must pass the geometry layer's rigidity check and is then replaced by the nearest
/// rotation: 7-Scenes poses (KinectFusion, printed to 7 digits) deviate from orthonormal by up to
/// 3e-4, and inverses use Rᵀ.
pub fn read_pose_txt(path: &Path) -> Result<Rigid, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| DataError::format(path, format!("'{t}' is not a number")))
        })
        .collect::<Result<_, _>>()?;
    if values.len() != 16 {
        return Err(DataError::format(
            path,
            format!("expected 16 numbers (a 4x4 matrix), found {}", values.len()),
        ));
    }
    let rows: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| values[4 * r + c]));
    Rigid::from_rows(&rows)
        .map(|pose| pose.orthonormalized())
        .map_err(|e| DataError::NotRigid {
            path: path.to_path_buf(),
            problem: e.to_string(),
        })
}

/// The intrinsics of a 7-Scenes-style sequence: `camera-intrinsics.txt` in `dir` or its parent, else
/// `default`.
pub fn find_intrinsics(dir: &Path, default: Intrinsics) -> Result<Intrinsics, DataError> {
    match intrinsics_file(dir) {
        Some(path) => read_intrinsics(&path),
        None => Ok(default),
    }
}

/// The `camera-intrinsics.txt` of the sequence folder `dir`, else of its parent, if either exists.
pub fn intrinsics_file(dir: &Path) -> Option<PathBuf> {
    [
        Some(dir.join(INTRINSICS_FILE)),
        dir.parent().map(|p| p.join(INTRINSICS_FILE)),
    ]
    .into_iter()
    .flatten()
    .find(|path| path.is_file())
}

/// Reads a `camera-intrinsics.txt` (a 3×3 K).
pub fn read_intrinsics(path: &Path) -> Result<Intrinsics, DataError> {
    Intrinsics::read_file(path).map_err(|e| DataError::about(path, e))
}

/// The entries of `dir`, sorted, without hidden ones: a name starting with '.' is no data (a
/// writer's partial output such as `matr synth`'s `.room.partial-<pid>` of an interrupted run).
pub(crate) fn list_dir(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut entries = std::fs::read_dir(dir)
        .map_err(|e| DataError::io(dir, e))?
        .map(|entry| entry.map(|e| e.path()).map_err(|e| DataError::io(dir, e)))
        .collect::<Result<Vec<_>, _>>()?;
    entries.retain(|p| !file_name(p).starts_with('.'));
    entries.sort();
    Ok(entries)
}

pub(crate) fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The kinds of file a 7-Scenes frame has.
#[derive(Default)]
struct FrameFiles {
    /// The number as written in the file names (kept to name a missing file).
    digits: String,
    colour: Option<PathBuf>,
    depth: Option<PathBuf>,
    pose: Option<PathBuf>,
}

/// `frame-000123.depth.png` → ("000123", "depth.png").
fn parse_seven_scenes_name(name: &str) -> Option<(&str, &str)> {
    let rest = name.strip_prefix("frame-")?;
    let (number, kind) = rest.split_once('.')?;
    if number.is_empty() || number.len() > 9 || !number.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some((number, kind))
}

fn has_seven_scenes_frames(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|entries| {
        entries.flatten().any(|e| {
            parse_seven_scenes_name(&e.file_name().to_string_lossy())
                .is_some_and(|(_, kind)| kind == "depth.png")
        })
    })
}

/// Reads one 7-Scenes-style sequence folder. Every frame needs colour, depth and pose; a frame
/// that lacks one is an error naming the missing file. An empty folder is an error too.
pub fn read_seven_scenes_sequence(
    dir: &Path,
    scene: &str,
    default: Intrinsics,
) -> Result<Sequence, DataError> {
    let mut files: BTreeMap<u32, FrameFiles> = BTreeMap::new();
    for path in list_dir(dir)? {
        let name = file_name(&path);
        let Some((digits, kind)) = parse_seven_scenes_name(&name) else {
            continue;
        };
        let number: u32 = digits.parse().expect("at most 9 digits");
        let entry = files.entry(number).or_insert_with(|| FrameFiles {
            digits: digits.to_string(),
            ..Default::default()
        });
        match kind {
            // PNG wins over JPEG when both exist (lossless).
            "color.png" => entry.colour = Some(path),
            "color.jpg" => {
                entry.colour.get_or_insert(path);
            }
            "depth.png" => entry.depth = Some(path),
            "pose.txt" => entry.pose = Some(path),
            _ => {}
        }
    }
    if files.is_empty() {
        return Err(DataError::Empty {
            path: dir.to_path_buf(),
            what: "no frame-XXXXXX.* files".into(),
        });
    }
    let expected = |digits: &str, suffix: &str| dir.join(format!("frame-{digits}.{suffix}"));
    let mut frames = Vec::with_capacity(files.len());
    for (number, f) in files {
        let missing = |suffix: &str| DataError::MissingFile {
            path: expected(&f.digits, suffix),
            frame: number,
        };
        let colour = f.colour.clone().ok_or_else(|| missing("color.png"))?;
        let depth = f.depth.clone().ok_or_else(|| missing("depth.png"))?;
        let pose = f.pose.clone().ok_or_else(|| missing("pose.txt"))?;
        frames.push(Frame {
            number,
            colour,
            depth,
            camera_to_world: read_pose_txt(&pose)?,
            timestamp: None,
        });
    }
    Ok(Sequence {
        scene: scene.to_string(),
        name: file_name(dir),
        dir: dir.to_path_buf(),
        intrinsics: find_intrinsics(dir, default)?,
        depth_scale: MILLIMETRES,
        frames,
    })
}

/// Finds the 7-Scenes-style sequences under `root`, which may be a sequence folder, a scene folder
/// of sequences, or a dataset folder of scenes. The scene of a sequence is its parent folder's name.
pub fn find_seven_scenes_sequences(root: &Path) -> Result<Vec<Sequence>, DataError> {
    if !root.is_dir() {
        return Err(DataError::format(root, "not a folder"));
    }
    let default = Intrinsics::seven_scenes();
    let scene_of = |dir: &Path| {
        dir.parent()
            .map(file_name)
            .filter(|s| !s.is_empty())
            .unwrap_or_else(|| "scene".into())
    };
    if has_seven_scenes_frames(root) {
        return Ok(vec![read_seven_scenes_sequence(
            root,
            &scene_of(root),
            default,
        )?]);
    }
    let mut sequences = Vec::new();
    for sub in list_dir(root)?.into_iter().filter(|p| p.is_dir()) {
        if has_seven_scenes_frames(&sub) {
            sequences.push(read_seven_scenes_sequence(&sub, &file_name(root), default)?);
            continue;
        }
        for seq in list_dir(&sub)?.into_iter().filter(|p| p.is_dir()) {
            if has_seven_scenes_frames(&seq) {
                sequences.push(read_seven_scenes_sequence(&seq, &file_name(&sub), default)?);
            }
        }
    }
    if sequences.is_empty() {
        return Err(DataError::Empty {
            path: root.to_path_buf(),
            what: "no 7-Scenes-style sequence (folder of frame-XXXXXX.depth.png files) found"
                .into(),
        });
    }
    Ok(sequences)
}

/// Parses one line of an RGB-D Scenes V2 `.pose` file.
///
/// Format decision: `w x y z tx ty tz`, a unit quaternion **scalar first** then the translation,
/// camera-to-world (camera pose in the scene's world frame, the frame of `pc/XX.ply`). The
/// dataset's README gives "quaternion, translation" per line; the scalar-first order is what the
/// public converters to the TUM format read (they output `tx ty tz qx qy qz qw` from
/// `qw qx qy qz x y z`). Not checked against the real files here (no copy of the dataset):
/// **[UNVERIFIED]**. Quaternions printed with few digits are renormalised; a norm off by more than
/// 1e-3 is rejected as not a rotation.
pub fn parse_rgbd_v2_pose(line: &str, path: &Path, line_number: usize) -> Result<Rigid, DataError> {
    let values: Vec<f64> = line
        .split_whitespace()
        .map(|t| t.parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| DataError::format(path, format!("line {line_number}: not 7 numbers")))?;
    if values.len() != 7 || values.iter().any(|v| !v.is_finite()) {
        return Err(DataError::format(
            path,
            format!(
                "line {line_number}: expected 7 finite numbers (w x y z tx ty tz), found {}",
                values.len()
            ),
        ));
    }
    let q = Quaternion::new(values[0], values[1], values[2], values[3]);
    let norm = q.norm();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(DataError::NotRigid {
            path: path.to_path_buf(),
            problem: format!("line {line_number}: quaternion norm {norm}, expected 1"),
        });
    }
    let rotation = *UnitQuaternion::from_quaternion(q)
        .to_rotation_matrix()
        .matrix();
    Rigid::from_parts(rotation, Vector3::new(values[4], values[5], values[6])).map_err(|e| {
        DataError::NotRigid {
            path: path.to_path_buf(),
            problem: format!("line {line_number}: {e}"),
        }
    })
}

/// `00123-depth.png` → (123, "depth.png").
fn parse_rgbd_v2_name(name: &str) -> Option<(u32, &str)> {
    let (number, kind) = name.split_once('-')?;
    if number.is_empty() || number.len() > 9 || !number.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some((number.parse().ok()?, kind))
}

/// Reads the RGB-D Scenes V2 scenes under `root` (the folder holding `imgs/` and `pc/`). Each
/// scene `imgs/scene_XX` is one sequence (scene and sequence names are both `scene_XX`); frame
/// number k takes line k + 1 of `pc/XX.pose`.
pub fn find_rgbd_v2_sequences(root: &Path) -> Result<Vec<Sequence>, DataError> {
    let imgs = root.join("imgs");
    let pc = root.join("pc");
    if !imgs.is_dir() {
        return Err(DataError::format(
            &imgs,
            "missing: RGB-D Scenes V2 root must hold imgs/ and pc/",
        ));
    }
    let intrinsics = match root.join(INTRINSICS_FILE) {
        path if path.is_file() => read_intrinsics(&path)?,
        _ => Intrinsics::from_array(RGBD_V2_INTRINSICS).expect("valid constant"),
    };
    let mut sequences = Vec::new();
    for dir in list_dir(&imgs)?.into_iter().filter(|p| p.is_dir()) {
        let scene = file_name(&dir);
        let Some(id) = scene.strip_prefix("scene_") else {
            continue;
        };
        let pose_path = pc.join(format!("{id}.pose"));
        let text = std::fs::read_to_string(&pose_path).map_err(|e| DataError::io(&pose_path, e))?;
        let poses = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| parse_rgbd_v2_pose(l, &pose_path, i + 1))
            .collect::<Result<Vec<_>, _>>()?;
        let mut files: BTreeMap<u32, (Option<PathBuf>, Option<PathBuf>)> = BTreeMap::new();
        for path in list_dir(&dir)? {
            let name = file_name(&path);
            let Some((number, kind)) = parse_rgbd_v2_name(&name) else {
                continue;
            };
            let entry = files.entry(number).or_default();
            match kind {
                "color.png" => entry.0 = Some(path),
                "depth.png" => entry.1 = Some(path),
                _ => {}
            }
        }
        if files.is_empty() {
            return Err(DataError::Empty {
                path: dir.clone(),
                what: "no NNNNN-color.png / NNNNN-depth.png frames".into(),
            });
        }
        let mut frames = Vec::with_capacity(files.len());
        for (number, (colour, depth)) in files {
            let colour = colour.ok_or_else(|| DataError::MissingFile {
                path: dir.join(format!("{number:05}-color.png")),
                frame: number,
            })?;
            let depth = depth.ok_or_else(|| DataError::MissingFile {
                path: dir.join(format!("{number:05}-depth.png")),
                frame: number,
            })?;
            let camera_to_world = *poses.get(number as usize).ok_or_else(|| {
                DataError::format(
                    &pose_path,
                    format!(
                        "has {} poses, none for frame {number:05} of {}",
                        poses.len(),
                        dir.display()
                    ),
                )
            })?;
            frames.push(Frame {
                number,
                colour,
                depth,
                camera_to_world,
                timestamp: None,
            });
        }
        sequences.push(Sequence {
            scene: scene.clone(),
            name: scene,
            dir,
            intrinsics,
            depth_scale: MILLIMETRES,
            frames,
        });
    }
    if sequences.is_empty() {
        return Err(DataError::Empty {
            path: imgs,
            what: "no scene_XX folders".into(),
        });
    }
    Ok(sequences)
}

/// Which camera axes a calibration with a negative focal length mirrors (see
/// [`standard_camera`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AxisMirror {
    /// fx < 0: image columns run against the pose's x axis.
    pub x: bool,
    /// fy < 0: image rows run against the pose's y axis (ICL-NUIM's published fy = −480).
    pub y: bool,
}

impl AxisMirror {
    pub fn is_identity(&self) -> bool {
        !self.x && !self.y
    }

    /// A camera-to-world pose of the given camera as the pose of the standard camera (x right,
    /// y down in the image) in the mirrored world: with F = diag(±1, ±1, 1) the given camera's
    /// point X is the standard camera's F·X, so x_w = R·X + t = R·F·(F·X) + t, and mirroring the
    /// world by F too gives F·x_w = (F·R·F)·(F·X) + F·t: the pose (F·R·F, F·t). F·R·F is a
    /// rotation (det F² = 1), so every frame's pose stays rigid and the fragments fused from
    /// them are the mirror image of the scene as the poses describe it, consistent with the
    /// images seen through |fx|, |fy|.
    pub fn apply(&self, camera_to_world: &Rigid) -> Rigid {
        let f = Vector3::new(
            if self.x { -1.0 } else { 1.0 },
            if self.y { -1.0 } else { 1.0 },
            1.0,
        );
        let f = nalgebra::Matrix3::from_diagonal(&f);
        Rigid {
            rotation: f * camera_to_world.rotation * f,
            translation: f * camera_to_world.translation,
        }
    }
}

/// The standard camera of intrinsics given as `[fx, fy, cx, cy]` with possibly negative focal
/// lengths: |fx|, |fy| and the principal point, and the axes a negative focal length mirrors
/// (to apply to every pose with [`AxisMirror::apply`]). With fy < 0 the projection row =
/// fy·Y/Z + cy grows as Y decreases, i.e. the calibration's camera y axis points up the image;
/// the pipeline (back-projection, PnP, the network) assumes y down, so the poses are converted
/// instead of the images.
pub fn standard_camera(
    k: [f64; 4],
) -> Result<(Intrinsics, AxisMirror), crate::geometry::camera::CameraError> {
    let [fx, fy, cx, cy] = k;
    let mirror = AxisMirror {
        x: fx < 0.0,
        y: fy < 0.0,
    };
    Ok((Intrinsics::new(fx.abs(), fy.abs(), cx, cy)?, mirror))
}
