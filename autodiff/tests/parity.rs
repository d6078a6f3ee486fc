//! Parity of the engine with PyTorch: every case of `fixtures/autodiff/cases.json` (written by
//! `fixtures/reference/gen_autodiff.py`, see `fixtures/README.md`) is run through the engine and its
//! forward value and input gradients are compared with the stored references. A missing fixture
//! file, an unknown op or a missing gradient is a failure, never a skip.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use autodiff::{Adam, Conv2d, ParamStore, StepLr, Tape, Tensor, Var};
use serde_json::Value;

fn fixture_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/autodiff")
}

/// Elementwise acceptance `|got − want| ≤ rel·|want| + abs·max|want| + floor`: relative for
/// ordinary values, and relative to the tensor's scale for entries that are small by cancellation.
#[derive(Clone, Copy, Debug)]
struct Tolerance {
    rel: f32,
    abs: f32,
    floor: f32,
}

/// The default: about a hundred f32 roundings.
const TIGHT: Tolerance = Tolerance {
    rel: 1e-4,
    abs: 1e-5,
    floor: 0.0,
};

/// Tolerance of each op's case family; anything looser than [`TIGHT`] says why.
fn tolerance(op: &str) -> Tolerance {
    match op {
        // The key bias's gradient is exactly zero (softmax is invariant to a per-row shift of the
        // scores), so its reference is f64 round-off (~1e-17) and the engine's is f32 round-off
        // (~3e-7) — with no scale of its own, it is held to an absolute 1e-6, i.e. ~1e-5 of the
        // layer's other gradients.
        "attention_layer" | "attention_layer_self" => Tolerance {
            floor: 1e-6,
            ..TIGHT
        },
        _ => TIGHT,
    }
}

/// Comparison of one tensor: largest absolute error and largest error / allowed error.
struct Check {
    what: String,
    max_abs_err: f32,
    worst_ratio: f32,
}

fn compare(what: &str, got: &Tensor, want: &Tensor, tol: Tolerance) -> Result<Check, String> {
    if got.shape() != want.shape() {
        return Err(format!(
            "{what}: shape {:?}, expected {:?}",
            got.shape(),
            want.shape()
        ));
    }
    let scale = want.data().iter().fold(0f32, |m, v| m.max(v.abs()));
    let (mut max_abs_err, mut worst_ratio, mut any_nan) = (0f32, 0f32, false);
    for (&g, &w) in got.data().iter().zip(want.data()) {
        let err = (g - w).abs();
        if err.is_nan() {
            any_nan = true; // `f32::max` would silently drop it
            continue;
        }
        let allowed = tol.rel * w.abs() + tol.abs * scale + tol.floor;
        let ratio = if err == 0.0 {
            0.0
        } else if allowed > 0.0 {
            err / allowed
        } else {
            f32::INFINITY
        };
        max_abs_err = max_abs_err.max(err);
        worst_ratio = worst_ratio.max(ratio);
    }
    if any_nan {
        (max_abs_err, worst_ratio) = (f32::NAN, f32::INFINITY);
    }
    Ok(Check {
        what: what.to_string(),
        max_abs_err,
        worst_ratio,
    })
}

// ------------------------------------------------------------------ fixture loading

fn open_npy(path: &Path) -> Result<npyz::NpyFile<BufReader<File>>, String> {
    let file = File::open(path).map_err(|e| format!("missing fixture {}: {e}", path.display()))?;
    let npy =
        npyz::NpyFile::new(BufReader::new(file)).map_err(|e| format!("{}: {e}", path.display()))?;
    if npy.order() != npyz::Order::C {
        return Err(format!("{}: Fortran-ordered array", path.display()));
    }
    Ok(npy)
}

fn shape_of<R: std::io::Read>(npy: &npyz::NpyFile<R>) -> Vec<usize> {
    npy.shape().iter().map(|&d| d as usize).collect()
}

fn load_f32(path: &Path) -> Result<Tensor, String> {
    let npy = open_npy(path)?;
    let shape = shape_of(&npy);
    let data = npy
        .into_vec::<f32>()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Tensor::new(&shape, data).map_err(|e| format!("{}: {e}", path.display()))
}

