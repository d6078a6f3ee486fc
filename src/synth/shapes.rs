//! Analytic ray intersection with the scene's primitives: yawed boxes, vertical cylinders and the
//! room shell.
//!
//! A ray is `origin + t·dir` with `dir` **not** normalised: the renderer uses the camera ray whose
//! optical-axis component is 1, so the hit parameter `t` is directly the depth Z along the axis.

use nalgebra::Vector3;

pub type V3 = Vector3<f64>;

#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub origin: V3,
    pub dir: V3,
}

/// The nearest surface a ray meets.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f64,
    /// Unit outward normal in world coordinates.
    pub normal: V3,
    /// Surface coordinates in metres, fixed to the object so texture does not swim between views.
    pub uv: [f64; 2],
    /// Which face of the primitive (box: 0..6, cylinder: 0 side, 1 bottom, 2 top; room: 0..6).
    pub face: u32,
    pub material: u32,
}

/// A shape's own hit: (t, unit normal, surface coordinates, face); see [`Hit`].
pub type FaceHit = (f64, V3, [f64; 2], u32);

/// A box rotated about the vertical (world z) axis.
#[derive(Clone, Debug)]
pub struct Cuboid {
    pub center: V3,
    pub half: V3,
    /// sin and cos of the yaw, cached: they would otherwise dominate the intersection test.
    sin_yaw: f64,
    cos_yaw: f64,
}

/// A cylinder with a vertical axis, closed by two discs.
#[derive(Clone, Debug)]
pub struct Cylinder {
    pub center_x: f64,
    pub center_y: f64,
    pub radius: f64,
    pub z0: f64,
    pub z1: f64,
}

#[derive(Clone, Debug)]
pub enum Shape {
    Cuboid(Cuboid),
    Cylinder(Cylinder),
}

#[derive(Clone, Debug)]
pub struct Primitive {
    pub shape: Shape,
    pub material: u32,
}

/// Slab test of a ray against an axis-aligned box, in the box's frame: returns (t_near, t_far, axis
/// of t_near, whether that face is the positive one).
#[inline]
fn slabs(origin: &V3, dir: &V3, half: &V3) -> (f64, f64, usize, bool) {
    let mut t_near = f64::NEG_INFINITY;
    let mut t_far = f64::INFINITY;
    let mut axis = 0;
    let mut positive = false;
    for k in 0..3 {
        let inv = 1.0 / dir[k];
        let ta = (-half[k] - origin[k]) * inv;
        let tb = (half[k] - origin[k]) * inv;
        let (lo, hi, lo_positive) = if ta <= tb {
            (ta, tb, false)
        } else {
            (tb, ta, true)
        };
        if lo > t_near {
            t_near = lo;
            axis = k;
            positive = lo_positive;
        }
        t_far = t_far.min(hi);
    }
    (t_near, t_far, axis, positive)
}

impl Cuboid {
    /// A box centred at `center` with half-extents `half` along its local axes, turned by `yaw`
    /// radians about world z.
    pub fn new(center: V3, half: V3, yaw: f64) -> Cuboid {
        let (sin_yaw, cos_yaw) = yaw.sin_cos();
        Cuboid {
            center,
            half,
            sin_yaw,
            cos_yaw,
        }
    }

    fn to_local(&self, v: &V3) -> V3 {
        let (s, c) = (self.sin_yaw, self.cos_yaw);
        V3::new(c * v.x + s * v.y, -s * v.x + c * v.y, v.z)
    }

