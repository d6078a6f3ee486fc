//! Finite-difference gradient checks of every op of the engine and of the composites the
//! network is built from (conv-GN-LeakyReLU block, 4-head attention layer, circle loss), plus
//! the tape's bookkeeping (params, sharing, stop-gradient, inference mode, errors).

use autodiff::gradcheck::GradCheck;
use autodiff::rng::SplitMix64;
use autodiff::{Conv2d, Error, ParamStore, Tape, Tensor, Var};

fn rand(shape: &[usize], lo: f32, hi: f32, seed: u64) -> Tensor {
    Tensor::uniform(shape, lo, hi, &mut SplitMix64::new(seed))
}

/// Uniform in ±[gap, 1 + gap]: keeps inputs away from the kink at 0 of relu-like ops by more
/// than the finite-difference step.
fn away_from_zero(shape: &[usize], gap: f32, seed: u64) -> Tensor {
    let mut t = rand(shape, -1.0, 1.0, seed);
    for v in t.data_mut() {
        *v += gap * v.signum();
    }
    t
}

fn check(what: &str, inputs: Vec<Tensor>, f: impl Fn(&mut Tape, &[Var]) -> Result<Var, Error>) {
    GradCheck::default()
        .run(&inputs, f)
        .unwrap()
        .assert_ok(what);
}

#[test]
fn matmul_all_layouts_and_batched() {
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        let a = rand(if ta { &[4, 3] } else { &[3, 4] }, -1.0, 1.0, 1);
        let b = rand(if tb { &[5, 4] } else { &[4, 5] }, -1.0, 1.0, 2);
        check(&format!("matmul {ta} {tb}"), vec![a, b], |t, v| {
            t.matmul(v[0], v[1], ta, tb)
        });
        let a = rand(if ta { &[2, 4, 3] } else { &[2, 3, 4] }, -1.0, 1.0, 3);
        let b = rand(if tb { &[2, 5, 4] } else { &[2, 4, 5] }, -1.0, 1.0, 4);
        check(&format!("batched matmul {ta} {tb}"), vec![a, b], |t, v| {
            t.matmul(v[0], v[1], ta, tb)
        });
    }
}

#[test]
fn linear_with_and_without_bias() {
    let x = rand(&[2, 3, 5], -1.0, 1.0, 5);
    let w = rand(&[4, 5], -1.0, 1.0, 6);
    let b = rand(&[4], -1.0, 1.0, 7);
    check("linear", vec![x.clone(), w.clone(), b], |t, v| {
        t.linear(v[0], v[1], Some(v[2]))
    });
    check("linear no bias", vec![x, w], |t, v| {
        t.linear(v[0], v[1], None)
    });
}

#[test]
fn conv2d_geometries() {
    for (k, cfg) in [
        (3, Conv2d::new(1, 1, 1)),
        (3, Conv2d::new(2, 2, 2)),
        (1, Conv2d::default()),
        (7, Conv2d::new(2, 3, 1)),
    ] {
        let x = rand(&[2, 2, 8, 7], -1.0, 1.0, 8);
        let w = rand(&[3, 2, k, k], -0.5, 0.5, 9);
        let b = rand(&[3], -1.0, 1.0, 10);
        check(&format!("conv2d k{k} {cfg:?}"), vec![x, w, b], |t, v| {
            t.conv2d(v[0], v[1], Some(v[2]), cfg)
        });
    }
}

#[test]
fn resize_bilinear_up_and_down() {
    let x = rand(&[1, 2, 3, 4], -1.0, 1.0, 11);
    check("resize up", vec![x], |t, v| t.resize_bilinear(v[0], 5, 7));
    let x = rand(&[2, 1, 5, 6], -1.0, 1.0, 12);
    check("resize down", vec![x], |t, v| t.resize_bilinear(v[0], 3, 4));
}

#[test]
fn broadcast_binary_ops() {
    let a = rand(&[2, 3, 4], -1.0, 1.0, 13);
    let b = rand(&[3, 1], 0.5, 1.5, 14); // positive: keeps div away from the pole
    check("add", vec![a.clone(), b.clone()], |t, v| t.add(v[0], v[1]));
    check("sub", vec![b.clone(), a.clone()], |t, v| t.sub(v[0], v[1]));
    check("mul", vec![a.clone(), b.clone()], |t, v| t.mul(v[0], v[1]));
    check("div", vec![a.clone(), b.clone()], |t, v| t.div(v[0], v[1]));
    check(
        "div by scalar-shaped",
        vec![a.clone(), Tensor::scalar(1.3)],
        |t, v| t.div(v[0], v[1]),
    );
    check("mul same var twice", vec![a.clone()], |t, v| {
        t.mul(v[0], v[0])
    });
    check("scale", vec![a.clone()], |t, v| t.scale(v[0], -2.5));
    check("add_scalar", vec![a], |t, v| t.add_scalar(v[0], 3.0));
}

