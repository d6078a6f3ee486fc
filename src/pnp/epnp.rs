//! EPnP (Lepetit, Moreno-Noguer & Fua, "EPnP: An Accurate O(n) Solution to the PnP Problem",
//! IJCV 2009), for n ≥ 4 points, planar or not:
//!
//! 1. Control points from PCA of the world points: the centroid plus one point along each
//!    principal axis at one standard deviation (two axes, i.e. three control points, when the
//!    points are planar). Each point is an affine combination Xᵢ = Σⱼ αᵢⱼ Cⱼ, Σⱼ αᵢⱼ = 1.
//! 2. The same α hold in the camera frame. Each observation (u, v) gives two linear equations
//!    Σⱼ αᵢⱼ (Cⱼˣ − u Cⱼᶻ) = 0, Σⱼ αᵢⱼ (Cⱼʸ − v Cⱼᶻ) = 0 in the stacked camera control points,
//!    M·x = 0; x lies in the span of the N right-singular vectors vₖ of M with the smallest
//!    singular values (eigenvectors of MᵀM), x = Σₖ βₖvₖ, N ∈ 1..=4.
//! 3. β follows from the control-point distances, which rigid motion keeps:
//!    |Σₖ βₖ(vₖ⁽ⁱ⁾ − vₖ⁽ʲ⁾)|² = |Cᵢ − Cⱼ|², linear in the products βₖβₗ (solved by least squares, or
//!    for the products β₁βₖ alone when there are more products than distances), then refined by
//!    Gauss–Newton on the distances.
//! 4. Each N gives camera points; absolute orientation (Kabsch) gives (R, t); the N with the
//!    smallest reprojection error wins.
//!
//! Planar points (smallest principal variance < 1e-10 of the largest) use three control points
//! (a 2n×9 system, N ≤ 3). For n < 6 non-planar points P3P candidates also compete (see below).

use super::p3p::p3p;
use super::PnpError;
use crate::geometry::Rigid;
use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen, Vector2, Vector3};

