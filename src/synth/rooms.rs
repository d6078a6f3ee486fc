//! The varied rooms of `matr synth --rooms` (issue 26 §3): a domain wide enough that a model
//! trained on a few rooms cannot memorise one.
//!
//! Per room, from its seed ([`Scene::varied`]): the kind and size (small rooms, standard rooms,
//! corridors, large rooms; an L-shape by a full-height block in one corner; a pillar), the layout
//! (a table anywhere in the free floor, a kitchen island, floor clutter, or a sparse floor), the
//! object counts, the wall furniture density, the materials ([`Material::varied`]: also plain and
//! exactly repeating surfaces), the light (position, power, ambient level), the exposure drift and
//! shutter time, the sensor noise, and the camera ([`room_camera`]: resolution and focal length).
//! Per sequence: the camera path ([`PathKind`]): a walk around the room like 7-Scenes, a rotation
//! in place like TUM fr1_rpy, or close-range views of the table.
//!
//! Conventions: world z up, metres, as in [`super::scene`]. Every path is checked against the
//! geometry as a whole region (the ellipse, segment, ball or arc it moves in), never frame by
//! frame, so a path's first frames do not depend on how many are asked for. Each aspect draws from
//! its own stream of the seed, so adding a draw to one does not move the others.

use nalgebra::Rotation3;
use serde_json::json;

use super::render::{Blur, FrameEffects, SensorNoise};
use super::scene::{
    furnish_wall, objects_on_top, outer_walls, table_set, Builder, Furnishing, Scene, Wall,
};
use super::shapes::{Room, V3};
use super::texture::Surface;
use crate::geometry::{Intrinsics, Rigid};
use crate::rng::{approx_normal_from_hash, hash2, SplitMix64};

const TAU: f64 = std::f64::consts::TAU;
/// Keys separating the varied rooms' streams from the classic room's and from each other.
const ROOM_KEY: u64 = 0x7A71_ED00_0000_0001;
const PATH_KEY: u64 = 0x7A71_ED00_0000_0002;
const EXPOSURE_KEY: u64 = 0x7A71_ED00_0000_0003;
const CAMERA_KEY: u64 = 0x7A71_ED00_0000_0004;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum RoomKind {
    Small,
    Standard,
    Corridor,
    Large,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Layout {
    /// A table with things on it and chairs, anywhere in the free floor.
    Table,
    /// A counter-height block with many things on it.
    Island,
    /// Boxes, crates and cylinders on the floor.
    Clutter,
    /// One to three things on the floor.
    Sparse,
}

/// The camera motion of one sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PathKind {
    /// Around the room looking at the table (an ellipse), or along a corridor (back and forth).
    Walk,
    /// Mostly rotation about all three axes with millimetres of translation (TUM fr1_rpy).
    Rotate,
    /// Close-range views of the table, swinging along an arc 0.6–1.2 m from its objects.
    Close,
}

impl PathKind {
    pub fn name(self) -> &'static str {
        match self {
            PathKind::Walk => "walk",
            PathKind::Rotate => "rotate",
            PathKind::Close => "close",
        }
    }
}

/// What a varied room keeps beside its geometry: what its paths and frames need.
pub(crate) struct Plan {
    kind: RoomKind,
    layout: Layout,
    /// The largest free rectangle of floor `[x0, x1, y0, y1]` (the room less the L-shape's block).
    free: [f64; 4],
    /// What the camera looks at, and the horizontal radius of what stands there.
    focus: V3,
    focus_radius: f64,
    l_shape: bool,
    pillar: bool,
    /// Amplitude of the log exposure drift along a sequence.
    exposure_amp: f64,
    /// Fraction of the inter-frame motion the shutter stays open for (motion blur).
    shutter: f64,
    noise: SensorNoise,
}

/// A slow sinusoid `amp · sin(2π t / period + phase)`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Wave {
    amp: f64,
    period: f64,
    phase: f64,
}

impl Wave {
    fn draw(rng: &mut SplitMix64, amp: f64, periods: (f64, f64)) -> Wave {
        Wave {
            amp,
            period: rng.range(periods.0, periods.1),
            phase: rng.range(0.0, TAU),
        }
    }

    /// As [`Wave::draw`] with the amplitude drawn first from `amps`.
    fn ranged(rng: &mut SplitMix64, amps: (f64, f64), periods: (f64, f64)) -> Wave {
        let amp = rng.range(amps.0, amps.1);
        Wave::draw(rng, amp, periods)
    }

    fn at(&self, t: f64) -> f64 {
        self.amp * (TAU * t / self.period + self.phase).sin()
    }
}

