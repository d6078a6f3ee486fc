//! The cross-modal fusion transformer (docs/method/04-transformer.md): image tokens from L4
//! resized to the coarse grid, point tokens from S4, each plus a projected Fourier embedding of
//! its position; post-norm attention layers, one per block and shared by both modalities, on the
//! self/cross schedule (the points attend to the *updated* image tokens); one shared output
//! projection.

use super::layers::{free, Linear, NORM_EPS};
use super::preset::{BlockKind, Preset};
use super::weights::{Builder, Weights};
use autodiff::{Error, ParamId, Tape, Tensor, Var};

/// Frequencies 2^0 … 2^9 of the Fourier embedding.
const FOURIER_BANDS: usize = 10;

/// φ(x) = [x, sin(2^l x), cos(2^l x) for l = 0..9] per row (n + 20n values, no π).
pub fn fourier_embedding(x: &[f32], n: usize) -> Tensor {
    let rows = x.len() / n;
    let dim = n * (1 + 2 * FOURIER_BANDS);
    let mut out = Vec::with_capacity(rows * dim);
    for r in x.chunks_exact(n) {
        out.extend_from_slice(r);
        for l in 0..FOURIER_BANDS {
            let f = (1u32 << l) as f32;
            out.extend(r.iter().map(|&v| (f * v).sin()));
            out.extend(r.iter().map(|&v| (f * v).cos()));
        }
    }
    Tensor::new(&[rows, dim], out).expect("rows × dim values")
}

/// LayerNorm parameters (`weight` ones, `bias` zeros).
#[derive(Clone, Debug)]
struct LayerNorm {
    w: ParamId,
    b: ParamId,
}

impl LayerNorm {
    fn new(b: &mut Builder, c: usize) -> Self {
        LayerNorm {
            w: b.filled("weight", &[c], 1.0),
            b: b.filled("bias", &[c], 0.0),
        }
    }

    fn forward(&self, tape: &mut Tape, w: &Weights, x: Var) -> Result<Var, Error> {
        let (lw, lb) = (tape.param(&w.params, self.w), tape.param(&w.params, self.b));
        tape.layer_norm(x, lw, lb, NORM_EPS)
    }
}

/// One post-norm attention layer (multi-head attention + FFN).
#[derive(Clone, Debug)]
struct AttentionLayer {
    q: Linear,
    k: Linear,
    v: Linear,
    linear: Linear,
    norm1: LayerNorm,
    expand: Linear,
    squeeze: Linear,
    norm2: LayerNorm,
    heads: usize,
}

impl AttentionLayer {
    fn new(b: &mut Builder, d: usize, heads: usize) -> Self {
        let mut att = b.scope("attention");
        let (q, k, v) = {
            let mut inner = att.scope("attention");
            (
                Linear::new(&mut inner.scope("q_token_layer"), d, d),
                Linear::new(&mut inner.scope("k_token_layer"), d, d),
                Linear::new(&mut inner.scope("v_token_layer"), d, d),
            )
        };
        let linear = Linear::new(&mut att.scope("linear"), d, d);
        let norm1 = LayerNorm::new(&mut att.scope("norm"), d);
        let mut out = b.scope("output");
        AttentionLayer {
            q,
            k,
            v,
            linear,
            norm1,
            expand: Linear::new(&mut out.scope("expand"), d, 2 * d),
            squeeze: Linear::new(&mut out.scope("squeeze"), 2 * d, d),
            norm2: LayerNorm::new(&mut out.scope("norm"), d),
            heads,
        }
    }

    /// `x_q` `[Nq, d]` attends to `x_m` `[Nm, d]`.
    fn forward(&self, tape: &mut Tape, w: &Weights, x_q: Var, x_m: Var) -> Result<Var, Error> {
        let dh = tape.get(x_q, "attention")?.shape()[1] / self.heads;
        // 1/√dh on the queries rather than on the [H, nq, nm] scores: the same product, one
        // pass over nq·d values instead of H·nq·nm (exact when dh is a power of 4).
        let q0 = self.q.forward(tape, w, x_q)?;
        let q = tape.scale(q0, 1.0 / (dh as f32).sqrt())?;
        free(tape, &[q0]);
        let k = self.k.forward(tape, w, x_m)?;
        let v = self.v.forward(tape, w, x_m)?;
        // Heads are column slices (channel = head·dh + c); the op keeps only the probabilities.
        let heads = tape.attention(q, k, v, self.heads)?;
        free(tape, &[q, k, v]);
        let o = self.linear.forward(tape, w, heads)?;
        free(tape, &[heads]);
        let s1 = tape.add(o, x_q)?;
        let x1 = self.norm1.forward(tape, w, s1)?;
        free(tape, &[o, s1]);
        let f0 = self.expand.forward(tape, w, x1)?;
        let f1 = tape.relu(f0)?;
        let f = self.squeeze.forward(tape, w, f1)?;
        free(tape, &[f0, f1]);
        let x2 = tape.add(x1, f)?;
        free(tape, &[x1, f]);
        let y = self.norm2.forward(tape, w, x2)?;
        free(tape, &[x2]);
        Ok(y)
    }
}

