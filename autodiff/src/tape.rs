//! The tape: an arena of nodes in creation order (so creation order is a topological order and
//! backward is one reverse walk), each holding its value and the op that produced it.
//!
//! Every op is a method returning `Result<Var, Error>`; its forward kernel lives in `ops/*`,
//! its derivative in `backward.rs`.

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;

use crate::ops::{attention, conv, elementwise as ew, index, matmul, norm, reduce, resize, shape};
use crate::{Error, ParamId, ParamStore, Tensor};

/// A node of a [`Tape`]. It carries the id of the tape that created it, so using it on another
/// tape (or on this one after `backward` consumed its pass) is an error instead of a silent
/// read of whatever node has the same position there.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var {
    pub(crate) id: u32,
    pub(crate) tape: u32,
}

impl Var {
    /// Position on the tape (creation order).
    pub fn index(self) -> usize {
        self.id as usize
    }
}

/// Ids handed to tapes (and to a tape again after each backward): never reused in a process.
static NEXT_TAPE_ID: AtomicU32 = AtomicU32::new(1);

/// Names of every op a tape can record for backward (the [`Op`] variants but the leaves), for
/// the test that every one of them has a PyTorch fixture.
#[doc(hidden)]
pub fn recordable_ops() -> impl Iterator<Item = &'static str> {
    OP_NAMES
        .iter()
        .copied()
        .filter(|n| !["Constant", "Input", "Param"].contains(n))
}

fn fresh_tape_id() -> u32 {
    NEXT_TAPE_ID.fetch_add(1, Ordering::Relaxed)
}

/// Convolution geometry (square stride/padding/dilation on both spatial axes, as in
/// docs/method/02-image-backbone.md §2).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2d {
    pub stride: usize,
    pub padding: usize,
    pub dilation: usize,
}

impl Default for Conv2d {
    fn default() -> Self {
        Conv2d {
            stride: 1,
            padding: 0,
            dilation: 1,
        }
    }
}

impl Conv2d {
    pub fn new(stride: usize, padding: usize, dilation: usize) -> Self {
        Conv2d {
            stride,
            padding,
            dilation,
        }
    }
}

/// Where the channel axis sits for group normalisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum GroupLayout {
    /// `[N, C, spatial...]`: each of the N samples normalised separately.
    Nchw,
    /// `[N, C]` point features: the whole set is one sample (docs/method/03-point-backbone.md
    /// §3.4).
    Points,
}

