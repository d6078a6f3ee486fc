//! `matr calibrate` (docs/verdict.md): fits the verdict's rule ([`crate::eval::verdict::fit`]) on
//! the pairs of `matr eval` output folders whose scenes the weights never saw, and writes a copy
//! of the weights with the rule in their `matr_config` (every other byte unchanged).
//!
//! A pair is fitted on only when its `results.jsonl` line says `"scene_kind": "unseen"` and the
//! weights' own record of their training scenes agrees (a folder evaluated with other weights may
//! say otherwise); weights without that record cannot tell unseen pairs and are refused. stdout
//! gets the fitted rule as one JSON line, stderr the counts and the figures.

use super::CliError;
use crate::eval::metrics::SceneKind;
use crate::eval::verdict::{fit, Labelled, VerdictFeatures};
use crate::model::weights;
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct CalibrateArgs {
    /// A `matr eval` output folder of these weights (repeat for several).
    #[arg(long = "eval", required = true, value_name = "DIR")]
    pub evals: Vec<PathBuf>,
    /// The weights evaluated there (.npz with `matr_config`).
    #[arg(long)]
    pub weights: PathBuf,
    /// Where to write the calibrated copy (atomically; may be --weights itself).
    #[arg(long)]
    pub out: PathBuf,
    /// The precision on the fitted pairs the threshold must keep.
    #[arg(long, value_name = "P", default_value_t = 0.95)]
    pub target_precision: f64,
}

/// What calibrate reads of a `results.jsonl` line (other fields are ignored).
#[derive(serde::Deserialize)]
struct Line {
    id: String,
    scene: String,
    scene_kind: Option<SceneKind>,
    registered: bool,
    verdict_features: Option<VerdictFeatures>,
}

/// What one folder gives: its unseen pairs (with their ids), and the count of the others by
/// scene.
struct EvalPairs {
    unseen: Vec<(String, Labelled)>,
    skipped: BTreeMap<String, usize>,
}

/// The pairs of the `matr eval` folder `dir`, which must be of `preset`.
fn read_eval(dir: &Path, preset: &str, trained: &[String]) -> Result<EvalPairs, CliError> {
    let summary_path = dir.join("summary.json");
    let summary: serde_json::Value = std::fs::read_to_string(&summary_path)
        .map_err(|e| {
            format!(
                "{}: {e} (not a `matr eval` output folder?)",
                summary_path.display()
            )
        })
        .and_then(|t| {
            serde_json::from_str(&t).map_err(|e| format!("{}: {e}", summary_path.display()))
        })?;
    if summary["preset"] != preset {
        return Err(format!(
            "{}: evaluated with preset {}, but the weights are of preset {preset}",
            summary_path.display(),
            summary["preset"]
        )
        .into());
    }
    let path = dir.join("results.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let (mut unseen, mut skipped) = (Vec::new(), BTreeMap::new());
    for (i, raw) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let at = || format!("{} line {}", path.display(), i + 1);
        let line: Line = serde_json::from_str(raw).map_err(|e| format!("{}: {e}", at()))?;
        let Some(features) = line.verdict_features else {
            return Err(format!(
                "{}: no verdict_features (written by an older matr eval: evaluate again)",
                at()
            )
            .into());
        };
        let seen_by_weights = SceneKind::of(&line.scene, Some(trained)) == SceneKind::Seen;
        if line.scene_kind != Some(SceneKind::Unseen) || seen_by_weights {
            *skipped.entry(line.scene).or_insert(0) += 1;
            continue;
        }
        unseen.push((
            line.id,
            Labelled {
                scene: line.scene,
                features,
                registered: line.registered,
            },
        ));
    }
    Ok(EvalPairs { unseen, skipped })
}

pub fn run(args: &CalibrateArgs) -> Result<(), CliError> {
    let p = args.target_precision;
    if !(p > 0.0 && p <= 1.0) {
        return Err(format!("--target-precision {p}: expected a fraction in (0, 1]").into());
    }
    let file = weights::read(&args.weights, None).map_err(|e| match e {
        crate::model::ModelError::NoConfig { path } => format!(
            "{}: no '{}' entry: only weights matr wrote can carry a calibration",
            path.display(),
            weights::CONFIG_ENTRY
        )
        .into(),
        other => CliError::from(other),
    })?;
    let Some(trained) = &file.trained_scenes else {
        return Err(format!(
            "{}: no record of the scenes these weights were trained on, so no pair can be shown \
             unseen: refusing to calibrate (weights from `matr train` carry the record)",
            args.weights.display()
        )
        .into());
    };
    let (mut pairs, mut skipped) = (Vec::new(), BTreeMap::<String, usize>::new());
    let mut ids = HashSet::new();
    for dir in &args.evals {
        let EvalPairs {
            unseen,
            skipped: other,
        } = read_eval(dir, &file.preset.name, trained)?;
        for (id, pair) in unseen {
            if !ids.insert(id.clone()) {
                return Err(format!("{}: pair {id} was already read", dir.display()).into());
            }
            pairs.push(pair);
        }
        for (scene, n) in other {
            *skipped.entry(scene).or_insert(0) += n;
        }
    }
    let skipped_pairs: usize = skipped.values().sum();
    if skipped_pairs > 0 {
        eprintln!(
            "left out {skipped_pairs} pairs of scenes the weights were trained on or that are not \
             marked unseen: {}",
            skipped
                .iter()
                .map(|(s, n)| format!("{s} ({n})"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    if pairs.is_empty() {
        return Err(format!(
            "{}: no pair of a scene these weights never saw: refusing to fit on trained scenes",
            args.evals[0].display()
        )
        .into());
    }
    let rule = fit(&pairs, p).map_err(|e| format!("{}: {e}", args.weights.display()))?;
    let report = rule.fit.as_ref().expect("a fitted rule has its report");
    eprintln!(
        "fitted on {} pairs of {} unseen scenes ({} registered): threshold {:.4}; on these pairs \
         {} trusted, precision {:.1} %, recall {:.1} % (target precision {:.1} %)",
        report.pairs,
        report.scenes.len(),
        report.registered,
        rule.threshold,
        report.trusted,
        100.0 * report.precision,
        100.0 * report.recall,
        100.0 * p
    );
    weights::write_with_verdict(&args.weights, &args.out, &rule)?;
    eprintln!(
        "wrote {} (the weights with this calibration)",
        args.out.display()
    );
    println!("{}", serde_json::to_string(&rule)?);
    Ok(())
}