#[test]
fn reductions() {
    let x = rand(&[2, 3, 4], -1.0, 1.0, 15);
    check("sum all", vec![x.clone()], |t, v| t.sum(v[0], &[], false));
    check("sum 0,2 keepdim", vec![x.clone()], |t, v| {
        t.sum(v[0], &[2, 0], true)
    });
    check("mean 1", vec![x.clone()], |t, v| t.mean(v[0], &[1], false));
    check("mean all keepdim", vec![x.clone()], |t, v| {
        t.mean(v[0], &[], true)
    });
    // Distinct random values: the max is unique with margin far above the FD step.
    check("max axis 1", vec![x.clone()], |t, v| t.max(v[0], 1, false));
    check("max axis 2 keepdim", vec![x.clone()], |t, v| {
        t.max(v[0], 2, true)
    });
    check("logsumexp 0", vec![x.clone()], |t, v| {
        t.logsumexp(v[0], 0, false)
    });
    check("logsumexp 1", vec![x.clone()], |t, v| {
        t.logsumexp(v[0], 1, false)
    });
    check("logsumexp 2 keepdim", vec![x.clone()], |t, v| {
        t.logsumexp(v[0], 2, true)
    });
    check("softmax 1", vec![x.clone()], |t, v| t.softmax(v[0], 1));
    check("softmax 2", vec![x.clone()], |t, v| t.softmax(v[0], 2));
    check("l2_normalize 2", vec![x.clone()], |t, v| {
        t.l2_normalize(v[0], 2, 1e-12)
    });
    check("l2_normalize 0", vec![x], |t, v| {
        t.l2_normalize(v[0], 0, 1e-12)
    });
}

#[test]
fn unary_maps() {
    let x = away_from_zero(&[3, 5], 0.05, 16);
    check("relu", vec![x.clone()], |t, v| t.relu(v[0]));
    check("leaky_relu", vec![x.clone()], |t, v| {
        t.leaky_relu(v[0], 0.2)
    });
    check("exp", vec![x.clone()], |t, v| t.exp(v[0]));
    let pos = rand(&[3, 5], 0.5, 2.0, 17);
    check("log", vec![pos.clone()], |t, v| t.log(v[0]));
    check("sqrt", vec![pos], |t, v| t.sqrt(v[0]));
    // Both branches of softplus (threshold 20).
    let mut sp = rand(&[2, 4], -4.0, 4.0, 18);
    sp.data_mut()[0] = 25.0;
    sp.data_mut()[1] = 19.5;
    check("softplus", vec![sp], |t, v| t.softplus(v[0]));
    // Clamp: keep values at least 0.05 away from the bounds ±0.5.
    let mut c = rand(&[4, 4], -1.0, 1.0, 19);
    for v in c.data_mut() {
        if (v.abs() - 0.5).abs() < 0.05 {
            *v *= 1.3;
        }
    }
    check("clamp", vec![c.clone()], |t, v| t.clamp(v[0], -0.5, 0.5));
    check("clamp one-sided", vec![c], |t, v| {
        t.clamp(v[0], -0.5, f32::INFINITY)
    });
}

#[test]
fn masks() {
    let x = rand(&[3, 4], -1.0, 1.0, 20);
    let y = rand(&[3, 4], -1.0, 1.0, 21);
    let mask: Vec<bool> = (0..12).map(|i| i % 3 == 1).collect();
    check("masked_fill", vec![x.clone()], |t, v| {
        t.masked_fill(v[0], &mask, -7.0)
    });
    check("where", vec![x, y], |t, v| t.where_(&mask, v[0], v[1]));
}

#[test]
fn norms() {
    let x = rand(&[4, 6], -2.0, 2.0, 22);
    let w = rand(&[6], 0.5, 1.5, 23);
    let b = rand(&[6], -1.0, 1.0, 24);
    check(
        "layer_norm",
        vec![x.clone(), w.clone(), b.clone()],
        |t, v| t.layer_norm(v[0], v[1], v[2], 1e-5),
    );
    check(
        "group_norm_points",
        vec![rand(&[7, 6], -2.0, 2.0, 25), w.clone(), b.clone()],
        |t, v| t.group_norm_points(v[0], 3, v[1], v[2], 1e-5),
    );
    let xi = rand(&[2, 6, 3, 3], -2.0, 2.0, 26);
    check("group_norm nchw", vec![xi, w, b], |t, v| {
        t.group_norm(v[0], 2, v[1], v[2], 1e-5)
    });
}