/// EPnP pose from `world` points and their normalised image coordinates. Errors on fewer than
/// four points, non-finite values or coincident/collinear world points.
pub fn epnp(world: &[Vector3<f64>], normalised: &[Vector2<f64>]) -> Result<Rigid, PnpError> {
    if world.len() != normalised.len() {
        return Err(PnpError::LengthMismatch {
            points: world.len(),
            pixels: normalised.len(),
        });
    }
    let n = world.len();
    if n < 4 {
        return Err(PnpError::TooFewPoints { needed: 4, got: n });
    }
    if let Some(index) = (0..n).find(|&i| {
        !(world[i].iter().all(|v| v.is_finite()) && normalised[i].iter().all(|v| v.is_finite()))
    }) {
        return Err(PnpError::NonFinite { index });
    }

    // Step 1: control points.
    let axes = principal_axes(world).ok_or(PnpError::DegeneratePoints)?;
    let planar = axes.variances[2] < 1e-10 * axes.variances[0];
    let n_control = if planar { 3 } else { 4 };
    let mut control_world = vec![axes.centroid];
    let mut scaled_axes = Vec::with_capacity(3);
    for k in 0..n_control - 1 {
        let sd = axes.variances[k].sqrt();
        control_world.push(axes.centroid + axes.vectors[k] * sd);
        scaled_axes.push(axes.vectors[k] / sd);
    }
    let alphas: Vec<[f64; 4]> = world
        .iter()
        .map(|p| {
            let d = p - axes.centroid;
            let mut a = [0.0; 4];
            for (k, axis) in scaled_axes.iter().enumerate() {
                a[k + 1] = d.dot(axis);
            }
            a[0] = 1.0 - a[1..].iter().sum::<f64>();
            a
        })
        .collect();

    // Step 2: MᵀM accumulated row by row (3·n_control square), then its smallest eigenvectors.
    let dim = 3 * n_control;
    let mut mtm = DMatrix::<f64>::zeros(dim, dim);
    let mut row_u = DVector::<f64>::zeros(dim);
    let mut row_v = DVector::<f64>::zeros(dim);
    for (a, uv) in alphas.iter().zip(normalised) {
        for j in 0..n_control {
            row_u[3 * j] = a[j];
            row_u[3 * j + 2] = -a[j] * uv.x;
            row_v[3 * j + 1] = a[j];
            row_v[3 * j + 2] = -a[j] * uv.y;
        }
        mtm.ger(1.0, &row_u, &row_u, 1.0);
        mtm.ger(1.0, &row_v, &row_v, 1.0);
    }
    // Bounded iterations: coordinates near f64's range can overflow into inf/NaN, on which an
    // unbounded eigen-solver would never converge.
    let eig = SymmetricEigen::try_new(mtm, f64::EPSILON, 1000).ok_or(PnpError::DegeneratePoints)?;
    let mut order: Vec<usize> = (0..dim).collect();
    order.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    let null_vectors: Vec<Vec<Vector3<f64>>> = order
        .iter()
        .take(4)
        .map(|&c| {
            (0..n_control)
                .map(|j| {
                    Vector3::new(
                        eig.eigenvectors[(3 * j, c)],
                        eig.eigenvectors[(3 * j + 1, c)],
                        eig.eigenvectors[(3 * j + 2, c)],
                    )
                })
                .collect()
        })
        .collect();

    // Step 3 and 4 for every null-space dimension N.
    let mut pairs = Vec::new();
    for i in 0..n_control {
        for j in i + 1..n_control {
            pairs.push((i, j, (control_world[i] - control_world[j]).norm_squared()));
        }
    }
    let max_dims = n_control.min(4);
    let distances = Distances::new(&null_vectors[..max_dims], &pairs);
    let mut best: Option<(f64, Rigid)> = None;
    for dims in 1..=max_dims {
        let Some(initial) = distances.initial_betas(dims) else {
            continue;
        };
        // Refine within the N-dimensional span and, as the original EPnP does, also in the full
        // one from the same start (padded with zeros): a second start that rescues the cases
        // (e.g. n = 4, whose null space is 4-dimensional) where the linearisation is poor.
        let mut candidates = vec![distances.gauss_newton(initial.clone())];
        if dims < max_dims {
            let mut padded = initial;
            padded.resize(max_dims, 0.0);
            candidates.push(distances.gauss_newton(padded));
        }
        for betas in candidates
            .iter()
            .filter(|b| b.iter().all(|v| v.is_finite()))
        {
            let control_camera: Vec<Vector3<f64>> = (0..n_control)
                .map(|j| {
                    betas
                        .iter()
                        .enumerate()
                        .map(|(k, b)| null_vectors[k][j] * *b)
                        .sum()
                })
                .collect();
            let mut camera: Vec<Vector3<f64>> = alphas
                .iter()
                .map(|a| (0..n_control).map(|j| control_camera[j] * a[j]).sum())
                .collect();
            // x and −x solve M·x = 0 equally; the points must be in front of the camera.
            if camera.iter().map(|c| c.z).sum::<f64>() < 0.0 {
                camera.iter_mut().for_each(|c| *c = -*c);
            }
            let Some(pose) = absolute_orientation(world, &camera) else {
                continue;
            };
            let error = reprojection_error(&pose, world, normalised);
            if error.is_finite() && best.is_none_or(|(e, _)| error < e) {
                best = Some((error, pose));
            }
        }
    }
    // With fewer than six points the null space has several dimensions and the six distance
    // equations can trap Gauss–Newton in a spurious minimum (n = 4 does, on random data), so
    // P3P on the first three points also competes; it is exact for noise-free data.
    if n < 6 && !planar {
        let first = [world[0], world[1], world[2]];
        let rays = [0, 1, 2].map(|i| Vector3::new(normalised[i].x, normalised[i].y, 1.0));
        for pose in p3p(&first, &rays).as_slice() {
            let error = reprojection_error(pose, world, normalised);
            if error.is_finite() && best.is_none_or(|(e, _)| error < e) {
                best = Some((error, *pose));
            }
        }
    }
    best.map(|(_, pose)| pose).ok_or(PnpError::DegeneratePoints)
}

