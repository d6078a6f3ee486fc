//! KPConv and the point backbone at paper size (docs/method/03-point-backbone.md §3)
//! (`cargo bench -p autodiff --bench kpconv`):
//!
//! 1. one rigid KPConv two ways: fused (`neighbor_sum` straight from the support features, then
//!    one GEMM with the weights) against the composition (`gather_rows` of the K neighbours,
//!    a batched matmul with the influences, then the same GEMM), forward and forward + backward,
//!    at level 0 (M = N = 20 000, K = 38, Cin = Cout = 32 and 64) and level 3 (400 points,
//!    K = 39, Cin = Cout = 256), 15 kernel points;
//! 2. the KPFCNN encoder of docs/method/03-point-backbone.md §3.5 (levels of 20 000 / 5 600 / 1 500
//!    / 400 points, K = 40, random tables with sentinels) forward + backward, with and without
//!    `retain_only` at the block boundaries, and with the buffer pool capped at 256 MiB
//!    (`pool::set_max_bytes`).
//!
//! Every measurement runs in a child process of its own (this binary, re-run with
//! `MATR_KPCONV_CHILD`), so its peak resident memory (VmHWM) is its own. Best of
//! `MATR_BENCH_RUNS` timed runs after a warm-up.
//!
//! Influences are random with about two thirds exact zeros (a neighbour lies within σ of only a
//! few of the 15 kernel points) and each table row has between K/2 and K real neighbours, the
//! rest sentinels.

#[allow(dead_code)] // the PyTorch helpers are for the other benches
mod common;

use std::sync::Arc;

use autodiff::rng::SplitMix64;
use autodiff::{Error, ParamId, ParamStore, Tape, Tensor, Var};

const KERNEL_POINTS: usize = 15;
const GROUPS: usize = 32;
const SLOPE: f32 = 0.1;
const CHILD_VAR: &str = "MATR_KPCONV_CHILD";

/// (key, queries M, supports N, neighbours K, channels Cin = Cout).
const KPCONV_CASES: [(&str, usize, usize, usize, usize); 3] = [
    ("l0_20000_k38_c32", 20_000, 20_000, 38, 32),
    ("l0_20000_k38_c64", 20_000, 20_000, 38, 64),
    ("l3_400_k39_c256", 400, 400, 39, 256),
];

/// Point counts of the four levels and the neighbour-table width.
const LEVELS: [usize; 4] = [20_000, 5_600, 1_500, 400];
const CHAIN_K: usize = 40;

fn main() {
    if let Ok(what) = std::env::var(CHILD_VAR) {
        let runs = common::runs();
        let (fwd, fb) = child(&what, runs).unwrap_or_else(|e| {
            println!("ERROR {e}");
            std::process::exit(0)
        });
        println!("RESULT {fwd} {fb} {}", peak_mb());
        return;
    }
    println!(
        "KPConv (15 kernel points), best of {} runs, {} rayon threads; peak = VmHWM of the \
         child process running that row (inputs included)",
        common::runs(),
        rayon::current_num_threads()
    );
    println!(
        "{:<20} {:<12} {:>9} {:>9} {:>9}",
        "case", "path", "fwd ms", "f+b ms", "peak MB"
    );
    for (key, ..) in KPCONV_CASES {
        for path in ["fused", "composed"] {
            let row = spawn(&format!("kpconv:{key}:{path}"));
            println!("{key:<20} {path:<12} {row}");
        }
    }
    println!();
    println!(
        "KPFCNN encoder (docs/method/03-point-backbone.md §3.5, N = {LEVELS:?}, \
         K = {CHAIN_K}), forward + backward; fwd ms = forward alone on a training tape"
    );
    println!(
        "{:<20} {:<12} {:>9} {:>9} {:>9}",
        "chain", "variant", "fwd ms", "f+b ms", "peak MB"
    );
    for variant in ["plain", "retain_only", "retain+pool256M"] {
        let row = spawn(&format!("chain:{variant}"));
        println!("{:<20} {variant:<12} {row}", "encoder");
    }
}

