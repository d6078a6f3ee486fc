//! The procedural room: layout from a seed, and the camera path through it.
//!
//! World frame: x and y horizontal, z up, metres; the room spans `[-sx/2, sx/2] × [-sy/2, sy/2] ×
//! [0, sz]`. A table stands near the centre with objects on it and chairs around it; cabinets,
//! shelves with books, sideboards, bins and lamps line the walls; posters hang on the walls. The
//! camera circles the table, like the 7-Scenes redkitchen recording.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

use super::shapes::{Cuboid, Cylinder, Primitive, Room, Shape, V3};
use super::texture::{Material, Surface};
use crate::geometry::Rigid;
use crate::rng::{hash2, SplitMix64};

/// A generated room: geometry, materials and lighting. Build with [`Scene::generate`].
pub struct Scene {
    pub(crate) room: Room,
    pub(crate) objects: Vec<Primitive>,
    pub(crate) materials: Vec<Material>,
    pub(crate) light: V3,
    /// Scale of the point light's Lambert term (6 in the classic room).
    pub(crate) light_power: f64,
    /// Brightness of the soft sky term (0.42 in the classic room).
    pub(crate) ambient: f32,
    /// Centre of the table top: what the camera circles and looks at.
    pub(super) table_top: V3,
    /// Half-axes of the horizontal ellipse the camera path follows around the table.
    pub(super) orbit: (f64, f64),
    pub(super) seed: u64,
    /// The plan of a varied room ([`Scene::varied`]): its paths, exposure and blur; `None` for
    /// the classic room of [`Scene::generate`].
    pub(super) varied: Option<super::rooms::Plan>,
}

/// Collects primitives and materials while the layout is generated.
pub(super) struct Builder {
    pub(super) prims: Vec<Primitive>,
    pub(super) materials: Vec<Material>,
    /// Draw materials with [`Material::varied`] (the varied rooms) instead of [`Material::random`].
    varied: bool,
}

impl Builder {
    pub(super) fn new(varied: bool) -> Builder {
        Builder {
            prims: Vec::new(),
            materials: Vec::new(),
            varied,
        }
    }

    pub(super) fn material(&mut self, rng: &mut SplitMix64, surface: Surface) -> u32 {
        self.materials.push(if self.varied {
            Material::varied(rng, surface)
        } else {
            Material::random(rng, surface)
        });
        (self.materials.len() - 1) as u32
    }

    pub(super) fn cuboid(&mut self, center: V3, half: V3, yaw: f64, material: u32) {
        self.prims.push(Primitive {
            shape: Shape::Cuboid(Cuboid::new(center, half, yaw)),
            material,
        });
    }

    pub(super) fn cylinder(
        &mut self,
        x: f64,
        y: f64,
        radius: f64,
        z0: f64,
        z1: f64,
        material: u32,
    ) {
        self.prims.push(Primitive {
            shape: Shape::Cylinder(Cylinder {
                center_x: x,
                center_y: y,
                radius,
                z0,
                z1,
            }),
            material,
        });
    }
}

/// A horizontal frame along one wall: `origin` on the wall, `along` its direction, `inward` into
/// the room, `yaw` of a box whose local x runs along the wall.
pub(super) struct Wall {
    pub(super) origin: V3,
    pub(super) along: V3,
    pub(super) inward: V3,
    pub(super) length: f64,
    pub(super) yaw: f64,
}

impl Wall {
    pub(super) fn at(&self, s: f64, depth: f64, z: f64) -> V3 {
        self.origin + self.along * s + self.inward * depth + V3::new(0.0, 0.0, z)
    }
}

