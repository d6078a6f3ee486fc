//! `matr pnp` (see docs/commands.md): PnP-RANSAC on an (M, 5) correspondence array
//! (row, col, x, y, z; float64 or float32), printing
//! `{"transform": 4×4 row-major or null, "inliers": n, "iterations": k}`.

use super::{CliError, PnpMode};
use crate::pnp::{solve_pnp_ransac, RansacParams};
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
// Values may start with `-`, so `--threshold -1` meets the range check instead of
// clap taking it for a flag (see the module doc of `cli`).
#[command(allow_hyphen_values = true)]
pub struct PnpArgs {
    /// (M, 5) .npy array, float64 or float32: row, col, x, y, z (x, y, z in the fragment frame).
    #[arg(long)]
    correspondences: PathBuf,
    /// Camera intrinsics "fx,fy,cx,cy" in pixels.
    #[arg(long)]
    intrinsics: String,
    /// Inlier threshold on the reprojection distance, pixels.
    #[arg(long, value_name = "PX", default_value_t = 8.0)]
    threshold: f64,
    /// Maximum number of RANSAC samples.
    #[arg(long, value_name = "N", default_value_t = 50_000)]
    iterations: usize,
    /// Seed of the sampler.
    #[arg(long, value_name = "S", default_value_t = 0)]
    seed: u64,
    /// `lo` (LO-RANSAC, default) or `reference` (OpenCV solvePnPRansac semantics,
    /// docs/method/11-evaluation.md §11.2).
    #[arg(long, value_enum, default_value_t = PnpMode::Lo)]
    mode: PnpMode,
}

pub fn run(args: &PnpArgs) -> Result<(), CliError> {
    let k = super::parse_intrinsics(&args.intrinsics)?;
    // Checked here, not left to the solver, so the message names the flag.
    if !(args.threshold.is_finite() && args.threshold > 0.0) {
        return Err(format!(
            "--threshold {}: must be a finite number > 0",
            args.threshold
        )
        .into());
    }
    if args.iterations == 0 {
        return Err("--iterations 0: at least one sample is needed".into());
    }
    let (points, pixels) = read_correspondences(&args.correspondences)?;
    let params = RansacParams {
        threshold_px: args.threshold,
        max_iterations: args.iterations,
        ..args.mode.params(args.seed)
    };
    // The input was checked above (flags) and by the reader (file), so an error left here is
    // the solver's own and names neither.
    let outcome = solve_pnp_ransac(&points, &pixels, &k, &params)?;
    // A struct, not json!{}, so that the keys keep the contract's order.
    let json = serde_json::to_string(&PnpOutput {
        transform: outcome.transform().map(|t| t.to_rows()),
        inliers: outcome.inlier_count(),
        iterations: outcome.iterations(),
    })?;
    println!("{json}");
    Ok(())
}

#[derive(serde::Serialize)]
struct PnpOutput {
    transform: Option<[[f64; 4]; 4]>,
    inliers: usize,
    iterations: usize,
}

/// 3D points and their (row, col) pixels.
type Correspondences = (Vec<Vector3<f64>>, Vec<[f64; 2]>);

/// Reads the (M, 5) array; every problem is reported with the file name.
fn read_correspondences(path: &Path) -> Result<Correspondences, CliError> {
    let fail = |what: String| -> CliError { format!("{}: {what}", path.display()).into() };
    let bytes = std::fs::read(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    let npy =
        npyz::NpyFile::new(&bytes[..]).map_err(|e| fail(format!("not a valid .npy file: {e}")))?;
    let shape = npy.shape().to_vec();
    if shape.len() != 2 || shape[1] != 5 {
        return Err(fail(format!("expected shape (M, 5), got {shape:?}")));
    }
    if npy.order() != npyz::Order::C {
        return Err(fail("Fortran-ordered arrays are not supported".into()));
    }
    let descr = npy.dtype().descr();
    let values: Vec<f64> = match &npy.dtype() {
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 8 => {
            npy.into_vec::<f64>()
                .map_err(|e| fail(format!("cannot read data: {e}")))?
        }
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4 => {
            npy.into_vec::<f32>()
                .map_err(|e| fail(format!("cannot read data: {e}")))?
                .into_iter()
                .map(f64::from)
                .collect()
        }
        _ => {
            return Err(fail(format!(
                "expected float64 or float32, got dtype {descr}"
            )))
        }
    };
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(fail(format!("row {} holds a NaN or infinite value", i / 5)));
    }
    let rows = values.chunks_exact(5);
    let pixels = rows.clone().map(|r| [r[0], r[1]]).collect();
    let points = rows.map(|r| Vector3::new(r[2], r[3], r[4])).collect();
    Ok((points, pixels))
}
