//! Pinhole camera: intrinsics, depth back-projection (docs/method/06-patches.md §6.1) and point
//! projection (docs/method/06-patches.md §6.2).
//!
//! Pixels are (row, col); col = fx·X/Z + cx, row = fy·Y/Z + cy (docs/conventions.md), no +0.5
//! offset.

use std::fmt;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::depth::DepthImage;
use super::se3::Rigid;

/// Depths above this many millimetres (6 m) are dropped, as in the reference model.
pub const MAX_DEPTH_MM: u16 = 6000;
/// Depth value 7-Scenes uses for "no measurement" (0 is the other invalid value).
pub const INVALID_DEPTH_MM: u16 = 65535;
/// Lower bound on Z in projection, so points on or behind the camera plane do not divide by 0.
pub const MIN_PROJECTION_DEPTH: f64 = 1e-8;

/// Pinhole intrinsics in pixels: finite values, positive focal lengths. The fields are private so
/// that every value went through [`Intrinsics::new`]; code taking an `Intrinsics` never re-checks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
}

#[derive(Debug)]
pub enum CameraError {
    /// Focal lengths must be finite and > 0, centres finite.
    InvalidIntrinsics { fx: f64, fy: f64, cx: f64, cy: f64 },
    /// An intrinsics file could not be read.
    Io { path: PathBuf, message: String },
    /// An intrinsics file is not a 3×3 pinhole matrix.
    BadFile { path: PathBuf, message: String },
}

impl fmt::Display for CameraError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CameraError::InvalidIntrinsics { fx, fy, cx, cy } => write!(
                f,
                "invalid intrinsics fx={fx} fy={fy} cx={cx} cy={cy}: focal lengths must be finite and positive"
            ),
            CameraError::Io { path, message } => write!(f, "{}: {message}", path.display()),
            CameraError::BadFile { path, message } => write!(
                f,
                "{}: not a 3×3 intrinsics matrix: {message}",
                path.display()
            ),
        }
    }
}

impl std::error::Error for CameraError {}

impl Intrinsics {
    /// The one constructor: finite values and fx, fy > 0, or [`CameraError::InvalidIntrinsics`].
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, CameraError> {
        let ok = fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0;
        if !ok || !cx.is_finite() || !cy.is_finite() {
            return Err(CameraError::InvalidIntrinsics { fx, fy, cx, cy });
        }
        Ok(Intrinsics { fx, fy, cx, cy })
    }

    pub fn fx(&self) -> f64 {
        self.fx
    }

    pub fn fy(&self) -> f64 {
        self.fy
    }

    pub fn cx(&self) -> f64 {
        self.cx
    }

    pub fn cy(&self) -> f64 {
        self.cy
    }

    /// The 7-Scenes depth camera (585, 585, 320, 240) scaled to a `width × height` image: focal
    /// length scales with the width (square pixels), the principal point sits at the centre.
    /// A zero width gives a zero focal length, hence an error.
    pub fn for_size(width: u32, height: u32) -> Result<Intrinsics, CameraError> {
        let f = 585.0 * width as f64 / 640.0;
        Self::new(f, f, width as f64 / 2.0, height as f64 / 2.0)
    }

    /// Pixel (row, col) to normalised image coordinates (x, y) with x along columns.
    pub fn normalise(&self, row_col: [f64; 2]) -> nalgebra::Vector2<f64> {
        nalgebra::Vector2::new(
            (row_col[1] - self.cx) / self.fx,
            (row_col[0] - self.cy) / self.fy,
        )
    }

    /// From `[fx, fy, cx, cy]` (the docs/conventions.md order).
    pub fn from_array(k: [f64; 4]) -> Result<Self, CameraError> {
        Self::new(k[0], k[1], k[2], k[3])
    }

    pub fn to_array(&self) -> [f64; 4] {
        [self.fx, self.fy, self.cx, self.cy]
    }

    /// The 7-Scenes depth camera: 585, 585, 320, 240.
    pub fn seven_scenes() -> Self {
        Intrinsics {
            fx: 585.0,
            fy: 585.0,
            cx: 320.0,
            cy: 240.0,
        }
    }