/// An int64 index array as the engine's `u32` tables.
fn load_indices(path: &Path) -> Result<(Vec<usize>, Vec<u32>), String> {
    let npy = open_npy(path)?;
    let shape = shape_of(&npy);
    let data = npy
        .into_vec::<i64>()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let data = data.into_iter().map(|v| {
        u32::try_from(v).map_err(|_| format!("{}: index {v} is not a u32", path.display()))
    });
    Ok((shape, data.collect::<Result<_, _>>()?))
}

fn load_mask(path: &Path) -> Result<Vec<bool>, String> {
    let npy = open_npy(path)?;
    let data = npy
        .into_vec::<u8>()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(data.into_iter().map(|v| v != 0).collect())
}

/// One entry of `cases.json`.
struct Case {
    name: String,
    op: String,
    entry: Value,
    dir: PathBuf,
}

impl Case {
    fn attr(&self, key: &str) -> Result<&Value, String> {
        self.entry["attrs"]
            .get(key)
            .ok_or_else(|| format!("attribute {key:?} missing"))
    }

    fn f32_attr(&self, key: &str) -> Result<f32, String> {
        self.attr(key)?
            .as_f64()
            .map(|v| v as f32)
            .ok_or_else(|| format!("attribute {key:?} is not a number"))
    }

    fn usize_attr(&self, key: &str) -> Result<usize, String> {
        self.attr(key)?
            .as_u64()
            .map(|v| v as usize)
            .ok_or_else(|| format!("attribute {key:?} is not a count"))
    }

    fn bool_attr(&self, key: &str) -> Result<bool, String> {
        self.attr(key)?
            .as_bool()
            .ok_or_else(|| format!("attribute {key:?} is not a bool"))
    }

    fn usizes_attr(&self, key: &str) -> Result<Vec<usize>, String> {
        let list = self
            .attr(key)?
            .as_array()
            .ok_or_else(|| format!("attribute {key:?} is not a list"))?;
        list.iter()
            .map(|v| {
                v.as_u64()
                    .map(|v| v as usize)
                    .ok_or_else(|| format!("{key:?}: not a count"))
            })
            .collect()
    }

    /// The file named by `entry[section][role]` (or `entry[section]` when `role` is None).
    fn file(&self, section: &str, role: Option<&str>) -> Result<PathBuf, String> {
        let value = match role {
            Some(role) => &self.entry[section][role],
            None => &self.entry[section],
        };
        let name = value
            .as_str()
            .ok_or_else(|| format!("no {section} {role:?} in cases.json"))?;
        Ok(self.dir.join(name))
    }

    fn roles(&self, section: &str) -> Vec<String> {
        self.entry[section]
            .as_object()
            .map(|m| m.keys().cloned().collect())
            .unwrap_or_default()
    }

    fn input(&self, role: &str) -> Result<Tensor, String> {
        load_f32(&self.file("inputs", Some(role))?)
    }

    fn table(&self, role: &str) -> Result<(Vec<usize>, Vec<u32>), String> {
        load_indices(&self.file("int_inputs", Some(role))?)
    }

    fn mask(&self, role: &str) -> Result<Vec<bool>, String> {
        load_mask(&self.file("int_inputs", Some(role))?)
    }
}

fn load_cases() -> Vec<Case> {
    let root = fixture_root();
    let index = root.join("cases.json");
    let text = std::fs::read_to_string(&index)
        .unwrap_or_else(|e| panic!("missing {} ({e}); see fixtures/README.md", index.display()));
    let json: Value =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", index.display()));
    let cases = json["cases"]
        .as_array()
        .unwrap_or_else(|| panic!("{}: no \"cases\" list", index.display()));
    cases
        .iter()
        .map(|entry| {
            let name = entry["name"]
                .as_str()
                .expect("case without a name")
                .to_string();
            let op = entry["op"]
                .as_str()
                .expect("case without an op")
                .to_string();
            Case {
                dir: root.join(&name),
                name,
                op,
                entry: entry.clone(),
            }
        })
        .collect()
}

// ------------------------------------------------------------------ running a case

/// The float inputs of a case as `input` leaves, by role.
type Vars = BTreeMap<String, Var>;

fn var(vars: &Vars, role: &str) -> Result<Var, String> {
    vars.get(role)
        .copied()
        .ok_or_else(|| format!("input {role:?} missing from cases.json"))
}

