//! The point backbone, KPFCNN (docs/method/03-point-backbone.md §3.5): a 4-stage KPConv encoder
//! on the graph pyramid that `geometry::build_pyramid` makes, and a decoder that interpolates
//! each stage's features one level down (inverse-squared-distance weights over all coarse
//! neighbours within 2r) and fuses them with the skip. Input features: a column of ones. Outputs:
//! the stage features S1..S4 (`[N_l, 2^(l+1)·init]`) and the fine features F_pcd `[N_0, out]`.

use super::kpconv::{KpConvBlock, KpResidualBlock, Neighborhood};
use super::layers::{free, Linear, Unary};
use super::preset::Preset;
use super::weights::{Builder, Weights};
use crate::geometry::{NeighborTable, Pyramid};
use autodiff::{Error, Tape, Tensor, Var};
use std::sync::Arc;

/// The pyramid in the form the network reads: points per level and shared tables.
#[derive(Clone, Debug)]
pub struct PointGraph {
    pub points: Vec<Vec<[f32; 3]>>,
    /// `(table, width)` of `neighbors[l]`, `subsampling[l]`, `upsampling[l]` (docs §3.1).
    pub neighbors: Vec<(Arc<[u32]>, usize)>,
    pub subsampling: Vec<(Arc<[u32]>, usize)>,
    pub upsampling: Vec<(Arc<[u32]>, usize)>,
}

fn shared(t: &NeighborTable) -> (Arc<[u32]>, usize) {
    (t.indices.as_slice().into(), t.width)
}

impl From<&Pyramid> for PointGraph {
    fn from(p: &Pyramid) -> Self {
        PointGraph {
            points: p.points.clone(),
            neighbors: p.neighbors.iter().map(shared).collect(),
            subsampling: p.subsampling.iter().map(shared).collect(),
            upsampling: p.upsampling.iter().map(shared).collect(),
        }
    }
}

impl PointGraph {
    fn neighborhood<'a>(
        &'a self,
        table: &(Arc<[u32]>, usize),
        q: usize,
        s: usize,
    ) -> Neighborhood<'a> {
        Neighborhood {
            queries: &self.points[q],
            supports: &self.points[s],
            table: table.0.clone(),
            k: table.1,
        }
    }
}

#[derive(Clone, Debug)]
pub struct PointBackbone {
    encoder1_1: KpConvBlock,
    /// encoder1_2, 2_1 … 4_3 in order: (block, query level, strided).
    residuals: Vec<(KpResidualBlock, usize, bool)>,
    decoders: [Unary; 3],
    out_proj: Linear,
}

/// Every named intermediate of one forward pass.
#[derive(Clone, Debug)]
pub struct PointFeatures {
    /// Output of encoder1_1, then of every residual block in order (11 in all).
    pub blocks: Vec<Var>,
    /// Stage outputs S1..S4.
    pub stages: [Var; 4],
    /// decoder3, decoder2, decoder1 outputs.
    pub decoders: [Var; 3],
    pub f_pcd: Var,
}

/// The encoder's outputs ([`PointBackbone::encode`]).
#[derive(Clone, Debug)]
pub struct PointEncoding {
    /// Output of encoder1_1, then of every residual block in order (11 in all).
    pub blocks: Vec<Var>,
    /// Stage outputs S1..S4.
    pub stages: [Var; 4],
}

/// Residual blocks after encoder1_1: (name, query level, strided, input width, output width),
/// widths in multiples of init_dim.
const RESIDUALS: [(&str, usize, bool, usize, usize); 10] = [
    ("encoder1_2", 0, false, 1, 2),
    ("encoder2_1", 1, true, 2, 2),
    ("encoder2_2", 1, false, 2, 4),
    ("encoder2_3", 1, false, 4, 4),
    ("encoder3_1", 2, true, 4, 4),
    ("encoder3_2", 2, false, 4, 8),
    ("encoder3_3", 2, false, 8, 8),
    ("encoder4_1", 3, true, 8, 8),
    ("encoder4_2", 3, false, 8, 16),
    ("encoder4_3", 3, false, 16, 16),
];

impl PointBackbone {
    pub fn new(b: &mut Builder, preset: &Preset) -> PointBackbone {
        let p = &preset.point;
        let init = p.init_dim;
        // A block on level l convolves at the radius and extent of its support level (a
        // strided block reads the finer level l − 1).
        let radius = |level: usize| p.base_voxel * p.radius_factor * (1 << level) as f32;
        let sigma = |level: usize| p.base_voxel * p.sigma_factor * (1 << level) as f32;
        let encoder1_1 = KpConvBlock::new(
            &mut b.scope("encoder1_1"),
            p.input_dim,
            init,
            radius(0),
            sigma(0),
        );
        let residuals = RESIDUALS
            .iter()
            .map(|&(name, level, strided, cin, cout)| {
                let support = if strided { level - 1 } else { level };
                let block = KpResidualBlock::new(
                    &mut b.scope(name),
                    cin * init,
                    cout * init,
                    radius(support),
                    sigma(support),
                    strided,
                );
                (block, level, strided)
            })
            .collect();
        let decoders = [
            Unary::new(&mut b.scope("decoder3"), 24 * init, 8 * init, true),
            Unary::new(&mut b.scope("decoder2"), 12 * init, 4 * init, true),
            Unary::new(&mut b.scope("decoder1"), 6 * init, 2 * init, true),
        ];
        PointBackbone {
            encoder1_1,
            residuals,
            decoders,
            out_proj: Linear::new(&mut b.scope("out_proj"), 2 * init, p.output_dim),
        }
    }

