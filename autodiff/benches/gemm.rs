//! f32 GEMM throughput through the engine's `matmul` (`cargo bench -p autodiff --bench gemm`):
//! square sizes and the im2col shape of a 3×3 conv at 1/8 resolution, each with the operand
//! transpositions the backward pass uses. Prints ms, GFLOP/s, % of the machine's 305 GFLOP/s
//! peak, the same product through faer's own parallel matmul (what the engine's tiling adds or
//! costs) and, when `.venv/bin/python` exists, PyTorch's figures for the same products.

mod common;

use autodiff::ops::matmul::view;
use autodiff::rng::SplitMix64;
use autodiff::{Tape, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, Par};

/// Peak f32 throughput of the 2-core target machine (AVX-512 FMA), GFLOP/s: an FMA-only loop
/// on 12 independent zmm accumulators per core measured 289–307.
const PEAK_GFLOPS: f64 = 305.0;

/// M×K×N products: squares, then the im2col GEMM of a 3×3 conv (16384 pixels, 128·9 taps, 128 out).
const SHAPES: [(usize, usize, usize); 4] = [
    (256, 256, 256),
    (1024, 1024, 1024),
    (2048, 2048, 2048),
    (16384, 1152, 128),
];

/// Operand layouts: `nn` = A·B, `tn` = Aᵀ·B (A stored K×M), `nt` = A·Bᵀ (B stored N×K).
const VARIANTS: [(&str, bool, bool); 3] = [
    ("nn", false, false),
    ("tn", true, false),
    ("nt", false, true),
];

fn random(rng: &mut SplitMix64, shape: &[usize]) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, rng)
}

fn main() {
    let runs = common::runs();
    let torch = common::torch_reference("gemm", runs);
    if let Err(why) = &torch {
        println!("matr only: {why}");
    }
    println!(
        "f32 GEMM through Tape::matmul, best of {runs} runs after a warm-up, {} rayon threads; \
         peak {PEAK_GFLOPS} GFLOP/s",
        rayon::current_num_threads()
    );
    println!(
        "{:<18} {:>4} {:>9} {:>8} {:>7} {:>11} {:>9} {:>8} {:>13}",
        "M×K×N",
        "op",
        "matr ms",
        "GFLOP/s",
        "% peak",
        "faer GFLOP/s",
        "torch ms",
        "GFLOP/s",
        "matr/torch t"
    );
    let mut rng = SplitMix64::new(7351);
    for (m, k, n) in SHAPES {
        for (name, trans_a, trans_b) in VARIANTS {
            let a_shape = if trans_a { [k, m] } else { [m, k] };
            let b_shape = if trans_b { [n, k] } else { [k, n] };
            let mut tape = Tape::inference();
            let a = tape.constant(random(&mut rng, &a_shape));
            let b = tape.constant(random(&mut rng, &b_shape));
            let ms = common::best_ms(runs, || {
                let (product, ms) =
                    common::time_ms(|| tape.matmul(a, b, trans_a, trans_b).expect("matmul"));
                tape.release(product);
                ms
            });
            let faer_ms = common::best_ms(runs, || {
                let mut c = vec![0.0f32; m * n];
                let (av, bv) = (tape.value(a), tape.value(b));
                let av = view(av.data(), a_shape[0], a_shape[1], trans_a);
                let bv = view(bv.data(), b_shape[0], b_shape[1], trans_b);
                let dst = MatMut::from_row_major_slice_mut(&mut c, m, n);
                let one = 1.0f32;
                common::time_ms(|| matmul(dst, Accum::Replace, av, bv, one, Par::rayon(0))).1
            });
            let gflops = |ms: f64| 2.0 * (m * k * n) as f64 / (ms * 1e6);
            let torch_ms = torch
                .as_ref()
                .ok()
                .and_then(|t| t.get(&format!("gemm_{m}x{k}x{n}_{name}")).copied());
            println!(
                "{:<18} {:>4} {:>9.3} {:>8.1} {:>6.1}% {:>11.1} {:>9} {:>8} {:>13}",
                format!("{m}×{k}×{n}"),
                name,
                ms,
                gflops(ms),
                100.0 * gflops(ms) / PEAK_GFLOPS,
                gflops(faer_ms),
                torch_ms.map_or("-".into(), |t| format!("{t:.3}")),
                torch_ms.map_or("-".into(), |t| format!("{:.1}", gflops(t))),
                common::ratio(ms, torch_ms),
            );
        }
    }
}