/// Records the case's op on `tape` and returns its output.
fn build(tape: &mut Tape, case: &Case, v: &Vars) -> Result<Var, String> {
    let e = |err: autodiff::Error| err.to_string();
    let x = || var(v, "x");
    let bias = v.get("b").copied();
    Ok(match case.op.as_str() {
        "matmul" => {
            let (ta, tb) = (case.bool_attr("trans_a")?, case.bool_attr("trans_b")?);
            tape.matmul(var(v, "a")?, var(v, "b")?, ta, tb).map_err(e)?
        }
        "linear" => tape.linear(x()?, var(v, "w")?, bias).map_err(e)?,
        "conv2d" => {
            let cfg = Conv2d::new(
                case.usize_attr("stride")?,
                case.usize_attr("padding")?,
                case.usize_attr("dilation")?,
            );
            tape.conv2d(x()?, var(v, "w")?, bias, cfg).map_err(e)?
        }
        "resize_bilinear" => tape
            .resize_bilinear(x()?, case.usize_attr("out_h")?, case.usize_attr("out_w")?)
            .map_err(e)?,
        "add" => tape.add(var(v, "a")?, var(v, "b")?).map_err(e)?,
        "sub" => tape.sub(var(v, "a")?, var(v, "b")?).map_err(e)?,
        "mul" => tape.mul(var(v, "a")?, var(v, "b")?).map_err(e)?,
        "div" => tape.div(var(v, "a")?, var(v, "b")?).map_err(e)?,
        "scale" => tape.scale(x()?, case.f32_attr("factor")?).map_err(e)?,
        "add_scalar" => tape.add_scalar(x()?, case.f32_attr("value")?).map_err(e)?,
        "sum" => tape
            .sum(x()?, &case.usizes_attr("axes")?, case.bool_attr("keepdim")?)
            .map_err(e)?,
        "mean" => tape
            .mean(x()?, &case.usizes_attr("axes")?, case.bool_attr("keepdim")?)
            .map_err(e)?,
        "max" => tape
            .max(x()?, case.usize_attr("axis")?, case.bool_attr("keepdim")?)
            .map_err(e)?,
        "relu" => tape.relu(x()?).map_err(e)?,
        "leaky_relu" => tape.leaky_relu(x()?, case.f32_attr("slope")?).map_err(e)?,
        "exp" => tape.exp(x()?).map_err(e)?,
        "log" => tape.log(x()?).map_err(e)?,
        "sqrt" => tape.sqrt(x()?).map_err(e)?,
        "softplus" => tape.softplus(x()?).map_err(e)?,
        "logsumexp" => tape
            .logsumexp(x()?, case.usize_attr("axis")?, case.bool_attr("keepdim")?)
            .map_err(e)?,
        "softmax" => tape.softmax(x()?, case.usize_attr("axis")?).map_err(e)?,
        "attention" => tape
            .attention(
                var(v, "q")?,
                var(v, "k")?,
                var(v, "v")?,
                case.usize_attr("heads")?,
            )
            .map_err(e)?,
        "layer_norm" => tape
            .layer_norm(x()?, var(v, "w")?, var(v, "b")?, case.f32_attr("eps")?)
            .map_err(e)?,
        "group_norm" | "group_norm_points" => {
            let (groups, eps) = (case.usize_attr("groups")?, case.f32_attr("eps")?);
            let (w, b) = (var(v, "w")?, var(v, "b")?);
            if case.op == "group_norm" {
                tape.group_norm(x()?, groups, w, b, eps).map_err(e)?
            } else {
                tape.group_norm_points(x()?, groups, w, b, eps).map_err(e)?
            }
        }
        "group_norm_leaky_relu" | "group_norm_points_leaky_relu" => {
            let (groups, eps) = (case.usize_attr("groups")?, case.f32_attr("eps")?);
            let (w, b, slope) = (var(v, "w")?, var(v, "b")?, case.f32_attr("slope")?);
            if case.op == "group_norm_leaky_relu" {
                tape.group_norm_leaky_relu(x()?, groups, w, b, eps, slope)
            } else {
                tape.group_norm_points_leaky_relu(x()?, groups, w, b, eps, slope)
            }
            .map_err(e)?
        }
        "group_norm_add_leaky_relu" | "group_norm_points_add_leaky_relu" => {
            let (groups, eps) = (case.usize_attr("groups")?, case.f32_attr("eps")?);
            let (w, b, slope) = (var(v, "w")?, var(v, "b")?, case.f32_attr("slope")?);
            let r = var(v, "r")?;
            if case.op == "group_norm_add_leaky_relu" {
                tape.group_norm_add_leaky_relu(x()?, groups, w, b, eps, r, slope)
            } else {
                tape.group_norm_points_add_leaky_relu(x()?, groups, w, b, eps, r, slope)
            }
            .map_err(e)?
        }
        "concat" => {
            // Roles x0, x1, ... in order (fewer than ten, so lexical order is numeric order).
            let parts: Vec<Var> = v
                .iter()
                .filter(|(role, _)| role.starts_with('x'))
                .map(|(_, &p)| p)
                .collect();
            tape.concat(&parts, case.usize_attr("axis")?).map_err(e)?
        }
        "slice" => {
            let (axis, start, end) = (
                case.usize_attr("axis")?,
                case.usize_attr("start")?,
                case.usize_attr("end")?,
            );
            tape.slice(x()?, axis, start, end).map_err(e)?
        }
        "reshape" => tape.reshape(x()?, &case.usizes_attr("shape")?).map_err(e)?,
        "permute" => tape.permute(x()?, &case.usizes_attr("perm")?).map_err(e)?,
        "transpose" => tape
            .transpose(x()?, case.usize_attr("a")?, case.usize_attr("b")?)
            .map_err(e)?,
        "index_select" => tape.index_select(x()?, case.table("idx")?.1).map_err(e)?,
        "gather_rows" => tape.gather_rows(x()?, case.table("idx")?.1).map_err(e)?,
        "gather_columns" => tape.gather_columns(x()?, case.table("idx")?.1).map_err(e)?,
        "gather_max" => {
            let (shape, table) = case.table("table")?;
            let k = case.usize_attr("k")?;
            if shape.get(1) != Some(&k) {
                return Err(format!(
                    "table shape {shape:?} does not have k = {k} columns"
                ));
            }
            tape.gather_max(x()?, &table, k).map_err(e)?
        }
        "neighbor_sum" => {
            let (shape, table) = case.table("table")?;
            let k = case.usize_attr("k")?;
            if shape.get(1) != Some(&k) {
                return Err(format!(
                    "table shape {shape:?} does not have k = {k} columns"
                ));
            }
            let weights = std::sync::Arc::new(case.input("weights")?);
            tape.neighbor_sum(x()?, table.into(), k, weights)
                .map_err(e)?
        }
        "l2_normalize" => tape
            .l2_normalize(x()?, case.usize_attr("axis")?, case.f32_attr("eps")?)
            .map_err(e)?,
        "clamp" => tape
            .clamp(x()?, case.f32_attr("min")?, case.f32_attr("max")?)
            .map_err(e)?,
        "masked_fill" => tape
            .masked_fill(x()?, &case.mask("mask")?, case.f32_attr("value")?)
            .map_err(e)?,
        "where" => tape
            .where_(&case.mask("mask")?, var(v, "a")?, var(v, "b")?)
            .map_err(e)?,
        "stop_gradient_product" => {
            let detached = tape.stop_gradient(x()?).map_err(e)?;
            tape.mul(x()?, detached).map_err(e)?
        }
        "conv_gn_lrelu" => {
            let cfg = Conv2d::new(1, case.usize_attr("padding")?, 1);
            let y = tape.conv2d(x()?, var(v, "w")?, bias, cfg).map_err(e)?;
            let (groups, eps) = (case.usize_attr("groups")?, case.f32_attr("eps")?);
            let y = tape
                .group_norm(y, groups, var(v, "gn_w")?, var(v, "gn_b")?, eps)
                .map_err(e)?;
            tape.leaky_relu(y, case.f32_attr("slope")?).map_err(e)?
        }
        "attention_layer" | "attention_layer_self" => {
            let (xq, xm) = if case.op == "attention_layer" {
                (var(v, "xq")?, var(v, "xm")?)
            } else {
                (x()?, x()?)
            };
            for role in ATTENTION_PARAMS {
                var(v, role)?;
            }
            let (d, heads) = (case.usize_attr("d_model")?, case.usize_attr("heads")?);
            attention_layer(tape, v, xq, xm, d, heads, case.f32_attr("eps")?).map_err(e)?
        }
        "circle_loss" => circle_loss(tape, case, v)?,
        other => return Err(format!("no engine op for fixture op {other:?}")),
    })
}