/// Centroid, principal variances (descending) and unit axes of a point set.
pub(crate) struct PrincipalAxes {
    pub centroid: Vector3<f64>,
    pub variances: [f64; 3],
    pub vectors: [Vector3<f64>; 3],
}

/// PCA of `points`; `None` when they are coincident or collinear (or not finite).
pub(crate) fn principal_axes(points: &[Vector3<f64>]) -> Option<PrincipalAxes> {
    let n = points.len() as f64;
    let centroid = points.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p - centroid;
        cov += d * d.transpose();
    }
    cov /= n;
    if !cov.iter().all(|v| v.is_finite()) {
        return None;
    }
    let eig = SymmetricEigen::try_new(cov, f64::EPSILON, 1000)?;
    let mut idx = [0, 1, 2];
    idx.sort_by(|&i, &j| eig.eigenvalues[j].total_cmp(&eig.eigenvalues[i]));
    let variances = idx.map(|i| eig.eigenvalues[i].max(0.0));
    let vectors = idx.map(|i| eig.eigenvectors.column(i).into_owned());
    // Spread must be meaningful relative to the coordinates' own magnitude (rounding noise of
    // coincident points is ~1e-16 of it), and the second axis must carry real extent.
    let magnitude = centroid.norm_squared() + variances[0];
    let ok = variances[0].is_finite()
        && variances[0] > 1e-24 * magnitude.max(f64::MIN_POSITIVE)
        && variances[1] > 1e-12 * variances[0];
    ok.then_some(PrincipalAxes {
        centroid,
        variances,
        vectors,
    })
}

/// The control-point distance equations |Σₖ βₖ(vₖ⁽ⁱ⁾ − vₖ⁽ʲ⁾)|² = dᵢⱼ² in the betas.
struct Distances {
    /// Per pair p: Sₚ[k][l] = Δvₖ·Δvₗ, so that the left side is βᵀSₚβ.
    gram: Vec<DMatrix<f64>>,
    targets: Vec<f64>,
}

impl Distances {
    fn new(null_vectors: &[Vec<Vector3<f64>>], pairs: &[(usize, usize, f64)]) -> Self {
        let dims = null_vectors.len();
        let gram = pairs
            .iter()
            .map(|&(i, j, _)| {
                let deltas: Vec<Vector3<f64>> = null_vectors.iter().map(|v| v[i] - v[j]).collect();
                DMatrix::from_fn(dims, dims, |k, l| deltas[k].dot(&deltas[l]))
            })
            .collect();
        Distances {
            gram,
            targets: pairs.iter().map(|p| p.2).collect(),
        }
    }

