//! conv2d 3×3, 128→128 channels, padding 1 on a 1×128×240×320 input (the E2 blocks of SPEC §2)
//! (`cargo bench -p autodiff --bench conv`): forward on an inference tape, and forward + backward
//! (gradients for input, weight and bias) on a training tape. Prints ms and, when
//! `.venv/bin/python` exists, PyTorch's times for the same convolution.

mod common;

use autodiff::rng::SplitMix64;
use autodiff::{Conv2d, ParamStore, Tape, Tensor};

const X_SHAPE: [usize; 4] = [1, 128, 240, 320];
const W_SHAPE: [usize; 4] = [128, 128, 3, 3];

fn random(rng: &mut SplitMix64, shape: &[usize], bound: f32) -> Tensor {
    Tensor::uniform(shape, -bound, bound, rng)
}

fn main() {
    let runs = common::runs();
    let torch = common::torch_reference("conv", runs);
    if let Err(why) = &torch {
        println!("matr only: {why}");
    }
    let mut rng = SplitMix64::new(7351);
    let x = random(&mut rng, &X_SHAPE, 1.0);
    let w = random(&mut rng, &W_SHAPE, 1.0 / 34.0);
    let b = random(&mut rng, &[128], 0.1);
    let upstream = random(&mut rng, &X_SHAPE, 1.0);
    let cfg = Conv2d::new(1, 1, 1);

    let forward_ms = common::best_ms(runs, || {
        let mut tape = Tape::inference();
        let (xv, wv, bv) = (
            tape.constant(x.clone()),
            tape.constant(w.clone()),
            tape.constant(b.clone()),
        );
        common::time_ms(|| tape.conv2d(xv, wv, Some(bv), cfg).expect("conv2d")).1
    });
    let backward_ms = common::best_ms(runs, || {
        let mut tape = Tape::new();
        let (xv, wv, bv) = (
            tape.input(x.clone()),
            tape.input(w.clone()),
            tape.input(b.clone()),
        );
        let upstream = upstream.clone();
        let mut store = ParamStore::new();
        common::time_ms(|| {
            let y = tape.conv2d(xv, wv, Some(bv), cfg).expect("conv2d");
            tape.backward_with(y, upstream, &mut store)
                .expect("backward")
        })
        .1
    });

    // MACs of the forward: every output pixel × out channels × in channels × 9 taps.
    let gmacs = (240.0 * 320.0 * 128.0 * 128.0 * 9.0) / 1e9;
    println!(
        "conv2d 3×3 128→128 pad 1 on 1×128×240×320 ({:.1} GFLOP forward), best of {runs} runs, \
         {} rayon threads",
        2.0 * gmacs,
        rayon::current_num_threads()
    );
    println!(
        "{:<22} {:>10} {:>9} {:>10} {:>13}",
        "", "matr ms", "GFLOP/s", "torch ms", "matr/torch t"
    );
    for (label, key, ms, flop_factor) in [
        ("forward", "conv_forward", forward_ms, 1.0),
        (
            "forward+backward",
            "conv_forward_backward",
            backward_ms,
            3.0,
        ),
    ] {
        let torch_ms = torch.as_ref().ok().and_then(|t| t.get(key).copied());
        println!(
            "{:<22} {:>10.1} {:>9.1} {:>10} {:>13}",
            label,
            ms,
            flop_factor * 2.0 * gmacs / (ms * 1e-3),
            torch_ms.map_or("-".into(), |t| format!("{t:.1}")),
            common::ratio(ms, torch_ms),
        );
    }
}
