//! `matr info --preset NAME` / `matr info --weights FILE [--preset NAME]`: a model's
//! configuration and its parameters per module and part, ending with `parameters: N`. With
//! `--weights`, the file is first checked against its preset (every name, shape and dtype).

use super::CliError;
use crate::model::{Model, Preset};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// A built-in preset (paper-7scenes, paper-rgbdv2, cpu) or a preset file (.json).
    #[arg(long)]
    pub preset: Option<String>,
    /// A weights file (.npz) to check and describe; its own preset unless --preset is given.
    #[arg(long)]
    pub weights: Option<PathBuf>,
}

pub fn run(args: &InfoArgs) -> Result<(), CliError> {
    let model = match (&args.weights, &args.preset) {
        (Some(path), preset) => super::load_model(path, preset.as_deref())?,
        (None, Some(preset)) => Model::new(&Preset::load(preset)?, 0),
        (None, None) => return Err("matr info needs --preset NAME or --weights FILE".into()),
    };
    print!("{}", describe(&model));
    Ok(())
}

/// The report `matr info` prints.
pub fn describe(model: &Model) -> String {
    let p = &model.preset;
    let mut out = String::new();
    let line = |out: &mut String, s: String| {
        out.push_str(&s);
        out.push('\n');
    };
    line(&mut out, format!("preset: {}", p.name));
    line(
        &mut out,
        format!(
            "image: {}x{}, channels {:?} → L4 {} / F_img {}, coarse grid {}x{}",
            p.image.height,
            p.image.width,
            p.image_stage_channels(),
            p.image_stage_channels()[2],
            p.image.output_channels,
            p.image.coarse_grid[0],
            p.image.coarse_grid[1]
        ),
    );
    line(
        &mut out,
        format!(
            "points: {} stages of {:?} channels, voxel {} m, {} kernel points, F_pcd {}, patches ≤ {} points",
            p.point.num_stages,
            p.point_stage_channels(),
            p.point.base_voxel,
            p.point.kernel_points,
            p.point.output_dim,
            p.point.patch_points
        ),
    );
    line(
        &mut out,
        format!(
            "transformer: {} channels, {} heads, blocks {:?}",
            p.transformer.hidden_dim, p.transformer.num_heads, p.transformer.blocks
        ),
    );
    line(
        &mut out,
        format!(
            "matching: coarse top-{} under {}, ≥ {} pairs; fine top-{} above {}",
            p.matching.coarse_topk,
            p.matching.coarse_threshold,
            p.matching.min_coarse_pairs,
            p.matching.fine_topk,
            p.matching.fine_score_threshold
        ),
    );
    line(
        &mut out,
        match &model.neighbor_limits {
            Some(l) => format!("neighbour limits: {l:?} (calibrated, from the weights)"),
            None => format!(
                "neighbour limits: {:?} (the preset's default)",
                p.default_neighbor_limits
            ),
        },
    );
    line(
        &mut out,
        format!("{:<14} {:<18} {:>12}", "module", "part", "parameters"),
    );
    let table = model.parameter_table();
    for module in crate::model::MODULES {
        let rows: Vec<_> = table.iter().filter(|r| r.0 == module).collect();
        for (_, part, n) in &rows {
            line(&mut out, format!("{module:<14} {part:<18} {n:>12}"));
        }
        let total: usize = rows.iter().map(|r| r.2).sum();
        line(
            &mut out,
            format!("{module:<14} {:<18} {total:>12}", "(total)"),
        );
    }
    line(
        &mut out,
        format!("parameters: {}", model.weights.num_parameters()),
    );
    out
}