impl Scene {
    /// Generates the classic room from `seed` (the room of `matr synth --seed S` and `matr demo`);
    /// the same seed always gives the same scene. [`Scene::varied`] draws from a wider domain.
    pub fn generate(seed: u64) -> Scene {
        let mut rng = SplitMix64::new(seed);
        let mut layout = rng.fork();
        let mut looks = rng.fork();
        let rng = &mut layout;
        let sx = rng.range(3.8, 4.4);
        let sy = rng.range(4.5, 5.5);
        let sz = rng.range(2.55, 2.85);
        let mut b = Builder::new(false);
        let wall_mats = [
            b.material(&mut looks, Surface::Wall),
            b.material(&mut looks, Surface::Wall),
            b.material(&mut looks, Surface::Wall),
            b.material(&mut looks, Surface::Wall),
        ];
        let floor = b.material(&mut looks, Surface::Floor);
        let ceiling = b.material(&mut looks, Surface::Ceiling);
        let room = Room {
            min: V3::new(-sx / 2.0, -sy / 2.0, 0.0),
            max: V3::new(sx / 2.0, sy / 2.0, sz),
            materials: [
                wall_mats[0],
                wall_mats[1],
                wall_mats[2],
                wall_mats[3],
                floor,
                ceiling,
            ],
        };

        // Central table with legs, things on it, and chairs around it.
        let table_center = V3::new(rng.range(-0.15, 0.15), rng.range(-0.2, 0.2), 0.0);
        let table = table_set(&mut b, rng, &mut looks, table_center, (5, 4), (2, 3));

        // Furniture along the walls, leaving the corners' clearance and random gaps.
        let walls = outer_walls(sx, sy);
        for wall in &walls {
            furnish_wall(
                &mut b,
                rng,
                &mut looks,
                wall,
                sz,
                &Furnishing::CLASSIC,
                |_| true,
            );
        }

        // The orbit is centred on the room and keeps ~0.3 m from the deepest wall furniture
        // (0.63 m) and passes at least ~0.4 m above anything on the table.
        let orbit = (sx / 2.0 - 0.95, sy / 2.0 - 0.95);
        let light = V3::new(rng.range(-0.5, 0.5), rng.range(-0.5, 0.5), sz - 0.3);
        Scene {
            room,
            objects: b.prims,
            materials: b.materials,
            light,
            light_power: 6.0,
            ambient: 0.42,
            table_top: table.top,
            orbit,
            seed,
            varied: None,
        }
    }

    /// Room size (x, y, z) in metres.
    pub fn room_size(&self) -> [f64; 3] {
        let d = self.room.max - self.room.min;
        [d.x, d.y, d.z]
    }

    /// Number of primitives besides the room shell.
    pub fn object_count(&self) -> usize {
        self.objects.len()
    }

    /// A smooth camera-to-world trajectory of `frames` poses, 30 Hz-like: the camera circles the
    /// table at 1.32–1.68 m height, ~2 cm (1.5–3) and ~0.5–1° per frame, looking at and around
    /// the table with slowly varying height, yaw offset, pitch and a little roll. (The real
    /// redkitchen seq-01 moves 0.7 cm and 0.4° per frame on average, with bursts to 3.6 cm: this
    /// path is a brisk walk, so a 25-frame fragment spans ~0.5 m.) Camera axes follow OpenCV:
    /// x right, y down, z forward. This is the path of sequence 0 (`seq-01`); see
    /// [`Scene::sequence_path`].
    pub fn camera_path(&self, frames: usize) -> Vec<Rigid> {
        self.sequence_path(0, frames)
    }

    /// The camera path of sequence `sequence` (0-based; folder `seq-<sequence+1>`): same kind of
    /// motion as [`Scene::camera_path`], with its own start, direction and sway, so several
    /// sequences of one room can serve as separate training and test recordings.
    pub fn sequence_path(&self, sequence: usize, frames: usize) -> Vec<Rigid> {
        if let Some(plan) = &self.varied {
            return plan.path(self, sequence).poses(frames);
        }
        let mut rng = SplitMix64::new(hash2(self.seed ^ 0xCA3E_7A7B, sequence as u64));
        let tau = std::f64::consts::TAU;
        let direction = if rng.chance(0.5) { 1.0 } else { -1.0 };
        let mut theta = rng.range(0.0, tau);
        // Slow sinusoids with random phases and periods of several seconds.
        let mut wave = |amp: f64, lo: f64, hi: f64| {
            let (period, phase) = (rng.range(lo, hi), rng.range(0.0, tau));
            move |i: f64| amp * (tau * i / period + phase).sin()
        };
        let speed = wave(0.3, 90.0, 200.0);
        let height = wave(0.18, 120.0, 260.0);
        let look_x = wave(0.35, 100.0, 220.0);
        let look_y = wave(0.35, 110.0, 240.0);
        let look_z = wave(0.2, 90.0, 200.0);
        let yaw_off = wave(0.3, 150.0, 300.0);
        let roll = wave(0.035, 80.0, 160.0);
        let (ax, ay) = self.orbit;
        let mut poses = Vec::with_capacity(frames);
        for i in 0..frames {
            let t = i as f64;
            let eye = V3::new(ax * theta.cos(), ay * theta.sin(), 1.5 + height(t));
            let target = self.table_top + V3::new(look_x(t), look_y(t), 0.1 + look_z(t));
            let forward = Rotation3::from_axis_angle(&V3::z_axis(), yaw_off(t)) * (target - eye);
            poses.push(look_at(&eye, &forward, roll(t)));
            // Advance along the ellipse by ~2 cm of arc.
            let step = 0.02 * (1.0 + speed(t));
            let radius = (ax * theta.sin()).hypot(ay * theta.cos());
            theta += direction * step / radius;
        }
        poses
    }
}

