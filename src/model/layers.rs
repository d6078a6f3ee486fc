//! The small building blocks both backbones and the patch pyramid share: convolutions, linear
//! maps, group norms with the automatic group rule, and the ResNet BasicBlock
//! (docs/method/02-image-backbone.md, 03-point-backbone.md §3.4). Each block is a struct of
//! parameter ids, declared through a [`Builder`] under the official names, with a `forward` on a
//! tape. Images are `[1, C, H, W]`, point features `[N, C]`.

use super::weights::{Builder, Weights};
use autodiff::{Conv2d, Error, ParamId, Tape, Var};

/// LeakyReLU slope of both backbones.
pub const LEAKY_SLOPE: f32 = 0.2;
/// GroupNorm / LayerNorm epsilon.
pub const NORM_EPS: f32 = 1e-5;

/// Frees the tape's own copy of intermediates once their consumers exist. On an inference tape
/// that is the whole value; on a training tape the recorded ops still hold what their
/// derivatives read (autodiff/API.md, "Memory"), so only values no derivative needs go.
pub fn free(tape: &mut Tape, vars: &[Var]) {
    vars.iter().for_each(|&v| tape.release(v));
}

/// The group count of a GroupNorm over `channels`: the largest of 32, 16, 8, 4, 2 that divides
/// it with at least 8 channels per group. Below 16 channels no such count exists and the
/// reference would fail; matr then uses one group (a decision: presets never go that narrow).
pub fn group_count(channels: usize) -> usize {
    [32, 16, 8, 4, 2]
        .into_iter()
        .find(|&g| channels % g == 0 && channels / g >= 8)
        .unwrap_or(1)
}

/// A convolution with bias, `name.weight` `[out, in, k, k]` and `name.bias`.
#[derive(Clone, Debug)]
pub struct Conv {
    w: ParamId,
    b: ParamId,
    geometry: Conv2d,
}

impl Conv {
    /// Declares `weight` and `bias` in `b`'s scope; padding keeps the size at stride 1.
    pub fn new(b: &mut Builder, cin: usize, cout: usize, k: usize, stride: usize) -> Conv {
        let bound = 1.0 / ((cin * k * k) as f32).sqrt();
        Conv {
            w: b.uniform("weight", &[cout, cin, k, k], bound),
            b: b.uniform("bias", &[cout], bound),
            geometry: Conv2d::new(stride, k / 2, 1),
        }
    }

