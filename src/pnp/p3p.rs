//! P3P by Lambda Twist (Persson & Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective
//! Three Point (P3P) Solver", ECCV 2018), written from the paper's derivation:
//!
//! 1. Unknown depths λᵢ > 0 along unit bearings yᵢ put the points at λᵢyᵢ in the camera. Rigid
//!    motion keeps distances, so |λᵢyᵢ − λⱼyⱼ|² = aᵢⱼ = |Xᵢ − Xⱼ|², i.e. λᵀMᵢⱼλ = aᵢⱼ with
//!    Mᵢⱼ the quadratic form λᵢ² + λⱼ² − 2bᵢⱼλᵢλⱼ, bᵢⱼ = yᵢ·yⱼ.
//! 2. Eliminating the right-hand sides gives two homogeneous conics
//!    D₁ = a₂₃M₁₂ − a₁₂M₂₃ and D₂ = a₂₃M₁₃ − a₁₃M₂₃ with λᵀD₁λ = λᵀD₂λ = 0.
//! 3. Every member D₀ = D₁ + γD₂ of the pencil also vanishes at λ. A real root γ of the cubic
//!    det(D₁ + γD₂) = 0 makes D₀ singular: a pair of lines through all intersection points.
//! 4. With D₀'s non-zero eigenpairs (σ₊ > 0, u₊), (σ₋ < 0, u₋), λᵀD₀λ = σ₊(u₊·λ)² + σ₋(u₋·λ)²,
//!    so u₊·λ = ±s·u₋·λ with s = √(−σ₋/σ₊): λ lies on one of two planes through the origin.
//! 5. On each plane λ = αe + βf; λᵀD₁λ = 0 is a binary quadratic in (α, β) giving ≤ 2 rays;
//!    the scale follows from the distances, and only rays with all λᵢ > 0 are kept (≤ 4 total).
//! 6. A few Gauss–Newton steps on the three distance equations polish λ; then the rotation
//!    maps the world triangle (X₁−X₂, X₁−X₃, their cross product) onto the camera one, and
//!    t = λ₁y₁ − R·X₁.

use crate::geometry::Rigid;
use nalgebra::{Matrix3, Vector3};

/// Up to four P3P poses, without allocation (the RANSAC inner loop calls P3P thousands of times).
#[derive(Clone, Copy, Debug)]
pub struct P3pSolutions {
    poses: [Rigid; 4],
    len: usize,
}

impl P3pSolutions {
    fn empty() -> Self {
        let zero = Rigid {
            rotation: Matrix3::zeros(),
            translation: Vector3::zeros(),
        };
        P3pSolutions {
            poses: [zero; 4],
            len: 0,
        }
    }

    fn push(&mut self, pose: Rigid) {
        if self.len < 4 {
            self.poses[self.len] = pose;
            self.len += 1;
        }
    }

