//! Building a map (see the module doc of [`super`]): the fusion of every frame into one coloured
//! world cloud, streamed so that memory holds the voxels and not the pixels (a 1000-frame
//! 7-Scenes sequence has 3·10⁸ valid pixels but a few million voxels), then its crops.
//!
//! Frames are back-projected and pre-voxelised in parallel, a chunk at a time, and merged into
//! the map in frame order, so the sums (f64) run in the same order whatever the thread count.

use super::{Crop, Map, MapError, MapFrame, CROP_STEP, MIN_CROP_POINTS};
use crate::data::colour::seven_scenes_zoom;
use crate::data::prepare::to_millimetres;
use crate::data::sequence::{Frame, Sequence};
use crate::data::DataError;
use crate::geometry::camera::depth_is_valid;
use crate::geometry::grid::KeyHasher;
use crate::geometry::{DepthImage, Intrinsics, Rigid};
use crate::progress::Progress;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::hash::BuildHasherDefault;

/// How a map is built.
#[derive(Clone, Debug, PartialEq)]
pub struct BuildOptions {
    /// Voxel size, metres.
    pub voxel: f64,
    /// Crop side, metres.
    pub crop_size: f64,
    /// Apply the 7-Scenes 585/525 colour zoom (colour not registered to depth), as `matr prepare`.
    pub rescale_colour: bool,
    /// Leave the last fraction of every sequence's frames out of the map (to localise them).
    pub hold_out_last: Option<f64>,
}

/// Bits per axis of a packed voxel key, and the offset that makes the signed voxel coordinates
/// non-negative: ±2²⁰ voxels (±26 km at 2.5 cm) around the world origin.
const KEY_BITS: u32 = 21;
const KEY_OFFSET: i64 = 1 << (KEY_BITS - 1);

/// Frames read and pre-voxelised at once (a few per thread; bounded memory).
const CHUNK: usize = 8;

/// One voxel's running sums.
#[derive(Clone, Copy, Debug)]
struct Voxel {
    sum: [f64; 3],
    colour: [u64; 3],
    count: u32,
    /// Index of the first map frame that saw it.
    first: u32,
}

type Slots = HashMap<u64, usize, BuildHasherDefault<KeyHasher>>;

/// The frames of `sequences` that go into the map (all, or all but the held-out tail).
pub fn mapped_frames(
    sequences: &[Sequence],
    hold_out_last: Option<f64>,
) -> Vec<(&Sequence, &Frame)> {
    let mut out = Vec::new();
    for seq in sequences {
        let n = seq.frames.len();
        let keep = match hold_out_last {
            None => n,
            Some(f) => n - ((n as f64 * f).round() as usize).min(n),
        };
        out.extend(seq.frames[..keep].iter().map(|f| (seq, f)));
    }
    out
}

/// Fuses the frames of `sequences` (minus any held-out tail) into a map and cuts its crops.
pub fn build_map(sequences: &[Sequence], options: &BuildOptions) -> Result<Map, MapError> {
    check_options(options)?;
    let frames = mapped_frames(sequences, options.hold_out_last);
    if frames.is_empty() {
        return Err(MapError::Invalid(
            "no frame to map (every frame is held out)".into(),
        ));
    }
    let progress = Progress::new("map frames", frames.len());
    let mut slots = Slots::default();
    let mut voxels: Vec<(u64, Voxel)> = Vec::new();
    for (c, chunk) in frames.chunks(CHUNK).enumerate() {
        let fused = chunk
            .par_iter()
            .enumerate()
            .map(|(i, (seq, frame))| {
                let index = (c * CHUNK + i) as u32;
                let v = frame_voxels(seq, frame, options, index);
                progress.tick(1);
                v
            })
            .collect::<Result<Vec<_>, MapError>>()?;
        for frame in fused {
            for (key, v) in frame {
                match slots.get(&key) {
                    Some(&s) => {
                        let acc = &mut voxels[s].1;
                        for a in 0..3 {
                            acc.sum[a] += v.sum[a];
                            acc.colour[a] += v.colour[a];
                        }
                        acc.count += v.count;
                    }
                    None => {
                        slots.insert(key, voxels.len());
                        voxels.push((key, v));
                    }
                }
            }
        }
    }
    progress.finish();
    drop(slots);
    voxels.sort_unstable_by_key(|v| v.0);
    let mut points = Vec::with_capacity(voxels.len());
    let mut colours = Vec::with_capacity(voxels.len());
    let mut first = Vec::with_capacity(voxels.len());
    for (_, v) in &voxels {
        let n = v.count as f64;
        points.push(v.sum.map(|s| (s / n) as f32));
        colours.push(v.colour.map(|c| (c as f64 / n).round() as u8));
        first.push(v.first);
    }
    drop(voxels);
    let frames: Vec<MapFrame> = frames
        .iter()
        .map(|(seq, f)| MapFrame {
            scene: seq.scene.clone(),
            sequence: seq.name.clone(),
            number: f.number,
            camera_to_world: f.camera_to_world,
        })
        .collect();
    let crops = cut_crops(&points, &first, &frames, options.crop_size);
    Ok(Map {
        voxel: options.voxel,
        crop_size: options.crop_size,
        frames,
        points,
        colours,
        crops,
    })
}

