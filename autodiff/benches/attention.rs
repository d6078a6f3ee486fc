//! Multi-head attention two ways (`cargo bench -p autodiff --bench attention`): the fused
//! `Tape::attention` against the composition it replaced in the fusion transformer (split to
//! [H, N, dh], batched q·kᵀ, softmax, ·v, merge), on an inference tape (forward) and on a
//! training tape (forward + backward from a random upstream), at the token counts of the
//! transformer's layers: 768 image tokens, 413 point nodes (the model bench's pair at the cpu
//! preset), self and cross, 4 heads of 32 (cpu) and 64 (paper) channels. Best of
//! `MATR_BENCH_RUNS` after a warm-up, the two ways alternated round by round.

#[allow(dead_code)] // the PyTorch helpers are for the other benches
mod common;

use autodiff::rng::SplitMix64;
use autodiff::{Error, ParamStore, Tape, Tensor, Var};

const HEADS: usize = 4;

/// (key, query tokens, memory tokens, channels).
const CASES: [(&str, usize, usize, usize); 6] = [
    ("cpu_self_768", 768, 768, 128),
    ("cpu_cross_768_413", 768, 413, 128),
    ("cpu_cross_413_768", 413, 768, 128),
    ("cpu_self_413", 413, 413, 128),
    ("paper_self_768", 768, 768, 256),
    ("paper_cross_768_413", 768, 413, 256),
];

fn composed(tape: &mut Tape, q: Var, k: Var, v: Var) -> Result<Var, Error> {
    let split = |tape: &mut Tape, x: Var| -> Result<Var, Error> {
        let s = tape.value(x).shape().to_vec();
        let y = tape.reshape(x, &[s[0], HEADS, s[1] / HEADS])?;
        tape.permute(y, &[1, 0, 2])
    };
    let (nq, d) = (tape.value(q).shape()[0], tape.value(q).shape()[1]);
    let (q, k, v) = (split(tape, q)?, split(tape, k)?, split(tape, v)?);
    let scores = tape.matmul(q, k, false, true)?;
    let attn = tape.softmax(scores, 2)?;
    let o = tape.matmul(attn, v, false, false)?;
    let o = tape.permute(o, &[1, 0, 2])?;
    tape.reshape(o, &[nq, d])
}

fn fused(tape: &mut Tape, q: Var, k: Var, v: Var) -> Result<Var, Error> {
    tape.attention(q, k, v, HEADS)
}

type Way = fn(&mut Tape, Var, Var, Var) -> Result<Var, Error>;

/// Milliseconds of one pass: forward only on an inference tape, or forward + backward.
fn pass(way: Way, inputs: &[Tensor; 4], backward: bool) -> f64 {
    let mut tape = if backward {
        Tape::new()
    } else {
        Tape::inference()
    };
    let [q, k, v] = [0, 1, 2].map(|i| tape.input(inputs[i].clone()));
    let (_, ms) = common::time_ms(|| {
        let o = way(&mut tape, q, k, v).expect("attention");
        if backward {
            let mut store = ParamStore::new();
            tape.backward_with(o, inputs[3].clone(), &mut store)
                .expect("backward");
        }
    });
    ms
}

fn main() {
    let runs = common::runs();
    println!("attention, {HEADS} heads, best of {runs}: fused / composed ms (ratio)");
    let mut rng = SplitMix64::new(5);
    for (key, nq, nm, d) in CASES {
        let inputs =
            [[nq, d], [nm, d], [nm, d], [nq, d]].map(|s| Tensor::uniform(&s, -1.0, 1.0, &mut rng));
        for backward in [false, true] {
            let ways: [Way; 2] = [fused, composed];
            let mut best = [f64::INFINITY; 2];
            for way in ways {
                pass(way, &inputs, backward);
            }
            for _ in 0..runs {
                for (best, way) in best.iter_mut().zip(ways) {
                    *best = best.min(pass(way, &inputs, backward));
                }
            }
            println!(
                "{key:<22} {:<16} {:>7.2} / {:>7.2} ({:.2})",
                if backward {
                    "forward+backward"
                } else {
                    "forward"
                },
                best[0],
                best[1],
                best[0] / best[1]
            );
        }
    }
}
