//! Rendering speed of `matr synth`: `cargo bench --bench synth` (set SYNTH_BENCH_FRAMES to change
//! the classic sequence length, 100 by default), then one varied room of `matr synth --rooms`
//! (SYNTH_ROOM_FRAMES, 150 by default) at 640×480, the larger of its resolutions, rendered and
//! prepared as `matr prepare --dataset 7scenes --no-rescale` does: the target is 30 s.

use std::time::Instant;

use matr::data::prepare::{prepare, DatasetKind, PrepareOptions};
use matr::data::sequence::find_seven_scenes_sequences;
use matr::geometry::Intrinsics;
use matr::synth::{write_rooms, write_sequence, Scene, SensorNoise, SynthConfig};

/// CPU seconds used by this process so far (Linux `/proc/self/stat`, 100 Hz ticks), to report
/// figures that mean something on a shared machine; `None` elsewhere.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split(' ').collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn cpu_note(start: Option<f64>, frames: usize) -> String {
    match (start, cpu_seconds()) {
        (Some(a), Some(b)) => format!(", CPU {:.0} ms/frame", (b - a) / frames as f64 * 1e3),
        _ => String::new(),
    }
}

fn main() {
    let frames: usize = std::env::var("SYNTH_BENCH_FRAMES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    let threads = rayon::current_num_threads();
    let t = Instant::now();
    let scene = Scene::generate(0);
    let poses = scene.camera_path(frames);
    println!(
        "scene: {} primitives, generated in {:.1} ms",
        scene.object_count(),
        t.elapsed().as_secs_f64() * 1e3
    );
    let k = Intrinsics::for_size(640, 480).unwrap();
    let sample = poses
        .iter()
        .step_by((frames / 10).max(1))
        .collect::<Vec<_>>();
    let t = Instant::now();
    let cpu = cpu_seconds();
    for pose in &sample {
        std::hint::black_box(scene.render(pose, &k, 640, 480));
    }
    let clean = t.elapsed().as_secs_f64() / sample.len() as f64;
    let clean_cpu = cpu_note(cpu, sample.len());
    let t = Instant::now();
    let cpu = cpu_seconds();
    for (i, pose) in sample.iter().enumerate() {
        std::hint::black_box(scene.render_noisy(
            pose,
            &k,
            640,
            480,
            &SensorNoise::default(),
            i as u64,
        ));
    }
    let noisy = t.elapsed().as_secs_f64() / sample.len() as f64;
    let noisy_cpu = cpu_note(cpu, sample.len());
    println!(
        "render 640x480 ({threads} threads): clean {:.1} ms/frame{clean_cpu}; noisy {:.1} ms/frame{noisy_cpu}",
        clean * 1e3,
        noisy * 1e3,
    );
    let out = std::env::temp_dir().join(format!("matr-synth-bench-{}", std::process::id()));
    let mut config = SynthConfig::new(0);
    config.frames = frames;
    let t = Instant::now();
    let cpu = cpu_seconds();
    let written = write_sequence(&config, &out).expect("writing the benchmark sequence");
    let total = t.elapsed().as_secs_f64();
    println!(
        "write_sequence: {} frames 640x480 with noise, PNGs included: {:.2} s ({:.1} ms/frame{})",
        written.frames,
        total,
        total / frames as f64 * 1e3,
        cpu_note(cpu, frames)
    );
    std::fs::remove_dir_all(&out).expect("removing the benchmark output");

    room_and_prepare();
}

/// A varied room rendered by [`write_rooms`] and prepared, the two timed apart.
fn room_and_prepare() {
    let frames: usize = std::env::var("SYNTH_ROOM_FRAMES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(150);
    let dir = std::env::temp_dir().join(format!("matr-synth-bench-room-{}", std::process::id()));
    let mut template = SynthConfig::new(0);
    template.frames = frames;
    let t = Instant::now();
    let cpu = cpu_seconds();
    let rooms = write_rooms(&template, 1, Some((640, 480)), &dir.join("rooms"), |_| {})
        .expect("writing the benchmark room");
    let render = t.elapsed().as_secs_f64();
    let render_cpu = cpu_note(cpu, frames);
    let t = Instant::now();
    let sequences = find_seven_scenes_sequences(&dir.join("rooms")).expect("readable rooms");
    let options = PrepareOptions {
        dataset: DatasetKind::SevenScenes,
        image_stride: None,
        min_overlap: DatasetKind::SevenScenes.default_min_overlap(),
        rescale_colour: false,
        force: false,
    };
    let summary = prepare(&sequences, &dir.join("bench"), &options).expect("prepare succeeds");
    let prepared = t.elapsed().as_secs_f64();
    let scene = Scene::varied(0);
    println!(
        "varied room {} ({}, {} primitives, path {}): {frames} frames 640x480 with noise in {render:.1} s{render_cpu}; \
         prepare {:.1} s ({} fragments, {} pairs); total {:.1} s (target <= 30 s)",
        rooms[0].scene_dir.display(),
        scene.description(1).expect("a varied room describes itself")["kind"],
        scene.object_count(),
        scene.path_kind(0).name(),
        prepared,
        summary.fragments,
        summary.pairs,
        render + prepared
    );
    std::fs::remove_dir_all(&dir).expect("removing the benchmark output");
}