#[derive(Clone, Debug)]
pub struct FusionTransformer {
    img_emb_proj: Linear,
    pcd_emb_proj: Linear,
    img_in_proj: Linear,
    pcd_in_proj: Linear,
    out_proj: Linear,
    layers: Vec<(AttentionLayer, BlockKind)>,
    grid: [usize; 2],
}

/// The tokens after each block and the projected outputs.
#[derive(Clone, Debug)]
pub struct FusedTokens {
    /// `(image, point)` tokens after each block.
    pub blocks: Vec<(Var, Var)>,
    /// Image tokens `[gh·gw, d]` (row-major over the grid) and point tokens `[N_3, d]`.
    pub image: Var,
    pub points: Var,
}

impl FusionTransformer {
    pub fn new(b: &mut Builder, preset: &Preset) -> Self {
        let t = &preset.transformer;
        let d = t.hidden_dim;
        let img_in = preset.image_stage_channels()[2];
        let pcd_in = *preset.point_stage_channels().last().expect("four stages");
        let img_emb_proj =
            Linear::new(&mut b.scope("img_emb_proj"), 2 * (1 + 2 * FOURIER_BANDS), d);
        let pcd_emb_proj =
            Linear::new(&mut b.scope("pcd_emb_proj"), 3 * (1 + 2 * FOURIER_BANDS), d);
        let img_in_proj = Linear::new(&mut b.scope("img_in_proj"), img_in, d);
        let pcd_in_proj = Linear::new(&mut b.scope("pcd_in_proj"), pcd_in, d);
        let out_proj = Linear::new(&mut b.scope("out_proj"), d, t.output_dim);
        let mut stack = b.scope("transformer");
        let layers = t
            .blocks
            .iter()
            .enumerate()
            .map(|(i, &kind)| {
                (
                    AttentionLayer::new(&mut stack.scope(&i.to_string()), d, t.num_heads),
                    kind,
                )
            })
            .collect();
        FusionTransformer {
            img_emb_proj,
            pcd_emb_proj,
            img_in_proj,
            pcd_in_proj,
            out_proj,
            layers,
            grid: preset.image.coarse_grid,
        }
    }

    /// `l4` `[1, C, h, w]`, `s4` `[N_3, C']`, `points` the N_3 level-3 points (fragment frame):
    /// [`FusionTransformer::image_tokens`], [`FusionTransformer::point_tokens`], then
    /// [`FusionTransformer::fuse`].
    pub fn forward(
        &self,
        tape: &mut Tape,
        w: &Weights,
        l4: Var,
        s4: Var,
        points: &[[f32; 3]],
    ) -> Result<FusedTokens, Error> {
        let image = self.image_tokens(tape, w, l4)?;
        let point = self.point_tokens(tape, w, s4, points)?;
        let (ti, tp) = (
            *image.last().expect("tokens"),
            *point.last().expect("tokens"),
        );
        let mut fused = self.fuse(tape, w, ti, tp)?;
        let leading = image.into_iter().zip(point).skip(1);
        fused.blocks.splice(0..0, leading);
        Ok(fused)
    }

    /// The blocks before the first cross-attention: each side attends to itself only there.
    fn leading(&self) -> usize {
        self.layers
            .iter()
            .take_while(|(_, kind)| *kind == BlockKind::SelfAttention)
            .count()
    }

