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
        let y = self.norm.forward(tape, w, c)?;
        free(tape, &[c]);
        if self.act {
            let a = tape.leaky_relu(y, LEAKY_SLOPE)?;
            free(tape, &[y]);
            Ok(a)
        } else {
            Ok(y)
        }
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
        let r = self.conv2.forward(tape, w, r1)?;
        free(tape, &[r1]);
        let s = match &self.shortcut {
            Some(proj) => proj.forward(tape, w, x)?,
            None => x,
        };
        let y = tape.add(r, s)?;
        free(tape, &[r]);
        if s != x {
            free(tape, &[s]);
        }
        let out = tape.leaky_relu(y, LEAKY_SLOPE)?;
        free(tape, &[y]);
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
        let y = self.norm.forward_points(tape, w, y)?;
        if self.act {
            tape.leaky_relu(y, LEAKY_SLOPE)
        } else {
            Ok(y)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::group_count;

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