#[test]
fn shape_ops() {
    let a = rand(&[2, 3, 4], -1.0, 1.0, 27);
    let b = rand(&[2, 2, 4], -1.0, 1.0, 28);
    check("concat", vec![a.clone(), b], |t, v| {
        t.concat(&[v[0], v[1], v[0]], 1)
    });
    check("slice", vec![a.clone()], |t, v| t.slice(v[0], 2, 1, 3));
    check("reshape", vec![a.clone()], |t, v| t.reshape(v[0], &[4, 6]));
    check("permute", vec![a.clone()], |t, v| {
        t.permute(v[0], &[2, 0, 1])
    });
    check("transpose", vec![a], |t, v| t.transpose(v[0], 0, 2));
}

#[test]
fn index_ops() {
    let x = rand(&[5, 3], -1.0, 1.0, 29);
    check("index_select", vec![x.clone()], |t, v| {
        t.index_select(v[0], vec![4, 0, 0, 2, 4, 4])
    });
    check("gather_rows sentinel", vec![x.clone()], |t, v| {
        t.gather_rows(v[0], vec![5, 1, 5, 3, 1])
    });
    check("gather_columns sentinel", vec![x], |t, v| {
        t.gather_columns(v[0], vec![3, 1, 0, 3, 2, 1])
    });
    // Values ≥ 0.05 from zero so a sentinel's zero never ties with a real neighbour.
    let x = away_from_zero(&[6, 4], 0.05, 30);
    let table = [0u32, 1, 2, 6, 3, 3, 4, 5, 6, 6, 6, 6, 5, 1, 0, 2];
    check("gather_max", vec![x], |t, v| t.gather_max(v[0], &table, 4));
    let x = rand(&[5, 3], -1.0, 1.0, 31);
    let table: std::sync::Arc<[u32]> = vec![0, 1, 5, 5, 4, 4, 2, 3, 5, 5, 5, 5].into();
    let weights = std::sync::Arc::new(rand(&[3, 4, 2], 0.0, 1.0, 32));
    check("neighbor_sum", vec![x], |t, v| {
        t.neighbor_sum(v[0], table.clone(), 4, weights.clone())
    });
}

/// A rigid-KPConv-shaped composite (docs/method/03-point-backbone.md §3.3): gather neighbour
/// features with sentinels, weight them by constant kernel influences (batched matmul), apply
/// per-kernel-point weights, divide by the constant neighbour count, add the bias.
#[test]
fn kpconv_like_composite() {
    let (n, m, k, kp, cin, cout) = (6, 4, 3, 2, 3, 2);
    let table: std::sync::Arc<[u32]> = vec![0, 1, 6, 2, 2, 5, 4, 6, 6, 3, 0, 1].into();
    let influence = rand(&[m, kp, k], 0.0, 1.0, 36);
    let counts = Tensor::new(&[m, 1], vec![2.0, 3.0, 1.0, 3.0]).unwrap();
    let inputs = vec![
        rand(&[n, cin], -1.0, 1.0, 37),
        rand(&[cout, kp * cin], -1.0, 1.0, 38),
        rand(&[cout], -1.0, 1.0, 39),
    ];
    check("kpconv-like", inputs, |t, v| {
        let f = t.gather_rows(v[0], table.clone())?;
        let f = t.reshape(f, &[m, k, cin])?;
        let h = t.constant(influence.clone());
        let agg = t.matmul(h, f, false, false)?; // [m, kp, cin]
        let agg = t.reshape(agg, &[m, kp * cin])?;
        let y = t.linear(agg, v[1], None)?;
        let c = t.constant(counts.clone());
        let y = t.div(y, c)?;
        t.add(y, v[2])
    });
}