/// Camera-to-world pose at `eye` looking along `forward` (world z up, so `forward` must not be
/// vertical), rolled by `roll` radians.
pub(crate) fn look_at(eye: &V3, forward: &V3, roll: f64) -> Rigid {
    let z = forward.normalize();
    let x = z.cross(&V3::z()).normalize(); // right: horizontal, since the camera never looks straight up
    let y = z.cross(&x); // down
    let r = Matrix3::from_columns(&[x, y, z]) * Rotation3::from_axis_angle(&V3::z_axis(), roll);
    // Through a unit quaternion and back: projects the product's rounding back onto SO(3), and
    // keeps the written pose files bit-identical to those of earlier versions.
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Rigid {
        rotation: *rotation.to_rotation_matrix().matrix(),
        translation: *eye,
    }
}

/// The four walls of the room `[-sx/2, sx/2] × [-sy/2, sy/2]`, each seen from inside.
pub(super) fn outer_walls(sx: f64, sy: f64) -> [Wall; 4] {
    [
        Wall {
            origin: V3::new(-sx / 2.0, sy / 2.0, 0.0),
            along: V3::new(0.0, -1.0, 0.0),
            inward: V3::new(1.0, 0.0, 0.0),
            length: sy,
            yaw: -std::f64::consts::FRAC_PI_2,
        },
        Wall {
            origin: V3::new(sx / 2.0, -sy / 2.0, 0.0),
            along: V3::new(0.0, 1.0, 0.0),
            inward: V3::new(-1.0, 0.0, 0.0),
            length: sy,
            yaw: std::f64::consts::FRAC_PI_2,
        },
        Wall {
            origin: V3::new(-sx / 2.0, -sy / 2.0, 0.0),
            along: V3::new(1.0, 0.0, 0.0),
            inward: V3::new(0.0, 1.0, 0.0),
            length: sx,
            yaw: 0.0,
        },
        Wall {
            origin: V3::new(sx / 2.0, sy / 2.0, 0.0),
            along: V3::new(-1.0, 0.0, 0.0),
            inward: V3::new(0.0, -1.0, 0.0),
            length: sx,
            yaw: std::f64::consts::PI,
        },
    ]
}

/// A table and what it carries, as placed by [`table_set`].
pub(super) struct Table {
    /// Centre of the top surface.
    pub(super) top: V3,
    /// Half length and half width of the top.
    pub(super) half: (f64, f64),
}

