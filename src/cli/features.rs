//! `matr features`: runs the network on one pair and writes one `.npz` with the exact inputs it
//! saw and every output, so anyone can hold matr against another implementation. The arrays are
//! listed in the README ("`matr features` output").

use super::CliError;
use crate::data::sequence::read_pose_txt;
use crate::model::input::prepare;
use crate::model::network::{forward_eval, forward_train, FineMap};
use crate::model::npz;
use autodiff::{Tape, Tensor};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct FeaturesArgs {
    /// A weights file (.npz); its own preset unless --preset is given.
    #[arg(long)]
    pub weights: PathBuf,
    /// A built-in preset or a preset file (needed for weights without `matr_config`).
    #[arg(long)]
    pub preset: Option<String>,
    /// The image (PNG or JPEG, any colour type); resized to the preset's size when it differs.
    #[arg(long)]
    pub image: PathBuf,
    /// Its depth (16-bit PNG, mm, same size). Without it every image patch counts as valid for
    /// matching (the reference always masks patches by depth) and no overlaps or losses exist.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// The point cloud (.ply, .npy or .pcd), metres.
    #[arg(long)]
    pub cloud: PathBuf,
    /// Intrinsics of the image as given, "fx,fy,cx,cy" (scaled with any resize).
    #[arg(long)]
    pub intrinsics: String,
    /// Ground truth cloud → camera, a 4×4 text matrix: adds overlaps and both losses.
    #[arg(long)]
    pub pose: Option<PathBuf>,
    /// Neighbour limits "a,b,c,d" (for weights without calibrated ones; default: the weights',
    /// else the preset's).
    #[arg(long)]
    pub limits: Option<String>,
    /// Seed of the fine loss's sampling of ground-truth pairs.
    #[arg(long, default_value_t = 7351)]
    pub seed: u64,
    /// Output `.npz` (written atomically).
    #[arg(long)]
    pub out: PathBuf,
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

fn parse_limits(text: &str) -> Result<Vec<usize>, CliError> {
    let bad = || format!("--limits {text:?}: expected four positive integers a,b,c,d");
    let v: Vec<usize> = text
        .split(',')
        .map(|s| s.trim().parse())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    if v.len() != 4 || v.contains(&0) {
        return Err(bad().into());
    }
    Ok(v)
}

pub fn run(args: &FeaturesArgs) -> Result<(), CliError> {
    let k = super::parse_intrinsics(&args.intrinsics)?;
    let limits = args.limits.as_deref().map(parse_limits).transpose()?;
    let model = super::load_model(&args.weights, args.preset.as_deref())?;
    let limits = limits.unwrap_or_else(|| model.limits().to_vec());
    let super::PairFiles {
        image,
        depth,
        cloud,
    } = super::read_pair(
        &model.preset,
        &args.image,
        args.depth.as_deref(),
        &args.cloud,
        &k,
    )?;
    let pose = args
        .pose
        .as_ref()
        .map(|p| read_pose_txt(p).map_err(|e| e.to_string()))
        .transpose()?;
    let prepared = prepare(&model.preset, &image, depth.as_ref(), &k, &cloud, &limits)
        .map_err(|e| format!("{}: {e}", args.image.display()))?;
    if let Some((from, to)) = prepared.image.resized {
        eprintln!(
            "resized the image from {}×{} to the preset's {}×{} (intrinsics scaled to {:?})",
            from.0, from.1, to.0, to.1, prepared.image.intrinsics
        );
    }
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
    let eval = forward_eval(&mut tape, &model, &pair, FineMap::Full)?;
    let f = &eval.features;
    let named = f.named();
    for (name, v) in &named {
        out.tensor(
            name,
            tape.get(*v, "matr features").map_err(|e| e.to_string())?,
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
    eprintln!("{} coarse pairs, {} fine correspondences", c.len(), m.len());
    drop(tape);

    if let (Some(t), true) = (pose, prepared.image.depth_mm.is_some()) {
        // Both losses on a training tape, with ground-truth pairs at the network's input size.
        let mut rng = crate::rng::SplitMix64::new(args.seed);
        let samples = prepared.fine_samples(&model.preset, &t, &mut rng)?;
        out.ints(
            "loss_samples",
            &[samples.len(), 2],
            samples.iter().flat_map(|s| [s.0 as i64, s.1 as i64]),
        );
        let mut tape = Tape::new();
        match forward_train(&mut tape, &model, &pair, &samples)? {
            Some(step) => {
                out.floats("coarse_loss", &[1], &[step.coarse]);
                out.floats("fine_loss", &[1], &[step.fine]);
                eprintln!("coarse loss {:.6}, fine loss {:.6}", step.coarse, step.fine);
            }
            None => eprintln!(
                "no loss: a circle loss has no row or column with both a positive and a negative"
            ),
        }
    }
    npz::write(&args.out, &out.0)?;
    eprintln!("wrote {} arrays to {}", out.0.len(), args.out.display());
    Ok(())
}
