//! The ground-truth pixel–point correspondences of a pair (docs/method/06-patches.md §6.6): the
//! labels of the fine loss, from the depth map, the intrinsics and the true pose.

use super::camera::back_project;
use super::{DepthImage, Intrinsics, PointIndex, Rigid, SearchError};

/// Pixel–point ground-truth correspondences (docs/method/06-patches.md §6.6), ordered by pixel.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GtCorrespondences {
    /// (row, col) of each pixel.
    pub pixels: Vec<[u32; 2]>,
    /// Index into the cloud.
    pub point_indices: Vec<u32>,
    /// row·W + col.
    pub flat_pixels: Vec<u32>,
}

/// Ground-truth correspondences (docs/method/06-patches.md §6.6): mutual nearest neighbours in 3D
/// between the valid-pixel points and the points moved to the camera by `transform`, kept when
/// closer than `radius_3d` and when the pixel is within `radius_2d` of the point's projection
/// truncated toward zero. Both tests are strict (<).
pub fn ground_truth_correspondences(
    depth: &DepthImage,
    k: &Intrinsics,
    points: &[[f32; 3]],
    transform: &Rigid,
    radius_3d: f64,
    radius_2d: f64,
) -> Result<GtCorrespondences, SearchError> {
    let (pixel_points, pixels) = back_project(depth, k).compact();
    if pixel_points.is_empty() || points.is_empty() {
        return Ok(GtCorrespondences::default());
    }
    let camera_points = transform.apply_points(points);
    let pixel_to_point = PointIndex::new(&camera_points)?.nearest_all(&pixel_points)?;
    let point_to_pixel = PointIndex::new(&pixel_points)?.nearest_all(&camera_points)?;
    let mut gt = GtCorrespondences::default();
    for (i, nn) in pixel_to_point.iter().enumerate() {
        let j = nn.index as usize;
        if point_to_pixel[j].index as usize != i || nn.dist2.sqrt() >= radius_3d {
            continue;
        }
        let p = camera_points[j];
        let [row, col] = k.project(&[p[0] as f64, p[1] as f64, p[2] as f64]);
        let [pr, pc] = pixels[i];
        let (dr, dc) = (pr as f64 - row.trunc(), pc as f64 - col.trunc());
        if (dr * dr + dc * dc).sqrt() < radius_2d {
            gt.pixels.push(pixels[i]);
            gt.point_indices.push(j as u32);
            gt.flat_pixels.push(pr * depth.width as u32 + pc);
        }
    }
    Ok(gt)
}
