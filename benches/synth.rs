//! Rendering speed of `matr synth`: `cargo bench --bench synth` (set SYNTH_BENCH_FRAMES to change
//! the sequence length, 100 by default).

use std::time::Instant;

use matr::synth::{write_sequence, Intrinsics, Scene, SensorNoise, SynthConfig};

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
    let k = Intrinsics::for_size(640, 480);
    let sample = poses
        .iter()
        .step_by((frames / 10).max(1))
        .collect::<Vec<_>>();
    let t = Instant::now();
    for pose in &sample {
        std::hint::black_box(scene.render(pose, &k, 640, 480));
    }
    let clean = t.elapsed().as_secs_f64() / sample.len() as f64;
    let t = Instant::now();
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
    println!(
        "render 640x480 ({threads} threads): clean {:.1} ms/frame, noisy {:.1} ms/frame ({:.2} Mpixel/s)",
        clean * 1e3,
        noisy * 1e3,
        640.0 * 480.0 / clean / 1e6
    );
    let out = std::env::temp_dir().join(format!("matr-synth-bench-{}", std::process::id()));
    let mut config = SynthConfig::new(0);
    config.frames = frames;
    let t = Instant::now();
    let written = write_sequence(&config, &out).expect("writing the benchmark sequence");
    let total = t.elapsed().as_secs_f64();
    println!(
        "write_sequence: {} frames 640x480 with noise in {:.2} s ({:.1} ms/frame; PNG encoding and I/O {:.0} % of it)",
        written.frames,
        total,
        total / frames as f64 * 1e3,
        100.0 * (1.0 - noisy * frames as f64 / total).max(0.0)
    );
    std::fs::remove_dir_all(&out).expect("removing the benchmark output");
}
