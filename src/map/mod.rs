//! Maps of whole places for relocalisation (`matr map`, `matr localize`, `matr eval-localize`):
//! every frame of RGB-D sequences fused into one coloured cloud, cut into fragment-sized crops
//! that the registration of [`crate::eval::register`] runs against.
//!
//! Conventions:
//! - **World frame**: the frame of the sequences' camera-to-world poses (`pose.txt`; 7-Scenes: the
//!   scene's, shared by its sequences; a `matr synth` room's). Metres.
//! - **Map cloud** ([`build`]): every valid depth pixel of every frame back-projected (the
//!   arithmetic of `matr prepare`'s fusion), moved into the world and voxelised at `voxel`
//!   (2.5 cm, the fragments' [`FRAGMENT_VOXEL`](crate::data::prepare::FRAGMENT_VOXEL)) on a grid anchored at the world origin (voxel
//!   floor(p / v) per axis), so the grid does not depend on which frames were fused: per voxel
//!   the barycentre of its points, the mean colour of their pixels and the first frame that saw
//!   it. Points in voxel order (x, then y, then z); the same inputs give the same bits.
//! - **Crops** ([`build::cut_crops`]): axis-aligned cubes of side `crop_size` (3 m by default,
//!   fragment-sized: on redkitchen the crops' median count, 25 729 points, is that of a prepared
//!   fragment, about 27 000; the fragments' extents themselves were not measured) centred on the grid of step [`CROP_STEP`]` · crop_size` anchored at the origin, so
//!   neighbouring crops overlap by a quarter and a point lies in 1 to 8 crops. A cube holding fewer than
//!   [`MIN_CROP_POINTS`] points is no crop. Each crop keeps its point indices, its `cameras` (the
//!   map frames that first saw one of its voxels, with how many) and a local frame for the
//!   network: the camera frame of the frame that first saw most of its voxels, as a fragment is
//!   in its first camera's frame (z forward). `crop_to_world` is that frame's camera-to-world.
//! - **Localisation** ([`localize`]): registration of the image against a crop's cloud in its
//!   local frame gives crop → camera `T`; the camera's pose in the map is
//!   `camera_to_world = crop_to_world · T⁻¹`, and `world_to_camera = T · crop_to_world⁻¹`.
//! - **Map file** ([`file`]): binary little endian, magic `MATRMAP\0` and a format version; a
//!   file of another version, a truncated one or one whose checksum does not match is refused
//!   with one line naming it. `matr map` also writes the cloud as a binary PLY with colour.

pub mod build;
pub mod file;
pub mod localize;

use crate::data::DataError;
use crate::eval::EvalError;
use crate::geometry::Rigid;
use std::fmt;
use std::path::PathBuf;

/// Default side of the crops, metres (see the module doc).
pub const DEFAULT_CROP_SIZE: f64 = 3.0;
/// Default voxel of the map, metres: the fragments' 2.5 cm ([`FRAGMENT_VOXEL`](crate::data::prepare::FRAGMENT_VOXEL)).
pub const DEFAULT_VOXEL: f64 = 0.025;
/// The crops' grid step as a fraction of their side: neighbouring crops overlap by a quarter
/// (0.75 m at 3 m), so a surface patch that small lies whole in some crop, while a map of
/// extent E has about (E / 2.25 m)³ crops instead of the 8 times more of half overlap: the
/// ranking without a prior costs one coarse pass per crop.
pub const CROP_STEP: f64 = 0.75;
/// A cube with fewer points is no crop: a fragment holds about 10 000–40 000 points, and a
/// cube that clips a wall's corner would only give the network a sliver to match.
pub const MIN_CROP_POINTS: usize = 1000;

/// One frame that built the map.
#[derive(Clone, Debug, PartialEq)]
pub struct MapFrame {
    pub scene: String,
    pub sequence: String,
    pub number: u32,
    pub camera_to_world: Rigid,
}

/// One crop of the map (see the module doc).
#[derive(Clone, Debug, PartialEq)]
pub struct Crop {
    /// Centre of the cube, world frame.
    pub centre: [f64; 3],
    /// Half its side, metres.
    pub half_size: f64,
    /// Indices into [`Map::points`], ascending.
    pub points: Vec<u32>,
    /// (index into [`Map::frames`], voxels of the crop that frame saw first), by frame index.
    pub cameras: Vec<(u32, u32)>,
    /// The crop's local frame (a contributing camera's) to the world.
    pub crop_to_world: Rigid,
}

/// A fused map and its crops.
#[derive(Clone, Debug, PartialEq)]
pub struct Map {
    /// Voxel size, metres.
    pub voxel: f64,
    /// Crop side, metres.
    pub crop_size: f64,
    pub frames: Vec<MapFrame>,
    /// World frame, voxel order.
    pub points: Vec<[f32; 3]>,
    /// Mean colour per point (8-bit RGB).
    pub colours: Vec<[u8; 3]>,
    pub crops: Vec<Crop>,
}

impl Map {
    /// The crop's points in its local frame (what the network sees).
    pub fn crop_cloud(&self, crop: &Crop) -> Vec<[f32; 3]> {
        let world_to_crop = crop.crop_to_world.inverse();
        crop.points
            .iter()
            .map(|&i| world_to_crop.apply_f32(&self.points[i as usize]))
            .collect()
    }

    /// Whether `frame` of `sequence` in `scene` built the map.
    pub fn has_frame(&self, scene: &str, sequence: &str, number: u32) -> bool {
        self.frames
            .iter()
            .any(|f| f.number == number && f.sequence == sequence && f.scene == scene)
    }
}

/// Everything that can go wrong building, reading or using a map; each names its file or
/// option.
#[derive(Debug)]
pub enum MapError {
    /// Reading the sequences (a frame's files, poses, intrinsics).
    Data(DataError),
    /// A file that cannot be read or written.
    Io { path: PathBuf, message: String },
    /// A map file of another version, truncated or damaged.
    Format { path: PathBuf, problem: String },
    /// An option or input out of range.
    Invalid(String),
    /// The prior's frustum holds no crop.
    NoCropInFrustum { radius: f64 },
    /// No crop registered the image.
    NotLocalised(String),
    /// The network or PnP failed on a crop.
    Eval(EvalError),
}

impl fmt::Display for MapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MapError::Data(e) => write!(f, "{e}"),
            MapError::Io { path, message } => write!(f, "{}: {message}", path.display()),
            MapError::Format { path, problem } => {
                write!(f, "{}: not a usable matr map: {problem}", path.display())
            }
            MapError::Invalid(problem) => write!(f, "{problem}"),
            MapError::NoCropInFrustum { radius } => write!(
                f,
                "no crop overlaps the prior's frustum (within {radius} m of its camera): the \
                 prior points away from the mapped place"
            ),
            MapError::NotLocalised(why) => write!(f, "not localised: {why}"),
            MapError::Eval(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for MapError {}

impl From<DataError> for MapError {
    fn from(e: DataError) -> Self {
        MapError::Data(e)
    }
}

impl From<EvalError> for MapError {
    fn from(e: EvalError) -> Self {
        MapError::Eval(e)
    }
}
