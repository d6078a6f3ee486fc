//! Map building and localisation (`matr map`, `matr localize`) on real frames.
//!
//! The map: redkitchen/seq-01 (650 frames) with its last 10 % held out, or, when the shared data
//! is absent, a generated `matr synth` scene (2 × 60 frames at 640×480). Weights:
//! MATR_BENCH_WEIGHTS (default `weights/cpu.npz`), or a seeded random cpu model when that file
//! is absent or does not load. MATR_BENCH_IMAGES (default 3) held-out frames are localised
//! without and with a prior (the frame's true pose: the frustum selection and a registration are
//! timed, not the accuracy), first cold (a fresh `Localizer` per image, as one `matr localize`),
//! then warm (one `Localizer` for all, as `matr eval-localize`: each crop's point sides are
//! built once).
//!
//! Rows: the map build (frames per second and the 1000-frame projection, points, crops), and
//! per localisation the wall time (and the process's CPU time: 100 ticks per second) of the
//! image side, the candidate selection (the coarse ranking of every crop, or the frustum test),
//! the network's registrations and PnP, and across both the point pyramids, the point
//! backbones (with the number of point sides built) and the fusion and matching of every pair.
//!
//! Run: `cargo bench --bench localize`.

use matr::data::colour::seven_scenes_zoom;
use matr::data::sequence::find_seven_scenes_sequences;
use matr::geometry::DepthImage;
use matr::map::build::{build_map, mapped_frames, BuildOptions};
use matr::map::localize::{LocalizeOptions, Localizer, Prior, Query};
use matr::model::{Model, Preset};
use matr::pnp::RansacParams;
use matr::synth::{write_sequence, SynthConfig};
use std::path::Path;
use std::time::Instant;

#[path = "../tests/shared_data/mod.rs"]
mod shared_data;

fn main() {
    let tmp = std::env::temp_dir().join(format!("matr-bench-localize-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let (root, rescale, source) = match shared_data::redkitchen_seq01() {
        Some(seq) => (seq, true, "7-Scenes redkitchen/seq-01"),
        None => {
            let mut config = SynthConfig::new(0);
            config.frames = 60;
            config.sequences = 2;
            config.progress = false;
            let scene = tmp.join("synth");
            write_sequence(&config, &scene).expect("synth");
            (
                scene,
                false,
                "a generated scene (matr synth, seed 0, 2 × 60 frames)",
            )
        }
    };
    let sequences = find_seven_scenes_sequences(&root).expect("readable sequences");
    let options = BuildOptions {
        voxel: matr::map::DEFAULT_VOXEL,
        crop_size: matr::map::DEFAULT_CROP_SIZE,
        rescale_colour: rescale,
        hold_out_last: Some(0.1),
    };
    let mapped = mapped_frames(&sequences, options.hold_out_last).len();
    let clock = Instant::now();
    let map = build_map(&sequences, &options).expect("map");
    let build_s = clock.elapsed().as_secs_f64();
    println!("map of {source}: {mapped} frames");
    println!(
        "  build      {build_s:>7.1} s  ({:.1} frames/s; 1000 frames: {:.0} s at this rate)",
        mapped as f64 / build_s,
        1000.0 / (mapped as f64 / build_s)
    );
    println!(
        "  points     {:>7}    crops {} (median {} points)",
        map.points.len(),
        map.crops.len(),
        {
            let mut n: Vec<usize> = map.crops.iter().map(|c| c.points.len()).collect();
            n.sort_unstable();
            n[n.len() / 2]
        }
    );
    let weights = std::env::var_os("MATR_BENCH_WEIGHTS")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/cpu.npz"));
    let model = Model::load(&weights, None).unwrap_or_else(|e| {
        println!(
            "  ({}: {e}; a seeded random cpu model instead)",
            weights.display()
        );
        Model::new(&Preset::load("cpu").unwrap(), 0)
    });
    let images: usize = std::env::var("MATR_BENCH_IMAGES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let seq = &sequences[0];
    let held_out: Vec<_> = seq
        .frames
        .iter()
        .filter(|f| !map.has_frame(&seq.scene, &seq.name, f.number))
        .step_by(10)
        .take(images)
        .collect();
    let queries: Vec<(u32, image::DynamicImage, DepthImage, matr::geometry::Rigid)> = held_out
        .iter()
        .map(|frame| {
            let colour = image::open(&frame.colour).unwrap().to_rgb8();
            let colour = if rescale {
                seven_scenes_zoom(&colour, seq.intrinsics.cx(), seq.intrinsics.cy())
            } else {
                colour
            };
            let depth = DepthImage::read_png(&frame.depth).unwrap();
            (
                frame.number,
                image::DynamicImage::ImageRgb8(colour),
                depth,
                frame.camera_to_world,
            )
        })
        .collect();
    let options = LocalizeOptions {
        top: 2,
        rank_points: 10_000,
        min_inliers: 4,
        ransac: RansacParams::default(),
    };
    // Cold: a fresh localizer per image (one `matr localize`); warm: one localizer for every
    // image (`matr eval-localize`), each crop's point sides kept from the images before.
    let mut warm = Localizer::new(&model, &map, options.clone()).expect("a map with crops");
    for pass in ["cold", "warm"] {
        for (number, image, depth, truth) in &queries {
            for prior in [
                None,
                Some(Prior {
                    camera_to_world: *truth,
                    radius: 3.0,
                }),
            ] {
                let query = Query {
                    image,
                    depth: Some(depth),
                    intrinsics: &seq.intrinsics,
                    prior,
                };
                let mut cold;
                let localizer = if pass == "cold" {
                    cold = Localizer::new(&model, &map, options.clone()).expect("a map with crops");
                    &mut cold
                } else {
                    &mut warm
                };
                let label = if prior.is_some() {
                    "prior   "
                } else {
                    "no prior"
                };
                let cpu = cpu_seconds();
                match localizer.localize(&query) {
                    Ok(loc) => {
                        let t = loc.timings;
                        println!(
                            "  {pass} frame {number:>4} {label}: {:>6.0} ms (cpu {:>5.1} s) = \
                             image {:>4.0} + select {:>5.0} ({} of {} crops) + network {:>5.0} \
                             + PnP {:>3.0} ({} registrations); pyramids {:>5.0}, point \
                             backbones {:>5.0} ({} sides built), fusion and matching {:>5.0}",
                            t.total_ms,
                            cpu_seconds() - cpu,
                            t.image_ms,
                            t.select_ms,
                            loc.candidates.len(),
                            map.crops.len(),
                            t.network_ms,
                            t.pnp_ms,
                            loc.attempts.len(),
                            t.pyramids_ms,
                            t.points_ms,
                            t.point_sides_built,
                            t.fusion_ms,
                        );
                    }
                    Err(e) => println!("  {pass} frame {number:>4} {label}: {e}"),
                }
            }
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// CPU seconds of this process so far (user + system, from /proc/self/stat; 0 elsewhere): on a
/// shared host the wall time depends on the other jobs, the CPU time much less.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the command's closing parenthesis; utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|v| v.parse().ok())
        .collect();
    f.iter().sum::<f64>() / 100.0
}