fn check_options(options: &BuildOptions) -> Result<(), MapError> {
    if !(options.voxel.is_finite() && options.voxel >= 0.001 && options.voxel <= 1.0) {
        return Err(MapError::Invalid(format!(
            "--voxel {}: expected a size in metres within [0.001, 1]",
            options.voxel
        )));
    }
    if !(options.crop_size.is_finite() && options.crop_size >= 10.0 * options.voxel) {
        return Err(MapError::Invalid(format!(
            "--crop-size {}: expected at least ten voxels ({} m)",
            options.crop_size,
            10.0 * options.voxel
        )));
    }
    if let Some(f) = options.hold_out_last {
        if !(0.0..1.0).contains(&f) {
            return Err(MapError::Invalid(format!(
                "--hold-out-last {f}: expected a fraction in [0, 1)"
            )));
        }
    }
    Ok(())
}

/// The packed key of the voxel holding world point `p`, or `None` past the key's range.
fn voxel_key(p: &[f64; 3], voxel: f64) -> Option<u64> {
    let mut key = 0u64;
    for c in p {
        let i = (c / voxel).floor() as i64 + KEY_OFFSET;
        if !(0..(1i64 << KEY_BITS)).contains(&i) {
            return None;
        }
        key = (key << KEY_BITS) | i as u64;
    }
    Some(key)
}

/// Reads one frame's depth (in millimetres) and colour (zoomed when asked, as `matr prepare`
/// does), and sums its valid pixels per voxel, in pixel order.
fn frame_voxels(
    seq: &Sequence,
    frame: &Frame,
    options: &BuildOptions,
    index: u32,
) -> Result<Vec<(u64, Voxel)>, MapError> {
    let mut depth =
        DepthImage::read_png(&frame.depth).map_err(|e| DataError::about(&frame.depth, e))?;
    to_millimetres(&mut depth.mm, seq.depth_scale);
    let colour = image::open(&frame.colour)
        .map_err(|e| DataError::format(&frame.colour, format!("cannot read image: {e}")))?
        .to_rgb8();
    let size = (depth.width as u32, depth.height as u32);
    if colour.dimensions() != size {
        return Err(DataError::SizeMismatch {
            path: frame.colour.clone(),
            expected: size,
            found: colour.dimensions(),
        }
        .into());
    }
    let colour = if options.rescale_colour {
        seven_scenes_zoom(&colour, seq.intrinsics.cx(), seq.intrinsics.cy())
    } else {
        colour
    };
    fuse_frame(
        &depth,
        &colour,
        &seq.intrinsics,
        &frame.camera_to_world,
        options.voxel,
        index,
    )
    .ok_or_else(|| {
        DataError::format(
            &frame.depth,
            format!(
                "a point lies more than {} voxels from the world origin",
                KEY_OFFSET
            ),
        )
        .into()
    })
}

/// One view's valid pixels (depth in mm, colour pixel-aligned with it) summed per world voxel,
/// in pixel order; `None` when a point falls outside the key's range.
fn fuse_frame(
    depth: &DepthImage,
    colour: &image::RgbImage,
    k: &Intrinsics,
    camera_to_world: &Rigid,
    voxel: f64,
    index: u32,
) -> Option<Vec<(u64, Voxel)>> {
    let mut slots = Slots::default();
    let mut out: Vec<(u64, Voxel)> = Vec::new();
    let mut last: Option<(u64, usize)> = None;
    for (i, &mm) in depth.mm.iter().enumerate() {
        if !depth_is_valid(mm) {
            continue;
        }
        let (row, col) = (i / depth.width, i % depth.width);
        // The fragments' arithmetic: f64 back-projection, f32 camera point, moved in f64.
        let c = k.unproject(row as f64, col as f64, mm as f64 / 1000.0);
        let c = [c[0] as f32, c[1] as f32, c[2] as f32];
        let p = camera_to_world.apply(&c.map(f64::from));
        let key = voxel_key(&p, voxel)?;
        // Neighbouring pixels mostly share a voxel.
        let slot = match last {
            Some((k, s)) if k == key => s,
            _ => *slots.entry(key).or_insert_with(|| {
                out.push((
                    key,
                    Voxel {
                        sum: [0.0; 3],
                        colour: [0; 3],
                        count: 0,
                        first: index,
                    },
                ));
                out.len() - 1
            }),
        };
        last = Some((key, slot));
        let rgb = colour.get_pixel(col as u32, row as u32).0;
        let v = &mut out[slot].1;
        for a in 0..3 {
            v.sum[a] += p[a];
            v.colour[a] += rgb[a] as u64;
        }
        v.count += 1;
    }
    Some(out)
}