/// Parameters of [`attention_layer`], by their role names in the fixtures.
const ATTENTION_PARAMS: [&str; 16] = [
    "w_q", "b_q", "w_k", "b_k", "w_v", "b_v", "w_o", "b_o", "ln1_w", "ln1_b", "w_ffn1", "b_ffn1",
    "w_ffn2", "b_ffn2", "ln2_w", "ln2_b",
];

/// docs/method/04-transformer.md §4.4 post-norm layer written with engine ops, the way the model
/// composes it.
fn attention_layer(
    tape: &mut Tape,
    v: &Vars,
    xq: Var,
    xm: Var,
    d: usize,
    heads: usize,
    eps: f32,
) -> Result<Var, autodiff::Error> {
    let p = |role: &str| v[role];
    let q = tape.linear(xq, p("w_q"), Some(p("b_q")))?;
    let q = tape.scale(q, 1.0 / ((d / heads) as f32).sqrt())?;
    let k = tape.linear(xm, p("w_k"), Some(p("b_k")))?;
    let val = tape.linear(xm, p("w_v"), Some(p("b_v")))?;
    let o = tape.attention(q, k, val, heads)?;
    let o = tape.linear(o, p("w_o"), Some(p("b_o")))?;
    let x1 = tape.add(o, xq)?;
    let x1 = tape.layer_norm(x1, p("ln1_w"), p("ln1_b"), eps)?;
    let h = tape.linear(x1, p("w_ffn1"), Some(p("b_ffn1")))?;
    let h = tape.relu(h)?;
    let h = tape.linear(h, p("w_ffn2"), Some(p("b_ffn2")))?;
    let x2 = tape.add(x1, h)?;
    tape.layer_norm(x2, p("ln2_w"), p("ln2_b"), eps)
}