    /// The whole backbone: [`PointBackbone::encode`], then [`PointBackbone::decode`].
    pub fn forward(
        &self,
        tape: &mut Tape,
        w: &Weights,
        graph: &PointGraph,
    ) -> Result<PointFeatures, Error> {
        let PointEncoding { blocks, stages } = self.encode(tape, w, graph)?;
        let (decoders, f_pcd) = self.decode(tape, w, graph, &stages)?;
        Ok(PointFeatures {
            blocks,
            stages,
            decoders,
            f_pcd,
        })
    }

    /// The encoder: every block's output and the stage features S1..S4 (S4 is all the
    /// transformer and coarse matching read).
    pub fn encode(
        &self,
        tape: &mut Tape,
        w: &Weights,
        graph: &PointGraph,
    ) -> Result<PointEncoding, Error> {
        let n0 = graph.points[0].len();
        let ones = tape.constant(Tensor::full(&[n0, 1], 1.0));
        let nb = graph.neighborhood(&graph.neighbors[0], 0, 0);
        let mut x = self.encoder1_1.forward(tape, w, ones, &nb)?;
        let mut blocks = vec![x];
        let mut stages = Vec::with_capacity(4);
        for (i, (block, level, strided)) in self.residuals.iter().enumerate() {
            let nb = if *strided {
                graph.neighborhood(&graph.subsampling[level - 1], *level, level - 1)
            } else {
                graph.neighborhood(&graph.neighbors[*level], *level, *level)
            };
            x = block.forward(tape, w, x, &nb)?;
            blocks.push(x);
            // A stage ends where the next block is strided, or at the last block.
            if self.residuals.get(i + 1).is_none_or(|next| next.2) {
                stages.push(x);
            }
        }
        Ok(PointEncoding {
            blocks,
            stages: stages.try_into().expect("four stages"),
        })
    }

    /// The decoder on the encoder's `stages`: decoder3, decoder2, decoder1 outputs and F_pcd;
    /// `graph` needs its upsampling tables.
    pub fn decode(
        &self,
        tape: &mut Tape,
        w: &Weights,
        graph: &PointGraph,
        stages: &[Var; 4],
    ) -> Result<([Var; 3], Var), Error> {
        if graph.upsampling.len() < self.decoders.len() {
            return Err(Error::Shape {
                op: "point_decoder",
                detail: format!(
                    "{} upsampling tables for {} decoder levels (an encoder-only pyramid)",
                    graph.upsampling.len(),
                    self.decoders.len()
                ),
            });
        }
        let mut up = stages[3];
        let mut decoders = Vec::with_capacity(3);
        for (d, level) in self.decoders.iter().zip([2usize, 1, 0]) {
            let coarse = interpolate(tape, graph, level, up)?;
            let cat = tape.concat(&[coarse, stages[level]], 1)?;
            free(tape, &[coarse]);
            up = d.forward(tape, w, cat)?;
            free(tape, &[cat]);
            decoders.push(up);
        }
        let f_pcd = self.out_proj.forward(tape, w, up)?;
        Ok((decoders.try_into().expect("three decoders"), f_pcd))
    }
}

/// Features of level `level + 1` carried to level `level` through `upsampling[level]`:
/// w_j = 1/(‖q − s_j‖² + 1e-8) over valid entries, normalised by (Σ w_j + 1e-8); a query
/// without coarse neighbours gets zeros.
fn interpolate(
    tape: &mut Tape,
    graph: &PointGraph,
    level: usize,
    coarse: Var,
) -> Result<Var, Error> {
    let (table, k) = &graph.upsampling[level];
    let (queries, supports) = (&graph.points[level], &graph.points[level + 1]);
    let mut weights = vec![0.0f32; queries.len() * k];
    for (q, (row, wrow)) in table
        .chunks_exact(*k)
        .zip(weights.chunks_exact_mut(*k))
        .enumerate()
    {
        let qp = queries[q];
        for (&j, w) in row.iter().zip(wrow.iter_mut()) {
            if let Some(s) = supports.get(j as usize) {
                let d2 = (s[0] - qp[0]).powi(2) + (s[1] - qp[1]).powi(2) + (s[2] - qp[2]).powi(2);
                *w = 1.0 / (d2 + 1e-8);
            }
        }
        let total: f32 = wrow.iter().sum();
        wrow.iter_mut().for_each(|w| *w /= total + 1e-8);
    }
    let weights = Arc::new(Tensor::new(&[queries.len(), *k, 1], weights).expect("M·K weights"));
    let c = tape.get(coarse, "interpolate")?.shape()[1];
    let y = tape.neighbor_sum(coarse, table.clone(), *k, weights)?;
    let out = tape.reshape(y, &[queries.len(), c])?;
    free(tape, &[y]);
    Ok(out)
}
