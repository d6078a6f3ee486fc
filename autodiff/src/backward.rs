//! Every derivative of the engine, in one match (`rule`), and the reverse walk that applies
//! them (`run`). Heavy adjoints (GEMM, convolution, norms, resampling) call kernels that live
//! beside their forward in `ops/*`; the rest is written out here.

use crate::ops::{attention, conv, elementwise as ew, index, matmul, norm, reduce, resize, shape};
use crate::tape::Op;
use crate::{Error, Grads, ParamStore, Tape, Tensor, Var};

/// The reverse walk from `out` seeded with `upstream`. Creation order is a topological order,
/// so when node i is reached every consumer of it (all created later) has already added its
/// contribution to i's gradient: its op (with the values it kept) and its value are freed
/// right away.
pub(crate) fn run(
    tape: &mut Tape,
    out: Var,
    upstream: Tensor,
    store: &mut ParamStore,
) -> Result<Grads, Error> {
    let out_value = tape.get(out, "backward")?;
    if upstream.shape() != out_value.shape() {
        return Err(Error::Shape {
            op: "backward",
            detail: format!(
                "upstream gradient {:?} for an output of shape {:?}",
                upstream.shape(),
                out_value.shape()
            ),
        });
    }
    let last = out.index();
    let mut grads: Vec<Option<Tensor>> = (0..=last).map(|_| None).collect();
    let mut result = Grads {
        grads: (0..=last).map(|_| None).collect(),
        tape: tape.id(),
    };
    if tape.nodes[last].needs_grad {
        grads[last] = Some(upstream);
    }
    for i in (0..=last).rev() {
        let op = std::mem::replace(&mut tape.nodes[i].op, Op::Constant);
        tape.nodes[i].value = None;
        let Some(g) = grads[i].take() else { continue };
        match op {
            Op::Input => result.grads[i] = Some(g),
            Op::Param { id } => store.grad_mut(id).add_assign(&g)?,
            Op::Constant => {}
            op => {
                let nodes = &tape.nodes;
                let need = |v: Var| nodes[v.index()].needs_grad;
                for (v, dv) in rule(op, g, need)? {
                    if !need(v) {
                        continue;
                    }
                    match &mut grads[v.index()] {
                        Some(acc) => acc.add_assign(&dv)?,
                        slot => *slot = Some(dv),
                    }
                }
            }
        }
    }
    tape.clear();
    Ok(result)
}