/// A sequence's path with every parameter drawn: [`PathPlan::poses`] evaluates it.
pub(crate) enum PathPlan {
    Orbit {
        centre: V3,
        axes: (f64, f64),
        theta: f64,
        direction: f64,
        step: f64,
        focus: V3,
        /// speed, height, look x, y, z, yaw offset, roll
        waves: [Wave; 7],
    },
    Pace {
        /// The two ends of the segment walked back and forth (at camera height).
        ends: [V3; 2],
        period: f64,
        phase: f64,
        yaw: f64,
        /// yaw, pitch, roll, height
        waves: [Wave; 4],
    },
    Rotate {
        eye: V3,
        yaw: f64,
        pitch: f64,
        /// yaw, pitch, roll, then x, y, z translation
        waves: [Wave; 6],
    },
    Close {
        focus: V3,
        radius: f64,
        height: f64,
        theta: f64,
        arc: Wave,
        /// radius, height, look x, y, roll
        waves: [Wave; 5],
    },
}

impl PathPlan {
    pub(crate) fn kind(&self) -> PathKind {
        match self {
            PathPlan::Orbit { .. } | PathPlan::Pace { .. } => PathKind::Walk,
            PathPlan::Rotate { .. } => PathKind::Rotate,
            PathPlan::Close { .. } => PathKind::Close,
        }
    }

    pub(crate) fn poses(&self, frames: usize) -> Vec<Rigid> {
        match self {
            PathPlan::Orbit {
                centre,
                axes: (ax, ay),
                theta,
                direction,
                step,
                focus,
                waves: [speed, height, lx, ly, lz, yaw_off, roll],
            } => {
                let mut theta = *theta;
                (0..frames)
                    .map(|i| {
                        let t = i as f64;
                        let eye =
                            centre + V3::new(ax * theta.cos(), ay * theta.sin(), height.at(t));
                        let target = focus + V3::new(lx.at(t), ly.at(t), 0.1 + lz.at(t));
                        let forward = Rotation3::from_axis_angle(&V3::z_axis(), yaw_off.at(t))
                            * (target - eye);
                        let pose = super::scene::look_at(&eye, &forward, roll.at(t));
                        let radius = (ax * theta.sin()).hypot(ay * theta.cos());
                        theta += direction * step * (1.0 + speed.at(t)) / radius;
                        pose
                    })
                    .collect()
            }
            PathPlan::Pace {
                ends,
                period,
                phase,
                yaw,
                waves: [yw, pw, rw, hw],
            } => (0..frames)
                .map(|i| {
                    let t = i as f64;
                    let s = 0.5 + 0.5 * (TAU * t / period + phase).sin();
                    let eye = ends[0] + (ends[1] - ends[0]) * s + V3::new(0.0, 0.0, hw.at(t));
                    super::scene::look_at(
                        &eye,
                        &direction(yaw + yw.at(t), pw.at(t) - 0.15),
                        rw.at(t),
                    )
                })
                .collect(),
            PathPlan::Rotate {
                eye,
                yaw,
                pitch,
                waves: [yw, pw, rw, xw, ysw, zw],
            } => (0..frames)
                .map(|i| {
                    let t = i as f64;
                    let p = eye + V3::new(xw.at(t), ysw.at(t), zw.at(t));
                    super::scene::look_at(
                        &p,
                        &direction(yaw + yw.at(t), pitch + pw.at(t)),
                        rw.at(t),
                    )
                })
                .collect(),
            PathPlan::Close {
                focus,
                radius,
                height,
                theta,
                arc,
                waves: [rw, hw, lx, ly, roll],
            } => (0..frames)
                .map(|i| {
                    let t = i as f64;
                    let a = theta + arc.at(t);
                    let r = radius + rw.at(t);
                    let eye = V3::new(
                        focus.x + r * a.cos(),
                        focus.y + r * a.sin(),
                        height + hw.at(t),
                    );
                    let target = focus + V3::new(lx.at(t), ly.at(t), 0.0);
                    super::scene::look_at(&eye, &(target - eye), roll.at(t))
                })
                .collect(),
        }
    }
}

/// The unit vector at `yaw` about world z and `pitch` above the horizon.
fn direction(yaw: f64, pitch: f64) -> V3 {
    V3::new(
        pitch.cos() * yaw.cos(),
        pitch.cos() * yaw.sin(),
        pitch.sin(),
    )
}

fn sign(rng: &mut SplitMix64) -> f64 {
    if rng.chance(0.5) {
        1.0
    } else {
        -1.0
    }
}

/// The resolution and intrinsics a varied room is recorded with.
#[derive(Clone, Debug, PartialEq)]
pub struct RoomCamera {
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
}