/// ConvGN block of the image backbone (docs/method/02-image-backbone.md §2): Conv3×3 → GN →
/// LReLU(0.2).
#[test]
fn conv_gn_leaky_relu_block() {
    let inputs = [
        rand(&[1, 4, 7, 6], -1.0, 1.0, 31),
        rand(&[8, 4, 3, 3], -0.3, 0.3, 32),
        rand(&[8], -0.5, 0.5, 33),
        rand(&[8], 0.5, 1.5, 34),
        rand(&[8], -0.5, 0.5, 35),
    ];
    // Every input element moves the whole group's statistics, so a step of 1e-2 pushes some of
    // the 336 GN outputs across LeakyReLU's kink; 1e-3 keeps them on their side.
    let fine_step = GradCheck {
        eps: 1e-3,
        ..GradCheck::default()
    };
    fine_step
        .run(&inputs, |t, v| {
            let y = t.conv2d(v[0], v[1], Some(v[2]), Conv2d::new(1, 1, 1))?;
            let y = t.group_norm(y, 2, v[3], v[4], 1e-5)?;
            t.leaky_relu(y, 0.2)
        })
        .unwrap()
        .assert_ok("conv-gn-lrelu");
    fine_step
        .run(&inputs, |t, v| {
            let y = t.conv2d(v[0], v[1], Some(v[2]), Conv2d::new(1, 1, 1))?;
            t.group_norm_leaky_relu(y, 2, v[3], v[4], 1e-5, 0.2)
        })
        .unwrap()
        .assert_ok("conv, then GN with the fused LReLU");
    // The residual as an input of the conv's output shape ([1, 8, 7, 6]; [42, 8] as points).
    // The sum moves the pre-activations, and with many seeds one lands within the step's reach
    // of the kink, so the central difference (not the gradient) is off at the few inputs that
    // move it (seeds 36 and 40 here, 41 and 42 for the points); the seeds below keep them clear.
    // The fused op's bits equal the three ops' (norm.rs tests) and PyTorch's (parity.rs).
    let with_residual: Vec<Tensor> = (inputs.iter().cloned())
        .chain([rand(&[1, 8, 7, 6], -1.0, 1.0, 37)])
        .collect();
    fine_step
        .run(&with_residual, |t, v| {
            let y = t.conv2d(v[0], v[1], Some(v[2]), Conv2d::new(1, 1, 1))?;
            t.group_norm_add_leaky_relu(y, 2, v[3], v[4], 1e-5, v[5], 0.2)
        })
        .unwrap()
        .assert_ok("conv, then GN with the fused residual and LReLU");
    fine_step
        .run(&inputs, |t, v| {
            let y = t.conv2d(v[0], v[1], Some(v[2]), Conv2d::new(1, 1, 1))?;
            let y = t.reshape(y, &[8, 42])?;
            let y = t.transpose(y, 0, 1)?; // [42 points, 8 channels]
            t.group_norm_points_leaky_relu(y, 2, v[3], v[4], 1e-5, 0.2)
        })
        .unwrap()
        .assert_ok("conv as points, then point GN with the fused LReLU");
    let points_residual: Vec<Tensor> = (inputs.iter().cloned())
        .chain([rand(&[42, 8], -1.0, 1.0, 38)])
        .collect();
    fine_step
        .run(&points_residual, |t, v| {
            let y = t.conv2d(v[0], v[1], Some(v[2]), Conv2d::new(1, 1, 1))?;
            let y = t.reshape(y, &[8, 42])?;
            let y = t.transpose(y, 0, 1)?;
            t.group_norm_points_add_leaky_relu(y, 2, v[3], v[4], 1e-5, v[5], 0.2)
        })
        .unwrap()
        .assert_ok("conv as points, then point GN with the fused residual and LReLU");
    let mut tape = Tape::new();
    let [x, w, b] = [&inputs[0], &inputs[3], &inputs[4]].map(|t| tape.input(t.clone()));
    let err = tape
        .group_norm_leaky_relu(x, 2, w, b, 1e-5, -0.1)
        .unwrap_err();
    assert!(err.to_string().contains("slope -0.1"), "{err}");
    check(
        "conv-gn (no kink) at the default step",
        inputs.to_vec(),
        |t, v| {
            let y = t.conv2d(v[0], v[1], Some(v[2]), Conv2d::new(1, 1, 1))?;
            t.group_norm(y, 2, v[3], v[4], 1e-5)
        },
    );
}

/// One post-norm transformer layer (docs/method/04-transformer.md §4.4) at d = 16, 4 heads of 4
/// channels, FFN 16→32→16. Inputs: xq, xm, then (w, b) for q, k, v, out, ffn1, ffn2, then ln1 (w,
/// b), ln2 (w, b).
fn attention_layer(t: &mut Tape, v: &[Var]) -> Result<Var, Error> {
    let (heads, d) = (4, 16);
    let dh = d / heads;
    let (xq, xm) = (v[0], v[1]);
    let lin = |t: &mut Tape, x, i: usize| t.linear(x, v[2 + 2 * i], Some(v[3 + 2 * i]));
    let split = |t: &mut Tape, x: Var, rows: usize| -> Result<Var, Error> {
        let x = t.reshape(x, &[rows, heads, dh])?;
        t.permute(x, &[1, 0, 2])
    };
    let (lq, lm) = (t.value(xq).shape()[0], t.value(xm).shape()[0]);
    let q = lin(t, xq, 0)?;
    let q = split(t, q, lq)?;
    let k = lin(t, xm, 1)?;
    let k = split(t, k, lm)?;
    let val = lin(t, xm, 2)?;
    let val = split(t, val, lm)?;
    let scores = t.matmul(q, k, false, true)?;
    let scores = t.scale(scores, 1.0 / (dh as f32).sqrt())?;
    let attn = t.softmax(scores, 2)?;
    let o = t.matmul(attn, val, false, false)?; // [heads, lq, dh]
    let o = t.permute(o, &[1, 0, 2])?;
    let o = t.reshape(o, &[lq, d])?;
    let o = lin(t, o, 3)?;
    let x1 = t.add(o, xq)?;
    let x1 = t.layer_norm(x1, v[14], v[15], 1e-5)?;
    let h = lin(t, x1, 4)?;
    let h = t.relu(h)?;
    let h = lin(t, h, 5)?;
    let x2 = t.add(x1, h)?;
    t.layer_norm(x2, v[16], v[17], 1e-5)
}

