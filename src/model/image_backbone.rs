//! The image backbone (docs/method/02-image-backbone.md): a ResNet encoder (7×7 stem, two
//! BasicBlocks per stage, strides 2 at E1, E3, E4) and an FPN decoder with align-corners
//! bilinear upsampling. Input: the grey, mean-removed image `[1, 1, H, W]`. Outputs: the coarse
//! map L4 `[1, 4b, H/8, W/8]` and the fine map F_img `[1, out, H, W]` (b = base width), or
//! F_img's rows at chosen pixels only ([`FinePixels`]).

use super::layers::{free, BasicBlock, Conv, ConvGn};
use super::preset::Preset;
use super::weights::{Builder, Weights};
use autodiff::{Error, Tape, Var};

#[derive(Clone, Debug)]
pub struct ImageBackbone {
    encoder1: ConvGn,
    encoder2: [BasicBlock; 2],
    encoder3: [BasicBlock; 2],
    encoder4: [BasicBlock; 2],
    decoder4_1: Conv,
    decoder3_1: Conv,
    decoder3_2: (ConvGn, Conv),
    decoder2_1: Conv,
    decoder2_2: (ConvGn, Conv),
    decoder1_1: Conv,
    decoder1_2: (ConvGn, Conv),
    out_proj: Conv,
}

/// Where the fine head (decoder1's last 3×3 convolution and `out_proj`) is evaluated. It runs
/// at full resolution and carries a sixth (paper-7scenes) to over a quarter (cpu) of the image
/// backbone's MACs, while matching
/// reads only the patches' pixels (a quarter of them) and the fine loss only its sampled pairs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FinePixels<'a> {
    /// Every pixel: F_img `[1, out, H, W]`, as the reference computes it.
    All,
    /// These flat pixels only: F_img as rows `[P, out]`, row i for `pixels[i]`.
    Only(&'a [u32]),
}

/// The named intermediates of one forward pass (for `matr features` and the parity tests).
/// Everything else is freed as soon as it is consumed; these stay.
#[derive(Clone, Copy, Debug)]
pub struct ImageFeatures {
    pub e1: Var,
    pub e2: Var,
    pub e3: Var,
    pub e4: Var,
    /// Coarse output, `[1, 4b, H/8, W/8]`.
    pub l4: Var,
    pub l3: Var,
    pub l2: Var,
    /// Fine output: `[1, out, H, W]` for [`FinePixels::All`], rows `[P, out]` for
    /// [`FinePixels::Only`].
    pub f_img: Var,
}

/// A "ConvGN 3×3 then plain 3×3" decoder pair, `name.0.{conv,norm}.*` and `name.1.conv.*`.
fn decoder_pair(b: &mut Builder, cin: usize, cmid: usize, cout: usize) -> (ConvGn, Conv) {
    (
        ConvGn::new(&mut b.scope("0"), cin, cmid, 3, 1, true),
        Conv::new(&mut b.scope("1").scope("conv"), cmid, cout, 3, 1),
    )
}

impl ImageBackbone {
    /// Declares the parameters under `b`'s scope (`img_backbone.` in the model).
    pub fn new(b: &mut Builder, preset: &Preset) -> ImageBackbone {
        let [c1, c2, c3] = preset.image_stage_channels();
        let cin = preset.image.input_channels;
        let out = preset.image.output_channels;
        let pair = |b: &mut Builder, name: &str, cin, cout, s| -> [BasicBlock; 2] {
            let mut stage = b.scope(name);
            [
                BasicBlock::new(&mut stage.scope("0"), cin, cout, s),
                BasicBlock::new(&mut stage.scope("1"), cout, cout, 1),
            ]
        };
        ImageBackbone {
            encoder1: ConvGn::new(&mut b.scope("encoder1"), cin, c1, 7, 2, true),
            encoder2: pair(b, "encoder2", c1, c1, 1),
            encoder3: pair(b, "encoder3", c1, c2, 2),
            encoder4: pair(b, "encoder4", c2, c3, 2),
            decoder4_1: Conv::new(&mut b.scope("decoder4_1").scope("conv"), c3, c3, 1, 1),
            decoder3_1: Conv::new(&mut b.scope("decoder3_1").scope("conv"), c2, c3, 1, 1),
            decoder3_2: decoder_pair(&mut b.scope("decoder3_2"), c3, c3, c2),
            decoder2_1: Conv::new(&mut b.scope("decoder2_1").scope("conv"), c1, c2, 1, 1),
            decoder2_2: decoder_pair(&mut b.scope("decoder2_2"), c2, c2, c1),
            decoder1_1: Conv::new(&mut b.scope("decoder1_1").scope("conv"), c1, c1, 1, 1),
            decoder1_2: decoder_pair(&mut b.scope("decoder1_2"), c1, c1, c1),
            out_proj: Conv::new(&mut b.scope("out_proj").scope("conv"), c1, out, 1, 1),
        }
    }

