//! Rigid transforms (SE(3)) in f64.
//!
//! [`Rigid`] is the project's one transform type (poses, ground truth, PnP estimates, the
//! renderer's cameras). It stores the rotation matrix and translation as they were given, rather
//! than an `nalgebra::Isometry3` (which keeps a quaternion): a 4×4 read from JSON and written back
//! is then bit-identical. Points stay f32 (the network's type); the arithmetic is done in f64.

use std::fmt;
use std::ops::Mul;

use rayon::prelude::*;

use nalgebra::{Matrix3, Matrix4, Vector3};

/// Tolerance of [`Rigid::from_rows`] and friends: max |RᵀR − I| entry, |det R − 1| and the last row.
/// 1e-3, not tighter: every 7-Scenes redkitchen seq-01 pose deviates by 1.1e-4 to 2.8e-4
/// (det ≈ 0.9996) and must still load; use [`Rigid::orthonormalized`] to clean such input up.
pub const RIGIDITY_TOLERANCE: f64 = 1e-3;

/// Why a 4×4 matrix is not a rigid transform.
#[derive(Debug, Clone, PartialEq)]
pub enum Se3Error {
    /// An entry is NaN or infinite.
    NotFinite,
    /// The last row is not (0, 0, 0, 1).
    BadLastRow([f64; 4]),
    /// RᵀR differs from the identity by `max_deviation` (largest absolute entry).
    NotOrthonormal { max_deviation: f64 },
    /// det R is `det` instead of +1 (e.g. a reflection).
    BadDeterminant { det: f64 },
}

impl fmt::Display for Se3Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Se3Error::NotFinite => write!(f, "transform has a NaN or infinite entry"),
            Se3Error::BadLastRow(r) => write!(
                f,
                "transform's last row is {r:?}, expected [0, 0, 0, 1]"
            ),
            Se3Error::NotOrthonormal { max_deviation } => write!(
                f,
                "transform's rotation is not orthonormal (max |RᵀR − I| = {max_deviation:.3e}, tolerance {RIGIDITY_TOLERANCE:e})"
            ),
            Se3Error::BadDeterminant { det } => {
                write!(f, "transform's rotation has determinant {det}, expected +1")
            }
        }
    }
}

impl std::error::Error for Se3Error {}

/// A rigid transform x ↦ R·x + t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Default for Rigid {
    fn default() -> Self {
        Rigid::identity()
    }
}

impl Rigid {
    pub fn identity() -> Self {
        Rigid {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Checks that `rotation` is a rotation (orthonormal within [`RIGIDITY_TOLERANCE`], det +1).
    pub fn from_parts(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Result<Self, Se3Error> {
        if rotation
            .iter()
            .chain(translation.iter())
            .any(|v| !v.is_finite())
        {
            return Err(Se3Error::NotFinite);
        }
        let max_deviation = (rotation.transpose() * rotation - Matrix3::identity()).amax();
        if max_deviation > RIGIDITY_TOLERANCE {
            return Err(Se3Error::NotOrthonormal { max_deviation });
        }
        let det = rotation.determinant();
        if (det - 1.0).abs() > RIGIDITY_TOLERANCE {
            return Err(Se3Error::BadDeterminant { det });
        }
        Ok(Rigid {
            rotation,
            translation,
        })
    }

    /// From a row-major 4×4 (the JSON layout of docs/conventions.md), validated.
    pub fn from_rows(m: &[[f64; 4]; 4]) -> Result<Self, Se3Error> {
        Self::from_matrix(&Matrix4::from_fn(|r, c| m[r][c]))
    }

    /// From a homogeneous 4×4 matrix, validated.
    pub fn from_matrix(m: &Matrix4<f64>) -> Result<Self, Se3Error> {
        if m.iter().any(|v| !v.is_finite()) {
            return Err(Se3Error::NotFinite);
        }
        let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        let expected = [0.0, 0.0, 0.0, 1.0];
        if last
            .iter()
            .zip(expected)
            .any(|(a, b)| (a - b).abs() > RIGIDITY_TOLERANCE)
        {
            return Err(Se3Error::BadLastRow(last));
        }
        let rotation = m.fixed_view::<3, 3>(0, 0).into_owned();
        let translation = m.fixed_view::<3, 1>(0, 3).into_owned();
        Self::from_parts(rotation, translation)
    }

    /// The same transform with R replaced by the nearest rotation (Frobenius norm, via SVD:
    /// R = UΣVᵀ ↦ UVᵀ). Removes the small drift of recorded poses before they are composed and
    /// inverted (the inverse uses Rᵀ, exact only for an orthonormal R).
    pub fn orthonormalized(&self) -> Rigid {
        let svd = self.rotation.svd(true, true);
        let (u, v_t) = (
            svd.u.expect("SVD computed with U"),
            svd.v_t.expect("SVD computed with Vᵀ"),
        );
        let mut rotation = u * v_t;
        if rotation.determinant() < 0.0 {
            // Only reachable for a reflection, which `from_parts` already rejects; kept so the
            // result is always a rotation.
            let mut u = u;
            u.column_mut(2).neg_mut();
            rotation = u * v_t;
        }
        Rigid {
            rotation,
            translation: self.translation,
        }
    }

    /// Row-major 4×4 with last row exactly (0, 0, 0, 1).
    pub fn to_rows(&self) -> [[f64; 4]; 4] {
        let m = self.to_matrix();
        std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
    }

    /// Row-major 4×4 as 16 `f32`: the network's `transform` input.
    pub fn to_f32_row_major(&self) -> [f32; 16] {
        let r = self.to_rows();
        std::array::from_fn(|i| r[i / 4][i % 4] as f32)
    }

    pub fn to_matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// `self ∘ other`: first `other`, then `self` (same as `self * other`).
    pub fn compose(&self, other: &Rigid) -> Rigid {
        Rigid {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    /// The inverse x ↦ Rᵀ·(x − t) (exact for a rotation; uses the transpose, not a matrix inverse).
    pub fn inverse(&self) -> Rigid {
        let rt = self.rotation.transpose();
        Rigid {
            rotation: rt,
            translation: -(rt * self.translation),
        }
    }

    pub fn apply(&self, p: &[f64; 3]) -> [f64; 3] {
        let q = self.apply_vector(&Vector3::from(*p));
        [q.x, q.y, q.z]
    }

    /// R·p + t on an nalgebra vector (the type of the PnP solvers and the renderer).
    pub fn apply_vector(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// Transforms one f32 point with f64 arithmetic.
    pub fn apply_f32(&self, p: &[f32; 3]) -> [f32; 3] {
        let q = self.apply(&[p[0] as f64, p[1] as f64, p[2] as f64]);
        [q[0] as f32, q[1] as f32, q[2] as f32]
    }

    /// Transforms every point (f64 arithmetic, f32 result; in parallel).
    pub fn apply_points(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        points.par_iter().map(|p| self.apply_f32(p)).collect()
    }

    /// Rotation angle in radians, in [0, π] (from the trace, clamped against rounding).
    pub fn rotation_angle(&self) -> f64 {
        ((self.rotation.trace() - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
    }
}

impl Mul for Rigid {
    type Output = Rigid;
    fn mul(self, rhs: Rigid) -> Rigid {
        self.compose(&rhs)
    }
}