    /// Betas of the first `dims` null vectors by linearisation: least squares in the products
    /// βₖβₗ (all of them when the distances suffice, else only β₁βₖ), then square roots.
    fn initial_betas(&self, dims: usize) -> Option<Vec<f64>> {
        let mut betas = vec![0.0; dims];
        if dims == 1 {
            // Least squares on the distances themselves: β = Σ|Δv|·d / Σ|Δv|².
            let (num, den) = self
                .gram
                .iter()
                .zip(&self.targets)
                .fold((0.0, 0.0), |(a, b), (g, d2)| {
                    (a + g[(0, 0)].sqrt() * d2.sqrt(), b + g[(0, 0)])
                });
            if !(den > 0.0) {
                return None;
            }
            betas[0] = num / den;
            return Some(betas);
        }
        let pairs = self.targets.len();
        let full = dims * (dims + 1) / 2 <= pairs;
        let products: Vec<(usize, usize)> = if full {
            (0..dims)
                .flat_map(|k| (k..dims).map(move |l| (k, l)))
                .collect()
        } else {
            (0..dims).map(|l| (0, l)).collect()
        };
        let lin = DMatrix::from_fn(pairs, products.len(), |p, c| {
            let (k, l) = products[c];
            if k == l {
                self.gram[p][(k, l)]
            } else {
                2.0 * self.gram[p][(k, l)]
            }
        });
        let rhs = DVector::from_column_slice(&self.targets);
        let mut b = lin.svd(true, true).solve(&rhs, 1e-12).ok()?;
        if b[0] < 0.0 {
            b = -b;
        }
        let b1 = b[0].max(0.0).sqrt();
        if !(b1 > 0.0) {
            return None;
        }
        betas[0] = b1;
        if full && dims == 2 {
            betas[1] = b[2].abs().sqrt() * b[1].signum();
        } else {
            for (l, beta) in betas.iter_mut().enumerate().skip(1) {
                let c = products.iter().position(|&pr| pr == (0, l))?;
                *beta = b[c] / b1;
            }
        }
        Some(betas)
    }

    fn residuals(&self, betas: &DVector<f64>) -> DVector<f64> {
        let dims = betas.len();
        DVector::from_iterator(
            self.targets.len(),
            self.gram
                .iter()
                .zip(&self.targets)
                .map(|(g, d2)| betas.dot(&(g.view((0, 0), (dims, dims)) * betas)) - d2),
        )
    }

    /// Gauss–Newton on rₚ = βᵀSₚβ − dₚ² (Jₚ = 2Sₚβ) in as many betas as given, until the cost
    /// stops falling by 1 %.
    fn gauss_newton(&self, betas: Vec<f64>) -> Vec<f64> {
        let dims = betas.len();
        let mut b = DVector::from_vec(betas);
        let mut res = self.residuals(&b);
        let mut cost = res.norm_squared();
        for _ in 0..20 {
            let mut jac = DMatrix::zeros(self.targets.len(), dims);
            for (p, g) in self.gram.iter().enumerate() {
                let gb = g.view((0, 0), (dims, dims)) * &b;
                jac.set_row(p, &(gb.transpose() * 2.0));
            }
            let Ok(step) = jac.svd(true, true).solve(&res, 1e-14) else {
                break;
            };
            let candidate = &b - step;
            let r = self.residuals(&candidate);
            let c = r.norm_squared();
            if !(c < cost) {
                break;
            }
            let converged = c > 0.99 * cost;
            (b, res, cost) = (candidate, r, c);
            if converged {
                break;
            }
        }
        b.iter().copied().collect()
    }
}

/// The rigid (R, t) minimising Σ|R·wᵢ + t − cᵢ|² (Kabsch/Umeyama without scale).
pub(crate) fn absolute_orientation(
    world: &[Vector3<f64>],
    camera: &[Vector3<f64>],
) -> Option<Rigid> {
    let n = world.len() as f64;
    let cw = world.iter().sum::<Vector3<f64>>() / n;
    let cc = camera.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (w, c) in world.iter().zip(camera) {
        h += (c - cc) * (w - cw).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let rotation = u * d * v_t;
    let translation = cc - rotation * cw;
    (rotation
        .iter()
        .chain(translation.iter())
        .all(|v| v.is_finite()))
    .then_some(Rigid {
        rotation,
        translation,
    })
}

/// Sum of squared reprojection errors in normalised coordinates. Points behind the camera are
/// projected as they are (their error is large anyway), so that one noisy point cannot make
/// every candidate unusable.
fn reprojection_error(pose: &Rigid, world: &[Vector3<f64>], normalised: &[Vector2<f64>]) -> f64 {
    world
        .iter()
        .zip(normalised)
        .map(|(w, uv)| {
            let c = pose.apply_vector(w);
            (c.x / c.z - uv.x).powi(2) + (c.y / c.z - uv.y).powi(2)
        })
        .sum()
}
