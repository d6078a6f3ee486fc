//! Back-projection of the depth map (docs/method/06-patches.md §6.1) and projection of the
//! fragment into the image (§6.2), in the fixed float32 operation order of the parent module.

use rayon::prelude::*;

use super::{PatchError, DEPTH_SCALE, MAX_DEPTH, MIN_PROJECTION_DEPTH};
use crate::geometry::BackProjection;

fn check_intrinsics(k: [f32; 4]) -> Result<(), PatchError> {
    let ok = k.iter().all(|v| v.is_finite()) && k[0] > 0.0 && k[1] > 0.0;
    if ok {
        Ok(())
    } else {
        Err(PatchError::BadIntrinsics(k))
    }
}

/// Back-projects a depth map in millimetres (§6.1): z = depth/1000, 0 beyond 6 m;
/// X = ((col − cx)·z)/fx, Y = ((row − cy)·z)/fy, Z = z, in f32 as the model does; a pixel is
/// valid iff z > 0 and invalid pixels sit at (0, 0, 0). (The data loader's f64
/// [`crate::geometry::camera::back_project`] fills the same type for the ground truth.)
pub fn back_project(
    depth_mm: &[f32],
    height: usize,
    width: usize,
    k: [f32; 4],
) -> Result<BackProjection, PatchError> {
    if depth_mm.len() != height * width {
        return Err(PatchError::DepthSize {
            len: depth_mm.len(),
            height,
            width,
        });
    }
    check_intrinsics(k)?;
    if let Some(index) = depth_mm.iter().position(|d| !(d.is_finite() && *d >= 0.0)) {
        return Err(PatchError::BadDepth {
            index,
            value: depth_mm[index],
        });
    }
    let [fx, fy, cx, cy] = k;
    let (points, valid) = depth_mm
        .par_iter()
        .enumerate()
        .map(|(i, &mm)| {
            let z = mm / DEPTH_SCALE;
            let z = if z > MAX_DEPTH { 0.0 } else { z };
            if z > 0.0 {
                let (row, col) = ((i / width) as f32, (i % width) as f32);
                ([(col - cx) * z / fx, (row - cy) * z / fy, z], true)
            } else {
                ([0.0; 3], false)
            }
        })
        .unzip();
    Ok(BackProjection {
        width,
        height,
        points,
        valid,
    })
}

/// Fragment points moved to the camera frame, with their pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraPoints {
    /// x_cam = R·x + t, per axis ((r₀x + r₁y) + r₂z) + t.
    pub points: Vec<[f32; 3]>,
    /// (row, col) floats: no rounding, no bounds check (§6.2).
    pub pixels: Vec<[f32; 2]>,
}

/// Moves fragment-frame `points` to the camera by `cloud_to_camera` (row-major 4×4) and projects
/// them (§6.2): row = (fy·Y)/max(Z, 1e-8) + cy, col = (fx·X)/max(Z, 1e-8) + cx.
pub fn project_points(
    points: &[[f32; 3]],
    cloud_to_camera: &[f32; 16],
    k: [f32; 4],
) -> Result<CameraPoints, PatchError> {
    let t = cloud_to_camera;
    if t.iter().any(|v| !v.is_finite()) || t[12..] != [0.0, 0.0, 0.0, 1.0] {
        return Err(PatchError::BadTransform(*t));
    }
    check_intrinsics(k)?;
    if let Some(index) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(PatchError::NonFinitePoint { index });
    }
    let [fx, fy, cx, cy] = k;
    let (points, pixels) = points
        .par_iter()
        .map(|p| {
            let q: [f32; 3] = std::array::from_fn(|a| {
                t[4 * a] * p[0] + t[4 * a + 1] * p[1] + t[4 * a + 2] * p[2] + t[4 * a + 3]
            });
            let z = q[2].max(MIN_PROJECTION_DEPTH);
            (q, [fy * q[1] / z + cy, fx * q[0] / z + cx])
        })
        .unzip();
    Ok(CameraPoints { points, pixels })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::patches::ImagePatches;

    #[test]
    fn back_projection_follows_the_model() {
        let k = [500.0, 400.0, 1.5, 0.5];
        let depth = [2000.0, 0.0, 6000.0, 6001.0, 65535.0, 1500.0];
        let b = back_project(&depth, 2, 3, k).unwrap();
        assert_eq!(b.valid, [true, false, true, false, false, true]);
        assert_eq!(
            b.points[0],
            [(0.0 - 1.5) * 2.0 / 500.0, -0.5 * 2.0 / 400.0, 2.0]
        );
        assert_eq!(b.points[3], [0.0; 3]);
        assert_eq!(b.points[5][2], 1.5);
        assert!(matches!(
            back_project(&depth, 3, 3, k),
            Err(PatchError::DepthSize { .. })
        ));
        assert!(matches!(
            back_project(&[-1.0], 1, 1, k),
            Err(PatchError::BadDepth { index: 0, .. })
        ));
        assert!(back_project(&depth, 2, 3, [0.0, 1.0, 0.0, 0.0]).is_err());
        let p = ImagePatches::new(8, 8, [4, 4]).unwrap();
        assert_eq!(p.node_validity(None).unwrap(), vec![true; 21]);
        assert!(p.node_validity(Some(&b)).is_err());
    }

    #[test]
    fn projection_moves_then_divides() {
        let mut t = [0f32; 16];
        for i in [0, 5, 10, 15] {
            t[i] = 1.0;
        }
        t[11] = 1.0; // z + 1
        let c = project_points(
            &[[0.5, -0.25, 1.0], [0.0, 0.0, -1.0]],
            &t,
            [100.0, 200.0, 3.0, 4.0],
        )
        .unwrap();
        assert_eq!(c.points[0], [0.5, -0.25, 2.0]);
        assert_eq!(
            c.pixels[0],
            [200.0 * -0.25 / 2.0 + 4.0, 100.0 * 0.5 / 2.0 + 3.0]
        );
        // On the camera plane: Z clamps to 1e-8, the pixel stays finite.
        assert!(c.pixels[1].iter().all(|v| v.is_finite()));
        t[12] = 1.0;
        assert!(matches!(
            project_points(&[], &t, [1.0; 4]),
            Err(PatchError::BadTransform(_))
        ));
    }
}
