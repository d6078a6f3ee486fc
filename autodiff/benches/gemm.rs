//! f32 GEMM throughput through the engine's `matmul` (`cargo bench -p autodiff --bench gemm`):
//! square sizes and the im2col shape of a 3×3 conv at 1/8 resolution, each with the operand
//! transpositions the backward pass uses. Prints ms, GFLOP/s, % of the machine's f32 peak
//! (measured first by an FMA loop on every thread, AVX-512 or AVX2), the same product through faer's own parallel matmul (what the engine's tiling adds or
//! costs) and, when `.venv/bin/python` exists, PyTorch's figures for the same products.

mod common;

use autodiff::ops::matmul::view;
use autodiff::rng::SplitMix64;
use autodiff::{Tape, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, Par};

/// The machine's f32 peak on `threads` threads, GFLOP/s, and the vector width it was read with:
/// each thread runs 12 independent chains of FMAs (enough to cover the FMA latency on two ports)
/// for a fraction of a second, 512-bit with AVX-512F, else 256-bit with AVX2 + FMA; best of 5.
/// `None` without either. The figure moves with the host's load (readings so far:
/// docs/performance.md).
fn measured_peak_gflops(threads: usize) -> Option<(f64, &'static str)> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        // The AVX-512 intrinsics are stable from Rust 1.89: this bench-only probe needs that
        // toolchain, the crates themselves keep rust-version 1.85.
        #[allow(clippy::incompatible_msrv)]
        #[target_feature(enable = "avx512f")]
        fn chains512(iters: usize) -> f32 {
            let mut acc = [_mm512_set1_ps(0.0); 12];
            let (a, b) = (_mm512_set1_ps(1.000_000_1), _mm512_set1_ps(0.999_999_9));
            for _ in 0..iters {
                for x in acc.iter_mut() {
                    *x = _mm512_fmadd_ps(*x, a, b);
                }
            }
            acc.iter().map(|&x| _mm512_reduce_add_ps(x)).sum()
        }
        #[target_feature(enable = "avx2,fma")]
        fn chains256(iters: usize) -> f32 {
            let mut acc = [_mm256_set1_ps(0.0); 12];
            let (a, b) = (_mm256_set1_ps(1.000_000_1), _mm256_set1_ps(0.999_999_9));
            for _ in 0..iters {
                for x in acc.iter_mut() {
                    *x = _mm256_fmadd_ps(*x, a, b);
                }
            }
            let mut lanes = [0.0f32; 8];
            acc.iter()
                .map(|&x| {
                    // SAFETY: `lanes` holds the 8 floats an unaligned 256-bit store writes.
                    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), x) };
                    lanes.iter().sum::<f32>()
                })
                .sum()
        }
        let (chains, lanes, width): (unsafe fn(usize) -> f32, usize, &str) =
            if std::arch::is_x86_feature_detected!("avx512f") {
                (chains512, 16, "AVX-512")
            } else if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                (chains256, 8, "AVX2")
            } else {
                return None;
            };
        const ITERS: usize = 30_000_000;
        let best = (0..5)
            .map(|_| {
                let start = std::time::Instant::now();
                let handles: Vec<_> = (0..threads)
                    // SAFETY: the features `chains` enables were detected at run time above.
                    .map(|_| std::thread::spawn(move || unsafe { chains(ITERS) }))
                    .collect();
                let sum: f32 = handles
                    .into_iter()
                    .map(|h| h.join().expect("fma thread"))
                    .sum();
                std::hint::black_box(sum);
                start.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min);
        Some((
            (threads * ITERS * 12 * lanes * 2) as f64 / best / 1e9,
            width,
        ))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = threads;
        None
    }
}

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
    let (runs, rounds) = (common::runs(), common::rounds());
    let threads = rayon::current_num_threads();
    let mut peak: Option<(f64, &str)> = None;
    let mut torch = Err("no round ran".to_string());
    // Best matr and faer-alone times per (shape, variant), over the rounds.
    let mut best = vec![(f64::INFINITY, f64::INFINITY); SHAPES.len() * VARIANTS.len()];
    let mut rng = SplitMix64::new(7351);
    for _ in 0..rounds {
        // Like every figure, the peak is the best over the rounds (one loaded round read 272).
        if let Some((p, width)) = measured_peak_gflops(threads) {
            peak = Some((peak.map_or(p, |(q, _)| p.max(q)), width));
        }
        common::torch_round(&mut torch, "gemm", runs);
        let cases = SHAPES
            .iter()
            .flat_map(|&s| VARIANTS.iter().map(move |&v| (s, v)));
        for (((m, k, n), (_, trans_a, trans_b)), slot) in cases.zip(best.iter_mut()) {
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
            *slot = (slot.0.min(ms), slot.1.min(faer_ms));
        }
    }
    if let Err(why) = &torch {
        println!("matr only: {why}");
    }
    println!(
        "f32 GEMM through Tape::matmul, best of {rounds} rounds × {runs} runs after a warm-up, \
         {threads} rayon threads; peak by an FMA loop: {}",
        peak.map_or(
            "not measured (neither AVX-512F nor AVX2 + FMA)".into(),
            |(p, width)| { format!("{p:.0} GFLOP/s ({width})") }
        )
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
    let cases = SHAPES
        .iter()
        .flat_map(|&s| VARIANTS.iter().map(move |&v| (s, v)));
    for (((m, k, n), (name, _, _)), &(ms, faer_ms)) in cases.zip(&best) {
        let gflops = |ms: f64| 2.0 * (m * k * n) as f64 / (ms * 1e6);
        let torch_ms = torch
            .as_ref()
            .ok()
            .and_then(|t| t.get(&format!("gemm_{m}x{k}x{n}_{name}")).copied());
        println!(
            "{:<18} {:>4} {:>9.3} {:>8.1} {:>7} {:>11.1} {:>9} {:>8} {:>13}",
            format!("{m}×{k}×{n}"),
            name,
            ms,
            gflops(ms),
            peak.map_or("-".into(), |(p, _)| format!(
                "{:.1}%",
                100.0 * gflops(ms) / p
            )),
            gflops(faer_ms),
            torch_ms.map_or("-".into(), |t| format!("{t:.3}")),
            torch_ms.map_or("-".into(), |t| format!("{:.1}", gflops(t))),
            common::ratio(ms, torch_ms),
        );
    }
}