    /// `image`: `[1, 1, H, W]` with H, W multiples of 8; F_img at `fine`'s pixels.
    pub fn forward(
        &self,
        tape: &mut Tape,
        w: &Weights,
        image: Var,
        fine: FinePixels,
    ) -> Result<ImageFeatures, Error> {
        let shape = tape.get(image, "image_backbone")?.shape().to_vec();
        let (h, wd) = (shape[2], shape[3]);
        let e1 = self.encoder1.forward(tape, w, image)?;
        let stage = |tape: &mut Tape, blocks: &[BasicBlock; 2], x: Var| -> Result<Var, Error> {
            let mid = blocks[0].forward(tape, w, x)?;
            let out = blocks[1].forward(tape, w, mid)?;
            free(tape, &[mid]);
            Ok(out)
        };
        let e2 = stage(tape, &self.encoder2, e1)?;
        let e3 = stage(tape, &self.encoder3, e2)?;
        let e4 = stage(tape, &self.encoder4, e3)?;
        let l4 = self.decoder4_1.forward(tape, w, e4)?;
        // Each decoder level: up(coarser) + lateral(skip) → ConvGN → plain conv, every
        // intermediate freed as soon as it is consumed.
        let level = |tape: &mut Tape,
                     coarse: Var,
                     skip: Var,
                     lateral: &Conv,
                     pair: &(ConvGn, Conv),
                     size: (usize, usize)|
         -> Result<Var, Error> {
            let up = tape.resize_bilinear(coarse, size.0, size.1)?;
            let lat = lateral.forward(tape, w, skip)?;
            let sum = tape.add(up, lat)?;
            free(tape, &[up, lat]);
            let a = pair.0.forward(tape, w, sum)?;
            free(tape, &[sum]);
            let out = pair.1.forward(tape, w, a)?;
            free(tape, &[a]);
            Ok(out)
        };
        let l3 = level(
            tape,
            l4,
            e3,
            &self.decoder3_1,
            &self.decoder3_2,
            (h / 4, wd / 4),
        )?;
        let l2 = level(
            tape,
            l3,
            e2,
            &self.decoder2_1,
            &self.decoder2_2,
            (h / 2, wd / 2),
        )?;
        // D1: lateral(E1) + L2 at half resolution, then up to full resolution.
        let lateral = self.decoder1_1.forward(tape, w, e1)?;
        let sum = tape.add(lateral, l2)?;
        free(tape, &[lateral]);
        let up = tape.resize_bilinear(sum, h, wd)?;
        free(tape, &[sum]);
        let a = self.decoder1_2.0.forward(tape, w, up)?;
        free(tape, &[up]);
        let f_img = match fine {
            FinePixels::All => {
                let b = self.decoder1_2.1.forward(tape, w, a)?;
                free(tape, &[a]);
                let f = self.out_proj.forward(tape, w, b)?;
                free(tape, &[b]);
                f
            }
            FinePixels::Only(pixels) => {
                let b = self.decoder1_2.1.forward_at(tape, w, a, pixels)?;
                free(tape, &[a]);
                let f = self.out_proj.forward_rows(tape, w, b)?;
                free(tape, &[b]);
                f
            }
        };
        Ok(ImageFeatures {
            e1,
            e2,
            e3,
            e4,
            l4,
            l3,
            l2,
            f_img,
        })
    }
}