/// A table standing at `table_center` (on the floor) with legs, `rng.below(objects.1) +
/// objects.0` tries at placing things on it and `rng.below(chairs.1) + chairs.0` chairs at its long
/// sides.
pub(super) fn table_set(
    b: &mut Builder,
    rng: &mut SplitMix64,
    looks: &mut SplitMix64,
    table_center: V3,
    objects: (usize, usize),
    chairs: (usize, usize),
) -> Table {
    let table_yaw = rng.range(-0.4, 0.4);
    let (tl, tw) = (rng.range(0.45, 0.6), rng.range(0.32, 0.42)); // half length, half width
    let th = rng.range(0.72, 0.78);
    let table_mat = b.material(looks, Surface::Furniture);
    let leg_mat = b.material(looks, Surface::Furniture);
    let rot = |yaw: f64, v: V3| Rotation3::from_axis_angle(&V3::z_axis(), yaw) * v;
    b.cuboid(
        table_center + V3::new(0.0, 0.0, th - 0.02),
        V3::new(tl, tw, 0.02),
        table_yaw,
        table_mat,
    );
    for (lx, ly) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        let p = table_center
            + rot(table_yaw, V3::new(lx * (tl - 0.06), ly * (tw - 0.06), 0.0))
            + V3::new(0.0, 0.0, (th - 0.04) / 2.0);
        b.cuboid(
            p,
            V3::new(0.025, 0.025, (th - 0.04) / 2.0),
            table_yaw,
            leg_mat,
        );
    }
    let tries = rng.below(objects.1) + objects.0;
    objects_on_top(b, rng, looks, table_center, table_yaw, (tl, tw), th, tries);
    let chair_mat = b.material(looks, Surface::Furniture);
    for k in 0..rng.below(chairs.1) + chairs.0 {
        // Chairs sit at the table's long sides, facing it, pulled out by varying amounts.
        let side = if k % 2 == 0 { 1.0 } else { -1.0 };
        let along = rng.range(-tl * 0.6, tl * 0.6);
        let out = tw + rng.range(0.15, 0.35);
        let yaw = table_yaw
            + rng.range(-0.3, 0.3)
            + if side > 0.0 {
                0.0
            } else {
                std::f64::consts::PI
            };
        let seat = table_center + rot(table_yaw, V3::new(along, side * out, 0.0));
        let sh = 0.45;
        b.cuboid(
            seat + V3::new(0.0, 0.0, sh),
            V3::new(0.21, 0.21, 0.025),
            yaw,
            chair_mat,
        );
        let back = seat + rot(yaw, V3::new(0.0, 0.19, 0.0));
        b.cuboid(
            back + V3::new(0.0, 0.0, sh + 0.22),
            V3::new(0.2, 0.02, 0.2),
            yaw,
            chair_mat,
        );
        for (lx, ly) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let p = seat + rot(yaw, V3::new(lx * 0.18, ly * 0.18, 0.0));
            b.cuboid(
                p + V3::new(0.0, 0.0, sh / 2.0),
                V3::new(0.018, 0.018, sh / 2.0),
                yaw,
                chair_mat,
            );
        }
    }
    Table {
        top: table_center + V3::new(0.0, 0.0, th),
        half: (tl, tw),
    }
}

/// Up to `tries` boxes and cylinders standing on a top of half extents `(tl, tw)` centred at
/// `center` (horizontally), turned by `yaw`, at height `th`; a try that would touch an earlier one
/// is dropped.
#[allow(clippy::too_many_arguments)] // the top's geometry plus the builder and both streams
pub(super) fn objects_on_top(
    b: &mut Builder,
    rng: &mut SplitMix64,
    looks: &mut SplitMix64,
    center: V3,
    yaw: f64,
    (tl, tw): (f64, f64),
    th: f64,
    tries: usize,
) {
    let rot = |yaw: f64, v: V3| Rotation3::from_axis_angle(&V3::z_axis(), yaw) * v;
    let mut placed: Vec<(f64, f64, f64)> = Vec::new(); // (x, y, radius) in table coordinates
    for _ in 0..tries {
        let r = rng.range(0.035, 0.12);
        let (x, y) = (rng.range(-tl + r, tl - r), rng.range(-tw + r, tw - r));
        if placed
            .iter()
            .any(|&(px, py, pr)| (px - x).hypot(py - y) < pr + r + 0.01)
        {
            continue;
        }
        placed.push((x, y, r));
        let p = center + rot(yaw, V3::new(x, y, 0.0));
        let mat = b.material(looks, Surface::Object);
        if rng.chance(0.5) {
            let h = rng.range(0.04, 0.3);
            let half = V3::new(r * 0.7, r * rng.range(0.4, 0.7), h / 2.0);
            b.cuboid(
                p + V3::new(0.0, 0.0, th + h / 2.0),
                half,
                rng.range(-3.0, 3.0),
                mat,
            );
        } else {
            let h = rng.range(0.06, 0.3);
            b.cylinder(p.x, p.y, r * rng.range(0.4, 0.8), th, th + h, mat);
        }
    }
}

/// How densely [`furnish_wall`] lines a wall: the classic room's figures, or a varied room's.
pub(super) struct Furnishing {
    /// Widths of a furniture slot, metres.
    pub(super) width: (f64, f64),
    /// Gaps between slots, metres.
    pub(super) gap: (f64, f64),
    /// Cumulative chances of a cabinet, shelf, sideboard, bin or lamp (else the slot stays empty).
    pub(super) kinds: [f64; 4],
    pub(super) poster: f64,
}

impl Furnishing {
    pub(super) const CLASSIC: Furnishing = Furnishing {
        width: (0.5, 1.2),
        gap: (0.02, 0.4),
        kinds: [0.3, 0.55, 0.75, 0.9],
        poster: 0.55,
    };
}

