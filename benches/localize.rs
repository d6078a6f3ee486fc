//! Map building and localisation (`matr map`, `matr localize`) on real frames.
//!
//! The map: redkitchen/seq-01 (650 frames) with its last 10 % held out, or, when the shared data
//! is absent, a generated `matr synth` scene (2 × 60 frames at 640×480). Weights:
//! MATR_BENCH_WEIGHTS (default `weights/cpu.npz`), or a seeded random cpu model when that file
//! is absent or does not load. MATR_BENCH_IMAGES (default 2) held-out frames are localised
//! without and with a prior (the frame's true pose: the frustum selection and a registration are
//! timed, not the accuracy).
//!
//! Rows: the map build (frames per second and the 1000-frame projection, points, crops), and
//! per localisation the time of the candidate selection (the coarse ranking of every crop, or the
//! frustum test), of the network's registrations and of PnP.
//!
//! Run: `cargo bench --bench localize`.

use matr::data::colour::seven_scenes_zoom;
use matr::data::sequence::find_seven_scenes_sequences;
use matr::geometry::DepthImage;
use matr::map::build::{build_map, mapped_frames, BuildOptions};
use matr::map::localize::{localize, LocalizeOptions, Prior, Query};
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
        .unwrap_or(2);
    let seq = &sequences[0];
    let held_out: Vec<_> = seq
        .frames
        .iter()
        .filter(|f| !map.has_frame(&seq.scene, &seq.name, f.number))
        .step_by(10)
        .take(images)
        .collect();
    for frame in held_out {
        let colour = image::open(&frame.colour).unwrap().to_rgb8();
        let colour = if rescale {
            seven_scenes_zoom(&colour, seq.intrinsics.cx(), seq.intrinsics.cy())
        } else {
            colour
        };
        let image = image::DynamicImage::ImageRgb8(colour);
        let depth = DepthImage::read_png(&frame.depth).unwrap();
        let query = Query {
            image: &image,
            depth: Some(&depth),
            intrinsics: &seq.intrinsics,
        };
        for prior in [
            None,
            Some(Prior {
                camera_to_world: frame.camera_to_world,
                radius: 3.0,
            }),
        ] {
            let options = LocalizeOptions {
                prior,
                top: 2,
                rank_points: 10_000,
                min_inliers: 4,
                ransac: RansacParams::default(),
            };
            let label = if prior.is_some() {
                "prior   "
            } else {
                "no prior"
            };
            match localize(&model, &map, &query, &options) {
                Ok(loc) => {
                    let t = loc.timings;
                    println!(
                        "  frame {:>4} {label}: {:>6.0} ms total = select {:>5.0} ms ({} \
                         candidates of {} crops) + network {:>5.0} ms + PnP {:>4.0} ms ({} \
                         registrations)",
                        frame.number,
                        t.total_ms,
                        t.select_ms,
                        loc.candidates.len(),
                        map.crops.len(),
                        t.network_ms,
                        t.pnp_ms,
                        loc.attempts.len()
                    );
                }
                Err(e) => println!("  frame {:>4} {label}: {e}", frame.number),
            }
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
}