/// docs/method/09-losses.md §9.1 circle loss written with engine ops; the reference is the PyTorch
/// transcription of the original code in gen_autodiff.py. The scales are data (no gradient asked
/// for them).
fn circle_loss(tape: &mut Tape, case: &Case, v: &Vars) -> Result<Var, String> {
    let e = |err: autodiff::Error| err.to_string();
    let (pos_margin, neg_margin) = (case.f32_attr("pos_margin")?, case.f32_attr("neg_margin")?);
    let (pos_optimal, neg_optimal) = (case.f32_attr("pos_optimal")?, case.f32_attr("neg_optimal")?);
    let gamma = case.f32_attr("gamma")?;
    let (pos, neg) = (case.mask("pos")?, case.mask("neg")?);
    let d = var(v, "d")?;
    let (rows, cols) = match tape.value(d).shape() {
        &[r, c] => (r, c),
        other => return Err(format!("distance matrix of shape {other:?}")),
    };
    let not = |m: &[bool]| m.iter().map(|&b| !b).collect::<Vec<bool>>();

    // Weights: max(0, D − Op) on positives (× scales), max(0, On − D) on negatives, detached.
    let pos_w = tape.add_scalar(d, -pos_optimal).map_err(e)?;
    let pos_w = tape.masked_fill(pos_w, &not(&pos), 0.0).map_err(e)?;
    let mut pos_w = tape.relu(pos_w).map_err(e)?;
    if let Some(&scales) = v.get("scales") {
        pos_w = tape.mul(pos_w, scales).map_err(e)?;
    }
    let pos_w = tape.stop_gradient(pos_w).map_err(e)?;
    let neg_d = tape.scale(d, -1.0).map_err(e)?;
    let neg_w = tape.add_scalar(neg_d, neg_optimal).map_err(e)?;
    let neg_w = tape.masked_fill(neg_w, &not(&neg), 0.0).map_err(e)?;
    let neg_w = tape.relu(neg_w).map_err(e)?;
    let neg_w = tape.stop_gradient(neg_w).map_err(e)?;

    let a_pos = tape.add_scalar(d, -pos_margin).map_err(e)?;
    let a_pos = tape.mul(a_pos, pos_w).map_err(e)?;
    let a_pos = tape.scale(a_pos, gamma).map_err(e)?;
    let a_neg = tape.add_scalar(neg_d, neg_margin).map_err(e)?;
    let a_neg = tape.mul(a_neg, neg_w).map_err(e)?;
    let a_neg = tape.scale(a_neg, gamma).map_err(e)?;

    let mut halves = Vec::new();
    for (axis, count) in [(1usize, rows), (0usize, cols)] {
        let lse_pos = tape.logsumexp(a_pos, axis, false).map_err(e)?;
        let lse_neg = tape.logsumexp(a_neg, axis, false).map_err(e)?;
        let t = tape.add(lse_pos, lse_neg).map_err(e)?;
        let t = tape.softplus(t).map_err(e)?;
        let t = tape.scale(t, 1.0 / gamma).map_err(e)?;
        // Valid rows (columns): at least one positive and one negative.
        let at = |m: &[bool], i: usize, j: usize| {
            if axis == 1 {
                m[i * cols + j]
            } else {
                m[j * cols + i]
            }
        };
        let other = if axis == 1 { cols } else { rows };
        let valid: Vec<u32> = (0..count as u32)
            .filter(|&i| {
                let i = i as usize;
                (0..other).any(|j| at(&pos, i, j)) && (0..other).any(|j| at(&neg, i, j))
            })
            .collect();
        let t = tape.reshape(t, &[count, 1]).map_err(e)?;
        let t = tape.index_select(t, valid).map_err(e)?;
        halves.push(tape.mean(t, &[], false).map_err(e)?);
    }
    let loss = tape.add(halves[0], halves[1]).map_err(e)?;
    let loss = tape.scale(loss, 0.5).map_err(e)?;
    tape.reshape(loss, &[1]).map_err(e)
}