/// Declares [`Op`] and, from the same list, the name of every variant ([`OP_NAMES`],
/// `Op::name`), so that the fixture-coverage test follows the enum instead of a hand-kept list.
macro_rules! ops {
    ($($(#[$meta:meta])* $name:ident $({ $($field:ident: $ty:ty),* $(,)? })?,)*) => {
        /// The recorded operation of a node: its inputs and exactly the values its derivative
        /// reads (shared tensors, not copies), so the tape itself may drop any node's value
        /// once the forward pass no longer needs it.
        #[derive(Clone, Debug)]
        pub(crate) enum Op {
            $($(#[$meta])* $name $({ $($field: $ty),* })?,)*
        }

        /// Names of all [`Op`] variants, in declaration order.
        pub(crate) const OP_NAMES: &[&str] = &[$(stringify!($name)),*];

        impl Op {
            pub(crate) fn name(&self) -> &'static str {
                match self {
                    $(Op::$name { .. } => stringify!($name),)*
                }
            }
        }
    };
}

ops! {
    /// No gradient flows through (constants, `stop_gradient`, anything on an inference tape).
    Constant,
    /// A leaf whose gradient is returned in [`Grads`].
    Input,
    /// A leaf whose gradient is added to the parameter store.
    Param { id: ParamId },
    MatMul { a: Var, b: Var, trans_a: bool, trans_b: bool, a_val: Tensor, b_val: Tensor },
    Linear { x: Var, w: Var, b: Option<Var>, x_val: Tensor, w_val: Tensor },
    Conv2d { x: Var, w: Var, b: Option<Var>, cfg: Conv2d, x_val: Tensor, w_val: Tensor },
    ResizeBilinear { x: Var, in_shape: Vec<usize> },
    Add { a: Var, b: Var, a_shape: Vec<usize>, b_shape: Vec<usize> },
    Sub { a: Var, b: Var, a_shape: Vec<usize>, b_shape: Vec<usize> },
    /// `a_val` is kept only when b needs a gradient, `b_val` only when a does.
    Mul {
        a: Var,
        b: Var,
        a_shape: Vec<usize>,
        b_shape: Vec<usize>,
        a_val: Option<Tensor>,
        b_val: Option<Tensor>,
    },
    /// `y` (the quotient) is kept only when b needs a gradient.
    Div { a: Var, b: Var, a_shape: Vec<usize>, b_val: Tensor, y: Option<Tensor> },
    Scale { x: Var, factor: f32 },
    AddScalar { x: Var },
    /// Sum (and mean, with `scale` = 1/count) over `axes`; `keep_shape` is the output shape
    /// with reduced axes kept as 1.
    Sum { x: Var, in_shape: Vec<usize>, keep_shape: Vec<usize>, scale: f32 },
    /// `argmax[o]` = flat input index chosen for output element `o`.
    Max { x: Var, in_shape: Vec<usize>, argmax: Vec<usize> },
    Relu { x: Var, y: Tensor },
    LeakyRelu { x: Var, slope: f32, x_val: Tensor },
    Exp { x: Var, y: Tensor },
    Log { x: Var, x_val: Tensor },
    Sqrt { x: Var, y: Tensor },
    Softplus { x: Var, x_val: Tensor },
    LogSumExp { x: Var, axis: usize, x_val: Tensor, y: Tensor },
    Softmax { x: Var, axis: usize, y: Tensor },
    /// Multi-head attention; `probs` are the softmax probabilities `[H, nq, nm]`.
    Attention {
        q: Var,
        k: Var,
        v: Var,
        heads: usize,
        q_val: Tensor,
        k_val: Tensor,
        v_val: Tensor,
        probs: Tensor,
    },
    LayerNorm {
        x: Var,
        w: Var,
        b: Var,
        x_val: Tensor,
        w_val: Tensor,
        mean: Vec<f32>,
        rstd: Vec<f32>,
    },
    /// `leaky`: the slope of a fused LeakyReLU and the op's (activated) output, whose sign is
    /// the pre-activation's for a slope ≥ 0; `residual`: a tensor added before the activation.
    GroupNorm {
        x: Var,
        w: Var,
        b: Var,
        layout: GroupLayout,
        groups: usize,
        x_val: Tensor,
        w_val: Tensor,
        mean: Vec<f32>,
        rstd: Vec<f32>,
        leaky: Option<(f32, Tensor)>,
        residual: Option<Var>,
    },
    /// `lens[i]` = extent of input i along `axis`.
    Concat { xs: Vec<Var>, axis: usize, lens: Vec<usize> },
    Slice { x: Var, axis: usize, start: usize, in_shape: Vec<usize> },
    Reshape { x: Var, in_shape: Vec<usize> },
    Permute { x: Var, perm: Vec<usize> },
    /// Row gather; `idx[i] == rows` selects a zero row (sentinel).
    GatherRows { x: Var, idx: Arc<[u32]>, in_shape: Vec<usize> },
    /// Column gather of a `[C, N]` matrix into rows; `idx[i] == N` selects a zero row.
    GatherColumns { x: Var, idx: Arc<[u32]>, in_shape: Vec<usize> },
    /// `argmax[m·C + c]` = source row, or `index::SENTINEL_WON` when a sentinel's zero won.
    GatherMax { x: Var, argmax: Vec<u32>, in_shape: Vec<usize> },
    /// Weighted neighbour sums; the weights are constants (geometry), only x gets a gradient.
    NeighborSum { x: Var, table: Arc<[u32]>, k: usize, weights: Arc<Tensor>, n: usize },
    L2Normalize { x: Var, axis: usize, eps: f32, x_val: Tensor, y: Tensor },
    Clamp { x: Var, min: f32, max: f32, x_val: Tensor },
    MaskedFill { x: Var, mask: Vec<bool> },
    Where { mask: Vec<bool>, a: Var, b: Var },
}

impl Op {
    /// The variables this op reads (the ones gradients flow back to).
    pub(crate) fn inputs(&self) -> Vec<Var> {
        use Op::*;
        match self {
            Constant | Input | Param { .. } => vec![],
            MatMul { a, b, .. }
            | Add { a, b, .. }
            | Sub { a, b, .. }
            | Mul { a, b, .. }
            | Div { a, b, .. }
            | Where { a, b, .. } => vec![*a, *b],
            Linear { x, w, b, .. } | Conv2d { x, w, b, .. } => {
                let mut v = vec![*x, *w];
                v.extend(b);
                v
            }
            LayerNorm { x, w, b, .. } => vec![*x, *w, *b],
            GroupNorm {
                x, w, b, residual, ..
            } => [*x, *w, *b].into_iter().chain(*residual).collect(),
            Attention { q, k, v, .. } => vec![*q, *k, *v],
            Concat { xs, .. } => xs.clone(),
            ResizeBilinear { x, .. }
            | Scale { x, .. }
            | AddScalar { x }
            | Sum { x, .. }
            | Max { x, .. }
            | Relu { x, .. }
            | LeakyRelu { x, .. }
            | Exp { x, .. }
            | Log { x, .. }
            | Sqrt { x, .. }
            | Softplus { x, .. }
            | LogSumExp { x, .. }
            | Softmax { x, .. }
            | Slice { x, .. }
            | Reshape { x, .. }
            | Permute { x, .. }
            | GatherRows { x, .. }
            | GatherColumns { x, .. }
            | GatherMax { x, .. }
            | NeighborSum { x, .. }
            | L2Normalize { x, .. }
            | Clamp { x, .. }
            | MaskedFill { x, .. } => vec![*x],
        }
    }
}

pub(crate) struct Node {
    pub(crate) op: Op,
    /// `None` once released or consumed by backward.
    pub(crate) value: Option<Tensor>,
    /// Whether some gradient-carrying leaf (input or param) is upstream of this node.
    pub(crate) needs_grad: bool,
}

/// A recording of one forward pass.
///
/// * [`Tape::new`] (training): every op is recorded with (shared references to) exactly the
///   values its derivative reads. Node values can be freed at any time with [`Tape::release`],
///   [`Tape::retain_only`] (keep just a block's outputs and skips) or [`Tape::take`] without
///   affecting the gradients: what backward needs lives in the ops. [`Tape::backward`] frees
///   each op as soon as the reverse walk has passed it and leaves the tape empty.
/// * [`Tape::inference`]: nothing is recorded for backward (every result is a constant, no
///   saved values or statistics), so a released value is gone for good.
///
/// Using a released variable afterwards is an `Error::Released`; using a variable of another
/// tape (or of this one before its last backward) is an `Error::ForeignVar`.
pub struct Tape {
    pub(crate) nodes: Vec<Node>,
    training: bool,
    /// Stamped on every `Var` this tape hands out; renewed by backward.
    id: u32,
}

/// Gradients of one backward pass with respect to the tape's `input` leaves.
#[derive(Debug, Default)]
pub struct Grads {
    pub(crate) grads: Vec<Option<Tensor>>,
    /// Id of the tape pass the variables belong to.
    pub(crate) tape: u32,
}

impl Grads {
    /// The gradient of an `input` leaf; `None` for constants, params (their gradient is in the
    /// store), intermediates, and inputs the output does not depend on. Panics if `v` is not a
    /// variable of the pass these gradients came from.
    pub fn wrt(&self, v: Var) -> Option<&Tensor> {
        self.check(v);
        self.grads.get(v.index()).and_then(Option::as_ref)
    }

    /// Moves a gradient out (same conditions as [`Grads::wrt`]).
    pub fn take(&mut self, v: Var) -> Option<Tensor> {
        self.check(v);
        self.grads.get_mut(v.index()).and_then(Option::take)
    }

    fn check(&self, v: Var) {
        assert_eq!(
            v.tape, self.tape,
            "Grads: variable {} belongs to tape {}, these gradients to tape {}",
            v.id, v.tape, self.tape
        );
    }
}

impl Default for Tape {
    fn default() -> Self {
        Tape::new()
    }
}

impl Tape {
    /// A training tape: ops are recorded for [`Tape::backward`].
    pub fn new() -> Tape {
        Tape {
            nodes: Vec::new(),
            training: true,
            id: fresh_tape_id(),
        }
    }

    /// An inference tape: nothing recorded for backward; free intermediates with `release`.
    pub fn inference() -> Tape {
        Tape {
            training: false,
            ..Tape::new()
        }
    }

    pub fn is_training(&self) -> bool {
        self.training
    }

    /// Number of nodes recorded so far.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Names of the ops recorded for backward so far, one per node, leaves excluded (what the
    /// fixture-coverage test collects).
    #[doc(hidden)]
    pub fn recorded_ops(&self) -> Vec<&'static str> {
        let leaf = |op: &Op| matches!(op, Op::Constant | Op::Input | Op::Param { .. });
        (self.nodes.iter().map(|n| &n.op))
            .filter(|op| !leaf(op))
            .map(Op::name)
            .collect()
    }

    /// Ends a pass (backward): the nodes go and the id changes, so variables of the pass are
    /// foreign from now on.
    pub(crate) fn clear(&mut self) {
        self.nodes.clear();
        self.id = fresh_tape_id();
    }

    pub(crate) fn id(&self) -> u32 {
        self.id
    }

    fn var(&self, index: usize) -> Var {
        Var {
            id: index as u32,
            tape: self.id,
        }
    }

    /// `Err(ForeignVar)` unless `v` was made by this tape in the current pass.
    fn check(&self, v: Var, op: &'static str) -> Result<(), Error> {
        if v.tape == self.id {
            Ok(())
        } else {
            Err(Error::ForeignVar {
                op,
                var: v.id,
                var_tape: v.tape,
                tape: self.id,
            })
        }
    }

    fn leaf(&mut self, t: Tensor, op: Op, needs_grad: bool) -> Var {
        self.nodes.push(Node {
            op,
            value: Some(t),
            needs_grad: needs_grad && self.training,
        });
        self.var(self.nodes.len() - 1)
    }

    /// A leaf no gradient flows into.
    pub fn constant(&mut self, t: Tensor) -> Var {
        self.leaf(t, Op::Constant, false)
    }

    /// A leaf whose gradient [`Tape::backward`] returns in [`Grads`].
    pub fn input(&mut self, t: Tensor) -> Var {
        self.leaf(t, Op::Input, true)
    }

    /// Parameter `id` (sharing the store's buffer, no copy) whose gradient `backward` adds into
    /// `store`. Using the same parameter several times (weight sharing) accumulates all
    /// contributions. Changing the store's value meanwhile (an optimiser step) copies it there
    /// first, so the tape keeps the value it was given.
    pub fn param(&mut self, store: &ParamStore, id: ParamId) -> Var {
        self.leaf(store.value(id).clone(), Op::Param { id }, true)
    }

    /// The value of `v`. Panics if `v` was released, consumed by backward or made by another
    /// tape (a programming error; ops report it as an `Error` instead).
    pub fn value(&self, v: Var) -> &Tensor {
        self.get(v, "Tape::value").unwrap_or_else(|e| panic!("{e}"))
    }

    /// The value of `v`, or an error naming `op` if it is gone or not this tape's.
    pub fn get(&self, v: Var, op: &'static str) -> Result<&Tensor, Error> {
        self.check(v, op)?;
        self.nodes
            .get(v.index())
            .and_then(|n| n.value.as_ref())
            .ok_or(Error::Released { op, var: v.id })
    }

    /// Frees the value of `v`. Safe on both kinds of tape: a training tape's ops keep what
    /// their derivatives read. Panics if `v` is another tape's.
    pub fn release(&mut self, v: Var) {
        self.check(v, "Tape::release")
            .unwrap_or_else(|e| panic!("{e}"));
        if let Some(n) = self.nodes.get_mut(v.index()) {
            n.value = None;
        }
    }

    /// Frees every value except those of `keep` and of the parameter leaves (a checkpoint:
    /// call it after a block with the block's outputs and any skip connections still needed;
    /// on a training tape the gradients do not change). Parameter values share the store's
    /// buffers, so keeping them costs nothing and their `Var`s stay usable in later blocks.
    /// Panics if a kept variable is another tape's.
    pub fn retain_only(&mut self, keep: &[Var]) {
        let mut kept: Vec<bool> = (self.nodes.iter())
            .map(|n| matches!(n.op, Op::Param { .. }))
            .collect();
        for &v in keep {
            self.check(v, "Tape::retain_only")
                .unwrap_or_else(|e| panic!("{e}"));
            if let Some(k) = kept.get_mut(v.index()) {
                *k = true;
            }
        }
        for (n, keep) in self.nodes.iter_mut().zip(kept) {
            if !keep {
                n.value = None;
            }
        }
    }

    /// Moves the value of `v` out of the tape (as [`Tape::release`], but returning it).
    pub fn take(&mut self, v: Var) -> Result<Tensor, Error> {
        self.check(v, "Tape::take")?;
        self.nodes
            .get_mut(v.index())
            .and_then(|n| n.value.take())
            .ok_or(Error::Released {
                op: "Tape::take",
                var: v.id,
            })
    }

    /// Whether a gradient will flow into `v` (checked by a `get` before).
    fn needs(&self, v: Var) -> bool {
        self.nodes[v.index()].needs_grad
    }

    /// A shared handle on the value of `v` for an op to keep (checked by a `get` before).
    fn keep(&self, v: Var) -> Tensor {
        self.nodes[v.index()].value.clone().expect("checked by get")
    }

    /// Appends a computed node, recording `op` only when a gradient can flow through it (else
    /// the op and the values it kept are dropped here).
    fn push(&mut self, value: Tensor, op: Op) -> Var {
        let needs_grad = self.training && op.inputs().iter().any(|&v| self.needs(v));
        let op = if needs_grad { op } else { Op::Constant };
        self.nodes.push(Node {
            op,
            value: Some(value),
            needs_grad,
        });
        self.var(self.nodes.len() - 1)
    }

    /// Backpropagates from a one-element `loss` (seed 1). See [`Tape::backward_with`].
    pub fn backward(&mut self, loss: Var, store: &mut ParamStore) -> Result<Grads, Error> {
        let v = self.get(loss, "backward")?;
        if v.numel() != 1 {
            return Err(Error::NotScalar {
                op: "backward",
                shape: v.shape().to_vec(),
            });
        }
        let seed = Tensor::full(v.shape(), 1.0);
        self.backward_with(loss, seed, store)
    }

    /// Backpropagates the gradient `upstream` (same shape as `out`) to every input and param.
    /// Param gradients are added into `store`; input gradients are returned. The walk frees
    /// every op once passed, so the tape is empty afterwards (and its old variables foreign).
    pub fn backward_with(
        &mut self,
        out: Var,
        upstream: Tensor,
        store: &mut ParamStore,
    ) -> Result<Grads, Error> {
        crate::backward::run(self, out, upstream, store)
    }

    // ------------------------------------------------------------------ matmul family

    /// `op(a) · op(b)` where `op` transposes the last two axes when its flag is set (a faer view,
    /// no copy). 2-D, or ≥3-D with equal leading (batch) axes.
    pub fn matmul(&mut self, a: Var, b: Var, trans_a: bool, trans_b: bool) -> Result<Var, Error> {
        let y = matmul::matmul(
            self.get(a, "matmul")?,
            self.get(b, "matmul")?,
            trans_a,
            trans_b,
        )?;
        let (a_val, b_val) = (self.keep(a), self.keep(b));
        Ok(self.push(
            y,
            Op::MatMul {
                a,
                b,
                trans_a,
                trans_b,
                a_val,
                b_val,
            },
        ))
    }

    /// `x · wᵀ + b` with PyTorch's layout: x `[N, in]`, w `[out, in]`, b `[out]`.
    pub fn linear(&mut self, x: Var, w: Var, b: Option<Var>) -> Result<Var, Error> {
        let bias = match b {
            Some(b) => Some(self.get(b, "linear")?),
            None => None,
        };
        let y = matmul::linear(self.get(x, "linear")?, self.get(w, "linear")?, bias)?;
        let (x_val, w_val) = (self.keep(x), self.keep(w));
        Ok(self.push(
            y,
            Op::Linear {
                x,
                w,
                b,
                x_val,
                w_val,
            },
        ))
    }

    /// 2-D convolution (cross-correlation, as PyTorch): x `[N, C, H, W]`, w `[O, C, kh, kw]`,
    /// b `[O]`.
    pub fn conv2d(&mut self, x: Var, w: Var, b: Option<Var>, cfg: Conv2d) -> Result<Var, Error> {
        let bias = match b {
            Some(b) => Some(self.get(b, "conv2d")?),
            None => None,
        };
        let y = conv::conv2d(self.get(x, "conv2d")?, self.get(w, "conv2d")?, bias, cfg)?;
        let (x_val, w_val) = (self.keep(x), self.keep(w));
        Ok(self.push(
            y,
            Op::Conv2d {
                x,
                w,
                b,
                cfg,
                x_val,
                w_val,
            },
        ))
    }

    /// Bilinear resize of `[N, C, H, W]` to `[N, C, out_h, out_w]`, align_corners = true
    /// (docs/method/02-image-backbone.md §2.1: source coordinate i·(n_in − 1)/(n_out − 1)).
    pub fn resize_bilinear(&mut self, x: Var, out_h: usize, out_w: usize) -> Result<Var, Error> {
        let xv = self.get(x, "resize_bilinear")?;
        let in_shape = xv.shape().to_vec();
        let y = resize::resize_bilinear(xv, out_h, out_w)?;
        Ok(self.push(y, Op::ResizeBilinear { x, in_shape }))
    }

    // ------------------------------------------------------------------ element-wise

    /// `a + b` with NumPy broadcasting.
    pub fn add(&mut self, a: Var, b: Var) -> Result<Var, Error> {
        let (av, bv) = (self.get(a, "add")?, self.get(b, "add")?);
        let y = ew::binary("add", av, bv, |p, q| p + q)?;
        let (a_shape, b_shape) = (av.shape().to_vec(), bv.shape().to_vec());
        Ok(self.push(
            y,
            Op::Add {
                a,
                b,
                a_shape,
                b_shape,
            },
        ))
    }

    /// `a − b` with NumPy broadcasting.
    pub fn sub(&mut self, a: Var, b: Var) -> Result<Var, Error> {
        let (av, bv) = (self.get(a, "sub")?, self.get(b, "sub")?);
        let y = ew::binary("sub", av, bv, |p, q| p - q)?;
        let (a_shape, b_shape) = (av.shape().to_vec(), bv.shape().to_vec());
        Ok(self.push(
            y,
            Op::Sub {
                a,
                b,
                a_shape,
                b_shape,
            },
        ))
    }

    /// `a · b` with NumPy broadcasting.
    pub fn mul(&mut self, a: Var, b: Var) -> Result<Var, Error> {
        let (av, bv) = (self.get(a, "mul")?, self.get(b, "mul")?);
        let y = ew::binary("mul", av, bv, |p, q| p * q)?;
        let (a_shape, b_shape) = (av.shape().to_vec(), bv.shape().to_vec());
        // d(ab)/da = b and d(ab)/db = a: each operand is kept for the other's gradient.
        let a_val = self.needs(b).then(|| self.keep(a));
        let b_val = self.needs(a).then(|| self.keep(b));
        Ok(self.push(
            y,
            Op::Mul {
                a,
                b,
                a_shape,
                b_shape,
                a_val,
                b_val,
            },
        ))
    }

    /// `a / b` with NumPy broadcasting.
    pub fn div(&mut self, a: Var, b: Var) -> Result<Var, Error> {
        let (av, bv) = (self.get(a, "div")?, self.get(b, "div")?);
        let y = ew::binary("div", av, bv, |p, q| p / q)?;
        let a_shape = av.shape().to_vec();
        let b_val = self.keep(b);
        // d(a/b)/db = −y/b needs the quotient.
        let y_kept = self.needs(b).then(|| y.clone());
        Ok(self.push(
            y,
            Op::Div {
                a,
                b,
                a_shape,
                b_val,
                y: y_kept,
            },
        ))
    }

    /// `factor · x`.
    pub fn scale(&mut self, x: Var, factor: f32) -> Result<Var, Error> {
        let y = ew::map(self.get(x, "scale")?, |v| v * factor);
        Ok(self.push(y, Op::Scale { x, factor }))
    }

    /// `x + c`.
    pub fn add_scalar(&mut self, x: Var, c: f32) -> Result<Var, Error> {
        let y = ew::map(self.get(x, "add_scalar")?, |v| v + c);
        Ok(self.push(y, Op::AddScalar { x }))
    }

    /// `max(x, 0)`; the derivative at 0 is 0 (PyTorch).
    pub fn relu(&mut self, x: Var) -> Result<Var, Error> {
        let y = ew::map(self.get(x, "relu")?, |v| v.max(0.0));
        Ok(self.push(y.clone(), Op::Relu { x, y }))
    }

    /// `x` if `x > 0` else `slope·x`; the derivative at 0 is `slope` (PyTorch).
    pub fn leaky_relu(&mut self, x: Var, slope: f32) -> Result<Var, Error> {
        let y = ew::map(self.get(x, "leaky_relu")?, |v| ew::leaky_relu(v, slope));
        let x_val = self.keep(x);
        Ok(self.push(y, Op::LeakyRelu { x, slope, x_val }))
    }

    pub fn exp(&mut self, x: Var) -> Result<Var, Error> {
        let y = ew::map(self.get(x, "exp")?, f32::exp);
        Ok(self.push(y.clone(), Op::Exp { x, y }))
    }

    pub fn log(&mut self, x: Var) -> Result<Var, Error> {
        let y = ew::map(self.get(x, "log")?, f32::ln);
        let x_val = self.keep(x);
        Ok(self.push(y, Op::Log { x, x_val }))
    }

    pub fn sqrt(&mut self, x: Var) -> Result<Var, Error> {
        let y = ew::map(self.get(x, "sqrt")?, f32::sqrt);
        Ok(self.push(y.clone(), Op::Sqrt { x, y }))
    }

    /// `log(1 + eˣ)`, and `x` itself above the threshold 20 (PyTorch's beta 1, threshold 20).
    pub fn softplus(&mut self, x: Var) -> Result<Var, Error> {
        let y = ew::map(self.get(x, "softplus")?, ew::softplus);
        let x_val = self.keep(x);
        Ok(self.push(y, Op::Softplus { x, x_val }))
    }

    /// `min(max(x, min), max)`; the gradient passes where `min ≤ x ≤ max` (PyTorch). Use
    /// `f32::NEG_INFINITY` / `f32::INFINITY` for a one-sided clamp.
    pub fn clamp(&mut self, x: Var, min: f32, max: f32) -> Result<Var, Error> {
        if min > max {
            return Err(Error::Invalid {
                op: "clamp",
                detail: format!("min {min} > max {max}"),
            });
        }
        let y = ew::map(self.get(x, "clamp")?, |v| v.max(min).min(max));
        let x_val = self.keep(x);
        Ok(self.push(y, Op::Clamp { x, min, max, x_val }))
    }

    /// `value` where `mask` is true, `x` elsewhere; `mask` has one entry per element of `x`.
    pub fn masked_fill(&mut self, x: Var, mask: &[bool], value: f32) -> Result<Var, Error> {
        let xv = self.get(x, "masked_fill")?;
        ew::check_mask("masked_fill", mask, xv.shape())?;
        let data = xv
            .data()
            .iter()
            .zip(mask)
            .map(|(&v, &m)| if m { value } else { v })
            .collect();
        let y = Tensor::from_parts(xv.shape().to_vec(), data);
        Ok(self.push(
            y,
            Op::MaskedFill {
                x,
                mask: mask.to_vec(),
            },
        ))
    }

    /// `a` where `mask` is true, `b` elsewhere; `a`, `b` of equal shape, one mask entry each.
    pub fn where_(&mut self, mask: &[bool], a: Var, b: Var) -> Result<Var, Error> {
        let (av, bv) = (self.get(a, "where")?, self.get(b, "where")?);
        if av.shape() != bv.shape() {
            return Err(Error::Shape {
                op: "where",
                detail: format!("a {:?} vs b {:?}", av.shape(), bv.shape()),
            });
        }
        ew::check_mask("where", mask, av.shape())?;
        let data = mask
            .iter()
            .zip(av.data().iter().zip(bv.data()))
            .map(|(&m, (&p, &q))| if m { p } else { q })
            .collect();
        let y = Tensor::from_parts(av.shape().to_vec(), data);
        Ok(self.push(
            y,
            Op::Where {
                mask: mask.to_vec(),
                a,
                b,
            },
        ))
    }

    /// The same value (shared, no copy) with no gradient flowing back (PyTorch `detach`).
    pub fn stop_gradient(&mut self, x: Var) -> Result<Var, Error> {
        let y = self.get(x, "stop_gradient")?.clone();
        Ok(self.push(y, Op::Constant))
    }

    // ------------------------------------------------------------------ reductions

    /// Sum over `axes` (any order, no repeats; empty = all axes).
    pub fn sum(&mut self, x: Var, axes: &[usize], keepdim: bool) -> Result<Var, Error> {
        let xv = self.get(x, "sum")?;
        let in_shape = xv.shape().to_vec();
        let (y, keep_shape, _) = reduce::sum(xv, axes, keepdim, "sum")?;
        Ok(self.push(
            y,
            Op::Sum {
                x,
                in_shape,
                keep_shape,
                scale: 1.0,
            },
        ))
    }

    /// Mean over `axes` (empty = all axes).
    pub fn mean(&mut self, x: Var, axes: &[usize], keepdim: bool) -> Result<Var, Error> {
        let xv = self.get(x, "mean")?;
        let in_shape = xv.shape().to_vec();
        let (y, keep_shape, count) = reduce::sum(xv, axes, keepdim, "mean")?;
        let scale = 1.0 / count as f32;
        let y = ew::map(&y, |v| v * scale);
        Ok(self.push(
            y,
            Op::Sum {
                x,
                in_shape,
                keep_shape,
                scale,
            },
        ))
    }

    /// Maximum along `axis`; the gradient goes to the first maximal element.
    pub fn max(&mut self, x: Var, axis: usize, keepdim: bool) -> Result<Var, Error> {
        let xv = self.get(x, "max")?;
        let in_shape = xv.shape().to_vec();
        let (y, argmax) = reduce::max(xv, axis, keepdim)?;
        Ok(self.push(
            y,
            Op::Max {
                x,
                in_shape,
                argmax,
            },
        ))
    }

    /// `log Σ exp(x)` along `axis`, stabilised by the maximum (−inf if all are −inf).
    pub fn logsumexp(&mut self, x: Var, axis: usize, keepdim: bool) -> Result<Var, Error> {
        let y = reduce::logsumexp(self.get(x, "logsumexp")?, axis, keepdim)?;
        let x_val = self.keep(x);
        Ok(self.push(y.clone(), Op::LogSumExp { x, axis, x_val, y }))
    }

    /// Softmax along `axis`.
    pub fn softmax(&mut self, x: Var, axis: usize) -> Result<Var, Error> {
        let y = reduce::softmax(self.get(x, "softmax")?, axis)?;
        Ok(self.push(y.clone(), Op::Softmax { x, axis, y }))
    }

    /// Multi-head attention of queries q `[nq, d]` (already scaled) over keys k and values v
    /// `[nm, d]`: per head h (channels h·d/heads..), softmax(q_h k_hᵀ) v_h, heads side by side
    /// in the `[nq, d]` result (ops/attention.rs). The probabilities are kept only for a
    /// gradient.
    pub fn attention(&mut self, q: Var, k: Var, v: Var, heads: usize) -> Result<Var, Error> {
        let (qv, kv, vv) = (
            self.get(q, "attention")?,
            self.get(k, "attention")?,
            self.get(v, "attention")?,
        );
        // After the checks of `get`, which name a foreign or released variable.
        let grad = self.training && [q, k, v].into_iter().any(|x| self.needs(x));
        let (y, probs) = attention::attention(qv, kv, vv, heads, grad)?;
        let op = match probs {
            Some(probs) => Op::Attention {
                q,
                k,
                v,
                heads,
                q_val: self.keep(q),
                k_val: self.keep(k),
                v_val: self.keep(v),
                probs,
            },
            None => Op::Constant,
        };
        Ok(self.push(y, op))
    }

    /// `x / max(‖x‖₂, eps)` along `axis` (PyTorch `F.normalize`, whose eps default is 1e-12).
    pub fn l2_normalize(&mut self, x: Var, axis: usize, eps: f32) -> Result<Var, Error> {
        let y = reduce::l2_normalize(self.get(x, "l2_normalize")?, axis, eps)?;
        let x_val = self.keep(x);
        Ok(self.push(
            y.clone(),
            Op::L2Normalize {
                x,
                axis,
                eps,
                x_val,
                y,
            },
        ))
    }

    // ------------------------------------------------------------------ normalisation

    /// LayerNorm over the last axis with affine `w`, `b` (both `[C]`); biased variance.
    pub fn layer_norm(&mut self, x: Var, w: Var, b: Var, eps: f32) -> Result<Var, Error> {
        let (y, mean, rstd) = norm::layer_norm(
            self.get(x, "layer_norm")?,
            self.get(w, "layer_norm")?,
            self.get(b, "layer_norm")?,
            eps,
        )?;
        let (x_val, w_val) = (self.keep(x), self.keep(w));
        Ok(self.push(
            y,
            Op::LayerNorm {
                x,
                w,
                b,
                x_val,
                w_val,
                mean,
                rstd,
            },
        ))
    }

    /// GroupNorm of `[N, C, spatial...]` (each sample separately), affine `w`, `b` of `[C]`.
    pub fn group_norm(
        &mut self,
        x: Var,
        groups: usize,
        w: Var,
        b: Var,
        eps: f32,
    ) -> Result<Var, Error> {
        self.group_norm_impl(x, groups, w, b, eps, GroupLayout::Nchw, None, None)
    }

    /// `leaky_relu(group_norm(x, ..), slope)` as one op: the activation is applied as the
    /// normalised values are written, and its derivative inside GroupNorm's backward (one pass
    /// over the map fewer each way). The same bits as the two ops. `slope` must be ≥ 0 (the
    /// backward reads the derivative's mask off the output).
    pub fn group_norm_leaky_relu(
        &mut self,
        x: Var,
        groups: usize,
        w: Var,
        b: Var,
        eps: f32,
        slope: f32,
    ) -> Result<Var, Error> {
        self.group_norm_impl(x, groups, w, b, eps, GroupLayout::Nchw, Some(slope), None)
    }

    /// `leaky_relu(group_norm(x, ..) + residual, slope)` as one op (a residual block's sum and
    /// activation, two passes over the map fewer each way): the same bits as the three ops.
    /// `residual` has x's shape; `slope` ≥ 0 as for [`Tape::group_norm_leaky_relu`].
    #[allow(clippy::too_many_arguments)]
    pub fn group_norm_add_leaky_relu(
        &mut self,
        x: Var,
        groups: usize,
        w: Var,
        b: Var,
        eps: f32,
        residual: Var,
        slope: f32,
    ) -> Result<Var, Error> {
        let layout = GroupLayout::Nchw;
        self.group_norm_impl(x, groups, w, b, eps, layout, Some(slope), Some(residual))
    }

    /// GroupNorm of point features `[N, C]` where all N points form one sample
    /// (docs/method/03-point-backbone.md §3.4): statistics of a group run over every point × the
    /// group's channels.
    pub fn group_norm_points(
        &mut self,
        x: Var,
        groups: usize,
        w: Var,
        b: Var,
        eps: f32,
    ) -> Result<Var, Error> {
        self.group_norm_impl(x, groups, w, b, eps, GroupLayout::Points, None, None)
    }

    /// [`Tape::group_norm_add_leaky_relu`] on point features `[N, C]`.
    #[allow(clippy::too_many_arguments)]
    pub fn group_norm_points_add_leaky_relu(
        &mut self,
        x: Var,
        groups: usize,
        w: Var,
        b: Var,
        eps: f32,
        residual: Var,
        slope: f32,
    ) -> Result<Var, Error> {
        let layout = GroupLayout::Points;
        self.group_norm_impl(x, groups, w, b, eps, layout, Some(slope), Some(residual))
    }

    /// [`Tape::group_norm_leaky_relu`] on point features `[N, C]`.
    pub fn group_norm_points_leaky_relu(
        &mut self,
        x: Var,
        groups: usize,
        w: Var,
        b: Var,
        eps: f32,
        slope: f32,
    ) -> Result<Var, Error> {
        self.group_norm_impl(x, groups, w, b, eps, GroupLayout::Points, Some(slope), None)
    }

    #[allow(clippy::too_many_arguments)]
    fn group_norm_impl(
        &mut self,
        x: Var,
        groups: usize,
        w: Var,
        b: Var,
        eps: f32,
        layout: GroupLayout,
        slope: Option<f32>,
        residual: Option<Var>,
    ) -> Result<Var, Error> {
        let op = match (layout, slope, residual) {
            (GroupLayout::Nchw, _, Some(_)) => "group_norm_add_leaky_relu",
            (GroupLayout::Points, _, Some(_)) => "group_norm_points_add_leaky_relu",
            (GroupLayout::Nchw, None, _) => "group_norm",
            (GroupLayout::Nchw, Some(_), _) => "group_norm_leaky_relu",
            (GroupLayout::Points, None, _) => "group_norm_points",
            (GroupLayout::Points, Some(_), _) => "group_norm_points_leaky_relu",
        };
        if let Some(a) = slope.filter(|a| a.is_nan() || *a < 0.0) {
            return Err(Error::Invalid {
                op,
                detail: format!("LeakyReLU slope {a}: must be at least 0"),
            });
        }
        let residual_val = residual.map(|r| self.get(r, op)).transpose()?;
        let (y, mean, rstd) = norm::group_norm(
            self.get(x, op)?,
            groups,
            self.get(w, op)?,
            self.get(b, op)?,
            eps,
            layout,
            op,
            slope,
            residual_val,
        )?;
        let (x_val, w_val) = (self.keep(x), self.keep(w));
        let leaky = slope.map(|a| (a, y.clone()));
        Ok(self.push(
            y,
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
            },
        ))
    }

    // ------------------------------------------------------------------ shape

    /// Concatenation along `axis`; all other axes must agree.
    pub fn concat(&mut self, xs: &[Var], axis: usize) -> Result<Var, Error> {
        let values = xs
            .iter()
            .map(|&v| self.get(v, "concat"))
            .collect::<Result<Vec<_>, _>>()?;
        let y = shape::concat(&values, axis)?;
        let lens = values.iter().map(|v| v.shape()[axis]).collect();
        Ok(self.push(
            y,
            Op::Concat {
                xs: xs.to_vec(),
                axis,
                lens,
            },
        ))
    }

    /// Elements `start..end` along `axis`.
    pub fn slice(&mut self, x: Var, axis: usize, start: usize, end: usize) -> Result<Var, Error> {
        let xv = self.get(x, "slice")?;
        let in_shape = xv.shape().to_vec();
        let y = shape::slice(xv, axis, start, end)?;
        Ok(self.push(
            y,
            Op::Slice {
                x,
                axis,
                start,
                in_shape,
            },
        ))
    }

    /// Same elements, new shape (equal element count); shares x's buffer, no copy.
    pub fn reshape(&mut self, x: Var, new_shape: &[usize]) -> Result<Var, Error> {
        let xv = self.get(x, "reshape")?;
        let n: usize = new_shape.iter().product();
        if n != xv.numel() {
            return Err(Error::Shape {
                op: "reshape",
                detail: format!("{:?} -> {new_shape:?}", xv.shape()),
            });
        }
        let y = xv.view_as(new_shape);
        let in_shape = xv.shape().to_vec();
        Ok(self.push(y, Op::Reshape { x, in_shape }))
    }

    /// Axis permutation: output axis i is input axis `perm[i]`.
    pub fn permute(&mut self, x: Var, perm: &[usize]) -> Result<Var, Error> {
        let y = shape::permute(self.get(x, "permute")?, perm)?;
        Ok(self.push(
            y,
            Op::Permute {
                x,
                perm: perm.to_vec(),
            },
        ))
    }

    /// Swaps axes `a` and `b`.
    pub fn transpose(&mut self, x: Var, a: usize, b: usize) -> Result<Var, Error> {
        let ndim = self.get(x, "transpose")?.ndim();
        for axis in [a, b] {
            if axis >= ndim {
                return Err(Error::Axis {
                    op: "transpose",
                    axis,
                    ndim,
                });
            }
        }
        let mut perm: Vec<usize> = (0..ndim).collect();
        perm.swap(a, b);
        self.permute(x, &perm)
    }

    // ------------------------------------------------------------------ indexing

    /// Rows `idx` of `x` (first axis), every index `< rows`; gradient scatter-adds back. Pass
    /// an `Arc<[u32]>` to share the table, or a `Vec<u32>` / `&[u32]` (moved or copied once).
    pub fn index_select(&mut self, x: Var, idx: impl Into<Arc<[u32]>>) -> Result<Var, Error> {
        self.gather_impl(x, idx.into(), false, "index_select")
    }

    /// Like `index_select`, but an index equal to the row count (the neighbour-table sentinel,
    /// docs/method/03-point-backbone.md §3.1) selects a zero row.
    pub fn gather_rows(&mut self, x: Var, idx: impl Into<Arc<[u32]>>) -> Result<Var, Error> {
        self.gather_impl(x, idx.into(), true, "gather_rows")
    }

    fn gather_impl(
        &mut self,
        x: Var,
        idx: Arc<[u32]>,
        sentinel: bool,
        op: &'static str,
    ) -> Result<Var, Error> {
        let xv = self.get(x, op)?;
        let y = index::gather_rows(xv, &idx, sentinel, op)?;
        let in_shape = xv.shape().to_vec();
        Ok(self.push(y, Op::GatherRows { x, idx, in_shape }))
    }

    /// For x `[C, N]`, the columns `idx` as rows: `[idx.len(), C]`, row i = column `idx[i]`
    /// (index N selects a zero row) — `gather_rows(transpose(x), idx)` without the transpose of
    /// the whole matrix; the gradient scatter-adds back in index order (the same bits).
    pub fn gather_columns(&mut self, x: Var, idx: impl Into<Arc<[u32]>>) -> Result<Var, Error> {
        let idx = idx.into();
        let xv = self.get(x, "gather_columns")?;
        let y = index::gather_columns(xv, &idx)?;
        let in_shape = xv.shape().to_vec();
        Ok(self.push(y, Op::GatherColumns { x, idx, in_shape }))
    }

    /// For x `[N, C]` and an M×K neighbour `table` (row-major, `table.len() == M·K`), output
    /// `[M, C]` = channel-wise max over each row's neighbours; entries equal to N are sentinels
    /// contributing a zero row (KPConv strided shortcut, docs/method/03-point-backbone.md §3.4).
    /// The gradient goes to the first maximal neighbour; the table itself is not kept.
    pub fn gather_max(&mut self, x: Var, table: &[u32], k: usize) -> Result<Var, Error> {
        let xv = self.get(x, "gather_max")?;
        let (y, argmax) = index::gather_max(xv, table, k)?;
        let in_shape = xv.shape().to_vec();
        Ok(self.push(
            y,
            Op::GatherMax {
                x,
                argmax,
                in_shape,
            },
        ))
    }

    /// For x `[N, C]`, an M×K neighbour `table` (row-major; entries equal to N are sentinels,
    /// docs/method/03-point-backbone.md §3.1) and constant `weights` `[M, K, P]`, the `[M, P, C]`
    /// sums `out[m, p] = Σ_k weights[m, k, p] · x[table[m, k]]`: the KPConv aggregation with P
    /// kernel points (§3.3) and, with P = 1, the decoder's interpolation (§3.5). The gathered
    /// neighbour rows are never materialised. The table and weights are shared, not copied.
    pub fn neighbor_sum(
        &mut self,
        x: Var,
        table: Arc<[u32]>,
        k: usize,
        weights: Arc<Tensor>,
    ) -> Result<Var, Error> {
        let xv = self.get(x, "neighbor_sum")?;
        let y = index::neighbor_sum(xv, &table, k, &weights)?;
        let n = xv.shape()[0];
        Ok(self.push(
            y,
            Op::NeighborSum {
                x,
                table,
                k,
                weights,
                n,
            },
        ))
    }
}