#[test]
fn four_head_attention_layer() {
    let mut inputs = vec![rand(&[5, 16], -1.0, 1.0, 40), rand(&[6, 16], -1.0, 1.0, 41)];
    let dims = [(16, 16), (16, 16), (16, 16), (16, 16), (32, 16), (16, 32)];
    for (i, &(o, n)) in dims.iter().enumerate() {
        inputs.push(rand(&[o, n], -0.4, 0.4, 50 + i as u64));
        inputs.push(rand(&[o], -0.2, 0.2, 60 + i as u64));
    }
    for i in 0..2 {
        inputs.push(rand(&[16], 0.8, 1.2, 70 + i));
        inputs.push(rand(&[16], -0.2, 0.2, 72 + i));
    }
    // A step of 1e-2 moves FFN ReLU inputs across 0 (each input feeds all of them through
    // LayerNorm); 1e-3 does not.
    let fine_step = GradCheck {
        eps: 1e-3,
        ..GradCheck::default()
    };
    fine_step
        .run(&inputs, attention_layer)
        .unwrap()
        .assert_ok("attention layer");
}

/// Circle loss of docs/method/09-losses.md §9.1 on a distance matrix `d` with masks and optional
/// positive scales. `weights_from` is the variable the stop-gradient weights are computed from.
#[allow(clippy::too_many_arguments)]
fn circle_loss(
    t: &mut Tape,
    d: Var,
    weights_from: Var,
    pos: &[bool],
    neg: &[bool],
    scales: Option<&Tensor>,
    (rows, cols): (usize, usize),
) -> Result<Var, Error> {
    let (pos_margin, pos_opt, neg_margin, neg_opt, gamma) = (0.1, 0.1, 1.4, 1.4, 40.0);
    let src = t.stop_gradient(weights_from)?;
    let wp = t.add_scalar(src, -pos_opt)?;
    let wp = t.relu(wp)?;
    let mut wp = t.masked_fill(wp, &pos.iter().map(|p| !p).collect::<Vec<_>>(), 0.0)?;
    if let Some(s) = scales {
        let s = t.constant(s.clone());
        wp = t.mul(wp, s)?;
    }
    let wn = t.scale(src, -1.0)?;
    let wn = t.add_scalar(wn, neg_opt)?;
    let wn = t.relu(wn)?;
    let wn = t.masked_fill(wn, &neg.iter().map(|n| !n).collect::<Vec<_>>(), 0.0)?;
    let ap = t.add_scalar(d, -pos_margin)?;
    let ap = t.mul(ap, wp)?;
    let ap = t.scale(ap, gamma)?;
    let an = t.scale(d, -1.0)?;
    let an = t.add_scalar(an, neg_margin)?;
    let an = t.mul(an, wn)?;
    let an = t.scale(an, gamma)?;
    let mut halves = Vec::new();
    for axis in [1, 0] {
        let lp = t.logsumexp(ap, axis, false)?;
        let ln = t.logsumexp(an, axis, false)?;
        let s = t.add(lp, ln)?;
        let s = t.softplus(s)?;
        let s = t.scale(s, 1.0 / gamma)?;
        let n = if axis == 1 { rows } else { cols };
        let at = |i: usize, j: usize| {
            if axis == 1 {
                i * cols + j
            } else {
                j * cols + i
            }
        };
        let other = if axis == 1 { cols } else { rows };
        let valid: Vec<u32> = (0..n as u32)
            .filter(|&i| {
                let i = i as usize;
                (0..other).any(|j| pos[at(i, j)]) && (0..other).any(|j| neg[at(i, j)])
            })
            .collect();
        assert!(
            !valid.is_empty() && valid.len() < n,
            "test data should have valid and invalid lines"
        );
        let s = t.index_select(s, valid)?;
        halves.push(t.mean(s, &[], false)?);
    }
    let total = t.add(halves[0], halves[1])?;
    t.scale(total, 0.5)
}