/// Runs one case forward and backward and compares everything it stores.
fn run_case(case: &Case) -> Result<Vec<Check>, String> {
    let mut tape = Tape::new();
    let mut vars = Vars::new();
    for role in case.roles("inputs") {
        let t = case.input(&role)?;
        let leaf = if case.entry["grads"].get(&role).is_some() {
            tape.input(t)
        } else {
            tape.constant(t)
        };
        vars.insert(role, leaf);
    }
    let out = build(&mut tape, case, &vars)?;
    let tol = tolerance(&case.op);
    let mut checks = vec![compare(
        "output",
        tape.value(out),
        &load_f32(&case.file("output", None)?)?,
        tol,
    )?];
    let upstream = load_f32(&case.file("upstream", None)?)?;
    let mut store = ParamStore::new();
    let grads = tape
        .backward_with(out, upstream, &mut store)
        .map_err(|e| e.to_string())?;
    for role in case.roles("grads") {
        let want = load_f32(&case.file("grads", Some(&role))?)?;
        let got = grads
            .wrt(vars[&role])
            .ok_or_else(|| format!("no gradient for input {role:?}"))?;
        checks.push(compare(&format!("grad {role}"), got, &want, tol)?);
    }
    Ok(checks)
}

/// Every op a tape can record (derived from the engine's `Op` enum, so a new op without a
/// fixture fails here) is recorded by at least one PyTorch case. `adam` and `step_lr`, which
/// are not ops, are required by their own tests.
#[test]
fn fixtures_cover_every_op() {
    let mut recorded = std::collections::BTreeSet::new();
    for case in load_cases()
        .iter()
        .filter(|c| c.op != "adam" && c.op != "step_lr")
    {
        let mut tape = Tape::new();
        let mut vars = Vars::new();
        for role in case.roles("inputs") {
            let t = case
                .input(&role)
                .unwrap_or_else(|e| panic!("{}: {e}", case.name));
            vars.insert(role, tape.input(t));
        }
        build(&mut tape, case, &vars).unwrap_or_else(|e| panic!("{}: {e}", case.name));
        recorded.extend(tape.recorded_ops());
    }
    let missing: Vec<&str> = autodiff::recordable_ops()
        .filter(|op| !recorded.contains(op))
        .collect();
    assert!(
        missing.is_empty(),
        "no case of cases.json records the ops {missing:?}"
    );
}