    fn to_world(&self, v: &V3) -> V3 {
        let (s, c) = (self.sin_yaw, self.cos_yaw);
        V3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z)
    }

    /// Nearest hit with `t > t_min` from outside the box.
    pub fn intersect(&self, ray: &Ray, t_min: f64) -> Option<FaceHit> {
        let o = self.to_local(&(ray.origin - self.center));
        let d = self.to_local(&ray.dir);
        let (t_near, t_far, axis, positive) = slabs(&o, &d, &self.half);
        if t_near > t_far || t_near <= t_min {
            return None;
        }
        let p = o + d * t_near;
        let mut n = V3::zeros();
        n[axis] = if positive { 1.0 } else { -1.0 };
        // The two in-face axes, measured from the face's corner so each face has its own origin.
        let (a, b) = match axis {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        let uv = [p[a] + self.half[a], p[b] + self.half[b]];
        Some((
            t_near,
            self.to_world(&n),
            uv,
            (2 * axis + positive as usize) as u32,
        ))
    }

    /// The eight corners, whose convex hull is the box itself.
    pub fn corners(&self) -> [V3; 8] {
        std::array::from_fn(|k| {
            let sign = |bit: usize| if k >> bit & 1 == 1 { 1.0 } else { -1.0 };
            let local = V3::new(
                sign(0) * self.half.x,
                sign(1) * self.half.y,
                sign(2) * self.half.z,
            );
            self.center + self.to_world(&local)
        })
    }

    /// Whether a point lies inside (for brute-force tests).
    pub fn contains(&self, p: &V3) -> bool {
        let q = self.to_local(&(p - self.center));
        (0..3).all(|k| q[k].abs() <= self.half[k])
    }
}

impl Cylinder {
    /// Nearest hit with `t > t_min` from outside the cylinder.
    pub fn intersect(&self, ray: &Ray, t_min: f64) -> Option<FaceHit> {
        let px = ray.origin.x - self.center_x;
        let py = ray.origin.y - self.center_y;
        let (dx, dy, dz) = (ray.dir.x, ray.dir.y, ray.dir.z);
        let mut best: Option<FaceHit> = None;
        let a = dx * dx + dy * dy;
        if a > 0.0 {
            let b = px * dx + py * dy; // half of the usual b
            let c = px * px + py * py - self.radius * self.radius;
            let disc = b * b - a * c;
            if disc >= 0.0 {
                let t = (-b - disc.sqrt()) / a;
                let z = ray.origin.z + t * dz;
                if t > t_min && z >= self.z0 && z <= self.z1 {
                    let (hx, hy) = (px + t * dx, py + t * dy);
                    let n = V3::new(hx, hy, 0.0) / self.radius;
                    let arc = self.radius * hy.atan2(hx);
                    best = Some((t, n, [arc, z - self.z0], 0));
                }
            }
        }
        if dz != 0.0 {
            for (face, z, nz) in [(1u32, self.z0, -1.0), (2, self.z1, 1.0)] {
                // Only the disc facing the ray's origin can be met first from outside.
                if (ray.origin.z - z) * nz <= 0.0 {
                    continue;
                }
                let t = (z - ray.origin.z) / dz;
                if t <= t_min || best.is_some_and(|b| b.0 <= t) {
                    continue;
                }
                let (hx, hy) = (px + t * dx, py + t * dy);
                if hx * hx + hy * hy <= self.radius * self.radius {
                    best = Some((t, V3::new(0.0, 0.0, nz), [hx, hy], face));
                }
            }
        }
        best
    }

    /// Corners of the bounding box, whose convex hull contains the cylinder.
    pub fn corners(&self) -> [V3; 8] {
        std::array::from_fn(|k| {
            let sign = |bit: usize| if k >> bit & 1 == 1 { 1.0 } else { -1.0 };
            V3::new(
                self.center_x + sign(0) * self.radius,
                self.center_y + sign(1) * self.radius,
                if k >> 2 & 1 == 1 { self.z1 } else { self.z0 },
            )
        })
    }

    pub fn contains(&self, p: &V3) -> bool {
        let (x, y) = (p.x - self.center_x, p.y - self.center_y);
        x * x + y * y <= self.radius * self.radius && p.z >= self.z0 && p.z <= self.z1
    }
}