/// The camera of the varied room `seed`: 640×480 or 320×240 (or `size` when given), the focal
/// length fx from 0.75·W to 1.25·W with fy within ±1 % of it, and the principal point within
/// ±2 % of the image centre.
pub fn room_camera(seed: u64, size: Option<(u32, u32)>) -> RoomCamera {
    let mut rng = SplitMix64::new(hash2(seed, CAMERA_KEY));
    let small = rng.chance(0.5);
    let (width, height) = size.unwrap_or(if small { (320, 240) } else { (640, 480) });
    let (w, h) = (width as f64, height as f64);
    let fx = w * rng.range(0.75, 1.25);
    let fy = fx * rng.range(0.99, 1.01);
    let cx = w / 2.0 + w * rng.range(-0.02, 0.02);
    let cy = h / 2.0 + h * rng.range(-0.02, 0.02);
    RoomCamera {
        width,
        height,
        intrinsics: Intrinsics::new(fx, fy, cx, cy).expect("positive finite focal lengths"),
    }
}

impl Scene {
    /// Generates a varied room from `seed` (see the module docs); the same seed always gives the
    /// same room. Unrelated to [`Scene::generate`]`(seed)`'s classic room.
    pub fn varied(seed: u64) -> Scene {
        let mut root = SplitMix64::new(hash2(seed, ROOM_KEY));
        let mut style = root.fork();
        let mut layout = root.fork();
        let mut looks = root.fork();
        let (st, rng) = (&mut style, &mut layout);
        let kind = match st.next_f64() {
            u if u < 0.25 => RoomKind::Small,
            u if u < 0.6 => RoomKind::Standard,
            u if u < 0.8 => RoomKind::Corridor,
            _ => RoomKind::Large,
        };
        let (mut sx, mut sy) = match kind {
            RoomKind::Small => (st.range(2.4, 3.2), st.range(2.6, 3.6)),
            RoomKind::Standard => (st.range(3.4, 4.8), st.range(4.0, 6.0)),
            RoomKind::Corridor => (st.range(1.8, 2.4), st.range(5.0, 8.0)),
            RoomKind::Large => (st.range(5.0, 7.0), st.range(6.0, 8.0)),
        };
        if st.chance(0.5) {
            std::mem::swap(&mut sx, &mut sy);
        }
        let sz = st.range(2.3, 3.2);
        let mut b = Builder::new(true);
        let shell: [u32; 6] = [
            b.material(&mut looks, Surface::Wall),
            b.material(&mut looks, Surface::Wall),
            b.material(&mut looks, Surface::Wall),
            b.material(&mut looks, Surface::Wall),
            b.material(&mut looks, Surface::Floor),
            b.material(&mut looks, Surface::Ceiling),
        ];
        let room = Room {
            min: V3::new(-sx / 2.0, -sy / 2.0, 0.0),
            max: V3::new(sx / 2.0, sy / 2.0, sz),
            materials: shell,
        };

        // An L-shape: a full-height block filling one corner; the free floor is the larger of the
        // two rectangles it leaves whole.
        let block =
            (matches!(kind, RoomKind::Standard | RoomKind::Large) && st.chance(0.4)).then(|| {
                let (gx, gy) = (sign(st), sign(st));
                let (bx, by) = (sx * st.range(0.3, 0.45), sy * st.range(0.3, 0.45));
                let lo = V3::new(
                    if gx > 0.0 { sx / 2.0 - bx } else { -sx / 2.0 },
                    if gy > 0.0 { sy / 2.0 - by } else { -sy / 2.0 },
                    0.0,
                );
                (lo, lo + V3::new(bx, by, sz))
            });
        let free = match block {
            None => [-sx / 2.0, sx / 2.0, -sy / 2.0, sy / 2.0],
            Some((lo, hi)) => {
                let xs = if lo.x > -sx / 2.0 {
                    [-sx / 2.0, lo.x]
                } else {
                    [hi.x, sx / 2.0]
                };
                let ys = if lo.y > -sy / 2.0 {
                    [-sy / 2.0, lo.y]
                } else {
                    [hi.y, sy / 2.0]
                };
                if (xs[1] - xs[0]) * sy >= sx * (ys[1] - ys[0]) {
                    [xs[0], xs[1], -sy / 2.0, sy / 2.0]
                } else {
                    [-sx / 2.0, sx / 2.0, ys[0], ys[1]]
                }
            }
        };
        let mut walls: Vec<Wall> = outer_walls(sx, sy).into();
        if let Some((lo, hi)) = block {
            let mat = b.material(&mut looks, Surface::Wall);
            b.cuboid((lo + hi) / 2.0, (hi - lo) / 2.0, 0.0, mat);
            // Its two faces towards the room, as walls to furnish.
            let (ex, ey) = (
                if lo.x > -sx / 2.0 { lo.x } else { hi.x },
                if lo.y > -sy / 2.0 { lo.y } else { hi.y },
            );
            let (far_x, far_y) = (
                if lo.x > -sx / 2.0 { hi.x } else { lo.x },
                if lo.y > -sy / 2.0 { hi.y } else { lo.y },
            );
            let centre = (lo + hi) / 2.0;
            walls.push(wall_between(
                V3::new(ex, ey, 0.0),
                V3::new(ex, far_y, 0.0),
                &centre,
            ));
            walls.push(wall_between(
                V3::new(ex, ey, 0.0),
                V3::new(far_x, ey, 0.0),
                &centre,
            ));
        }
        let in_block = |p: V3, m: f64| {
            block.is_some_and(|(lo, hi)| {
                p.x > lo.x - m && p.x < hi.x + m && p.y > lo.y - m && p.y < hi.y + m
            })
        };

        // What stands in the middle, somewhere on the free floor.
        let [x0, x1, y0, y1] = free;
        let spot = |rng: &mut SplitMix64, margin: f64| {
            let pick = |rng: &mut SplitMix64, a: f64, b: f64| {
                if b - a > 2.0 * margin {
                    rng.range(a + margin, b - margin)
                } else {
                    (a + b) / 2.0
                }
            };
            let x = pick(rng, x0, x1);
            V3::new(x, pick(rng, y0, y1), 0.0)
        };
        let layout_kind = match st.next_f64() {
            u if u < 0.5 => Layout::Table,
            u if u < 0.65 => Layout::Island,
            u if u < 0.85 => Layout::Clutter,
            _ => Layout::Sparse,
        };
        let (focus, focus_radius) = match layout_kind {
            Layout::Table => {
                let objects = (st.below(5) + 1, st.below(10) + 1);
                let chairs = (0, st.below(6) + 1);
                let centre = spot(rng, 1.2);
                let t = table_set(&mut b, rng, &mut looks, centre, objects, chairs);
                (t.top, t.half.0.hypot(t.half.1))
            }
            Layout::Island => {
                let c = spot(rng, 1.3);
                let (hl, hw, h) = (
                    rng.range(0.5, 0.95),
                    rng.range(0.3, 0.5),
                    rng.range(0.85, 0.95),
                );
                let yaw = if rng.chance(0.6) {
                    0.0
                } else {
                    rng.range(-0.5, 0.5)
                };
                let mat = b.material(&mut looks, Surface::Furniture);
                b.cuboid(
                    c + V3::new(0.0, 0.0, h / 2.0),
                    V3::new(hl, hw, h / 2.0),
                    yaw,
                    mat,
                );
                let tries = st.below(14) + 4;
                objects_on_top(&mut b, rng, &mut looks, c, yaw, (hl, hw), h, tries);
                (c + V3::new(0.0, 0.0, h), hl.hypot(hw))
            }
            Layout::Clutter | Layout::Sparse => {
                let n = if layout_kind == Layout::Clutter {
                    st.below(8) + 3
                } else {
                    st.below(3) + 1
                };
                let centre = spot(rng, 1.3);
                let mut reach: f64 = 0.3;
                for _ in 0..n {
                    let p = centre + V3::new(rng.range(-0.9, 0.9), rng.range(-0.9, 0.9), 0.0);
                    if in_block(p, 0.5) {
                        continue;
                    }
                    reach = reach.max((p - centre).norm() + 0.3);
                    floor_object(&mut b, rng, &mut looks, p);
                }
                (centre + V3::new(0.0, 0.0, 0.4), reach)
            }
        };
        let pillar = matches!(kind, RoomKind::Standard | RoomKind::Large) && st.chance(0.3) && {
            let p = spot(rng, 0.8);
            let far = (p - focus).xy().norm() > focus_radius + 1.0 && !in_block(p, 0.5);
            if far {
                let mat = b.material(&mut looks, Surface::Wall);
                let r = rng.range(0.15, 0.3);
                if rng.chance(0.5) {
                    b.cylinder(p.x, p.y, r, 0.0, sz, mat);
                } else {
                    b.cuboid(
                        p + V3::new(0.0, 0.0, sz / 2.0),
                        V3::new(r, r, sz / 2.0),
                        0.0,
                        mat,
                    );
                }
            }
            far
        };

        // Furniture along the walls, fewer or more than in the classic room, and none in the
        // block or within reach of the centrepiece.
        let empty = st.range(0.05, 0.5);
        let weights: [f64; 4] = std::array::from_fn(|_| st.range(0.2, 1.0));
        let total: f64 = weights.iter().sum();
        let mut kinds = [0.0; 4];
        let mut acc = 0.0;
        for (k, w) in weights.iter().enumerate() {
            acc += w / total * (1.0 - empty);
            kinds[k] = acc;
        }
        let furnishing = Furnishing {
            width: (0.4, 1.4),
            gap: (0.02, st.range(0.1, 1.5)),
            kinds,
            poster: st.range(0.1, 0.8),
        };
        // Chairs reach ~0.4 m past a table's corners; floor objects are within their radius.
        let keep_out = focus_radius
            + match layout_kind {
                Layout::Table | Layout::Island => 0.5,
                Layout::Clutter | Layout::Sparse => 0.2,
            };
        for wall in &walls {
            furnish_wall(&mut b, rng, &mut looks, wall, sz, &furnishing, |p| {
                !in_block(p, 0.05) && (p - focus).xy().norm() > keep_out
            });
        }

        let light = V3::new(
            st.range(x0 + 0.3, x1 - 0.3),
            st.range(y0 + 0.3, y1 - 0.3),
            sz - st.range(0.15, 0.5),
        );
        let light_power = st.range(2.5, 10.0);
        let ambient = st.range(0.2, 0.6) as f32;
        let noise = SensorNoise {
            depth_sigma_per_m2: st.range(0.8e-3, 3e-3),
            disparity_constant: Some(351.0),
            grazing_cos: st.range(0.1, 0.3),
            edge_hole_probability: st.range(0.3, 0.9),
            blobs_per_frame: st.range(2.0, 20.0),
            colour_sigma: st.range(1.0, 5.0),
        };
        let plan = Plan {
            kind,
            layout: layout_kind,
            free,
            focus,
            focus_radius,
            l_shape: block.is_some(),
            pillar,
            exposure_amp: st.range(0.0, 0.3),
            shutter: st.range(0.0, 0.7),
            noise,
        };
        Scene {
            room,
            objects: b.prims,
            materials: b.materials,
            light,
            light_power,
            ambient,
            table_top: focus,
            orbit: (0.0, 0.0),
            seed,
            varied: Some(plan),
        }
    }