/// Runs one measurement in a child process; its table cells, or what went wrong.
fn spawn(what: &str) -> String {
    let exe = std::env::current_exe().expect("current exe");
    let out = std::process::Command::new(exe)
        .env(CHILD_VAR, what)
        .output()
        .expect("child bench");
    let text = String::from_utf8_lossy(&out.stdout);
    for line in text.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.first() == Some(&"RESULT") && f.len() == 4 {
            let num = |s: &str| s.parse::<f64>().unwrap_or(f64::NAN);
            return format!("{:>9.1} {:>9.1} {:>9.0}", num(f[1]), num(f[2]), num(f[3]));
        }
        if let Some(msg) = line.strip_prefix("ERROR ") {
            return format!("failed: {msg}");
        }
    }
    format!(
        "child failed: {}",
        String::from_utf8_lossy(&out.stderr).trim()
    )
}

/// Peak resident memory of this process so far, MB.
fn peak_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Best forward and forward + backward milliseconds of one named measurement.
fn child(what: &str, runs: usize) -> Result<(f64, f64), Error> {
    let parts: Vec<&str> = what.split(':').collect();
    match parts[..] {
        ["kpconv", key, path] => {
            let &(_, m, n, k, c) = KPCONV_CASES
                .iter()
                .find(|case| case.0 == key)
                .expect("known case");
            kpconv_case(m, n, k, c, path == "fused", runs)
        }
        ["chain", variant] => {
            if variant.ends_with("pool256M") {
                autodiff::pool::set_max_bytes(256 << 20);
            }
            chain_case(variant != "plain", runs)
        }
        _ => panic!("unknown measurement {what}"),
    }
}

/// An M×K table over `n` supports: each row has K/2..=K real neighbours, then sentinels (n).
fn random_table(rng: &mut SplitMix64, m: usize, n: usize, k: usize) -> Vec<u32> {
    let mut t = Vec::with_capacity(m * k);
    for _ in 0..m {
        let real = k / 2 + rng.below(k - k / 2 + 1);
        t.extend((0..k).map(|s| if s < real { rng.below(n) } else { n } as u32));
    }
    t
}

/// Influences `[M, K, P]`, about two thirds exactly zero.
fn random_influences(rng: &mut SplitMix64, m: usize, k: usize) -> Tensor {
    let data = (0..m * k * KERNEL_POINTS)
        .map(|_| rng.uniform(-2.0, 1.0).max(0.0))
        .collect();
    Tensor::new(&[m, k, KERNEL_POINTS], data).expect("influences")
}

/// `[M, K, P]` → `[M, P, K]` (the composition's batched-matmul layout).
fn influences_pk(h: &Tensor) -> Tensor {
    let (m, k, p) = (h.shape()[0], h.shape()[1], h.shape()[2]);
    let mut out = vec![0.0; m * p * k];
    for q in 0..m {
        for s in 0..k {
            for pi in 0..p {
                out[(q * p + pi) * k + s] = h.data()[(q * k + s) * p + pi];
            }
        }
    }
    Tensor::new(&[m, p, k], out).expect("influences")
}

/// The geometry of one KPConv: table, influences in both layouts, neighbour counts `[M, 1]`.
struct Geometry {
    k: usize,
    table: Arc<[u32]>,
    h_mkp: Arc<Tensor>,
    h_mpk: Tensor,
    counts: Tensor,
}

impl Geometry {
    fn new(rng: &mut SplitMix64, m: usize, n: usize, k: usize, composed: bool) -> Geometry {
        let table = random_table(rng, m, n, k);
        let h = random_influences(rng, m, k);
        let counts = (0..m)
            .map(|q| {
                table[q * k..(q + 1) * k]
                    .iter()
                    .filter(|&&j| (j as usize) < n)
                    .count()
            })
            .map(|c| c.max(1) as f32)
            .collect();
        Geometry {
            k,
            table: table.into(),
            h_mpk: if composed {
                influences_pk(&h)
            } else {
                Tensor::zeros(&[0])
            },
            h_mkp: Arc::new(h),
            counts: Tensor::new(&[m, 1], counts).expect("counts"),
        }
    }
}

/// y = (Σ_k W_kᵀ g_k) / n_q + b (docs/method/03-point-backbone.md §3.3) with W stored
/// `[Cout, P·Cin]`.
fn kpconv(
    t: &mut Tape,
    x: Var,
    geo: &Geometry,
    w: Var,
    b: Var,
    composed: bool,
) -> Result<Var, Error> {
    let (m, cin) = (geo.counts.numel(), t.value(x).shape()[1]);
    let agg = if composed {
        let f = t.gather_rows(x, geo.table.clone())?;
        let f = t.reshape(f, &[m, geo.k, cin])?;
        let h = t.constant(geo.h_mpk.clone());
        t.matmul(h, f, false, false)?
    } else {
        t.neighbor_sum(x, geo.table.clone(), geo.k, geo.h_mkp.clone())?
    };
    let agg = t.reshape(agg, &[m, KERNEL_POINTS * cin])?;
    let y = t.linear(agg, w, None)?;
    let counts = t.constant(geo.counts.clone());
    let y = t.div(y, counts)?;
    t.add(y, b)
}

