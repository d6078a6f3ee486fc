//! Every derivative of the engine, in one match (`rule`), and the reverse walk that applies
//! them (`run`). Heavy adjoints (GEMM, convolution, norms, resampling) call kernels that live
//! beside their forward in `ops/*`; the rest is written out here.

use crate::ops::{conv, elementwise as ew, index, matmul, norm, reduce, resize, shape};
use crate::tape::Op;
use crate::{Error, Grads, ParamStore, Tape, Tensor, Var};

/// The reverse walk from `out` seeded with `upstream`. Creation order is a topological order,
/// so when node i is reached every consumer of it (all created later) has already added its
/// contribution to i's gradient, and i's value is no longer needed: it is freed right away.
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
    };
    if tape.nodes[last].needs_grad {
        grads[last] = Some(upstream);
    }
    for i in (0..=last).rev() {
        if let Some(g) = grads[i].take() {
            match &tape.nodes[i].op {
                Op::Input => result.grads[i] = Some(g),
                Op::Param(id) => store.grad_mut(*id).add_assign(&g)?,
                Op::Constant => {}
                op => {
                    let y = tape.get(Var(i as u32), "backward")?;
                    for (v, dv) in rule(tape, op, y, g)? {
                        if !tape.nodes[v.index()].needs_grad {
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
        tape.nodes[i].value = None;
    }
    tape.nodes.clear();
    Ok(result)
}

/// Contributions of one node's gradient `g` to its inputs. `y` is the node's own value.
fn rule(tape: &Tape, op: &Op, y: &Tensor, g: Tensor) -> Result<Vec<(Var, Tensor)>, Error> {
    let val = |v: Var| tape.get(v, "backward");
    let need = |v: Var| tape.nodes[v.index()].needs_grad;
    let mut out = Vec::new();
    // Pushes a contribution if present.
    let mut give = |v: Var, t: Option<Tensor>| {
        if let Some(t) = t {
            out.push((v, t));
        }
    };
    match op {
        Op::Constant | Op::Input | Op::Param(_) => unreachable!("leaves are handled by the walk"),

        Op::MatMul {
            a,
            b,
            trans_a,
            trans_b,
        } => {
            let (da, db) = matmul::matmul_backward(
                val(*a)?,
                val(*b)?,
                &g,
                *trans_a,
                *trans_b,
                need(*a),
                need(*b),
            );
            give(*a, da);
            give(*b, db);
        }
        Op::Linear { x, w, b } => {
            let need_b = b.is_some_and(need);
            let (dx, dw, db) =
                matmul::linear_backward(val(*x)?, val(*w)?, &g, [need(*x), need(*w), need_b]);
            give(*x, dx);
            give(*w, dw);
            if let Some(b) = b {
                give(*b, db);
            }
        }
        Op::Conv2d { x, w, b, cfg } => {
            let need_b = b.is_some_and(need);
            let (dx, dw, db) =
                conv::conv2d_backward(val(*x)?, val(*w)?, &g, *cfg, [need(*x), need(*w), need_b]);
            give(*x, dx);
            give(*w, dw);
            if let Some(b) = b {
                give(*b, db);
            }
        }
        Op::ResizeBilinear { x } => give(
            *x,
            Some(resize::resize_bilinear_backward(&g, val(*x)?.shape())),
        ),

        // Broadcasting ops: the local derivative at the broadcast shape, summed back down.
        Op::Add { a, b } | Op::Sub { a, b } => {
            let (sa, sb) = (val(*a)?.shape(), val(*b)?.shape());
            let gb = if matches!(op, Op::Sub { .. }) {
                ew::map(&g, |v| -v)
            } else {
                g.clone()
            };
            give(*a, need(*a).then(|| ew::reduce_to_shape(g, sa)));
            give(*b, need(*b).then(|| ew::reduce_to_shape(gb, sb)));
        }
        Op::Mul { a, b } => {
            let (av, bv) = (val(*a)?, val(*b)?);
            if need(*a) {
                give(
                    *a,
                    Some(ew::reduce_to_shape(
                        ew::binary("mul", &g, bv, |p, q| p * q)?,
                        av.shape(),
                    )),
                );
            }
            if need(*b) {
                give(
                    *b,
                    Some(ew::reduce_to_shape(
                        ew::binary("mul", &g, av, |p, q| p * q)?,
                        bv.shape(),
                    )),
                );
            }
        }
        Op::Div { a, b } => {
            // d(a/b)/da = 1/b, d(a/b)/db = −(a/b)/b = −y/b.
            let (av, bv) = (val(*a)?, val(*b)?);
            if need(*a) {
                give(
                    *a,
                    Some(ew::reduce_to_shape(
                        ew::binary("div", &g, bv, |p, q| p / q)?,
                        av.shape(),
                    )),
                );
            }
            if need(*b) {
                let gy = ew::zip_map(y.shape(), g.data(), y.data(), |p, q| -p * q);
                give(
                    *b,
                    Some(ew::reduce_to_shape(
                        ew::binary("div", &gy, bv, |p, q| p / q)?,
                        bv.shape(),
                    )),
                );
            }
        }
        Op::Scale { x, factor } => give(*x, Some(ew::map(&g, |v| v * factor))),
        Op::AddScalar { x } => give(*x, Some(g)),

        Op::Sum {
            x,
            keep_shape,
            scale,
        } => give(
            *x,
            Some(reduce::expand(&g, keep_shape, val(*x)?.shape(), *scale)),
        ),
        Op::Max { x, argmax } => {
            let mut dx = Tensor::zeros(val(*x)?.shape());
            for (&at, &gv) in argmax.iter().zip(g.data()) {
                dx.data_mut()[at] += gv;
            }
            give(*x, Some(dx));
        }

        // Unary maps: g times the local derivative.
        Op::Relu { x } => give(
            *x,
            Some(ew::zip_map(y.shape(), g.data(), y.data(), |g, y| {
                if y > 0.0 {
                    g
                } else {
                    0.0
                }
            })),
        ),
        Op::LeakyRelu { x, slope } => {
            let s = *slope;
            give(
                *x,
                Some(ew::zip_map(y.shape(), g.data(), val(*x)?.data(), |g, x| {
                    if x > 0.0 {
                        g
                    } else {
                        g * s
                    }
                })),
            )
        }
        Op::Exp { x } => give(
            *x,
            Some(ew::zip_map(y.shape(), g.data(), y.data(), |g, y| g * y)),
        ),
        Op::Log { x } => give(
            *x,
            Some(ew::zip_map(y.shape(), g.data(), val(*x)?.data(), |g, x| {
                g / x
            })),
        ),
        Op::Sqrt { x } => give(
            *x,
            Some(ew::zip_map(y.shape(), g.data(), y.data(), |g, y| {
                g / (2.0 * y)
            })),
        ),
        Op::Softplus { x } => give(
            *x,
            Some(ew::zip_map(y.shape(), g.data(), val(*x)?.data(), |g, x| {
                g * ew::softplus_grad(x)
            })),
        ),
        Op::Clamp { x, min, max } => {
            let (lo, hi) = (*min, *max);
            let pass = |g: f32, x: f32| if x >= lo && x <= hi { g } else { 0.0 };
            give(
                *x,
                Some(ew::zip_map(y.shape(), g.data(), val(*x)?.data(), pass)),
            )
        }
        Op::MaskedFill { x, mask } => {
            let data = g
                .data()
                .iter()
                .zip(mask)
                .map(|(&g, &m)| if m { 0.0 } else { g })
                .collect();
            give(*x, Some(Tensor::from_parts(g.shape().to_vec(), data)))
        }
        Op::Where { mask, a, b } => {
            let pick = |keep: bool| {
                let data = g
                    .data()
                    .iter()
                    .zip(mask)
                    .map(|(&g, &m)| if m == keep { g } else { 0.0 })
                    .collect();
                Tensor::from_parts(g.shape().to_vec(), data)
            };
            give(*a, need(*a).then(|| pick(true)));
            give(*b, need(*b).then(|| pick(false)));
        }

        Op::LogSumExp { x, axis } => {
            give(*x, Some(reduce::logsumexp_backward(val(*x)?, y, &g, *axis)))
        }
        Op::Softmax { x, axis } => give(*x, Some(reduce::softmax_backward(y, &g, *axis))),
        Op::L2Normalize { x, axis, eps } => give(
            *x,
            Some(reduce::l2_normalize_backward(val(*x)?, y, &g, *axis, *eps)),
        ),

        Op::LayerNorm {
            x,
            w,
            b,
            mean,
            rstd,
        } => {
            let [dx, dw, db] = norm::layer_norm_backward(val(*x)?, val(*w)?, &g, mean, rstd);
            give(*x, Some(dx));
            give(*w, Some(dw));
            give(*b, Some(db));
        }
        Op::GroupNorm {
            x,
            w,
            b,
            layout,
            groups,
            mean,
            rstd,
        } => {
            let [dx, dw, db] =
                norm::group_norm_backward(val(*x)?, val(*w)?, &g, *groups, *layout, mean, rstd);
            give(*x, Some(dx));
            give(*w, Some(dw));
            give(*b, Some(db));
        }

        // Shape ops: route the gradient back to where each element came from.
        Op::Concat { xs, axis } => {
            let mut start = 0;
            for &x in xs {
                let len = val(x)?.shape()[*axis];
                if need(x) {
                    give(x, Some(shape::slice(&g, *axis, start, start + len)?));
                }
                start += len;
            }
        }
        Op::Slice { x, axis, start } => give(
            *x,
            Some(shape::unslice(&g, val(*x)?.shape(), *axis, *start)),
        ),
        Op::Reshape { x } => give(*x, Some(g.reshaped(val(*x)?.shape())?)),
        Op::Permute { x, perm } => give(
            *x,
            Some(shape::permute(&g, &shape::inverse_permutation(perm))?),
        ),
        Op::GatherRows { x, idx } => {
            give(*x, Some(index::scatter_add_rows(&g, idx, val(*x)?.shape())))
        }
        Op::GatherMax { x, argmax } => give(
            *x,
            Some(index::gather_max_backward(&g, argmax, val(*x)?.shape())),
        ),
        Op::NeighborSum {
            x,
            table,
            k,
            weights,
        } => {
            let n = val(*x)?.shape()[0];
            give(
                *x,
                Some(index::neighbor_sum_backward(&g, table, *k, weights, n)),
            )
        }
    }
    Ok(out)
}