    /// The sensor noise frames of this room are rendered with (per varied room; the default for
    /// the classic room).
    pub fn sensor_noise(&self) -> SensorNoise {
        self.varied
            .as_ref()
            .map_or_else(SensorNoise::default, |p| p.noise.clone())
    }

    /// The camera motion of sequence `sequence` (always a walk in the classic room).
    pub fn path_kind(&self, sequence: usize) -> PathKind {
        self.varied
            .as_ref()
            .map_or(PathKind::Walk, |p| p.path(self, sequence).kind())
    }

    /// The exposure and motion blur of frame `frame` of sequence `sequence` along `path` (its
    /// poses): none in the classic room; in a varied room a slow exposure drift with a little
    /// flicker, and blur over the shutter's share of the motion from the previous frame.
    pub fn frame_effects(&self, sequence: usize, frame: usize, path: &[Rigid]) -> FrameEffects {
        let Some(plan) = &self.varied else {
            return FrameEffects::NONE;
        };
        let key = hash2(self.seed ^ EXPOSURE_KEY, sequence as u64);
        let mut rng = SplitMix64::new(key);
        let slow = Wave::draw(&mut rng, 0.7 * plan.exposure_amp, (60.0, 300.0));
        let slower = Wave::draw(&mut rng, 0.3 * plan.exposure_amp, (200.0, 600.0));
        let t = frame as f64;
        let flicker = 0.02 * approx_normal_from_hash(hash2(key, frame as u64));
        let exposure = (slow.at(t) + slower.at(t) + flicker).exp() as f32;
        let blur = (frame > 0 && plan.shutter > 0.05).then(|| Blur {
            previous: path[frame - 1],
            shutter: plan.shutter,
        });
        FrameEffects { exposure, blur }
    }