/// Contributions of one node's gradient `g` to its inputs, from what the op kept.
fn rule(op: Op, g: Tensor, need: impl Fn(Var) -> bool) -> Result<Vec<(Var, Tensor)>, Error> {
    let mut out = Vec::new();
    // Pushes a contribution if present.
    let mut give = |v: Var, t: Option<Tensor>| {
        if let Some(t) = t {
            out.push((v, t));
        }
    };
    match op {
        Op::Constant | Op::Input | Op::Param { .. } => {
            unreachable!("leaves are handled by the walk")
        }

        Op::MatMul {
            a,
            b,
            trans_a,
            trans_b,
            a_val,
            b_val,
        } => {
            let (da, db) =
                matmul::matmul_backward(&a_val, &b_val, &g, trans_a, trans_b, need(a), need(b));
            give(a, da);
            give(b, db);
        }
        Op::Linear {
            x,
            w,
            b,
            x_val,
            w_val,
        } => {
            let need_b = b.is_some_and(&need);
            let (dx, dw, db) =
                matmul::linear_backward(&x_val, &w_val, &g, [need(x), need(w), need_b]);
            give(x, dx);
            give(w, dw);
            if let Some(b) = b {
                give(b, db);
            }
        }
        Op::Conv2d {
            x,
            w,
            b,
            cfg,
            x_val,
            w_val,
        } => {
            let need_b = b.is_some_and(&need);
            let (dx, dw, db) =
                conv::conv2d_backward(&x_val, &w_val, &g, cfg, [need(x), need(w), need_b]);
            give(x, dx);
            give(w, dw);
            if let Some(b) = b {
                give(b, db);
            }
        }
        Op::ResizeBilinear { x, in_shape } => {
            give(x, Some(resize::resize_bilinear_backward(&g, &in_shape)))
        }

        // Broadcasting ops: the local derivative at the broadcast shape, summed back down.
        Op::Add {
            a,
            b,
            a_shape,
            b_shape,
        } => {
            let gb = need(b).then(|| ew::reduce_to_shape(g.clone(), &b_shape));
            give(a, need(a).then(|| ew::reduce_to_shape(g, &a_shape)));
            give(b, gb);
        }
        Op::Sub {
            a,
            b,
            a_shape,
            b_shape,
        } => {
            let gb = need(b).then(|| ew::reduce_to_shape(ew::map(&g, |v| -v), &b_shape));
            give(a, need(a).then(|| ew::reduce_to_shape(g, &a_shape)));
            give(b, gb);
        }
        Op::Mul {
            a,
            b,
            a_shape,
            b_shape,
            a_val,
            b_val,
        } => {
            if let Some(bv) = b_val.filter(|_| need(a)) {
                let ga = ew::binary("mul", &g, &bv, |p, q| p * q)?;
                give(a, Some(ew::reduce_to_shape(ga, &a_shape)));
            }
            if let Some(av) = a_val.filter(|_| need(b)) {
                let gb = ew::binary("mul", &g, &av, |p, q| p * q)?;
                give(b, Some(ew::reduce_to_shape(gb, &b_shape)));
            }
        }
        Op::Div {
            a,
            b,
            a_shape,
            b_val,
            y,
        } => {
            // d(a/b)/da = 1/b, d(a/b)/db = −(a/b)/b = −y/b.
            if need(a) {
                let ga = ew::binary("div", &g, &b_val, |p, q| p / q)?;
                give(a, Some(ew::reduce_to_shape(ga, &a_shape)));
            }
            if let Some(y) = y.filter(|_| need(b)) {
                let gy = ew::zip_map(y.shape(), g.data(), y.data(), |p, q| -p * q);
                let gb = ew::binary("div", &gy, &b_val, |p, q| p / q)?;
                give(b, Some(ew::reduce_to_shape(gb, b_val.shape())));
            }
        }
        Op::Scale { x, factor } => give(x, Some(ew::map(&g, |v| v * factor))),
        Op::AddScalar { x } => give(x, Some(g)),

        Op::Sum {
            x,
            in_shape,
            keep_shape,
            scale,
        } => give(x, Some(ew::expand(&g, &keep_shape, &in_shape, scale))),
        Op::Max {
            x,
            in_shape,
            argmax,
        } => give(x, Some(reduce::max_backward(&g, &argmax, &in_shape))),

        // Unary maps: g times the local derivative, from x or y as the derivative needs.
        Op::Relu { x, y } => give(
            x,
            Some(ew::zip_map(y.shape(), g.data(), y.data(), |g, y| {
                if y > 0.0 {
                    g
                } else {
                    0.0
                }
            })),
        ),
        Op::LeakyRelu { x, slope, x_val } => give(
            x,
            Some(ew::zip_map(
                x_val.shape(),
                g.data(),
                x_val.data(),
                |g, x| ew::leaky_relu_grad(g, x, slope),
            )),
        ),
        Op::Exp { x, y } => give(
            x,
            Some(ew::zip_map(y.shape(), g.data(), y.data(), |g, y| g * y)),
        ),
        Op::Log { x, x_val } => give(
            x,
            Some(ew::zip_map(
                x_val.shape(),
                g.data(),
                x_val.data(),
                |g, x| g / x,
            )),
        ),
        Op::Sqrt { x, y } => give(
            x,
            Some(ew::zip_map(y.shape(), g.data(), y.data(), |g, y| {
                g / (2.0 * y)
            })),
        ),
        Op::Softplus { x, x_val } => give(
            x,
            Some(ew::zip_map(
                x_val.shape(),
                g.data(),
                x_val.data(),
                |g, x| g * ew::softplus_grad(x),
            )),
        ),
        Op::Clamp { x, min, max, x_val } => {
            let pass = |g: f32, x: f32| if x >= min && x <= max { g } else { 0.0 };
            give(
                x,
                Some(ew::zip_map(x_val.shape(), g.data(), x_val.data(), pass)),
            )
        }
        Op::MaskedFill { x, mask } => {
            let data = g
                .data()
                .iter()
                .zip(&mask)
                .map(|(&g, &m)| if m { 0.0 } else { g })
                .collect();
            give(x, Some(Tensor::from_parts(g.shape().to_vec(), data)))
        }
        Op::Where { mask, a, b } => {
            let pick = |keep: bool| {
                let data = g
                    .data()
                    .iter()
                    .zip(&mask)
                    .map(|(&g, &m)| if m == keep { g } else { 0.0 })
                    .collect();
                Tensor::from_parts(g.shape().to_vec(), data)
            };
            give(a, need(a).then(|| pick(true)));
            give(b, need(b).then(|| pick(false)));
        }

        Op::LogSumExp { x, axis, x_val, y } => {
            give(x, Some(reduce::logsumexp_backward(&x_val, &y, &g, axis)))
        }
        Op::Softmax { x, axis, y } => give(x, Some(reduce::softmax_backward(&y, &g, axis))),
        Op::Attention {
            q,
            k,
            v,
            heads,
            q_val,
            k_val,
            v_val,
            probs,
        } => {
            let (dq, dk, dv) =
                attention::attention_backward(&q_val, &k_val, &v_val, &probs, &g, heads)?;
            give(q, Some(dq));
            give(k, Some(dk));
            give(v, Some(dv));
        }
        Op::L2Normalize {
            x,
            axis,
            eps,
            x_val,
            y,
        } => give(
            x,
            Some(reduce::l2_normalize_backward(&x_val, &y, &g, axis, eps)),
        ),

        Op::LayerNorm {
            x,
            w,
            b,
            x_val,
            w_val,
            mean,
            rstd,
        } => {
            let [dx, dw, db] = norm::layer_norm_backward(&x_val, &w_val, &g, &mean, &rstd);
            give(x, Some(dx));
            give(w, Some(dw));
            give(b, Some(db));
        }
        Op::GroupNorm {
            x,
            w,
            b,
            layout,
            groups,
            x_val,
            w_val,
            mean,
            rstd,
            leaky,
            residual,
        } => {
            let leaky = leaky.as_ref().map(|(a, y)| (*a, y));
            // With a residual, the gradient through the activation is both the residual's and
            // GroupNorm's upstream.
            let (upstream, leaky, to_residual) = match residual {
                Some(r) => {
                    let through = match leaky {
                        Some((a, y)) => norm::leaky_relu_backward(&g, y, a),
                        None => g,
                    };
                    (through.clone(), None, Some((r, through)))
                }
                None => (g, leaky, None),
            };
            let [dx, dw, db] = norm::group_norm_backward(
                &x_val, &w_val, &upstream, groups, layout, &mean, &rstd, leaky,
            );
            give(x, Some(dx));
            give(w, Some(dw));
            give(b, Some(db));
            if let Some((r, through)) = to_residual {
                give(r, Some(through));
            }
        }

        // Shape ops: route the gradient back to where each element came from.
        Op::Concat { xs, axis, lens } => {
            let mut start = 0;
            for (x, len) in xs.into_iter().zip(lens) {
                if need(x) {
                    give(x, Some(shape::slice(&g, axis, start, start + len)?));
                }
                start += len;
            }
        }
        Op::Slice {
            x,
            axis,
            start,
            in_shape,
        } => give(x, Some(shape::unslice(&g, &in_shape, axis, start))),
        Op::Reshape { x, in_shape } => give(x, Some(g.view_as(&in_shape))),
        Op::Permute { x, perm } => give(
            x,
            Some(shape::permute(&g, &shape::inverse_permutation(&perm))?),
        ),
        Op::GatherRows { x, idx, in_shape } => {
            give(x, Some(index::scatter_add_rows(&g, &idx, &in_shape)))
        }
        Op::GatherColumns { x, idx, in_shape } => {
            give(x, Some(index::scatter_add_columns(&g, &idx, &in_shape)))
        }
        Op::GatherMax {
            x,
            argmax,
            in_shape,
        } => give(x, Some(index::gather_max_backward(&g, &argmax, &in_shape))),
        Op::NeighborSum {
            x,
            table,
            k,
            weights,
            n,
        } => give(
            x,
            Some(index::neighbor_sum_backward(&g, &table, k, &weights, n)),
        ),
    }
    Ok(out)
}