#[test]
fn every_op_matches_pytorch() {
    let cases = load_cases();
    let mut failures = Vec::new();
    let mut checked = 0;
    for case in cases.iter().filter(|c| c.op != "adam" && c.op != "step_lr") {
        checked += 1;
        match run_case(case) {
            Err(msg) => failures.push(format!("{}: {msg}", case.name)),
            Ok(checks) => {
                for c in checks {
                    let line = format!(
                        "{:<32} {:<12} max abs err {:.3e}  err/allowed {:.3}",
                        case.name, c.what, c.max_abs_err, c.worst_ratio
                    );
                    println!("{line}");
                    if c.worst_ratio > 1.0 {
                        failures.push(line);
                    }
                }
            }
        }
    }
    assert!(checked > 0, "no op cases in cases.json");
    assert!(
        failures.is_empty(),
        "{} of {checked} cases failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// Adam (with StepLr-free constant lr) on `mean((x wᵀ + b − y)²)`, compared with torch.optim.Adam
/// after every step: the loss seen before the step and the parameters after it.
#[test]
fn adam_matches_torch_optim() {
    let mut failures = Vec::new();
    let cases = load_cases();
    let adam_cases: Vec<&Case> = cases.iter().filter(|c| c.op == "adam").collect();
    assert!(!adam_cases.is_empty(), "no adam case in cases.json");
    for case in adam_cases {
        if let Err(msg) = run_adam(case, &mut failures) {
            failures.push(format!("{}: {msg}", case.name));
        }
    }
    assert!(
        failures.is_empty(),
        "Adam trajectories differ:\n{}",
        failures.join("\n")
    );
}

fn run_adam(case: &Case, failures: &mut Vec<String>) -> Result<(), String> {
    let e = |err: autodiff::Error| err.to_string();
    let (x, y) = (case.input("x")?, case.input("y")?);
    let (w0, b0) = (case.input("w")?, case.input("b")?);
    let losses = load_f32(&case.file("output", None)?)?;
    let w_steps = load_f32(&case.file("trajectory", Some("w"))?)?;
    let b_steps = load_f32(&case.file("trajectory", Some("b"))?)?;
    let mut store = ParamStore::new();
    let w_id = store.add("w", w0.clone());
    let b_id = store.add("b", b0.clone());
    let mut adam = Adam::new(case.f32_attr("lr")?, case.f32_attr("weight_decay")?);
    for step in 0..case.usize_attr("steps")? {
        store.zero_grad();
        let mut tape = Tape::new();
        let (xv, yv) = (tape.constant(x.clone()), tape.constant(y.clone()));
        let (w, b) = (tape.param(&store, w_id), tape.param(&store, b_id));
        let pred = tape.linear(xv, w, Some(b)).map_err(e)?;
        let diff = tape.sub(pred, yv).map_err(e)?;
        let sq = tape.mul(diff, diff).map_err(e)?;
        let loss = tape.mean(sq, &[], false).map_err(e)?;
        let loss_value = tape.value(loss).data()[0];
        tape.backward(loss, &mut store).map_err(e)?;
        adam.step(&mut store);

        let want_loss = losses.data()[step];
        if (loss_value - want_loss).abs() > 1e-4 * want_loss.abs() {
            failures.push(format!(
                "{} step {step}: loss {loss_value} vs {want_loss}",
                case.name
            ));
        }
        // Compare the distance travelled from the start: the Adam steps (~lr per coordinate)
        // are then held to TIGHT's 1e-4 relative, plus 1e-6 for the f32 rounding of parameters
        // of size ~1 over ten steps.
        for (label, id, start, steps) in [("w", w_id, &w0, &w_steps), ("b", b_id, &b0, &b_steps)] {
            let n = start.numel();
            let want = &steps.data()[step * n..(step + 1) * n];
            for (i, ((&got, &want), &p0)) in store
                .value(id)
                .data()
                .iter()
                .zip(want)
                .zip(start.data())
                .enumerate()
            {
                let (moved, want_moved) = (got - p0, want - p0);
                if (moved - want_moved).abs() > TIGHT.rel * want_moved.abs() + 1e-6 {
                    failures.push(format!(
                        "{} step {step}: {label}[{i}] moved {moved:e}, torch moved {want_moved:e}",
                        case.name
                    ));
                }
            }
        }
    }
    Ok(())
}

#[test]
fn step_lr_matches_torch_scheduler() {
    let cases = load_cases();
    let case = cases
        .iter()
        .find(|c| c.op == "step_lr")
        .expect("no step_lr case in cases.json");
    let lrs = load_f32(&case.file("output", None).unwrap()).unwrap();
    let schedule = StepLr::new(
        case.f32_attr("lr").unwrap(),
        case.usize_attr("step_size").unwrap(),
        case.f32_attr("gamma").unwrap(),
    );
    assert_eq!(lrs.numel(), case.usize_attr("epochs").unwrap());
    for (epoch, &want) in lrs.data().iter().enumerate() {
        let got = schedule.lr_at(epoch);
        // powi in f32 versus 19 successive f64 multiplications: a few ulps.
        assert!(
            (got - want).abs() <= 1e-5 * want,
            "epoch {epoch}: lr {got} vs torch {want}"
        );
    }
}