    /// What was drawn for this room and its first `sequences` paths, for `synth.json` (`None` for
    /// the classic room).
    pub fn description(&self, sequences: usize) -> Option<serde_json::Value> {
        let plan = self.varied.as_ref()?;
        let kind = match plan.kind {
            RoomKind::Small => "small",
            RoomKind::Standard => "standard",
            RoomKind::Corridor => "corridor",
            RoomKind::Large => "large",
        };
        let layout = match plan.layout {
            Layout::Table => "table",
            Layout::Island => "island",
            Layout::Clutter => "clutter",
            Layout::Sparse => "sparse",
        };
        let paths: Vec<&str> = (0..sequences).map(|s| self.path_kind(s).name()).collect();
        Some(json!({
            "kind": kind,
            "size_m": self.room_size(),
            "l_shape": plan.l_shape,
            "pillar": plan.pillar,
            "layout": layout,
            "primitives": self.objects.len(),
            "paths": paths,
        }))
    }
}

/// The wall along the segment `a`–`b` seen from the side away from `inside` (a point in the block
/// behind it).
fn wall_between(a: V3, b: V3, inside: &V3) -> Wall {
    let (a, b) = {
        let along = (b - a).normalize();
        let inward = V3::new(-along.y, along.x, 0.0);
        // `inward` must point away from the block.
        if inward.dot(&(inside - (a + b) / 2.0)) > 0.0 {
            (b, a)
        } else {
            (a, b)
        }
    };
    let along = (b - a).normalize();
    Wall {
        origin: a,
        along,
        inward: V3::new(-along.y, along.x, 0.0),
        length: (b - a).norm(),
        yaw: along.y.atan2(along.x),
    }
}