impl Primitive {
    pub fn intersect(&self, ray: &Ray, t_min: f64) -> Option<Hit> {
        let found = match &self.shape {
            Shape::Cuboid(b) => b.intersect(ray, t_min),
            Shape::Cylinder(c) => c.intersect(ray, t_min),
        };
        found.map(|(t, normal, uv, face)| Hit {
            t,
            normal,
            uv,
            face,
            material: self.material,
        })
    }

    /// Whether a point lies inside (for brute-force tests and layout checks).
    pub fn contains(&self, p: &V3) -> bool {
        match &self.shape {
            Shape::Cuboid(b) => b.contains(p),
            Shape::Cylinder(c) => c.contains(p),
        }
    }

    /// Eight points whose convex hull contains the primitive (used for screen-space culling).
    pub fn corners(&self) -> [V3; 8] {
        match &self.shape {
            Shape::Cuboid(b) => b.corners(),
            Shape::Cylinder(c) => c.corners(),
        }
    }
}

/// The room seen from inside: an axis-aligned box `[min, max]`; every ray from inside meets it.
#[derive(Clone, Debug)]
pub struct Room {
    pub min: V3,
    pub max: V3,
    /// Material per face: 2·axis + (1 for the max side), i.e. walls x-, x+, y-, y+, floor, ceiling.
    pub materials: [u32; 6],
}

