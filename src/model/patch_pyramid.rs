//! The multi-scale 2D patch pyramid (docs/method/05-patch-pyramid.md): the fused image tokens
//! as a `[1, d, gh, gw]` map, two stride-2 BasicBlocks for the coarser levels, a 1×1 head per
//! level, and the three levels flattened row-major and concatenated (finest first), then
//! L2-normalised: the image node features.

use super::layers::{BasicBlock, Conv};
use super::preset::Preset;
use super::weights::{Builder, Weights};
use autodiff::{Error, Tape, Var};

#[derive(Clone, Debug)]
pub struct PatchPyramid {
    latents: [Conv; 3],
    downsamples: [BasicBlock; 2],
    grid: [usize; 2],
}

impl PatchPyramid {
    pub fn new(b: &mut Builder, preset: &Preset) -> Self {
        let d = preset.transformer.output_dim;
        PatchPyramid {
            latents: [1, 2, 3].map(|i| Conv::new(&mut b.scope(&format!("latent_{i}")), d, d, 1, 1)),
            downsamples: [1, 2]
                .map(|i| BasicBlock::new(&mut b.scope(&format!("downsample{i}")), d, d, 2)),
            grid: preset.image.coarse_grid,
        }
    }

    /// Number of image nodes over the three levels (1008 for a 24×32 grid).
    pub fn num_nodes(&self) -> usize {
        let [h, w] = self.grid;
        h * w + (h / 2) * (w / 2) + (h / 4) * (w / 4)
    }

    /// `tokens` `[gh·gw, d]` → unit node features `[num_nodes, d]`.
    pub fn forward(&self, tape: &mut Tape, w: &Weights, tokens: Var) -> Result<Var, Error> {
        let [gh, gw] = self.grid;
        let d = tape.get(tokens, "patch_pyramid")?.shape()[1];
        let map = tape.transpose(tokens, 0, 1)?;
        let s1 = tape.reshape(map, &[1, d, gh, gw])?;
        let s2 = self.downsamples[0].forward(tape, w, s1)?;
        let s3 = self.downsamples[1].forward(tape, w, s2)?;
        let mut levels = Vec::with_capacity(3);
        for (head, s) in self.latents.iter().zip([s1, s2, s3]) {
            let y = head.forward(tape, w, s)?;
            let n = tape.get(y, "patch_pyramid")?.numel() / d;
            let y = tape.reshape(y, &[d, n])?;
            levels.push(tape.transpose(y, 0, 1)?);
        }
        let nodes = tape.concat(&levels, 0)?;
        tape.l2_normalize(nodes, 1, 1e-12)
    }
}