/// A crate, box, stool or bin standing on the floor at `p`, sometimes with a box on top.
fn floor_object(b: &mut Builder, rng: &mut SplitMix64, looks: &mut SplitMix64, p: V3) {
    let mat = b.material(looks, Surface::Object);
    if rng.chance(0.6) {
        let half = V3::new(
            rng.range(0.1, 0.35),
            rng.range(0.1, 0.35),
            rng.range(0.1, 0.4),
        );
        let yaw = rng.range(-3.0, 3.0);
        b.cuboid(p + V3::new(0.0, 0.0, half.z), half, yaw, mat);
        if rng.chance(0.3) {
            let top = V3::new(half.x * 0.6, half.y * 0.6, rng.range(0.05, 0.2));
            let mat = b.material(looks, Surface::Object);
            b.cuboid(
                p + V3::new(0.0, 0.0, 2.0 * half.z + top.z),
                top,
                yaw + rng.range(-0.5, 0.5),
                mat,
            );
        }
    } else {
        let r = rng.range(0.1, 0.3);
        b.cylinder(p.x, p.y, r, 0.0, rng.range(0.2, 0.8), mat);
    }
}

impl Plan {
    /// Whether a ball of radius `r` around `p` (probed at its centre and at r and r/2 along each
    /// axis) is inside the room and free of objects.
    fn clear(scene: &Scene, p: V3, r: f64) -> bool {
        let room = &scene.room;
        if (0..3).any(|k| p[k] - room.min[k] < r || room.max[k] - p[k] < r) {
            return false;
        }
        let axes = [V3::x(), -V3::x(), V3::y(), -V3::y(), V3::z(), -V3::z()];
        let probes = std::iter::once(p)
            .chain(axes.iter().map(|d| p + d * r))
            .chain(axes.iter().map(|d| p + d * (0.5 * r)));
        let probes: Vec<V3> = probes.collect();
        !scene
            .objects
            .iter()
            .any(|o| probes.iter().any(|q| o.contains(q)))
    }

    /// The path of sequence `sequence`: the drawn kind if its region is clear, else a walk, else
    /// a rotation in place (which finds a clear spot).
    pub(crate) fn path(&self, scene: &Scene, sequence: usize) -> PathPlan {
        let mut rng = SplitMix64::new(hash2(scene.seed ^ PATH_KEY, sequence as u64));
        let wanted = match rng.next_f64() {
            u if u < 0.5 => PathKind::Walk,
            u if u < 0.75 => PathKind::Rotate,
            _ => PathKind::Close,
        };
        let close = (wanted == PathKind::Close)
            .then(|| self.close(scene, &mut rng))
            .flatten();
        let walk = || {
            let mut rng =
                SplitMix64::new(hash2(scene.seed ^ PATH_KEY, sequence as u64 + (1 << 32)));
            if self.kind == RoomKind::Corridor {
                self.pace(scene, &mut rng)
            } else {
                self.orbit(scene, &mut rng)
                    .or_else(|| self.pace(scene, &mut rng))
            }
        };
        close
            .or_else(|| (wanted != PathKind::Rotate).then(walk).flatten())
            .unwrap_or_else(|| self.rotate(scene, &mut rng))
    }

    /// Camera height around which walks sway, under any ceiling.
    fn walk_height(&self, scene: &Scene) -> f64 {
        1.5f64.min(scene.room.max.z - 0.65)
    }