#[test]
fn circle_loss_with_stop_gradient_weights() {
    let (rows, cols) = (6, 7);
    let d0 = rand(&[rows, cols], 0.0, 1.8, 80);
    let mut rng = SplitMix64::new(81);
    let mut pos = vec![false; rows * cols];
    let mut neg = vec![false; rows * cols];
    for i in 0..rows * cols {
        let r = rng.next_f64();
        pos[i] = r < 0.25 && i / cols != 0; // row 0 has no positive: invalid
        neg[i] = r > 0.4;
    }
    let scales = rand(&[rows, cols], 0.5, 1.0, 82);
    // FD sees the weights as functions of d; the op's gradient treats them as constants. So the
    // FD check computes the weights from a fixed copy of d (a constant at the evaluation point)...
    let fixed = d0.clone();
    let report = GradCheck::default()
        .run(std::slice::from_ref(&d0), |t, v| {
            let w = t.constant(fixed.clone());
            circle_loss(t, v[0], w, &pos, &neg, Some(&scales), (rows, cols))
        })
        .unwrap();
    report.assert_ok("circle loss");
    // ...and stop_gradient on d itself must give exactly that gradient.
    let grad = |use_stop_gradient: bool| {
        let mut t = Tape::new();
        let d = t.input(d0.clone());
        let w = if use_stop_gradient {
            d
        } else {
            t.constant(d0.clone())
        };
        let loss = circle_loss(&mut t, d, w, &pos, &neg, Some(&scales), (rows, cols)).unwrap();
        let g = t.backward(loss, &mut ParamStore::new()).unwrap();
        g.wrt(d).unwrap().clone()
    };
    let g = grad(true);
    assert_eq!(g, grad(false));
    assert!(g.data().iter().any(|&v| v != 0.0));
}

#[test]
fn stop_gradient_blocks_flow() {
    // f = x · sg(x): df/dx = sg(x) = x, not 2x.
    let x = rand(&[4], -1.0, 1.0, 90);
    let mut t = Tape::new();
    let v = t.input(x.clone());
    let s = t.stop_gradient(v).unwrap();
    let y = t.mul(v, s).unwrap();
    let y = t.sum(y, &[], false).unwrap();
    let g = t.backward(y, &mut ParamStore::new()).unwrap();
    assert_eq!(g.wrt(v).unwrap(), &x);
}

#[test]
fn params_accumulate_across_uses_and_passes() {
    let mut store = ParamStore::new();
    let w = store.add("w", Tensor::new(&[2], vec![1.0, 2.0]).unwrap());
    for pass in 1..=2 {
        let mut t = Tape::new();
        // Weight sharing: the same parameter enters twice (as in docs/method/04-transformer.md
        // §4.5).
        let (a, b) = (t.param(&store, w), t.param(&store, w));
        let x = t.constant(Tensor::new(&[2], vec![3.0, 4.0]).unwrap());
        let p = t.mul(a, x).unwrap();
        let q = t.mul(b, b).unwrap();
        let s = t.add(p, q).unwrap();
        let loss = t.sum(s, &[], false).unwrap();
        let grads = t.backward(loss, &mut store).unwrap();
        assert!(grads.wrt(a).is_none() && t.is_empty());
        // d/dw (x·w + w²) = x + 2w = (5, 8), summed over passes.
        assert_eq!(
            store.grad(w).data(),
            &[5.0 * pass as f32, 8.0 * pass as f32]
        );
    }
    store.zero_grad();
    assert_eq!(store.grad(w).data(), &[0.0, 0.0]);
    assert_eq!(
        (store.len(), store.num_scalars(), store.find("w")),
        (1, 2, Some(w))
    );
}

#[test]
fn inference_tape_records_nothing_and_releases() {
    let mut store = ParamStore::new();
    let w = store.add("w", Tensor::full(&[2, 2], 0.5));
    let mut t = Tape::inference();
    let p = t.param(&store, w);
    let x = t.input(Tensor::full(&[2, 2], 1.0));
    let y = t.matmul(x, p, false, false).unwrap();
    t.release(x);
    assert!(matches!(t.relu(x), Err(Error::Released { .. })));
    assert_eq!(t.value(y).data(), &[1.0; 4]);
    let z = t.sum(y, &[], false).unwrap();
    t.retain_only(&[z]);
    assert!(t.get(y, "test").is_err() && t.get(x, "test").is_err());
    assert!(
        t.value(p).shares_data(store.value(w)),
        "parameters stay: they cost nothing"
    );
    assert_eq!(t.value(z).data(), &[4.0]);
    let g = t.backward(z, &mut store).unwrap();
    assert!(g.wrt(x).is_none());
    assert_eq!(store.grad(w).data(), &[0.0; 4]);
}

#[test]
fn backward_rejects_bad_seeds() {
    let mut t = Tape::new();
    let x = t.input(Tensor::zeros(&[2, 3]));
    let y = t.relu(x).unwrap();
    assert!(matches!(
        t.backward(y, &mut ParamStore::new()),
        Err(Error::NotScalar { .. })
    ));
    let e = t
        .backward_with(y, Tensor::zeros(&[3, 2]), &mut ParamStore::new())
        .unwrap_err();
    assert!(
        e.to_string().contains("[3, 2]") && e.to_string().contains("[2, 3]"),
        "{e}"
    );
}