    pub fn as_slice(&self) -> &[Rigid] {
        &self.poses[..self.len]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// All poses (≤ 4) with the three `world` points in front of the camera and on the rays
/// `bearings` (any non-zero length; for pixels use (x_n, y_n, 1)). Degenerate input (collinear
/// or coincident world points, parallel rays, non-finite values) gives no solution.
pub fn p3p(world: &[Vector3<f64>; 3], bearings: &[Vector3<f64>; 3]) -> P3pSolutions {
    let mut out = P3pSolutions::empty();
    let mut y = [Vector3::zeros(); 3];
    for (yi, b) in y.iter_mut().zip(bearings) {
        let n = b.norm();
        if !(n.is_finite() && n > 0.0) {
            return out;
        }
        *yi = b / n;
    }
    let (b12, b13, b23) = (y[0].dot(&y[1]), y[0].dot(&y[2]), y[1].dot(&y[2]));
    // Parallel rays make the distance equations rank-deficient.
    if [b12, b13, b23].iter().any(|b| 1.0 - b.abs() < 1e-14) {
        return out;
    }
    let d12 = world[0] - world[1];
    let d13 = world[0] - world[2];
    let n_world = d12.cross(&d13);
    let (a12, a13, a23) = (
        d12.norm_squared(),
        d13.norm_squared(),
        (world[1] - world[2]).norm_squared(),
    );
    if !(n_world.norm_squared() > 1e-20 * a12 * a13) {
        return out; // collinear or coincident world points (or NaN)
    }
    let Some(world_frame_inv) = Matrix3::from_columns(&[d12, d13, n_world]).try_inverse() else {
        return out;
    };

    // Step 2: the two homogeneous conics.
    let m12 = Matrix3::new(1.0, -b12, 0.0, -b12, 1.0, 0.0, 0.0, 0.0, 0.0);
    let m13 = Matrix3::new(1.0, 0.0, -b13, 0.0, 0.0, 0.0, -b13, 0.0, 1.0);
    let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, -b23, 0.0, -b23, 1.0);
    let d1 = m12 * a23 - m23 * a12;
    let d2 = m13 * a23 - m23 * a13;

    // Step 3: det(D₁ + γD₂) = c₃γ³ + c₂γ² + c₁γ + c₀; c₀ and c₃ are the determinants, the middle
    // coefficients follow from the values at γ = ±1 (exact up to rounding, fewer formulas to trust).
    let c0 = d1.determinant();
    let c3 = d2.determinant();
    let f_plus = (d1 + d2).determinant();
    let f_minus = (d1 - d2).determinant();
    let c2 = 0.5 * (f_plus + f_minus) - c0;
    let c1 = 0.5 * (f_plus - f_minus) - c3;
    // Solve in γ, or in μ = 1/γ (D₀ ∝ μD₁ + D₂) when that polynomial is better conditioned.
    let use_gamma = c3.abs() >= c0.abs();
    let (roots, n_roots) = if use_gamma {
        real_cubic_roots(c3, c2, c1, c0)
    } else {
        real_cubic_roots(c0, c1, c2, c3)
    };
    // Any real root whose degenerate conic is a real line pair (indefinite, eigenvalue product
    // < 0) contains every real solution; take the most clearly indefinite one.
    let mut best: Option<(f64, Matrix3<f64>)> = None;
    for &r in &roots[..n_roots] {
        let d0 = if use_gamma { d1 + d2 * r } else { d1 * r + d2 };
        let (trace, minors) = trace_and_minor_sum(&d0);
        let indefiniteness = minors / (trace * trace + minors.abs()).max(f64::MIN_POSITIVE);
        if best.is_none_or(|(b, _)| indefiniteness < b) {
            best = Some((indefiniteness, d0));
        }
    }
    let Some((_, d0)) = best else {
        return out;
    };

    // Step 4: eigenpairs of the singular D₀. Its characteristic polynomial is
    // σ(σ² − tr·σ + m) with m the sum of principal 2×2 minors.
    let (trace, minors) = trace_and_minor_sum(&d0);
    let disc = (trace * trace - 4.0 * minors).max(0.0).sqrt();
    let (sigma_a, sigma_b) = (0.5 * (trace + disc), 0.5 * (trace - disc));
    // Order so that |σ_p| ≥ |σ_n| with opposite signs when the pair is real.
    let (sigma_p, sigma_n) = if sigma_a.abs() >= sigma_b.abs() {
        (sigma_a, sigma_b)
    } else {
        (sigma_b, sigma_a)
    };
    if sigma_p == 0.0 {
        return out;
    }
    let (Some(u_p), Some(u_n)) = (
        symmetric_eigenvector(&d0, sigma_p),
        symmetric_eigenvector(&d0, sigma_n),
    ) else {
        return out;
    };
    let s = (-sigma_n / sigma_p).max(0.0).sqrt();

    let norm_terms = a12 + a13 + a23;
    for sign in [1.0, -1.0] {
        if s == 0.0 && sign < 0.0 {
            break; // both planes coincide (semidefinite D₀): do not report solutions twice
        }
        // Step 5: rays on the plane n·λ = 0.
        let n = u_p - u_n * (sign * s);
        let Some((e, f)) = plane_basis(&n) else {
            continue;
        };
        let restrict = |d: &Matrix3<f64>| {
            let (de, df) = (d * e, d * f);
            (e.dot(&de), e.dot(&df), f.dot(&df))
        };
        // D₁ and D₂ are proportional on the plane; use the restriction with more signal.
        let q1 = restrict(&d1);
        let q2 = restrict(&d2);
        let size = |q: (f64, f64, f64)| q.0.abs() + q.1.abs() + q.2.abs();
        let q = if size(q1) >= size(q2) { q1 } else { q2 };
        for dir in binary_quadratic_rays(q, &e, &f).iter().flatten() {
            // Scale from the sum of the three distance equations (all terms are ≥ 0).
            let l = dir;
            let denom = (y[0] * l[0] - y[1] * l[1]).norm_squared()
                + (y[0] * l[0] - y[2] * l[2]).norm_squared()
                + (y[1] * l[1] - y[2] * l[2]).norm_squared();
            if !(denom > 0.0) {
                continue;
            }
            let mut lambda = l * (norm_terms / denom).sqrt();
            if lambda.sum() < 0.0 {
                lambda = -lambda;
            }
            if lambda.iter().any(|&v| v <= 0.0) {
                continue;
            }
            // Step 6.
            refine_depths(&mut lambda, [a12, a13, a23], [b12, b13, b23]);
            if lambda.iter().any(|&v| !(v > 0.0)) {
                continue;
            }
            let c = [y[0] * lambda[0], y[1] * lambda[1], y[2] * lambda[2]];
            let e12 = c[0] - c[1];
            let e13 = c[0] - c[2];
            let camera_frame = Matrix3::from_columns(&[e12, e13, e12.cross(&e13)]);
            let rotation = camera_frame * world_frame_inv;
            // Congruent triangles give an exact rotation; anything else means the depths did
            // not satisfy the distances (near-degenerate input), so drop it.
            if (rotation.transpose() * rotation - Matrix3::identity()).norm() > 1e-6 {
                continue;
            }
            out.push(Rigid {
                rotation,
                translation: c[0] - rotation * world[0],
            });
        }
    }
    out
}

fn trace_and_minor_sum(d: &Matrix3<f64>) -> (f64, f64) {
    let trace = d[(0, 0)] + d[(1, 1)] + d[(2, 2)];
    let minors = d[(0, 0)] * d[(1, 1)] - d[(0, 1)] * d[(1, 0)] + d[(0, 0)] * d[(2, 2)]
        - d[(0, 2)] * d[(2, 0)]
        + d[(1, 1)] * d[(2, 2)]
        - d[(1, 2)] * d[(2, 1)];
    (trace, minors)
}

/// Unit eigenvector of the symmetric `d` for eigenvalue `sigma`: the largest cross product of
/// two rows of d − σI (each row is orthogonal to the eigenvector).
fn symmetric_eigenvector(d: &Matrix3<f64>, sigma: f64) -> Option<Vector3<f64>> {
    let a = d - Matrix3::identity() * sigma;
    let rows = [
        a.row(0).transpose(),
        a.row(1).transpose(),
        a.row(2).transpose(),
    ];
    let candidates = [
        rows[0].cross(&rows[1]),
        rows[0].cross(&rows[2]),
        rows[1].cross(&rows[2]),
    ];
    let best = candidates
        .iter()
        .max_by(|u, v| u.norm_squared().total_cmp(&v.norm_squared()))?;
    let n = best.norm();
    (n > 0.0 && n.is_finite()).then(|| best / n)
}

/// An orthonormal basis (e, f) of the plane orthogonal to `n`.
fn plane_basis(n: &Vector3<f64>) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let len = n.norm();
    if !(len > 0.0 && len.is_finite()) {
        return None;
    }
    let n = n / len;
    // Cross with the axis least aligned with n for a well-conditioned first vector.
    let axis = if n.x.abs() <= n.y.abs() && n.x.abs() <= n.z.abs() {
        Vector3::x()
    } else if n.y.abs() <= n.z.abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let e = n.cross(&axis).normalize();
    Some((e, n.cross(&e)))
}