    fn orbit(&self, scene: &Scene, rng: &mut SplitMix64) -> Option<PathPlan> {
        let [x0, x1, y0, y1] = self.free;
        let centre = V3::new((x0 + x1) / 2.0, (y0 + y1) / 2.0, self.walk_height(scene));
        let (mut ax, mut ay) = ((x1 - x0) / 2.0 - 0.95, (y1 - y0) / 2.0 - 0.95);
        let look = rng.range(0.5, 2.0);
        let waves = [
            Wave::draw(rng, 0.3, (90.0, 200.0)),
            Wave::draw(rng, 0.15, (120.0, 260.0)),
            Wave::draw(rng, 0.35 * look, (100.0, 220.0)),
            Wave::draw(rng, 0.35 * look, (110.0, 240.0)),
            Wave::draw(rng, 0.2, (90.0, 200.0)),
            Wave::draw(rng, 0.3 * look, (150.0, 300.0)),
            Wave::draw(rng, 0.035, (80.0, 160.0)),
        ];
        let (theta, direction, step) = (rng.range(0.0, TAU), sign(rng), 0.02 * rng.range(0.6, 1.3));
        for _ in 0..4 {
            if ax < 0.4 || ay < 0.4 {
                return None;
            }
            let fits = (0..96).all(|k| {
                let a = TAU * k as f64 / 96.0;
                let p = centre + V3::new(ax * a.cos(), ay * a.sin(), 0.0);
                // Far enough from the focus for the view to turn slowly, and clear at both
                // extremes of the height sway.
                (p - self.focus).xy().norm() > 0.8
                    && [-0.15, 0.15]
                        .iter()
                        .all(|&dz| Self::clear(scene, p + V3::new(0.0, 0.0, dz), 0.25))
            });
            if fits {
                return Some(PathPlan::Orbit {
                    centre,
                    axes: (ax, ay),
                    theta,
                    direction,
                    step,
                    focus: self.focus,
                    waves,
                });
            }
            (ax, ay) = (ax * 0.8, ay * 0.8);
        }
        None
    }

    fn pace(&self, scene: &Scene, rng: &mut SplitMix64) -> Option<PathPlan> {
        let [x0, x1, y0, y1] = self.free;
        let h = self.walk_height(scene);
        let along_x = x1 - x0 > y1 - y0;
        let (long, short) = if along_x {
            ((x0, x1), (y0, y1))
        } else {
            ((y0, y1), (x0, x1))
        };
        let reach = ((short.1 - short.0) / 2.0 - 0.7).max(0.0);
        let offset = (short.0 + short.1) / 2.0 + rng.range(-reach, reach);
        let (a, b) = (long.0 + 0.8, long.1 - 0.8);
        if b - a < 0.5 {
            return None;
        }
        let point = |s: f64| {
            if along_x {
                V3::new(s, offset, h)
            } else {
                V3::new(offset, s, h)
            }
        };
        let ends = [point(a), point(b)];
        let fits = (0..=48).all(|k| {
            let p = ends[0] + (ends[1] - ends[0]) * (k as f64 / 48.0);
            [-0.1, 0.1]
                .iter()
                .all(|&dz| Self::clear(scene, p + V3::new(0.0, 0.0, dz), 0.25))
        });
        // At most ~2 cm per frame at the middle of the swing.
        let period = TAU * (b - a) / 2.0 / (0.02 * rng.range(0.6, 1.2));
        let facing = if along_x {
            0.0
        } else {
            std::f64::consts::FRAC_PI_2
        };
        fits.then(|| PathPlan::Pace {
            ends,
            period,
            phase: rng.range(0.0, TAU),
            // Mostly along the corridor: looking sideways, the near wall would fill the view.
            yaw: facing
                + if rng.chance(0.5) {
                    0.0
                } else {
                    std::f64::consts::PI
                }
                + rng.range(-0.3, 0.3),
            waves: [
                Wave::ranged(rng, (0.2, 0.5), (120.0, 300.0)),
                Wave::draw(rng, 0.15, (100.0, 250.0)),
                Wave::draw(rng, 0.035, (80.0, 160.0)),
                Wave::draw(rng, 0.1, (120.0, 260.0)),
            ],
        })
    }