    /// Reads a whitespace-separated 3×3 matrix `fx 0 cx / 0 fy cy / 0 0 1`
    /// (`camera-intrinsics.txt`). Skew and the last row are checked, not silently ignored.
    pub fn read_file(path: &Path) -> Result<Self, CameraError> {
        let [fx, fy, cx, cy] = Self::read_file_values(path)?;
        Self::new(fx, fy, cx, cy).map_err(|e| CameraError::BadFile {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// [`Self::read_file`]'s `[fx, fy, cx, cy]` before the sign check, for readers that accept a
    /// negative focal length (a mirrored camera axis, `data::sequence::standard_camera`).
    pub fn read_file_values(path: &Path) -> Result<[f64; 4], CameraError> {
        let text = std::fs::read_to_string(path).map_err(|e| CameraError::Io {
            path: path.to_path_buf(),
            message: format!("cannot read: {e}"),
        })?;
        Self::parse_matrix(&text).map_err(|message| CameraError::BadFile {
            path: path.to_path_buf(),
            message,
        })
    }

    fn parse_matrix(text: &str) -> Result<[f64; 4], String> {
        let values: Vec<f64> = text
            .split_whitespace()
            .map(|t| {
                t.parse::<f64>()
                    .map_err(|_| format!("'{t}' is not a number"))
            })
            .collect::<Result<_, _>>()?;
        if values.len() != 9 {
            return Err(format!("expected 9 numbers, found {}", values.len()));
        }
        let zero_entries = [
            (1, "K[0][1] (skew)"),
            (3, "K[1][0]"),
            (6, "K[2][0]"),
            (7, "K[2][1]"),
        ];
        for (i, name) in zero_entries {
            if values[i] != 0.0 {
                return Err(format!("{name} is {}, expected 0", values[i]));
            }
        }
        if values[8] != 1.0 {
            return Err(format!("K[2][2] is {}, expected 1", values[8]));
        }
        Ok([values[0], values[4], values[2], values[5]])
    }

    /// Pixel (row, col) of a camera-frame point, as floats: no rounding and no bounds check;
    /// Z is clamped to ≥ [`MIN_PROJECTION_DEPTH`], so points behind the camera land far away.
    pub fn project(&self, p: &[f64; 3]) -> [f64; 2] {
        let z = p[2].max(MIN_PROJECTION_DEPTH);
        [self.fy * p[1] / z + self.cy, self.fx * p[0] / z + self.cx]
    }

    /// Camera-frame point of pixel (row, col) at depth `z` metres.
    pub fn unproject(&self, row: f64, col: f64, z: f64) -> [f64; 3] {
        [
            (col - self.cx) * z / self.fx,
            (row - self.cy) * z / self.fy,
            z,
        ]
    }
}

/// Projects fragment-frame points through `cloud_to_camera` to (row, col)
/// (docs/method/06-patches.md §6.2).
pub fn project_points(
    k: &Intrinsics,
    cloud_to_camera: &Rigid,
    points: &[[f32; 3]],
) -> Vec<[f32; 2]> {
    points
        .par_iter()
        .map(|p| {
            let cam = cloud_to_camera.apply(&[p[0] as f64, p[1] as f64, p[2] as f64]);
            let [row, col] = k.project(&cam);
            [row as f32, col as f32]
        })
        .collect()
}

/// The depth map as a dense point grid (docs/method/06-patches.md §6.1): one entry per pixel,
/// row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct BackProjection {
    pub width: usize,
    pub height: usize,
    /// Camera-frame point of every pixel; (0, 0, 0) where invalid.
    pub points: Vec<[f32; 3]>,
    /// Pixel has a usable depth: not 0, not 65535, not beyond 6 m.
    pub valid: Vec<bool>,
}

impl BackProjection {
    /// (row, col) of flat pixel index `i`.
    pub fn pixel(&self, i: usize) -> [u32; 2] {
        [(i / self.width) as u32, (i % self.width) as u32]
    }

    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|&&v| v).count()
    }

    /// Only the valid pixels, in row-major order: their points and (row, col).
    pub fn compact(&self) -> (Vec<[f32; 3]>, Vec<[u32; 2]>) {
        let mut points = Vec::with_capacity(self.valid_count());
        let mut pixels = Vec::with_capacity(points.capacity());
        for (i, (&p, &v)) in self.points.iter().zip(&self.valid).enumerate() {
            if v {
                points.push(p);
                pixels.push(self.pixel(i));
            }
        }
        (points, pixels)
    }
}

/// Whether a raw depth value is a measurement the model uses.
pub fn depth_is_valid(mm: u16) -> bool {
    mm != 0 && mm != INVALID_DEPTH_MM && mm <= MAX_DEPTH_MM
}

/// Back-projects every pixel: z = mm/1000, X = (col − cx)·z/fx, Y = (row − cy)·z/fy, using the
/// correct integer row (docs/method/06-patches.md §6.6 notes the reference's fractional-row quirk;
/// we do not copy it). Computed in f64, stored as f32.
pub fn back_project(depth: &DepthImage, k: &Intrinsics) -> BackProjection {
    let width = depth.width;
    let points = depth
        .mm
        .par_iter()
        .enumerate()
        .map(|(i, &mm)| {
            if depth_is_valid(mm) {
                let p = k.unproject((i / width) as f64, (i % width) as f64, mm as f64 / 1000.0);
                [p[0] as f32, p[1] as f32, p[2] as f32]
            } else {
                [0.0; 3]
            }
        })
        .collect();
    BackProjection {
        width,
        height: depth.height,
        points,
        valid: depth.mm.iter().map(|&mm| depth_is_valid(mm)).collect(),
    }
}
