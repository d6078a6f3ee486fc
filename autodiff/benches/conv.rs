//! conv2d at the shapes of the image backbone (docs/method/02-image-backbone.md §2.1, 480×640
//! input) (`cargo bench -p autodiff --bench conv`): forward on an inference tape, and forward +
//! backward (gradients for input, weight and bias) on a training tape. The first row, 3×3 128→128
//! on 240×320 (the E2 blocks), is the one with a target (≤ 1.0× PyTorch); the others show the
//! strided (im2col) path, other widths, the full-resolution D1 convs and the cpu preset's 3×3s
//! (base width 32 at 240×320, the shapes training runs). Prints ms, GFLOP/s and,
//! when `.venv/bin/python` exists, PyTorch's times for the same convolutions.

mod common;

use autodiff::rng::SplitMix64;
use autodiff::{Conv2d, ParamStore, Tape, Tensor};

/// (key, x [N, C, H, W], out channels, kernel, stride, padding).
type Case = (&'static str, [usize; 4], usize, usize, usize, usize);

/// The keys are shared with torch_ref.py, which lists the same shapes.
const CASES: [Case; 15] = [
    ("e2_3x3_128_240x320", [1, 128, 240, 320], 128, 3, 1, 1),
    ("e1_7x7s2_1_480x640", [1, 1, 480, 640], 128, 7, 2, 3),
    ("e3a_3x3s2_128_240x320", [1, 128, 240, 320], 256, 3, 2, 1),
    ("e3b_3x3_256_120x160", [1, 256, 120, 160], 256, 3, 1, 1),
    ("e4b_3x3_512_60x80", [1, 512, 60, 80], 512, 3, 1, 1),
    ("d4_1x1_512_60x80", [1, 512, 60, 80], 512, 1, 1, 0),
    ("d1_3x3_128_480x640", [1, 128, 480, 640], 128, 3, 1, 1),
    // The cpu preset's 3×3 convolutions (base width 32, 240×320 input), which training runs.
    ("cpu_e2_3x3_32_120x160", [1, 32, 120, 160], 32, 3, 1, 1),
    ("cpu_e3b_3x3_64_60x80", [1, 64, 60, 80], 64, 3, 1, 1),
    ("cpu_e4b_3x3_128_30x40", [1, 128, 30, 40], 128, 3, 1, 1),
    ("cpu_d2_3x3_64_120x160", [1, 64, 120, 160], 64, 3, 1, 1),
    ("cpu_d1_3x3_32_240x320", [1, 32, 240, 320], 32, 3, 1, 1),
    // The patch pyramid's first stride-2 BasicBlock at the cpu preset (128 channels, 24×32).
    ("cpu_pyr_3x3s2_128_24x32", [1, 128, 24, 32], 128, 3, 2, 1),
    ("cpu_pyr_3x3_128_12x16", [1, 128, 12, 16], 128, 3, 1, 1),
    ("cpu_pyr_1x1s2_128_24x32", [1, 128, 24, 32], 128, 1, 2, 0),
];

fn random(rng: &mut SplitMix64, shape: &[usize], bound: f32) -> Tensor {
    Tensor::uniform(shape, -bound, bound, rng)
}

fn main() {
    let (runs, rounds) = (common::runs(), common::rounds());
    let mut torch = Err("no round ran".to_string());
    // Best forward and forward + backward times per case over the rounds, and the GFLOP.
    let mut best = [(f64::INFINITY, f64::INFINITY, 0.0); CASES.len()];
    let mut rng = SplitMix64::new(7351);
    for _ in 0..rounds {
        common::torch_round(&mut torch, "conv", runs);
        for ((_, x_shape, o, k, stride, pad), slot) in CASES.into_iter().zip(best.iter_mut()) {
            let (forward_ms, backward_ms, gflop) =
                measure(&mut rng, runs, x_shape, o, k, stride, pad);
            *slot = (slot.0.min(forward_ms), slot.1.min(backward_ms), gflop);
        }
    }
    if let Err(why) = &torch {
        println!("matr only: {why}");
    }
    println!(
        "conv2d, best of {rounds} rounds × {runs} runs, {} rayon threads; fwd = forward, \
         f+b = forward + backward",
        rayon::current_num_threads()
    );
    println!(
        "{:<24} {:>6} {:>9} {:>8} {:>9} {:>10} {:>9} {:>8} {:>9}",
        "case",
        "GFLOP",
        "fwd ms",
        "GFLOP/s",
        "torch ms",
        "matr/torch",
        "f+b ms",
        "torch ms",
        "matr/torch"
    );
    for ((key, ..), (forward_ms, backward_ms, gflop)) in CASES.into_iter().zip(best) {
        let t = |suffix: &str| {
            (torch.as_ref().ok()).and_then(|t| t.get(&format!("{key}_{suffix}")).copied())
        };
        let (tf, tb) = (t("forward"), t("forward_backward"));
        let show = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
        println!(
            "{:<24} {:>6.1} {:>9.1} {:>8.1} {:>9} {:>10} {:>9.1} {:>8} {:>9}",
            key,
            gflop,
            forward_ms,
            gflop / (forward_ms * 1e-3),
            show(tf),
            common::ratio(forward_ms, tf),
            backward_ms,
            show(tb),
            common::ratio(backward_ms, tb),
        );
    }
}

/// Best forward and forward + backward milliseconds of one case, and its forward GFLOP.
fn measure(
    rng: &mut SplitMix64,
    runs: usize,
    x_shape: [usize; 4],
    o: usize,
    k: usize,
    stride: usize,
    pad: usize,
) -> (f64, f64, f64) {
    let c = x_shape[1];
    let x = random(rng, &x_shape, 1.0);
    let w = random(rng, &[o, c, k, k], 1.0 / ((c * k * k) as f32).sqrt());
    let b = random(rng, &[o], 0.1);
    let cfg = Conv2d::new(stride, pad, 1);
    let forward_ms = common::best_ms(runs, || {
        let mut tape = Tape::inference();
        let (xv, wv, bv) = (
            tape.constant(x.clone()),
            tape.constant(w.clone()),
            tape.constant(b.clone()),
        );
        common::time_ms(|| tape.conv2d(xv, wv, Some(bv), cfg).expect("conv2d")).1
    });
    let mut out_shape = Vec::new();
    let backward_ms = common::best_ms(runs, || {
        let mut tape = Tape::new();
        let (xv, wv, bv) = (
            tape.input(x.clone()),
            tape.input(w.clone()),
            tape.input(b.clone()),
        );
        let mut store = ParamStore::new();
        common::time_ms(|| {
            let y = tape.conv2d(xv, wv, Some(bv), cfg).expect("conv2d");
            out_shape = tape.value(y).shape().to_vec();
            // A fixed upstream of ones keeps its construction out of the comparison's noise;
            // the backward does the same work for any values.
            let upstream = Tensor::full(&out_shape, 1.0);
            tape.backward_with(y, upstream, &mut store)
                .expect("backward")
        })
        .1
    });
    // MACs of the forward: output pixels × out channels × in channels × taps.
    let gflop = 2.0 * (out_shape[2] * out_shape[3] * o * c * k * k) as f64 / 1e9;
    (forward_ms, backward_ms, gflop)
}