    fn rotate(&self, scene: &Scene, rng: &mut SplitMix64) -> PathPlan {
        let [x0, x1, y0, y1] = self.free;
        let top = (scene.room.max.z - 0.55).min(1.7);
        let inset = |a: f64, b: f64| {
            if b - a > 1.0 {
                (a + 0.5, b - 0.5)
            } else {
                ((a + b) / 2.0, (a + b) / 2.0)
            }
        };
        let ((ax, bx), (ay, by)) = (inset(x0, x1), inset(y0, y1));
        let candidate = |rng: &mut SplitMix64| {
            V3::new(
                rng.range(ax, bx),
                rng.range(ay, by),
                rng.range(1.2f64.min(top), top),
            )
        };
        // The first clear spot of a few dozen; the middle of the floor if none (it has never
        // happened: the test of the paths would say).
        let eye = (0..64)
            .map(|_| candidate(rng))
            .find(|&p| Self::clear(scene, p, 0.35))
            .unwrap_or(V3::new((x0 + x1) / 2.0, (y0 + y1) / 2.0, top));
        let to_focus = self.focus - eye;
        let (yaw, pitch) = if to_focus.xy().norm() > 0.5 {
            let pitch = (to_focus.z / to_focus.xy().norm()).atan().clamp(-0.6, 0.1);
            (to_focus.y.atan2(to_focus.x), pitch)
        } else {
            (rng.range(0.0, TAU), -0.2)
        };
        PathPlan::Rotate {
            eye,
            yaw,
            pitch,
            waves: [
                Wave::ranged(rng, (0.3, 0.7), (70.0, 160.0)),
                Wave::ranged(rng, (0.1, 0.3), (60.0, 140.0)),
                Wave::ranged(rng, (0.1, 0.4), (60.0, 150.0)),
                Wave::ranged(rng, (0.01, 0.04), (50.0, 150.0)),
                Wave::ranged(rng, (0.01, 0.04), (50.0, 150.0)),
                Wave::ranged(rng, (0.01, 0.03), (50.0, 150.0)),
            ],
        }
    }

    fn close(&self, scene: &Scene, rng: &mut SplitMix64) -> Option<PathPlan> {
        let radius = self.focus_radius + rng.range(0.25, 0.5);
        let height = (self.focus.z + rng.range(0.35, 0.6)).min(scene.room.max.z - 0.4);
        let arc = Wave::ranged(rng, (0.5, 1.5), (200.0, 400.0));
        let waves = [
            Wave::draw(rng, 0.08, (100.0, 240.0)),
            Wave::draw(rng, 0.06, (90.0, 200.0)),
            Wave::draw(rng, 0.1, (80.0, 200.0)),
            Wave::draw(rng, 0.1, (90.0, 210.0)),
            Wave::draw(rng, 0.04, (80.0, 160.0)),
        ];
        (0..8).map(|_| rng.range(0.0, TAU)).find_map(|theta| {
            let fits = (0..=24).all(|k| {
                let a = theta + arc.amp * (2.0 * k as f64 / 24.0 - 1.0);
                [radius - 0.08, radius + 0.08].iter().all(|&r| {
                    [height - 0.06, height + 0.06].iter().all(|&h| {
                        let p = V3::new(self.focus.x + r * a.cos(), self.focus.y + r * a.sin(), h);
                        Self::clear(scene, p, 0.18)
                    })
                })
            });
            fits.then_some(PathPlan::Close {
                focus: self.focus,
                radius,
                height,
                theta,
                arc,
                waves,
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every path of many varied rooms stays inside the room and clear of every object, and moves
    /// smoothly: at most a few cm and a few degrees per frame.
    #[test]
    fn varied_paths_stay_clear_and_smooth() {
        let mut kinds = [0usize; 3];
        for seed in 0..40 {
            let scene = Scene::varied(seed);
            for sequence in 0..2 {
                let plan = scene.varied.as_ref().unwrap().path(&scene, sequence);
                kinds[plan.kind() as usize] += 1;
                let poses = plan.poses(300);
                for pose in &poses {
                    assert!(
                        Plan::clear(&scene, pose.translation, 0.15),
                        "seed {seed} sequence {sequence} ({:?}): camera at {:?} too close",
                        plan.kind(),
                        pose.translation
                    );
                }
                for pair in poses.windows(2) {
                    let delta = pair[0].inverse() * pair[1];
                    let step = delta.translation.norm();
                    let angle = delta.rotation_angle().to_degrees();
                    assert!(step < 0.05, "seed {seed}: step {step}");
                    assert!(
                        angle < 6.0,
                        "seed {seed} {:?}: {angle} degrees",
                        plan.kind()
                    );
                }
            }
        }
        assert!(kinds.iter().all(|&k| k >= 8), "path kinds {kinds:?}");
    }

    #[test]
    fn room_cameras_vary_within_realistic_ranges() {
        let cams: Vec<RoomCamera> = (0..50).map(|s| room_camera(s, None)).collect();
        assert!(cams.iter().any(|c| c.width == 320) && cams.iter().any(|c| c.width == 640));
        for c in &cams {
            let w = c.width as f64;
            let fx = c.intrinsics.fx();
            assert!((0.75 * w..=1.25 * w).contains(&fx), "fx {fx} at {w}");
            assert_eq!(c.height * 4, c.width * 3);
        }
        assert_eq!(room_camera(7, Some((64, 48))).width, 64);
    }
}