/// The ≤ 2 directions αe + βf with q₀₀α² + 2q₀₁αβ + q₁₁β² = 0 (tangency counts once).
fn binary_quadratic_rays(
    (q00, q01, q11): (f64, f64, f64),
    e: &Vector3<f64>,
    f: &Vector3<f64>,
) -> [Option<Vector3<f64>>; 2] {
    let scale = q01 * q01 + (q00 * q11).abs();
    let mut disc = q01 * q01 - q00 * q11;
    if disc < 0.0 {
        // A slightly negative discriminant is a tangency blurred by rounding.
        if disc < -1e-10 * scale {
            return [None, None];
        }
        disc = 0.0;
    }
    let root = disc.sqrt();
    if q00 == 0.0 && q11 == 0.0 {
        return if q01 == 0.0 {
            [None, None]
        } else {
            [Some(*e), Some(*f)]
        };
    }
    // Divide by the larger leading coefficient; the "−sign·root" form avoids cancellation.
    let big = if q00.abs() >= q11.abs() { q00 } else { q11 };
    let first = -(q01 + q01.signum() * root) / big; // α/β if big = q00, else β/α
    let second = if first != 0.0 {
        (if big == q00 { q11 } else { q00 }) / (big * first)
    } else {
        -(q01 - q01.signum() * root) / big
    };
    let ray = |ratio: f64| {
        if big == q00 {
            e * ratio + f
        } else {
            e + f * ratio
        }
    };
    if root == 0.0 {
        [Some(ray(first)), None]
    } else {
        [Some(ray(first)), Some(ray(second))]
    }
}