#[test]
fn shape_errors_name_op_and_shapes() {
    let mut t = Tape::new();
    let a = t.input(Tensor::zeros(&[2, 3]));
    let b = t.input(Tensor::zeros(&[4]));
    let e = t.add(a, b).unwrap_err().to_string();
    assert!(
        e.starts_with("add") && e.contains("[2, 3]") && e.contains("[4]"),
        "{e}"
    );
    let e = t.linear(a, b, None).unwrap_err().to_string();
    assert!(
        e.starts_with("linear") && e.contains("[2, 3]") && e.contains("[4]"),
        "{e}"
    );
    assert!(matches!(
        t.softmax(a, 2),
        Err(Error::Axis {
            op: "softmax",
            axis: 2,
            ndim: 2
        })
    ));
    assert!(t.group_norm_points(a, 2, b, b, 1e-5).is_err());
    assert!(t.reshape(a, &[5]).is_err());
    assert!(t.masked_fill(a, &[true; 5], 0.0).is_err());
    assert!(matches!(
        t.index_select(a, vec![2]),
        Err(Error::Index { .. })
    ));
}

/// A point-block-shaped chain (neighbour sums, linear, GroupNorm, LeakyReLU, products, divide,
/// softmax, reductions) that, with `retain`, keeps only the current block output between blocks,
/// as the model does to bound the training memory.
fn point_chain(t: &mut Tape, store: &ParamStore, x: Var, retain: bool) -> Result<Var, Error> {
    let ids: Vec<_> = store.ids().collect();
    let checkpoint = |t: &mut Tape, v: Var| {
        if retain {
            t.retain_only(&[v]);
        }
        v
    };
    let table: std::sync::Arc<[u32]> = vec![0, 1, 5, 5, 4, 4, 2, 3, 5, 5, 5, 5].into();
    let weights = std::sync::Arc::new(rand(&[3, 4, 2], 0.0, 1.0, 95));
    // Parameter leaves taken up front survive the checkpoints.
    let (gw, gb) = (t.param(store, ids[1]), t.param(store, ids[2]));
    let y = t.neighbor_sum(x, table, 4, weights)?;
    let y = t.reshape(y, &[3, 6])?;
    let w = t.param(store, ids[0]);
    let y = t.linear(y, w, None)?;
    let y = checkpoint(t, y);
    let y = t.group_norm_points(y, 2, gw, gb, 1e-5)?;
    let y = t.leaky_relu(y, 0.1)?;
    let y = checkpoint(t, y);
    let e = t.exp(y)?;
    let y = t.mul(y, e)?;
    let d = t.add_scalar(e, 1.0)?;
    let y = t.div(y, d)?;
    let y = checkpoint(t, y);
    let y = t.softmax(y, 1)?;
    let y = t.gather_rows(y, vec![2, 0, 3, 1])?;
    let y = checkpoint(t, y);
    let y = t.sum(y, &[0], false)?;
    let y = t.sqrt(y)?;
    let y = t.sum(y, &[], false)?;
    Ok(checkpoint(t, y))
}

/// Freeing node values on a training tape (block-boundary checkpoints) leaves every gradient
/// bit for bit the same: each op keeps what its derivative reads.
#[test]
fn retain_only_on_a_training_tape_keeps_gradients_exact() {
    let x0 = rand(&[5, 3], -1.0, 1.0, 96);
    let grads = |retain: bool| {
        let mut store = ParamStore::new();
        store.add("w", rand(&[4, 6], -0.5, 0.5, 97));
        store.add("gn_w", rand(&[4], 0.5, 1.5, 98));
        store.add("gn_b", rand(&[4], -0.5, 0.5, 99));
        let mut t = Tape::new();
        let x = t.input(x0.clone());
        let loss = point_chain(&mut t, &store, x, retain).unwrap();
        if retain {
            assert!(t.get(x, "test").is_err(), "the input's value was freed");
        }
        let loss_value = t.value(loss).clone();
        let mut g = t.backward(loss, &mut store).unwrap();
        let params: Vec<Tensor> = store.ids().map(|id| store.grad(id).clone()).collect();
        (loss_value, g.take(x).unwrap(), params)
    };
    let (plain, checkpointed) = (grads(false), grads(true));
    assert_eq!(plain, checkpointed);
    assert!(plain.1.data().iter().any(|&v| v != 0.0));
}