/// Furniture and posters along one wall in slots of random width, leaving the corners' clearance
/// and random gaps; a slot whose footprint (0.3 m out from the wall) `keep` rejects stays empty.
pub(super) fn furnish_wall(
    b: &mut Builder,
    rng: &mut SplitMix64,
    looks: &mut SplitMix64,
    wall: &Wall,
    sz: f64,
    f: &Furnishing,
    keep: impl Fn(V3) -> bool,
) {
    let mut s = rng.range(0.0, 0.3);
    while s < wall.length - 0.5 {
        let width = rng.range(f.width.0, f.width.1).min(wall.length - s - 0.02);
        let kind = rng.next_f64();
        let mid = s + width / 2.0;
        if !keep(wall.at(mid, 0.3, 0.0)) {
            s += width + rng.range(f.gap.0, f.gap.1);
            continue;
        }
        if kind < f.kinds[0] {
            cabinet(b, rng, looks, wall, mid, width);
        } else if kind < f.kinds[1] {
            shelf(b, rng, looks, wall, mid, width);
        } else if kind < f.kinds[2] {
            sideboard(b, rng, looks, wall, mid, width);
        } else if kind < f.kinds[3] {
            bin_or_lamp(b, rng, looks, wall, mid);
        }
        // Posters above low furniture or empty wall.
        if rng.chance(f.poster) {
            let mat = b.material(looks, Surface::Poster);
            let (pw, ph) = (rng.range(0.2, width.min(0.8) / 2.0), rng.range(0.15, 0.4));
            let z = rng.range(1.3, (sz - ph - 0.15).max(1.35)) + ph;
            b.cuboid(
                wall.at(mid, 0.006, z),
                V3::new(pw, 0.006, ph),
                wall.yaw,
                mat,
            );
        }
        s += width + rng.range(f.gap.0, f.gap.1);
    }
}

fn cabinet(
    b: &mut Builder,
    rng: &mut SplitMix64,
    looks: &mut SplitMix64,
    wall: &Wall,
    mid: f64,
    width: f64,
) {
    let depth = rng.range(0.4, 0.6);
    let height = rng.range(0.8, 2.1);
    let body = b.material(looks, Surface::Furniture);
    b.cuboid(
        wall.at(mid, depth / 2.0, height / 2.0),
        V3::new(width / 2.0, depth / 2.0, height / 2.0),
        wall.yaw,
        body,
    );
    // Door panels, slightly proud of the front, with contrasting handles.
    let doors = if width > 0.7 { 2 } else { 1 };
    let door_mat = b.material(looks, Surface::Furniture);
    let handle_mat = b.material(looks, Surface::Object);
    let dw = width / doors as f64;
    for k in 0..doors {
        let c = mid - width / 2.0 + dw * (k as f64 + 0.5);
        b.cuboid(
            wall.at(c, depth + 0.01, height / 2.0),
            V3::new(dw / 2.0 - 0.02, 0.01, height / 2.0 - 0.04),
            wall.yaw,
            door_mat,
        );
        let hx = if k == 0 && doors == 2 {
            dw / 2.0 - 0.07
        } else {
            -(dw / 2.0 - 0.07)
        };
        b.cuboid(
            wall.at(c + hx, depth + 0.03, height * 0.55),
            V3::new(0.012, 0.012, 0.08),
            wall.yaw,
            handle_mat,
        );
    }
}

fn shelf(
    b: &mut Builder,
    rng: &mut SplitMix64,
    looks: &mut SplitMix64,
    wall: &Wall,
    mid: f64,
    width: f64,
) {
    let depth = rng.range(0.28, 0.4);
    let height = rng.range(1.4, 2.1);
    let frame = b.material(looks, Surface::Furniture);
    let t = 0.02;
    b.cuboid(
        wall.at(mid, t / 2.0, height / 2.0),
        V3::new(width / 2.0, t / 2.0, height / 2.0),
        wall.yaw,
        frame,
    );
    for side in [-1.0, 1.0] {
        b.cuboid(
            wall.at(
                mid + side * (width / 2.0 - t / 2.0),
                depth / 2.0,
                height / 2.0,
            ),
            V3::new(t / 2.0, depth / 2.0, height / 2.0),
            wall.yaw,
            frame,
        );
    }
    let boards = rng.below(3) + 3;
    for k in 0..=boards {
        let z = t / 2.0 + (height - t) * k as f64 / boards as f64;
        b.cuboid(
            wall.at(mid, depth / 2.0, z),
            V3::new(width / 2.0 - t, depth / 2.0, t / 2.0),
            wall.yaw,
            frame,
        );
        if k == boards {
            break;
        }
        // Books: a run of thin boxes of random height, some leaning gaps.
        let gap = (height - t) / boards as f64 - t;
        let mut s = mid - width / 2.0 + t + rng.range(0.0, 0.1);
        while s < mid + width / 2.0 - t - 0.05 {
            let bw = rng.range(0.015, 0.05);
            if rng.chance(0.12) {
                s += rng.range(0.05, 0.15);
                continue;
            }
            let bh = rng.range(0.5, 0.95) * gap;
            let bd = rng.range(0.6, 0.95) * depth;
            let mat = b.material(looks, Surface::Object);
            b.cuboid(
                wall.at(s + bw / 2.0, bd / 2.0 + t, z + t / 2.0 + bh / 2.0),
                V3::new(bw / 2.0, bd / 2.0, bh / 2.0),
                wall.yaw,
                mat,
            );
            s += bw + 0.002;
        }
    }
}