/// Gauss–Newton on λᵢ² + λⱼ² − 2bᵢⱼλᵢλⱼ = aᵢⱼ; stops at rounding level or when a step does not
/// reduce the residual. The closed form is usually that accurate already, so this costs one
/// residual evaluation in most calls.
fn refine_depths(lambda: &mut Vector3<f64>, a: [f64; 3], b: [f64; 3]) {
    let pairs = [(0, 1), (0, 2), (1, 2)];
    let residual = |l: &Vector3<f64>| {
        Vector3::from_fn(|k, _| {
            let (i, j) = pairs[k];
            l[i] * l[i] + l[j] * l[j] - 2.0 * b[k] * l[i] * l[j] - a[k]
        })
    };
    let tolerance = (1e-15 * (a[0] + a[1] + a[2])).powi(2);
    let mut r = residual(lambda);
    for _ in 0..5 {
        if r.norm_squared() <= tolerance {
            return;
        }
        let mut jac = Matrix3::zeros();
        for (k, &(i, j)) in pairs.iter().enumerate() {
            jac[(k, i)] = 2.0 * (lambda[i] - b[k] * lambda[j]);
            jac[(k, j)] = 2.0 * (lambda[j] - b[k] * lambda[i]);
        }
        let Some(inverse) = jac.try_inverse() else {
            return;
        };
        let candidate = *lambda - inverse * r;
        let r_new = residual(&candidate);
        if !(r_new.norm_squared() < r.norm_squared()) {
            return;
        }
        *lambda = candidate;
        r = r_new;
    }
}

/// Real roots of c₃x³ + c₂x² + c₁x + c₀ (lower degree when leading coefficients vanish), each
/// polished by Newton steps on the original polynomial.
fn real_cubic_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> ([f64; 3], usize) {
    let mut roots = [0.0; 3];
    let scale = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if !(scale > 0.0 && scale.is_finite()) {
        return (roots, 0);
    }
    let (c3, c2, c1, c0) = (c3 / scale, c2 / scale, c1 / scale, c0 / scale);
    let mut n = 0;
    if c3.abs() < 1e-12 {
        // Quadratic (or linear) fallback.
        if c2.abs() < 1e-12 {
            if c1.abs() > 0.0 {
                roots[0] = -c0 / c1;
                n = 1;
            }
        } else {
            let disc = c1 * c1 - 4.0 * c2 * c0;
            if disc >= 0.0 {
                let q = -0.5 * (c1 + c1.signum() * disc.sqrt());
                roots[0] = q / c2;
                n = 1;
                if q != 0.0 {
                    roots[1] = c0 / q;
                    n = 2;
                }
            }
        }
    } else {
        // Depressed cubic t³ + pt + q with x = t − a/3.
        let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
        let p = b - a * a / 3.0;
        let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
        let disc = 0.25 * q * q + p * p * p / 27.0;
        if disc > 0.0 {
            let u = (-0.5 * q - q.signum() * disc.sqrt()).cbrt();
            roots[0] = if u != 0.0 { u - p / (3.0 * u) } else { 0.0 } - a / 3.0;
            n = 1;
        } else if p == 0.0 {
            roots[0] = -a / 3.0;
            n = 1;
        } else {
            let r = 2.0 * (-p / 3.0).sqrt();
            let phi = ((3.0 * q / (p * r)).clamp(-1.0, 1.0)).acos() / 3.0;
            for (k, root) in roots.iter_mut().enumerate() {
                *root = r * (phi - std::f64::consts::TAU * k as f64 / 3.0).cos() - a / 3.0;
            }
            n = 3;
        }
    }
    for root in roots.iter_mut().take(n) {
        for _ in 0..3 {
            let x = *root;
            let value = ((c3 * x + c2) * x + c1) * x + c0;
            let slope = (3.0 * c3 * x + 2.0 * c2) * x + c1;
            if slope == 0.0 {
                break;
            }
            let next = x - value / slope;
            if !next.is_finite() {
                break;
            }
            *root = next;
        }
    }
    (roots, n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_roots_of_a_known_polynomial() {
        // (x − 1)(x + 2)(x − 3) = x³ − 2x² − 5x + 6
        let (r, n) = real_cubic_roots(1.0, -2.0, -5.0, 6.0);
        assert_eq!(n, 3);
        let mut r = r.to_vec();
        r.sort_by(f64::total_cmp);
        for (got, want) in r.iter().zip([-2.0, 1.0, 3.0]) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        // x³ + x + 1 has a single real root near −0.6823278.
        let (r, n) = real_cubic_roots(1.0, 0.0, 1.0, 1.0);
        assert_eq!(n, 1);
        assert!((r[0] + 0.682_327_803_828_019_3).abs() < 1e-12);
    }
}
