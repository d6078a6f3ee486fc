//! Every input and output of the network on one pair as named `.npy` arrays (`matr features`),
//! so anyone can hold matr against another implementation: the names are those the reference
//! scripts read (README, "`matr features` output").

use super::input::Prepared;
use super::network::{forward_eval, forward_train, FineMap};
use super::{npz, Model, ModelError};
use crate::geometry::Rigid;
use autodiff::{Tape, Tensor};

/// The arrays of one pair and what they hold.
pub struct Dump {
    /// `.npy` members in order (for [`npz::write`]).
    pub arrays: Vec<(String, Vec<u8>)>,
    pub coarse_pairs: usize,
    pub correspondences: usize,
    /// With a pose and a depth map: the coarse and fine losses, `None` inside when a circle loss
    /// has no row or column with both a positive and a negative.
    pub losses: Option<Option<(f32, f32)>>,
}

/// Members of the output archive, in order.
#[derive(Default)]
struct Archive(Vec<(String, Vec<u8>)>);

impl Archive {
    fn floats(&mut self, name: &str, shape: &[usize], data: &[f32]) {
        self.0
            .push((name.to_string(), npz::npy(shape, data.iter().copied())));
    }

    fn tensor(&mut self, name: &str, t: &Tensor) {
        self.floats(name, t.shape(), t.data());
    }

    fn ints(&mut self, name: &str, shape: &[usize], data: impl Iterator<Item = i64>) {
        self.0.push((name.to_string(), npz::npy(shape, data)));
    }

    fn points(&mut self, name: &str, p: &[[f32; 3]]) {
        self.floats(name, &[p.len(), 3], &p.concat());
    }
}

/// The inputs `prepared` (with the neighbour `limits` it was built with), the features, the
/// matches, and with the ground truth `pose` the overlaps and both losses (their pairs drawn by
/// `seed`).
pub fn pair_arrays(
    model: &Model,
    prepared: &Prepared,
    limits: &[usize],
    pose: Option<Rigid>,
    seed: u64,
) -> Result<Dump, ModelError> {
    let transform = pose.map(|t| t.to_f32_row_major());
    let pair = prepared.pair(transform);
    let (h, w) = (model.preset.image.height, model.preset.image.width);
    let mut out = Archive::default();
    out.floats("image", &[h, w], &prepared.image.grey);
    if let Some(d) = &prepared.image.depth_mm {
        out.floats("depth", &[h, w], d);
    }
    out.floats("intrinsics", &[4], &prepared.image.intrinsics);
    if let Some(t) = &transform {
        out.floats("transform", &[4, 4], t);
    }
    out.ints("limits", &[4], limits.iter().map(|&l| l as i64));
    let g = &prepared.graph;
    for (l, p) in g.points.iter().enumerate() {
        out.points(&format!("points_{l}"), p);
    }
    for (kind, tables) in [
        ("neighbors", &g.neighbors),
        ("subsampling", &g.subsampling),
        ("upsampling", &g.upsampling),
    ] {
        for (l, (table, width)) in tables.iter().enumerate() {
            let rows = table.len().checked_div(*width).unwrap_or(0);
            out.ints(
                &format!("{kind}_{l}"),
                &[rows, *width],
                table.iter().map(|&i| i as i64),
            );
        }
    }

    let mut tape = Tape::inference();
    let eval = forward_eval(&mut tape, model, &pair, FineMap::Full)?;
    let f = &eval.features;
    let named = f.named();
    for (name, v) in &named {
        out.tensor(
            name,
            tape.get(*v, "model::dump").map_err(ModelError::Engine)?,
        );
    }
    let pp = &f.point_patches;
    out.ints(
        "point_patches",
        &[pp.num_nodes, pp.width],
        pp.indices.iter().map(|&i| i as i64),
    );
    if let Some(ov) = &eval.overlaps {
        out.ints(
            "overlap_nodes",
            &[ov.len(), 2],
            ov.iter()
                .flat_map(|o| [o.image_node as i64, o.point_node as i64]),
        );
        let ratios: Vec<f32> = ov
            .iter()
            .flat_map(|o| [o.ratio_image, o.ratio_points])
            .collect();
        out.floats("overlap_ratios", &[ov.len(), 2], &ratios);
    }
    let c = &eval.coarse;
    out.ints(
        "coarse_nodes",
        &[c.len(), 2],
        c.iter()
            .flat_map(|p| [p.image_node as i64, p.point_node as i64]),
    );
    out.floats(
        "coarse_distances",
        &[c.len()],
        &c.iter().map(|p| p.distance).collect::<Vec<_>>(),
    );
    let m = &eval.correspondences;
    out.ints(
        "fine_pixels",
        &[m.len(), 2],
        m.iter()
            .flat_map(|c| [c.pixel[0] as i64, c.pixel[1] as i64]),
    );
    out.ints("fine_points", &[m.len()], m.iter().map(|c| c.point as i64));
    out.floats(
        "fine_scores",
        &[m.len()],
        &m.iter().map(|c| c.score).collect::<Vec<_>>(),
    );
    out.points(
        "fine_pixel_points",
        &m.iter().map(|c| c.pixel_point).collect::<Vec<_>>(),
    );
    out.points(
        "fine_cloud_points",
        &m.iter().map(|c| c.cloud_point).collect::<Vec<_>>(),
    );
    let (coarse_pairs, correspondences) = (c.len(), m.len());
    drop(tape);

    let mut losses = None;
    if let (Some(t), true) = (pose, prepared.image.depth_mm.is_some()) {
        // Both losses on a training tape, with ground-truth pairs at the network's input size.
        let mut rng = crate::rng::SplitMix64::new(seed);
        let samples = prepared.fine_samples(&model.preset, &t, &mut rng)?;
        out.ints(
            "loss_samples",
            &[samples.len(), 2],
            samples.iter().flat_map(|s| [s.0 as i64, s.1 as i64]),
        );
        let mut tape = Tape::new();
        losses = Some(
            forward_train(&mut tape, model, &pair, &samples)?.map(|step| {
                out.floats("coarse_loss", &[1], &[step.coarse]);
                out.floats("fine_loss", &[1], &[step.fine]);
                (step.coarse, step.fine)
            }),
        );
    }
    Ok(Dump {
        arrays: out.0,
        coarse_pairs,
        correspondences,
        losses,
    })
}