/// Cuts the crops of a map's `points` (see the module doc of [`super`]); `first[i]` is the
/// index into `frames` of the first frame that saw point i.
pub fn cut_crops(
    points: &[[f32; 3]],
    first: &[u32],
    frames: &[MapFrame],
    crop_size: f64,
) -> Vec<Crop> {
    let half = crop_size / 2.0;
    let step = crop_size * CROP_STEP;
    let mut cubes: BTreeMap<[i64; 3], Vec<u32>> = BTreeMap::new();
    for (i, p) in points.iter().enumerate() {
        // Cube j holds p when |p − j·step| ≤ half along every axis.
        let range = |a: usize| {
            let x = p[a] as f64;
            ((x - half) / step).ceil() as i64..=((x + half) / step).floor() as i64
        };
        for x in range(0) {
            for y in range(1) {
                for z in range(2) {
                    cubes.entry([x, y, z]).or_default().push(i as u32);
                }
            }
        }
    }
    cubes
        .into_iter()
        .filter(|(_, members)| members.len() >= MIN_CROP_POINTS)
        .map(|(j, members)| {
            let mut counts: BTreeMap<u32, u32> = BTreeMap::new();
            for &i in &members {
                *counts.entry(first[i as usize]).or_default() += 1;
            }
            // The most voxels first seen; the earliest frame on a tie.
            let dominant = counts
                .iter()
                .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
                .map(|(&f, _)| f)
                .expect("a crop has points");
            Crop {
                centre: j.map(|c| c as f64 * step),
                half_size: half,
                points: members,
                cameras: counts.into_iter().collect(),
                crop_to_world: frames[dominant as usize].camera_to_world,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(number: u32, t: [f64; 3]) -> MapFrame {
        let mut camera_to_world = Rigid::identity();
        camera_to_world.translation = t.into();
        MapFrame {
            scene: "s".into(),
            sequence: "seq-01".into(),
            number,
            camera_to_world,
        }
    }

    #[test]
    fn crops_hold_exactly_the_points_of_their_cube_and_take_the_dominant_camera() {
        // A 4 m × 4 m plane at z = 0.5 on a 5 cm lattice: x, y in [0, 4).
        let points: Vec<[f32; 3]> = (0..80 * 80)
            .map(|i| [(i % 80) as f32 * 0.05, (i / 80) as f32 * 0.05, 0.5])
            .collect();
        // Frame 1 saw the x < 1 strip first, frame 0 the rest.
        let first: Vec<u32> = points.iter().map(|p| (p[0] < 1.0) as u32).collect();
        let frames = [frame(7, [1.0, 2.0, 3.0]), frame(9, [-1.0, 0.0, 0.0])];
        let crops = cut_crops(&points, &first, &frames, 2.0);
        assert!(!crops.is_empty());
        for crop in &crops {
            let inside: Vec<u32> = (0..points.len() as u32)
                .filter(|&i| {
                    let p = points[i as usize];
                    (0..3).all(|a| (p[a] as f64 - crop.centre[a]).abs() <= crop.half_size)
                })
                .collect();
            assert_eq!(crop.points, inside, "crop at {:?}", crop.centre);
            assert!(crop.points.len() >= MIN_CROP_POINTS);
            let first_counts: u32 = crop.cameras.iter().map(|c| c.1).sum();
            assert_eq!(first_counts as usize, crop.points.len());
            let best = crop
                .cameras
                .iter()
                .max_by_key(|c| (c.1, u32::MAX - c.0))
                .unwrap();
            assert_eq!(crop.crop_to_world, frames[best.0 as usize].camera_to_world);
            // Centres on the grid of step 0.75 · 2 m.
            for c in crop.centre {
                assert!((c / 1.5 - (c / 1.5).round()).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn fusion_averages_positions_and_colours_per_world_voxel() {
        // A 4×2 depth image: every pixel at 1 m; intrinsics put pixels 1 mm apart at 1 m.
        let depth = DepthImage::new(4, 2, vec![1000; 8]).unwrap();
        let k = Intrinsics::new(1000.0, 1000.0, 0.0, 0.0).unwrap();
        let colour = image::RgbImage::from_fn(4, 2, |x, _| image::Rgb([10 * x as u8, 0, 255]));
        let mut pose = Rigid::identity();
        pose.translation = [0.5, 0.5, 0.0].into();
        let v = fuse_frame(&depth, &colour, &k, &pose, 0.025, 3).unwrap();
        assert_eq!(v.len(), 1, "all eight points share one voxel");
        let (key, voxel) = v[0];
        assert_eq!(voxel.count, 8);
        assert_eq!(voxel.first, 3);
        assert_eq!(voxel.colour, [2 * (10 + 20 + 30), 0, 8 * 255]);
        assert!((voxel.sum[2] / 8.0 - 1.0).abs() < 1e-6);
        assert_eq!(key, voxel_key(&[0.51, 0.51, 1.001], 0.025).unwrap());
    }
}