fn uniform_param(
    store: &mut ParamStore,
    rng: &mut SplitMix64,
    shape: &[usize],
    bound: f32,
) -> ParamId {
    store.add("p", Tensor::uniform(shape, -bound, bound, rng))
}

fn kpconv_case(
    m: usize,
    n: usize,
    k: usize,
    c: usize,
    fused: bool,
    runs: usize,
) -> Result<(f64, f64), Error> {
    let mut rng = SplitMix64::new(11);
    let geo = Geometry::new(&mut rng, m, n, k, !fused);
    let x = Tensor::uniform(&[n, c], -1.0, 1.0, &mut rng);
    let mut store = ParamStore::new();
    let bound = 1.0 / (c as f32);
    let w = uniform_param(&mut store, &mut rng, &[c, KERNEL_POINTS * c], bound);
    let b = uniform_param(&mut store, &mut rng, &[c], bound);
    let mut failure = None;
    let mut run = |train: bool| {
        let mut tape = if train {
            Tape::new()
        } else {
            Tape::inference()
        };
        let xv = tape.input(x.clone());
        let (wv, bv) = (tape.param(&store, w), tape.param(&store, b));
        common::time_ms(|| {
            let y = kpconv(&mut tape, xv, &geo, wv, bv, !fused)?;
            if train {
                let up = Tensor::full(tape.value(y).shape(), 1.0);
                tape.backward_with(y, up, &mut store)?;
            }
            Ok::<_, Error>(())
        })
        .pipe_err(&mut failure)
    };
    let fwd = common::best_ms(runs, || run(false));
    let fb = common::best_ms(runs, || run(true));
    failure.map_or(Ok((fwd, fb)), Err)
}

/// Keeps the first error of a timed closure and returns its time.
trait PipeErr {
    fn pipe_err(self, slot: &mut Option<Error>) -> f64;
}

impl PipeErr for (Result<(), Error>, f64) {
    fn pipe_err(self, slot: &mut Option<Error>) -> f64 {
        if let Err(e) = self.0 {
            slot.get_or_insert(e);
        }
        self.1
    }
}

// ------------------------------------------------------------------ the encoder chain

/// Parameters of one Linear/KPConv + GroupNorm.
struct Layer {
    w: ParamId,
    b: ParamId,
    gn_w: ParamId,
    gn_b: ParamId,
}

impl Layer {
    fn new(store: &mut ParamStore, rng: &mut SplitMix64, cout: usize, fan_in: usize) -> Layer {
        let bound = 1.0 / (fan_in as f32).sqrt();
        Layer {
            w: uniform_param(store, rng, &[cout, fan_in], bound),
            b: uniform_param(store, rng, &[cout], bound),
            gn_w: store.add("gn_w", Tensor::full(&[cout], 1.0)),
            gn_b: store.add("gn_b", Tensor::zeros(&[cout])),
        }
    }

    fn norm(&self, t: &mut Tape, store: &ParamStore, y: Var, act: bool) -> Result<Var, Error> {
        let (gw, gb) = (t.param(store, self.gn_w), t.param(store, self.gn_b));
        let y = t.group_norm_points(y, GROUPS, gw, gb, 1e-5)?;
        if act {
            t.leaky_relu(y, SLOPE)
        } else {
            Ok(y)
        }
    }

    /// Unary: Linear → GN → (LReLU).
    fn unary(&self, t: &mut Tape, store: &ParamStore, x: Var, act: bool) -> Result<Var, Error> {
        let (w, b) = (t.param(store, self.w), t.param(store, self.b));
        let y = t.linear(x, w, Some(b))?;
        self.norm(t, store, y, act)
    }

    /// KPConvBlock: KPConv → GN → LReLU.
    fn kpconv(
        &self,
        t: &mut Tape,
        store: &ParamStore,
        x: Var,
        geo: &Geometry,
    ) -> Result<Var, Error> {
        let (w, b) = (t.param(store, self.w), t.param(store, self.b));
        let y = kpconv(t, x, geo, w, b, false)?;
        self.norm(t, store, y, true)
    }
}