impl Room {
    pub fn intersect(&self, ray: &Ray) -> Hit {
        let mut best = (f64::INFINITY, 0usize, false);
        for k in 0..3 {
            let d = ray.dir[k];
            if d == 0.0 {
                continue;
            }
            let (wall, positive) = if d > 0.0 {
                (self.max[k], true)
            } else {
                (self.min[k], false)
            };
            let t = (wall - ray.origin[k]) / d;
            if t < best.0 {
                best = (t, k, positive);
            }
        }
        let (t, axis, positive) = best;
        let p = ray.origin + ray.dir * t;
        let mut normal = V3::zeros();
        normal[axis] = if positive { -1.0 } else { 1.0 }; // pointing into the room
        let (a, b) = match axis {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        let face = 2 * axis + positive as usize;
        Hit {
            t,
            normal,
            uv: [p[a] - self.min[a], p[b] - self.min[b]],
            face: face as u32,
            material: self.materials[face],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// Brute-force oracle: march along the ray in small steps and return the first `t` inside.
    fn march(contains: impl Fn(&V3) -> bool, ray: &Ray, t_end: f64, step: f64) -> Option<f64> {
        let n = (t_end / step) as usize;
        (1..=n)
            .map(|i| i as f64 * step)
            .find(|&t| contains(&(ray.origin + ray.dir * t)))
    }

    fn random_ray(rng: &mut SplitMix64) -> Ray {
        let origin = V3::new(
            rng.range(-3.0, 3.0),
            rng.range(-3.0, 3.0),
            rng.range(-1.0, 3.0),
        );
        let target = V3::new(
            rng.range(-0.5, 0.5),
            rng.range(-0.5, 0.5),
            rng.range(0.0, 1.5),
        );
        Ray {
            origin,
            dir: (target - origin) * rng.range(0.3, 1.0), // unnormalised on purpose
        }
    }

    #[test]
    fn cuboid_and_cylinder_hits_match_ray_marching() {
        let mut rng = SplitMix64::new(11);
        let cuboid = Cuboid::new(V3::new(0.1, -0.2, 0.6), V3::new(0.5, 0.3, 0.4), 0.7);
        let cylinder = Cylinder {
            center_x: -0.1,
            center_y: 0.2,
            radius: 0.35,
            z0: 0.1,
            z1: 1.2,
        };
        let step = 1e-4;
        let mut hits = [0usize; 2];
        for _ in 0..400 {
            let ray = random_ray(&mut rng);
            if cuboid.contains(&ray.origin) || cylinder.contains(&ray.origin) {
                continue; // the intersectors are for rays from outside
            }
            let t_end = 8.0 / ray.dir.norm();
            let pairs: [(Option<FaceHit>, Option<f64>); 2] = [
                (
                    cuboid.intersect(&ray, 0.0),
                    march(|p| cuboid.contains(p), &ray, t_end, step),
                ),
                (
                    cylinder.intersect(&ray, 0.0),
                    march(|p| cylinder.contains(p), &ray, t_end, step),
                ),
            ];
            for (k, (analytic, marched)) in pairs.into_iter().enumerate() {
                match (analytic, marched) {
                    (Some((t, n, _, _)), Some(tm)) => {
                        hits[k] += 1;
                        // The marched hit lies within one step after the true entry.
                        assert!(t <= tm + 1e-12 && tm - t <= step, "shape {k}: {t} vs {tm}");
                        assert!((n.norm() - 1.0).abs() < 1e-12);
                        assert!(n.dot(&ray.dir) < 0.0, "normal must face the ray");
                    }
                    (None, None) => {}
                    // Only a ray grazing an edge closer than one step could disagree; with 400
                    // random rays that has probability ~1e-3, and the seed is fixed.
                    (a, m) => panic!("shape {k}: analytic {a:?} vs marched {m:?}"),
                }
            }
        }
        assert!(
            hits.iter().all(|&h| h > 100),
            "too few hits to test: {hits:?}"
        );
    }

    #[test]
    fn corners_enclose_the_shapes() {
        let cuboid = Cuboid::new(V3::new(0.3, 0.1, 0.5), V3::new(0.4, 0.2, 0.5), 0.9);
        let cylinder = Cylinder {
            center_x: 0.2,
            center_y: -0.3,
            radius: 0.25,
            z0: 0.1,
            z1: 0.7,
        };
        let mut rng = SplitMix64::new(4);
        for (shape, contains) in [
            (
                cuboid.corners(),
                Box::new(|p: &V3| cuboid.contains(p)) as Box<dyn Fn(&V3) -> bool>,
            ),
            (cylinder.corners(), Box::new(|p: &V3| cylinder.contains(p))),
        ] {
            let lo = shape
                .iter()
                .fold(V3::repeat(f64::INFINITY), |a, c| a.inf(c));
            let hi = shape
                .iter()
                .fold(V3::repeat(f64::NEG_INFINITY), |a, c| a.sup(c));
            let mut inside = 0;
            for _ in 0..20000 {
                let p = V3::new(
                    rng.range(-1.0, 1.5),
                    rng.range(-1.0, 1.0),
                    rng.range(-0.2, 1.2),
                );
                if contains(&p) {
                    inside += 1;
                    assert!((0..3).all(|k| p[k] >= lo[k] - 1e-12 && p[k] <= hi[k] + 1e-12));
                }
            }
            assert!(inside > 100);
        }
    }

    #[test]
    fn room_hit_is_on_the_boundary_with_inward_normal() {
        let room = Room {
            min: V3::new(-2.0, -2.5, 0.0),
            max: V3::new(2.0, 2.5, 2.7),
            materials: [0, 1, 2, 3, 4, 5],
        };
        let mut rng = SplitMix64::new(2);
        for _ in 0..500 {
            let origin = V3::new(
                rng.range(-1.9, 1.9),
                rng.range(-2.4, 2.4),
                rng.range(0.1, 2.6),
            );
            let dir = V3::new(rng.normal(), rng.normal(), rng.normal());
            let h = room.intersect(&Ray { origin, dir });
            let p = origin + dir * h.t;
            let on_face = (0..3)
                .any(|k| (p[k] - room.min[k]).abs() < 1e-9 || (p[k] - room.max[k]).abs() < 1e-9);
            assert!(h.t > 0.0 && on_face && h.normal.dot(&dir) < 0.0);
            assert!((0..3).all(|k| p[k] >= room.min[k] - 1e-9 && p[k] <= room.max[k] + 1e-9));
        }
    }
}