/// A `Var` is stamped with its tape: using it on another tape, or on its own after backward
/// consumed the pass, is an error instead of a read of whichever node has that position.
#[test]
fn vars_of_another_tape_are_rejected() {
    let mut a = Tape::new();
    let mut b = Tape::new();
    let xa = a.input(Tensor::full(&[2], 1.0));
    let _xb = b.input(Tensor::full(&[2], 2.0));
    assert!(matches!(b.relu(xa), Err(Error::ForeignVar { .. })));
    assert!(matches!(b.get(xa, "test"), Err(Error::ForeignVar { .. })));
    assert!(matches!(b.take(xa), Err(Error::ForeignVar { .. })));
    // One beyond the other tape's nodes, through an op of three operands.
    let far = (0..2).fold(xa, |_, _| a.input(Tensor::full(&[1, 2], 1.0)));
    assert!(matches!(
        b.attention(far, far, far, 1),
        Err(Error::ForeignVar { .. })
    ));
    let y = a.sum(xa, &[], false).unwrap();
    let g = a.backward(y, &mut ParamStore::new()).unwrap();
    assert_eq!(g.wrt(xa).unwrap().data(), &[1.0, 1.0]);
    // The tape is reusable, but the old pass's variables are stale.
    let again = a.input(Tensor::full(&[2], 3.0));
    assert_eq!(again.index(), xa.index());
    let e = a.relu(xa).unwrap_err();
    assert!(
        matches!(e, Error::ForeignVar { .. }) && e.to_string().starts_with("relu"),
        "{e}"
    );
    let foreign = std::panic::catch_unwind(|| g.wrt(again));
    assert!(
        foreign.is_err(),
        "Grads::wrt rejects another pass's variable"
    );
}

/// Parameters, reshapes and stop_gradient share storage instead of copying; writing to a shared
/// value copies it first.
#[test]
fn params_and_views_share_storage() {
    let mut store = ParamStore::new();
    let id = store.add("w", rand(&[4, 3], -1.0, 1.0, 100));
    let mut t = Tape::new();
    let w = t.param(&store, id);
    let r = t.reshape(w, &[12]).unwrap();
    let s = t.stop_gradient(r).unwrap();
    assert!(t.value(w).shares_data(store.value(id)));
    assert!(t.value(r).shares_data(store.value(id)));
    assert!(t.value(s).shares_data(store.value(id)));
    let before = t.value(w).clone();
    store.value_mut(id).data_mut()[0] += 1.0;
    assert!(!t.value(w).shares_data(store.value(id)), "copied on write");
    assert_eq!(t.value(w), &before);
}

/// The parallel sums outside GEMM (broadcast adjoints, sum/mean, LayerNorm and point GroupNorm
/// statistics and weight gradients, row scatter-adds, neighbour sums) are cut into fixed blocks
/// added in order: the same bits on 1 and 4 threads, and on repeated runs.
#[test]
fn parallel_sums_are_bit_reproducible_across_thread_counts() {
    let (n, c) = (3000, 64);
    let x0 = rand(&[n, c], -1.0, 1.0, 110);
    let bias0 = rand(&[c], -1.0, 1.0, 111);
    let table: std::sync::Arc<[u32]> = {
        let mut rng = SplitMix64::new(112);
        (0..n * 8).map(|_| rng.below(n + 1) as u32).collect()
    };
    let weights = std::sync::Arc::new(rand(&[n, 8, 2], 0.0, 1.0, 113));
    let run = || {
        let mut store = ParamStore::new();
        let ids: Vec<_> = ["ln_w", "ln_b", "gn_w", "gn_b"]
            .iter()
            .map(|name| store.add(name, rand(&[c], 0.5, 1.5, 114)))
            .collect();
        let mut t = Tape::new();
        let x = t.input(x0.clone());
        let bias = t.input(bias0.clone());
        let p: Vec<Var> = ids.iter().map(|&id| t.param(&store, id)).collect();
        let y = t.add(x, bias).unwrap();
        let y = t.layer_norm(y, p[0], p[1], 1e-5).unwrap();
        let y = t.group_norm_points(y, 8, p[2], p[3], 1e-5).unwrap();
        let y = t.gather_rows(y, table.clone()).unwrap();
        let y = t.reshape(y, &[n, 8 * c]).unwrap();
        let y = t.softmax(y, 1).unwrap();
        let y = t.reshape(y, &[n * 8, c]).unwrap();
        let y = t.slice(y, 0, 0, n).unwrap();
        let y = t
            .neighbor_sum(y, table.clone(), 8, weights.clone())
            .unwrap();
        let y = t.mean(y, &[0], false).unwrap();
        let y = t.mul(y, y).unwrap();
        let loss = t.sum(y, &[], false).unwrap();
        let value = t.value(loss).clone();
        let mut g = t.backward(loss, &mut store).unwrap();
        let params: Vec<Tensor> = ids.iter().map(|&id| store.grad(id).clone()).collect();
        (value, g.take(x).unwrap(), g.take(bias).unwrap(), params)
    };
    let pool = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
    };
    let one = pool(1).install(run);
    let four = pool(4);
    for _ in 0..3 {
        assert!(four.install(run) == one, "4 threads differ from 1");
    }
    assert!(one.1.data().iter().any(|&v| v != 0.0));
}