    pub fn forward(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let (cw, cb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        tape.conv2d(x, cw, Some(cb), self.geometry)
    }

    /// The output of this stride-1 convolution at `pixels` only (flat indices into the H×W of
    /// `x` `[1, C, H, W]`), as rows `[P, out]` in the order given: each pixel's k×k window is
    /// gathered as rows (zero rows past the border, the padding) and multiplied by the kernel
    /// laid out as `[out, k·k·C]`. The same sums as [`Conv::forward`] in another order; what a
    /// caller saves is the pixels it does not ask for.
    pub fn forward_at(
        &self,
        tape: &mut Tape,
        w: &Weights,
        x: Var,
        pixels: &[u32],
    ) -> Result<Var, Error> {
        const OP: &str = "conv_at";
        let shape = tape.get(x, OP)?.shape().to_vec();
        let (cw, cb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        let w_shape = tape.get(cw, OP)?.shape().to_vec();
        let (&[1, c, h, width], &[out, _, k, _]) = (&shape[..], &w_shape[..]) else {
            return Err(Error::Shape {
                op: OP,
                detail: format!("x {shape:?} must be [1, C, H, W], weight {w_shape:?}"),
            });
        };
        if self.geometry.stride != 1 || self.geometry.dilation != 1 {
            return Err(Error::Invalid {
                op: OP,
                detail: format!("only stride-1 convolutions, not {:?}", self.geometry),
            });
        }
        let hw = h * width;
        if let Some(bad) = pixels.iter().find(|&&p| p as usize >= hw) {
            return Err(Error::Index {
                op: OP,
                detail: format!("pixel {bad} of a {h}×{width} map"),
            });
        }
        let pad = self.geometry.padding as isize;
        let inside = |v: isize, n: usize| (0..n as isize).contains(&v);
        let windows: Vec<u32> = pixels
            .iter()
            .flat_map(|&p| {
                let (row, col) = ((p as usize / width) as isize, (p as usize % width) as isize);
                (0..k as isize).flat_map(move |i| {
                    (0..k as isize).map(move |j| {
                        let (r, q) = (row + i - pad, col + j - pad);
                        if inside(r, h) && inside(q, width) {
                            (r as usize * width + q as usize) as u32
                        } else {
                            hw as u32
                        }
                    })
                })
            })
            .collect();
        let flat = tape.reshape(x, &[c, hw])?;
        let gathered = tape.gather_columns(flat, windows)?;
        free(tape, &[flat]);
        let taps = tape.reshape(gathered, &[pixels.len(), k * k * c])?;
        let kernel = tape.permute(cw, &[0, 2, 3, 1])?;
        let kernel = tape.reshape(kernel, &[out, k * k * c])?;
        let y = tape.linear(taps, kernel, Some(cb))?;
        free(tape, &[gathered, taps]);
        Ok(y)
    }

    /// This 1×1 convolution on features laid out as rows `[P, C]` (one pixel per row): `[P, out]`.
    pub fn forward_rows(&self, tape: &mut Tape, w: &Weights, rows: Var) -> Result<Var, Error> {
        let (cw, cb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        let w_shape = tape.get(cw, "conv_rows")?.shape().to_vec();
        let [out, c, 1, 1] = w_shape[..] else {
            return Err(Error::Shape {
                op: "conv_rows",
                detail: format!("weight {w_shape:?} is not a 1×1 kernel"),
            });
        };
        let kernel = tape.reshape(cw, &[out, c])?;
        tape.linear(rows, kernel, Some(cb))
    }
}

/// A linear map with bias, `weight` `[out, in]`.
#[derive(Clone, Debug)]
pub struct Linear {
    w: ParamId,
    b: ParamId,
}

impl Linear {
    pub fn new(b: &mut Builder, cin: usize, cout: usize) -> Linear {
        let bound = 1.0 / (cin as f32).sqrt();
        Linear {
            w: b.uniform("weight", &[cout, cin], bound),
            b: b.uniform("bias", &[cout], bound),
        }
    }

    pub fn forward(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let (lw, lb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        tape.linear(x, lw, Some(lb))
    }
}

/// GroupNorm with affine `weight` (ones) and `bias` (zeros), groups by [`group_count`].
#[derive(Clone, Debug)]
pub struct GroupNorm {
    w: ParamId,
    b: ParamId,
    groups: usize,
}

impl GroupNorm {
    pub fn new(b: &mut Builder, channels: usize) -> GroupNorm {
        GroupNorm {
            w: b.filled("weight", &[channels], 1.0),
            b: b.filled("bias", &[channels], 0.0),
            groups: group_count(channels),
        }
    }

    /// On an image `[1, C, H, W]`.
    pub fn forward(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let (gw, gb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        tape.group_norm(x, self.groups, gw, gb, NORM_EPS)
    }

    /// On point features `[N, C]`: statistics over all points × the group's channels.
    pub fn forward_points(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let (gw, gb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        tape.group_norm_points(x, self.groups, gw, gb, NORM_EPS)
    }

    /// [`GroupNorm::forward`] then LeakyReLU, as one op.
    pub fn forward_leaky(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let (gw, gb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        tape.group_norm_leaky_relu(x, self.groups, gw, gb, NORM_EPS, LEAKY_SLOPE)
    }

    /// [`GroupNorm::forward_points`] then LeakyReLU, as one op.
    pub fn forward_points_leaky(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let (gw, gb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        tape.group_norm_points_leaky_relu(x, self.groups, gw, gb, NORM_EPS, LEAKY_SLOPE)
    }

    /// LeakyReLU([`GroupNorm::forward`] + `residual`), a residual block's tail, as one op.
    pub fn forward_add_leaky(
        &self,
        tape: &mut Tape,
        w: &Weights,
        x: Var,
        residual: Var,
    ) -> Result<Var, Error> {
        let (gw, gb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        tape.group_norm_add_leaky_relu(x, self.groups, gw, gb, NORM_EPS, residual, LEAKY_SLOPE)
    }

    /// LeakyReLU([`GroupNorm::forward_points`] + `residual`), as one op.
    pub fn forward_points_add_leaky(
        &self,
        tape: &mut Tape,
        w: &Weights,
        x: Var,
        residual: Var,
    ) -> Result<Var, Error> {
        let (gw, gb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        let slope = LEAKY_SLOPE;
        tape.group_norm_points_add_leaky_relu(x, self.groups, gw, gb, NORM_EPS, residual, slope)
    }
}

/// `conv` → `norm` → optional LeakyReLU (vision3d's ConvBlock: `name.conv.*`, `name.norm.*`).
#[derive(Clone, Debug)]
pub struct ConvGn {
    conv: Conv,
    norm: GroupNorm,
    act: bool,
}

impl ConvGn {
    pub fn new(
        b: &mut Builder,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        act: bool,
    ) -> ConvGn {
        ConvGn {
            conv: Conv::new(&mut b.scope("conv"), cin, cout, k, stride),
            norm: GroupNorm::new(&mut b.scope("norm"), cout),
            act,
        }
    }

    pub fn forward(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let c = self.conv.forward(tape, w, x)?;
        let y = if self.act {
            self.norm.forward_leaky(tape, w, c)?
        } else {
            self.norm.forward(tape, w, c)?
        };
        free(tape, &[c]);
        Ok(y)
    }

    /// `conv` → `norm` → + `residual` → LeakyReLU (the activation after the sum, whatever
    /// `act` says), the norm, sum and activation as one op.
    pub fn forward_add_leaky(
        &self,
        tape: &mut Tape,
        w: &Weights,
        x: Var,
        residual: Var,
    ) -> Result<Var, Error> {
        let c = self.conv.forward(tape, w, x)?;
        let y = self.norm.forward_add_leaky(tape, w, c, residual)?;
        free(tape, &[c]);
        Ok(y)
    }
}

/// ResNet BasicBlock: 3×3 (stride s) → GN → LReLU → 3×3 → GN, plus the identity or, when
/// strided, a 3×3 stride-s projection with GN (`identity.*`); LReLU of the sum.
#[derive(Clone, Debug)]
pub struct BasicBlock {
    conv1: ConvGn,
    conv2: ConvGn,
    shortcut: Option<ConvGn>,
}

impl BasicBlock {
    pub fn new(b: &mut Builder, cin: usize, cout: usize, stride: usize) -> BasicBlock {
        let conv1 = ConvGn::new(&mut b.scope("conv1"), cin, cout, 3, stride, true);
        let conv2 = ConvGn::new(&mut b.scope("conv2"), cout, cout, 3, 1, false);
        let shortcut = (stride != 1 || cin != cout)
            .then(|| ConvGn::new(&mut b.scope("identity"), cin, cout, 3, stride, false));
        BasicBlock {
            conv1,
            conv2,
            shortcut,
        }
    }

    pub fn forward(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let r1 = self.conv1.forward(tape, w, x)?;
        let s = match &self.shortcut {
            Some(proj) => proj.forward(tape, w, x)?,
            None => x,
        };
        let out = self.conv2.forward_add_leaky(tape, w, r1, s)?;
        free(tape, &[r1]);
        if s != x {
            free(tape, &[s]);
        }
        Ok(out)
    }
}

/// vision3d's UnaryBlock on points: Linear (`mlp.*`) → GroupNorm (`norm.norm.*`) → optional
/// LeakyReLU.
#[derive(Clone, Debug)]
pub struct Unary {
    mlp: Linear,
    norm: GroupNorm,
    act: bool,
}

impl Unary {
    pub fn new(b: &mut Builder, cin: usize, cout: usize, act: bool) -> Unary {
        Unary {
            mlp: Linear::new(&mut b.scope("mlp"), cin, cout),
            norm: GroupNorm::new(&mut b.scope("norm").scope("norm"), cout),
            act,
        }
    }

    pub fn forward(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let y = self.mlp.forward(tape, w, x)?;
        let n = if self.act {
            self.norm.forward_points_leaky(tape, w, y)?
        } else {
            self.norm.forward_points(tape, w, y)?
        };
        free(tape, &[y]);
        Ok(n)
    }

    /// `mlp` → `norm` → + `residual` → LeakyReLU (whatever `act` says), the norm, sum and
    /// activation as one op.
    pub fn forward_add_leaky(
        &self,
        tape: &mut Tape,
        w: &Weights,
        x: Var,
        residual: Var,
    ) -> Result<Var, Error> {
        let y = self.mlp.forward(tape, w, x)?;
        let n = self.norm.forward_points_add_leaky(tape, w, y, residual)?;
        free(tape, &[y]);
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::{group_count, Builder, Conv, Weights};
    use crate::rng::SplitMix64;
    use autodiff::{Tape, Tensor};

    /// `forward_at` then `forward_rows` against the whole convolutions read at the same pixels
    /// (corners, edges, a pixel twice): the values, and the gradients of a weighted sum over
    /// those pixels for every parameter and for the input.
    #[test]
    fn convolution_at_pixels_equals_the_whole_convolution() {
        let mut weights = Weights::default();
        let mut rng = SplitMix64::new(3);
        let (conv, proj) = {
            let mut b = Builder::new(&mut weights, &mut rng);
            (
                Conv::new(&mut b.scope("a"), 5, 7, 3, 1),
                Conv::new(&mut b.scope("b"), 7, 4, 1, 1),
            )
        };
        let (h, w) = (6, 9);
        let x: Vec<f32> = (0..5 * h * w)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
            .collect();
        let pixels = [0u32, 8, 9, 27, 53, 17, 17, 44];
        let u: Vec<f32> = (0..pixels.len() * 4)
            .map(|i| ((i * 13 % 11) as f32 - 5.0) / 3.0)
            .collect();
        let run = |at: bool| {
            let mut tape = Tape::new();
            let xv = tape.input(Tensor::new(&[1, 5, h, w], x.clone()).unwrap());
            let rows = if at {
                let b = conv.forward_at(&mut tape, &weights, xv, &pixels).unwrap();
                proj.forward_rows(&mut tape, &weights, b).unwrap()
            } else {
                let b = conv.forward(&mut tape, &weights, xv).unwrap();
                let f = proj.forward(&mut tape, &weights, b).unwrap();
                let f = tape.reshape(f, &[4, h * w]).unwrap();
                let f = tape.transpose(f, 0, 1).unwrap();
                tape.index_select(f, &pixels[..]).unwrap()
            };
            let values = tape.value(rows).data().to_vec();
            let uv = tape.constant(Tensor::new(&[pixels.len(), 4], u.clone()).unwrap());
            let p = tape.mul(rows, uv).unwrap();
            let loss = tape.sum(p, &[], false).unwrap();
            let mut store = weights.params.clone();
            let grads = tape.backward(loss, &mut store).unwrap();
            let mut all = vec![values, grads.wrt(xv).unwrap().data().to_vec()];
            all.extend(store.ids().map(|id| store.grad(id).data().to_vec()));
            all
        };
        let (got, want) = (run(true), run(false));
        assert_eq!(got.len(), 2 + 4, "values, input gradient, four parameters");
        for (k, (g, e)) in got.iter().zip(&want).enumerate() {
            // The same sums in another order: float32 round-off of values about 1–10.
            let scale = e.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            for (a, b) in g.iter().zip(e) {
                assert!((a - b).abs() <= 1e-5 * scale, "array {k}: {a} vs {b}");
            }
        }
        let mut tape = Tape::new();
        let xv = tape.input(Tensor::new(&[1, 5, h, w], x.clone()).unwrap());
        assert!(conv.forward_at(&mut tape, &weights, xv, &[54]).is_err());
        assert!(
            conv.forward_rows(&mut tape, &weights, xv).is_err(),
            "not a 1×1 kernel"
        );
    }

    #[test]
    fn group_rule_of_the_reference() {
        for (c, g) in [
            (32, 4),
            (64, 8),
            (128, 16),
            (256, 32),
            (512, 32),
            (1024, 32),
            (16, 2),
            (48, 4),
        ] {
            assert_eq!(group_count(c), g, "C = {c}");
        }
        assert_eq!(group_count(8), 1);
    }
}