fn sideboard(
    b: &mut Builder,
    rng: &mut SplitMix64,
    looks: &mut SplitMix64,
    wall: &Wall,
    mid: f64,
    width: f64,
) {
    let depth = rng.range(0.35, 0.55);
    let height = rng.range(0.6, 1.0);
    let body = b.material(looks, Surface::Furniture);
    b.cuboid(
        wall.at(mid, depth / 2.0, height / 2.0),
        V3::new(width / 2.0, depth / 2.0, height / 2.0),
        wall.yaw,
        body,
    );
    // A few things on top, some turned.
    for _ in 0..rng.below(3) + 1 {
        let s = mid + rng.range(-width / 2.0 + 0.1, width / 2.0 - 0.1);
        let d = rng.range(0.1, depth - 0.1);
        let mat = b.material(looks, Surface::Object);
        let p = wall.at(s, d, height);
        if rng.chance(0.5) {
            let h = rng.range(0.05, 0.35);
            b.cuboid(
                p + V3::new(0.0, 0.0, h / 2.0),
                V3::new(rng.range(0.03, 0.1), rng.range(0.03, 0.08), h / 2.0),
                wall.yaw + rng.range(-0.8, 0.8),
                mat,
            );
        } else {
            b.cylinder(
                p.x,
                p.y,
                rng.range(0.03, 0.08),
                height,
                height + rng.range(0.08, 0.35),
                mat,
            );
        }
    }
}

fn bin_or_lamp(
    b: &mut Builder,
    rng: &mut SplitMix64,
    looks: &mut SplitMix64,
    wall: &Wall,
    mid: f64,
) {
    if rng.chance(0.5) {
        let r = rng.range(0.12, 0.2);
        let p = wall.at(mid, r + 0.05, 0.0);
        let mat = b.material(looks, Surface::Object);
        b.cylinder(p.x, p.y, r, 0.0, rng.range(0.3, 0.55), mat);
    } else {
        let p = wall.at(mid, 0.25, 0.0);
        let pole_mat = b.material(looks, Surface::Object);
        let shade_mat = b.material(looks, Surface::Object);
        let h = rng.range(1.3, 1.7);
        b.cylinder(p.x, p.y, 0.13, 0.0, 0.03, pole_mat);
        b.cylinder(p.x, p.y, 0.015, 0.03, h, pole_mat);
        b.cylinder(
            p.x,
            p.y,
            rng.range(0.14, 0.22),
            h - 0.05,
            h + 0.22,
            shade_mat,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_stays_inside_the_room_and_clear_of_every_object() {
        for seed in 0..30 {
            let scene = Scene::generate(seed);
            for pose in scene.camera_path(400) {
                let eye = pose.translation;
                let margin = (0..3)
                    .map(|k| (eye[k] - scene.room.min[k]).min(scene.room.max[k] - eye[k]))
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    margin > 0.5,
                    "seed {seed}: camera {eye:?} is {margin} m from a wall"
                );
                // Probe a 0.15 m ball around the eye: nothing may be that close.
                for d in [
                    V3::zeros(),
                    V3::x(),
                    -V3::x(),
                    V3::y(),
                    -V3::y(),
                    V3::z(),
                    -V3::z(),
                ] {
                    let p = eye + d * 0.15;
                    assert!(
                        !scene.objects.iter().any(|o| o.contains(&p)),
                        "seed {seed}: camera {eye:?} inside or touching an object"
                    );
                }
            }
        }
    }
}