/// KPResidualBlock (docs/method/03-point-backbone.md §3.4); `geo` maps the supports to the queries.
struct Residual {
    unary1: Layer,
    conv: Layer,
    unary2: Layer,
    shortcut: Option<Layer>,
    strided: bool,
}

impl Residual {
    fn new(
        store: &mut ParamStore,
        rng: &mut SplitMix64,
        cin: usize,
        cout: usize,
        strided: bool,
    ) -> Residual {
        let mid = cout / 4;
        Residual {
            unary1: Layer::new(store, rng, mid, cin),
            conv: Layer::new(store, rng, mid, KERNEL_POINTS * mid),
            unary2: Layer::new(store, rng, cout, mid),
            shortcut: (cin != cout).then(|| Layer::new(store, rng, cout, cin)),
            strided,
        }
    }

    fn forward(
        &self,
        t: &mut Tape,
        store: &ParamStore,
        x: Var,
        geo: &Geometry,
    ) -> Result<Var, Error> {
        let r = self.unary1.unary(t, store, x, true)?;
        let r = self.conv.kpconv(t, store, r, geo)?;
        let r = self.unary2.unary(t, store, r, false)?;
        let mut s = if self.strided {
            t.gather_max(x, &geo.table, geo.k)?
        } else {
            x
        };
        if let Some(sc) = &self.shortcut {
            s = sc.unary(t, store, s, false)?;
        }
        let y = t.add(r, s)?;
        t.leaky_relu(y, SLOPE)
    }
}

fn chain_case(retain: bool, runs: usize) -> Result<(f64, f64), Error> {
    let mut rng = SplitMix64::new(21);
    // neighbors[l] and subsampling[l] (queries l + 1, supports l).
    let neighbours: Vec<Geometry> = LEVELS
        .iter()
        .map(|&n| Geometry::new(&mut rng, n, n, CHAIN_K, false))
        .collect();
    let subsampling: Vec<Geometry> = (0..3)
        .map(|l| Geometry::new(&mut rng, LEVELS[l + 1], LEVELS[l], CHAIN_K, false))
        .collect();
    let mut store = ParamStore::new();
    let enc1_1 = Layer::new(&mut store, &mut rng, 64, KERNEL_POINTS);
    // (cin, cout, strided) of enc1_2 .. enc4_3, and the level each block's queries are on.
    let plan = [
        (64, 128, false, 0),
        (128, 128, true, 1),
        (128, 256, false, 1),
        (256, 256, false, 1),
        (256, 256, true, 2),
        (256, 512, false, 2),
        (512, 512, false, 2),
        (512, 512, true, 3),
        (512, 1024, false, 3),
        (1024, 1024, false, 3),
    ];
    let blocks: Vec<(Residual, bool, usize)> = plan
        .iter()
        .map(|&(cin, cout, strided, lvl)| {
            (
                Residual::new(&mut store, &mut rng, cin, cout, strided),
                strided,
                lvl,
            )
        })
        .collect();
    let upstream = Tensor::uniform(&[LEVELS[3], 1024], -1.0, 1.0, &mut rng);
    let mut failure = None;
    let mut forward_ms = f64::INFINITY;
    let mut run = |store: &mut ParamStore| -> f64 {
        let mut tape = Tape::new();
        let result = common::time_ms(|| {
            let (x, fwd) = common::time_ms(|| -> Result<Var, Error> {
                let ones = tape.constant(Tensor::full(&[LEVELS[0], 1], 1.0));
                let mut x = enc1_1.kpconv(&mut tape, store, ones, &neighbours[0])?;
                for (block, strided, lvl) in &blocks {
                    let geo = if *strided {
                        &subsampling[lvl - 1]
                    } else {
                        &neighbours[*lvl]
                    };
                    x = block.forward(&mut tape, store, x, geo)?;
                    if retain {
                        tape.retain_only(&[x]);
                    }
                }
                Ok(x)
            });
            forward_ms = forward_ms.min(fwd);
            tape.backward_with(x?, upstream.clone(), store)?;
            Ok::<_, Error>(())
        });
        result.pipe_err(&mut failure)
    };
    let fb = common::best_ms(runs, || run(&mut store));
    failure.map_or(Ok((forward_ms, fb)), Err)
}
