//! Levenberg–Marquardt refinement of a pose on the pixel reprojection error.
//!
//! Parameters: a rotation increment ω ∈ so(3) applied on the left, R ← exp(ω)·R, and a
//! translation increment δt, t ← t + δt. With c = R·X + t, ∂c/∂ω = −[R·X]ₓ and ∂c/∂δt = I; the
//! residual (fx(cₓ/c_z − x), fy(c_y/c_z − y)) has ∂r/∂c = [fx/c_z, 0, −fx·cₓ/c_z²; 0, fy/c_z,
//! −fy·c_y/c_z²]. The damped normal equations (JᵀWJ + μ·diag(JᵀWJ))δ = −JᵀWr are solved in 6×6,
//! with W = I for the squared loss and the IRLS weights ρ'(e²) = 1/(1 + e²/s²) for Cauchy.

use super::sq_error_in_front;
use crate::geometry::Rigid;
use nalgebra::{Matrix3, Matrix6, Rotation3, Vector2, Vector3, Vector6};

/// The loss ρ(e²) applied to each squared pixel reprojection error e².
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Loss {
    /// ρ = e²: least squares, for clean data.
    Squared,
    /// ρ = s²·ln(1 + e²/s²): residuals beyond the scale s (pixels) weigh less and less, so a few
    /// outliers that slipped under an inlier threshold barely pull the pose.
    Cauchy { scale_px: f64 },
}

impl Loss {
    fn rho(&self, e2: f64) -> f64 {
        match *self {
            Loss::Squared => e2,
            Loss::Cauchy { scale_px } => {
                let s2 = scale_px * scale_px;
                s2 * (e2 / s2).ln_1p()
            }
        }
    }

    /// dρ/d(e²), the IRLS weight.
    fn weight(&self, e2: f64) -> f64 {
        match *self {
            Loss::Squared => 1.0,
            Loss::Cauchy { scale_px } => 1.0 / (1.0 + e2 / (scale_px * scale_px)),
        }
    }
}

/// Refines `pose` for at most `max_iterations` LM steps and returns a pose whose summed loss of
/// the pixel reprojection errors (`fx`/`fy` scaling) is never larger than the start's. Points
/// behind the camera are left out of the cost; a step that moves a point behind is refused.
pub fn refine_lm(
    world: &[Vector3<f64>],
    normalised: &[Vector2<f64>],
    fx: f64,
    fy: f64,
    pose: &Rigid,
    loss: Loss,
    max_iterations: usize,
) -> Rigid {
    let cost_of = |p: &Rigid| -> (f64, usize) {
        let mut cost = 0.0;
        let mut in_front = 0;
        for (w, uv) in world.iter().zip(normalised) {
            let e = sq_error_in_front(p, w, uv, fx, fy);
            if e.is_finite() {
                cost += loss.rho(e);
                in_front += 1;
            }
        }
        (cost, in_front)
    };
    let mut best = *pose;
    let (mut cost, mut in_front) = cost_of(&best);
    let mut damping = 1e-3;
    for _ in 0..max_iterations {
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        for (w, uv) in world.iter().zip(normalised) {
            let rotated = best.rotation * w;
            let c = rotated + best.translation;
            if c.z <= 0.0 {
                continue;
            }
            let iz = 1.0 / c.z;
            let (px, py) = (c.x * iz, c.y * iz);
            let r = Vector2::new(fx * (px - uv.x), fy * (py - uv.y));
            // d(residual)/dc, 2×3.
            let dx = Vector3::new(fx * iz, 0.0, -fx * px * iz);
            let dy = Vector3::new(0.0, fy * iz, -fy * py * iz);
            // dc/dω = −[RX]ₓ, so (dr/dc)·(dc/dω) = (RX × dr/dc)ᵀ row-wise.
            let jacobian_row = |d: Vector3<f64>| {
                let m = rotated.cross(&d);
                Vector6::new(m.x, m.y, m.z, d.x, d.y, d.z)
            };
            let (jx, jy) = (jacobian_row(dx), jacobian_row(dy));
            let weight = loss.weight(r.norm_squared());
            jtj += (jx * jx.transpose() + jy * jy.transpose()) * weight;
            jtr += (jx * r.x + jy * r.y) * weight;
        }
        let mut improved = false;
        // Raise the damping until a step lowers the cost (or give up).
        for _ in 0..10 {
            let mut a = jtj;
            for d in 0..6 {
                a[(d, d)] += damping * jtj[(d, d)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|ch| ch.solve(&(-jtr))) else {
                damping *= 10.0;
                continue;
            };
            let omega = Vector3::new(step[0], step[1], step[2]);
            let rotation: Matrix3<f64> = Rotation3::new(omega).into_inner() * best.rotation;
            let candidate = Rigid {
                rotation,
                translation: best.translation + Vector3::new(step[3], step[4], step[5]),
            };
            let (c_cost, c_front) = cost_of(&candidate);
            if c_front >= in_front && c_cost < cost {
                let relative_gain = (cost - c_cost) / cost.max(f64::MIN_POSITIVE);
                best = candidate;
                cost = c_cost;
                in_front = c_front;
                damping = (damping * 0.1).max(1e-12);
                improved = relative_gain > 1e-12;
                break;
            }
            damping *= 10.0;
        }
        if !improved {
            break;
        }
    }
    best
}