    /// The image tokens `[gh·gw, d]` of `l4` `[1, C, h, w]` (grid positions embedded), then after
    /// each leading self-attention block: they depend on the image alone.
    pub fn image_tokens(&self, tape: &mut Tape, w: &Weights, l4: Var) -> Result<Vec<Var>, Error> {
        let [gh, gw] = self.grid;
        let c = tape.get(l4, "transformer")?.shape()[1];
        let img = tape.resize_bilinear(l4, gh, gw)?;
        let img = tape.reshape(img, &[c, gh * gw])?;
        let img = tape.transpose(img, 0, 1)?;
        // Grid positions (i/(gh−1), j/(gw−1)), row first; a one-cell axis sits at 0.
        let axis = |i: usize, n: usize| {
            if n > 1 {
                i as f32 / (n - 1) as f32
            } else {
                0.0
            }
        };
        let pix: Vec<f32> = (0..gh * gw)
            .flat_map(|n| [axis(n / gw, gh), axis(n % gw, gw)])
            .collect();
        let img_emb = tape.constant(fourier_embedding(&pix, 2));
        let a = self.img_in_proj.forward(tape, w, img)?;
        let e = self.img_emb_proj.forward(tape, w, img_emb)?;
        let ti = tape.add(a, e)?;
        self.self_blocks(tape, w, ti)
    }

    /// The point tokens `[N_3, d]` of `s4` at the level-3 `points` (centred positions
    /// embedded), then after each leading self-attention block: they depend on the cloud alone.
    pub fn point_tokens(
        &self,
        tape: &mut Tape,
        w: &Weights,
        s4: Var,
        points: &[[f32; 3]],
    ) -> Result<Vec<Var>, Error> {
        let mean = points.iter().fold([0.0f64; 3], |m, p| {
            [m[0] + p[0] as f64, m[1] + p[1] as f64, m[2] + p[2] as f64]
        });
        let count = points.len().max(1) as f64;
        let centred: Vec<f32> = points
            .iter()
            .flat_map(|p| (0..3).map(move |a| (p[a] as f64 - mean[a] / count) as f32))
            .collect();
        let pcd_emb = tape.constant(fourier_embedding(&centred, 3));
        let a = self.pcd_in_proj.forward(tape, w, s4)?;
        let e = self.pcd_emb_proj.forward(tape, w, pcd_emb)?;
        let tp = tape.add(a, e)?;
        self.self_blocks(tape, w, tp)
    }

    /// `tokens`, then after each leading self-attention block.
    fn self_blocks(&self, tape: &mut Tape, w: &Weights, tokens: Var) -> Result<Vec<Var>, Error> {
        let mut out = vec![tokens];
        for (layer, _) in &self.layers[..self.leading()] {
            let x = *out.last().expect("tokens");
            out.push(layer.forward(tape, w, x, x)?);
        }
        Ok(out)
    }

    /// The blocks from the first cross-attention on, on the image tokens `ti` and point tokens
    /// `tp` of [`FusionTransformer::image_tokens`] and [`FusionTransformer::point_tokens`], and
    /// the output projection; `blocks` holds those blocks' tokens.
    pub fn fuse(
        &self,
        tape: &mut Tape,
        w: &Weights,
        ti: Var,
        tp: Var,
    ) -> Result<FusedTokens, Error> {
        let (mut ti, mut tp) = (ti, tp);
        let mut blocks = Vec::with_capacity(self.layers.len());
        for (layer, kind) in &self.layers[self.leading()..] {
            match kind {
                BlockKind::SelfAttention => {
                    ti = layer.forward(tape, w, ti, ti)?;
                    tp = layer.forward(tape, w, tp, tp)?;
                }
                BlockKind::Cross => {
                    ti = layer.forward(tape, w, ti, tp)?;
                    tp = layer.forward(tape, w, tp, ti)?;
                }
            }
            blocks.push((ti, tp));
        }
        let image = self.out_proj.forward(tape, w, ti)?;
        let points = self.out_proj.forward(tape, w, tp)?;
        Ok(FusedTokens {
            blocks,
            image,
            points,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::fourier_embedding;

    #[test]
    fn fourier_layout_raw_then_sin_cos_per_band() {
        let e = fourier_embedding(&[0.5, -1.0], 2);
        assert_eq!(e.shape(), &[1, 42]);
        let d = e.data();
        assert_eq!(&d[..2], &[0.5, -1.0]);
        assert_eq!(d[2], 0.5f32.sin());
        assert_eq!(d[5], (-1.0f32).cos());
        assert_eq!(d[2 + 4 * 9 + 1], (-512.0f32).sin());
    }
}
