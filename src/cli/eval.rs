//! `matr eval` (docs/commands.md): the network and PnP-RANSAC on the pairs of prepared folders,
//! with the paper's metrics (docs/method/11-evaluation.md §11.1, `crate::eval`).
//!
//! Output (docs/conventions.md, "Evaluation output"): `OUT/results.jsonl`, `OUT/corr/<file>.npy`
//! and `OUT/summary.json`, built in a sibling folder `OUT.tmp-<pid>` and renamed onto `OUT` at
//! the end, so a failed or interrupted run leaves no `OUT` (at worst a stale `OUT.tmp-*`). The
//! correspondence file of a pair is its id with every byte outside `[A-Za-z0-9_.-]` (so every
//! `/`), and a leading `.`, written `%XX` ([`corr_file_name`]). The files hold no timings, so two
//! runs with the same inputs, seed and thread count are byte-identical; timings go to stderr.
//! Every pair is also judged by the weights' verdict rule (docs/verdict.md), as `matr register`
//! would judge it, and the verdict's precision and recall against `registered` are reported per
//! scene kind.

use super::{CliError, PnpMode};
use crate::data::loader::{load_sample, LoaderConfig, PreparedDataset};
use crate::data::metadata::PairRecord;
use crate::data::splits::Split;
use crate::eval::evaluate_sample;
use crate::eval::metrics::{
    Figures, PairMetrics, SceneKind, Summary, FMR_INLIER_RATIO, INLIER_DISTANCE, RR_RMSE,
};
use crate::eval::verdict::{precision_recall, VerdictFeatures};
use crate::model::npz;
use crate::progress::Progress;
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args, Debug)]
#[command(allow_hyphen_values = true)]
pub struct EvalArgs {
    /// A folder made by `matr prepare` (repeat for several; ids are then prefixed by folder).
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// A weights file (.npz); its own preset unless --preset is given.
    #[arg(long)]
    pub weights: PathBuf,
    /// Output folder: results.jsonl, corr/, summary.json (must not exist unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// A built-in preset or a preset file (needed for weights without `matr_config`).
    #[arg(long)]
    pub preset: Option<String>,
    /// The pairs to evaluate: a prepared split, or every pair.
    #[arg(long, value_enum, default_value_t = SplitArg::Test, conflicts_with = "val_last")]
    pub split: SplitArg,
    /// Evaluate the pairs `matr train --val-last F` validates on: the last fraction F of every
    /// sequence's frames, test pairs excluded, pairs straddling the cut dropped.
    #[arg(long, value_name = "F")]
    pub val_last: Option<f64>,
    /// At most this many pairs (the first in file order).
    #[arg(long, value_name = "N")]
    pub max_pairs: Option<usize>,
    /// PnP-RANSAC: `reference` (OpenCV solvePnPRansac semantics, as the paper's numbers) or `lo`.
    #[arg(long, value_enum, default_value_t = PnpMode::Reference)]
    pub pnp: PnpMode,
    /// Seed of every PnP-RANSAC call.
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Replace an existing output folder.
    #[arg(long)]
    pub force: bool,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SplitArg {
    Test,
    Val,
    Train,
    All,
}

/// The correspondence file name of pair `id`: every byte outside `[A-Za-z0-9_.-]`, and a leading
/// `.`, as `%XX` (upper-case hex), then `.npy`. Injective, and never a path separator, a hidden
/// file, `.` or `..`: `room/seq-01/img000000-frag000000` → `room%2Fseq-01%2Fimg000000-frag000000.npy`.
pub fn corr_file_name(id: &str) -> String {
    let mut name = String::with_capacity(id.len() + 4);
    for (i, b) in id.bytes().enumerate() {
        let plain = b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || (b == b'.' && i > 0);
        if plain {
            name.push(b as char);
        } else {
            name.push_str(&format!("%{b:02X}"));
        }
    }
    name.push_str(".npy");
    name
}

/// The selected pairs, in file order.
fn select(args: &EvalArgs) -> Result<PreparedDataset, CliError> {
    let mut set = match (args.val_last, args.split) {
        (Some(fraction), _) => {
            // As `matr train --val-last` (src/train/mod.rs): every pair but the test split's,
            // then the held-out last frames.
            let mut all = PreparedDataset::open_all(&args.data)?;
            let test: HashSet<String> = PreparedDataset::open_split_all(&args.data, Split::Test)?
                .records
                .into_iter()
                .map(|r| r.id)
                .collect();
            all.retain(|r| !test.contains(&r.id));
            all.hold_out_last_frames(fraction).1
        }
        (None, SplitArg::All) => PreparedDataset::open_all(&args.data)?,
        (None, SplitArg::Test) => PreparedDataset::open_split_all(&args.data, Split::Test)?,
        (None, SplitArg::Val) => PreparedDataset::open_split_all(&args.data, Split::Val)?,
        (None, SplitArg::Train) => PreparedDataset::open_split_all(&args.data, Split::Train)?,
    };
    if let Some(n) = args.max_pairs {
        let mut kept = 0;
        set.retain(|_| {
            kept += 1;
            kept <= n
        });
    }
    Ok(set)
}

/// One line of `results.jsonl`: the record's fields, then the evaluation's.
#[derive(serde::Serialize)]
struct ResultLine<'a> {
    #[serde(flatten)]
    record: &'a PairRecord,
    scene_kind: SceneKind,
    correspondences: String,
    transform: Option<[[f64; 4]; 4]>,
    inlier_ratio: f64,
    rmse: Option<f64>,
    registered: bool,
    pir: f64,
    rre: Option<f64>,
    rte: Option<f64>,
    num_correspondences: usize,
    coarse_pairs: usize,
    pnp_inliers: usize,
    pnp_iterations: usize,
    trusted: bool,
    confidence: f64,
    verdict_features: VerdictFeatures,
}

/// The verdict's figures over a set of pairs: trusted ones, truly registered ones, and the
/// precision (registered among trusted) and recall (trusted among registered), `None` without a
/// denominator.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
struct VerdictFigures {
    pairs: usize,
    trusted: usize,
    registered: usize,
    precision: Option<f64>,
    recall: Option<f64>,
}

impl VerdictFigures {
    fn of(pairs: &[(bool, bool)]) -> VerdictFigures {
        let (trusted, registered, precision, recall) = precision_recall(pairs.iter().copied());
        VerdictFigures {
            pairs: pairs.len(),
            trusted,
            registered,
            precision,
            recall,
        }
    }
}

#[derive(serde::Serialize)]
struct VerdictSummary {
    /// `default` or `fitted`, and the rule's threshold on the confidence.
    rule: String,
    threshold: f64,
    /// Per scene kind with pairs, then over every pair.
    kinds: BTreeMap<&'static str, VerdictFigures>,
    all: VerdictFigures,
}

#[derive(serde::Serialize)]
struct SceneRow<'a> {
    scene: &'a str,
    kind: SceneKind,
    #[serde(flatten)]
    figures: &'a Figures,
}

#[derive(serde::Serialize)]
struct PnpSettings {
    mode: &'static str,
    threshold_px: f64,
    max_iterations: usize,
    confidence: f64,
    seed: u64,
}

#[derive(serde::Serialize)]
struct Thresholds {
    inlier_distance_m: f64,
    fmr_inlier_ratio: f64,
    rr_rmse_m: f64,
}

#[derive(serde::Serialize)]
struct SummaryFile<'a> {
    weights: String,
    preset: &'a str,
    data: Vec<String>,
    split: &'static str,
    val_last: Option<f64>,
    max_pairs: Option<usize>,
    pnp: PnpSettings,
    thresholds: Thresholds,
    scenes: Vec<SceneRow<'a>>,
    mean: Option<&'a Figures>,
    /// The mean over the scenes of each kind (seen, unseen, unknown) that has pairs.
    kinds: BTreeMap<&'static str, Figures>,
    verdict: VerdictSummary,
}

/// Removes the temporary output folder unless the run completed.
struct Staging {
    dir: PathBuf,
    done: bool,
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), CliError> {
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()).into())
}

pub fn run(args: &EvalArgs) -> Result<(), CliError> {
    if let Some(f) = args.val_last {
        if !(f > 0.0 && f < 1.0) {
            return Err(format!("--val-last {f}: expected a fraction between 0 and 1").into());
        }
    }
    if args.max_pairs == Some(0) {
        return Err("--max-pairs 0: at least one pair is needed".into());
    }
    if args.out.exists() && !args.force {
        return Err(format!(
            "{}: already exists (pass --force to replace it)",
            args.out.display()
        )
        .into());
    }
    let model = super::load_model(&args.weights, args.preset.as_deref())?;
    let dataset = select(args)?;
    if dataset.is_empty() {
        return Err(format!("{}: no pairs to evaluate", args.data[0].display()).into());
    }
    // Every file first, so a missing one fails before an hour of work.
    for (i, r) in dataset.records.iter().enumerate() {
        for file in [&r.image, &r.depth, &r.cloud] {
            let path = dataset.root_of(i).join(file);
            if !path.is_file() {
                return Err(format!("{}: missing (pair {})", path.display(), r.id).into());
            }
        }
    }
    let pnp = args.pnp.params(args.seed);
    let config = LoaderConfig::evaluation(model.preset.point.max_points_test);
    let (rule, default_rule) = model.verdict_rule();
    if default_rule {
        eprintln!(
            "{} carries no verdict calibration: judging with the default rule (docs/verdict.md)",
            args.weights.display()
        );
    }

    let mut staging_name = args.out.as_os_str().to_owned();
    staging_name.push(format!(".tmp-{}", std::process::id()));
    let mut staging = Staging {
        dir: PathBuf::from(staging_name),
        done: false,
    };
    let corr_dir = staging.dir.join("corr");
    std::fs::create_dir_all(&corr_dir).map_err(|e| format!("{}: {e}", corr_dir.display()))?;

    let start = Instant::now();
    let progress = Progress::new("eval", dataset.len());
    let mut results = Vec::new();
    let mut metrics = Vec::new();
    let mut judged: Vec<(SceneKind, bool, bool)> = Vec::new();
    let (mut registered, mut ir_sum) = (0usize, 0.0f64);
    let kind = |scene: &str| SceneKind::of(scene, model.trained_scenes.as_deref());
    for (i, record) in dataset.records.iter().enumerate() {
        let sample = load_sample(&dataset, i, &config, 0)?;
        let e =
            evaluate_sample(&model, &sample, &pnp).map_err(|e| format!("{}: {e}", record.id))?;
        let file = format!("corr/{}", corr_file_name(&record.id));
        let rows: Vec<f64> = e.rows().flatten().collect();
        write(
            &staging.dir.join(&file),
            &npz::npy(&[e.pixels.len(), 5], rows),
        )?;
        let m = &e.metrics;
        let verdict = rule.judge(&e.verdict, e.pnp.transform().is_some());
        judged.push((kind(&record.scene), verdict.trusted, m.registered));
        let line = ResultLine {
            record,
            scene_kind: kind(&record.scene),
            correspondences: file,
            transform: e.pnp.transform().map(|t| t.to_rows()),
            inlier_ratio: m.inlier_ratio,
            rmse: m.rmse,
            registered: m.registered,
            pir: m.pir,
            rre: m.rre,
            rte: m.rte,
            num_correspondences: e.pixels.len(),
            coarse_pairs: e.coarse_pairs,
            pnp_inliers: e.pnp.inlier_count(),
            pnp_iterations: e.pnp.iterations(),
            trusted: verdict.trusted,
            confidence: verdict.confidence,
            verdict_features: e.verdict,
        };
        results.extend(serde_json::to_vec(&line)?);
        results.push(b'\n');
        registered += m.registered as usize;
        ir_sum += m.inlier_ratio;
        progress.set_message(format!(
            "IR {:.1} %, registered {registered}/{}",
            100.0 * ir_sum / (i + 1) as f64,
            i + 1
        ));
        progress.tick(1);
        metrics.push(e.metrics);
    }
    progress.finish();
    let seconds = start.elapsed().as_secs_f64();

    let per_kind = kind_means(
        dataset
            .records
            .iter()
            .zip(&metrics)
            .map(|(r, m)| (kind(&r.scene), r.scene.as_str(), *m)),
    );
    let verdict = verdict_summary(&rule.source, rule.threshold, &judged);
    let summary = Summary::new(
        dataset
            .records
            .iter()
            .zip(metrics)
            .map(|(r, m)| (r.scene.as_str(), m)),
    );
    let file = SummaryFile {
        weights: args.weights.display().to_string(),
        preset: &model.preset.name,
        data: args.data.iter().map(|d| d.display().to_string()).collect(),
        split: match (args.val_last, args.split) {
            (Some(_), _) => "val-last",
            (None, SplitArg::Test) => "test",
            (None, SplitArg::Val) => "val",
            (None, SplitArg::Train) => "train",
            (None, SplitArg::All) => "all",
        },
        val_last: args.val_last,
        max_pairs: args.max_pairs,
        pnp: PnpSettings {
            mode: pnp.mode.name(),
            threshold_px: pnp.threshold_px,
            max_iterations: pnp.max_iterations,
            confidence: pnp.confidence,
            seed: pnp.seed,
        },
        thresholds: Thresholds {
            inlier_distance_m: INLIER_DISTANCE,
            fmr_inlier_ratio: FMR_INLIER_RATIO,
            rr_rmse_m: RR_RMSE,
        },
        scenes: summary
            .scenes
            .iter()
            .map(|(scene, figures)| SceneRow {
                scene,
                kind: kind(scene),
                figures,
            })
            .collect(),
        mean: summary.mean.as_ref(),
        kinds: per_kind
            .iter()
            .map(|(k, f)| (k.name(), f.clone()))
            .collect(),
        verdict,
    };
    let mut json = serde_json::to_vec_pretty(&file)?;
    json.push(b'\n');
    write(&staging.dir.join("results.jsonl"), &results)?;
    write(&staging.dir.join("summary.json"), &json)?;
    if args.out.exists() {
        std::fs::remove_dir_all(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    }
    std::fs::rename(&staging.dir, &args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    staging.done = true;

    print!("{}", table(&summary, &per_kind));
    print!("{}", verdict_table(&file.verdict));
    eprintln!(
        "evaluated {} pairs in {seconds:.1} s ({:.1} pairs per minute); wrote {}",
        dataset.len(),
        dataset.len() as f64 * 60.0 / seconds.max(1e-9),
        args.out.display()
    );
    Ok(())
}

/// The verdict's figures per scene kind and over all of `judged` (kind, trusted, registered).
fn verdict_summary(
    source: &str,
    threshold: f64,
    judged: &[(SceneKind, bool, bool)],
) -> VerdictSummary {
    let mut by_kind: BTreeMap<SceneKind, Vec<(bool, bool)>> = BTreeMap::new();
    for &(kind, t, r) in judged {
        by_kind.entry(kind).or_default().push((t, r));
    }
    let all: Vec<(bool, bool)> = judged.iter().map(|&(_, t, r)| (t, r)).collect();
    VerdictSummary {
        rule: source.to_string(),
        threshold,
        kinds: by_kind
            .into_iter()
            .map(|(k, pairs)| (k.name(), VerdictFigures::of(&pairs)))
            .collect(),
        all: VerdictFigures::of(&all),
    }
}

/// The verdict's lines under the table: per kind and over all pairs, how many pairs were trusted
/// and the precision and recall of trusting them (in %, `-` without a denominator).
fn verdict_table(v: &VerdictSummary) -> String {
    let pct = |x: Option<f64>| x.map_or("-".into(), |x| format!("{:.1}", 100.0 * x));
    let title = format!("verdict: {} rule, threshold {:.3}", v.rule, v.threshold);
    let width = title.chars().count().max(24);
    let mut out = format!(
        "{title:<width$} {:>6} {:>8} {:>10} {:>9} {:>7}\n",
        "pairs", "trusted", "registered", "precision", "recall"
    );
    let mut row = |name: &str, f: &VerdictFigures| {
        out.push_str(&format!(
            "{:<width$} {:>6} {:>8} {:>10} {:>9} {:>7}\n",
            format!("  {name}"),
            f.pairs,
            f.trusted,
            f.registered,
            pct(f.precision),
            pct(f.recall)
        ));
    };
    for (kind, f) in &v.kinds {
        row(&format!("{kind} scenes"), f);
    }
    row("all scenes", &v.all);
    out
}

/// The mean over scenes of each scene kind that has pairs, in kind order.
fn kind_means<'a>(
    pairs: impl Iterator<Item = (SceneKind, &'a str, PairMetrics)>,
) -> Vec<(SceneKind, Figures)> {
    let mut by_kind: BTreeMap<SceneKind, Vec<(&str, PairMetrics)>> = BTreeMap::new();
    for (kind, scene, m) in pairs {
        by_kind.entry(kind).or_default().push((scene, m));
    }
    by_kind
        .into_iter()
        .filter_map(|(kind, pairs)| Summary::new(pairs).mean.map(|f| (kind, f)))
        .collect()
}

/// The paper's table: per scene PIR / IR / FMR / RR in %, RRE (°) and RTE (m) mean and median
/// over registered pairs, then the mean over the scenes of each kind (seen / unseen by the
/// weights' training record) and over all scenes.
pub fn table(summary: &Summary, kinds: &[(SceneKind, Figures)]) -> String {
    let pct = |v: f64| format!("{:.1}", 100.0 * v);
    let opt = |v: Option<f64>, digits: usize| v.map_or("-".into(), |v| format!("{v:.digits$}"));
    let width = summary
        .scenes
        .iter()
        .map(|(s, _)| s.chars().count())
        .max()
        .unwrap_or(0)
        .max(21);
    let mut out = format!(
        "{:<width$} {:>6} {:>6} {:>6} {:>6} {:>6} {:>8} {:>8} {:>8} {:>8}\n",
        "scene", "pairs", "PIR", "IR", "FMR", "RR", "RRE", "RRE med", "RTE", "RTE med"
    );
    let mut row = |name: &str, f: &Figures| {
        out.push_str(&format!(
            "{:<width$} {:>6} {:>6} {:>6} {:>6} {:>6} {:>8} {:>8} {:>8} {:>8}\n",
            name,
            f.pairs,
            pct(f.pir),
            pct(f.ir),
            pct(f.fmr),
            pct(f.rr),
            opt(f.rre_mean, 2),
            opt(f.rre_median, 2),
            opt(f.rte_mean, 3),
            opt(f.rte_median, 3),
        ));
    };
    for (scene, f) in &summary.scenes {
        row(scene, f);
    }
    for (kind, f) in kinds {
        row(&format!("mean, {} scenes", kind.name()), f);
    }
    if let Some(m) = &summary.mean {
        row("mean", m);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corr_names_are_flat_safe_and_injective() {
        assert_eq!(
            corr_file_name("room/seq-01/img000000-frag000000"),
            "room%2Fseq-01%2Fimg000000-frag000000.npy"
        );
        assert_eq!(corr_file_name("../x"), "%2E.%2Fx.npy");
        assert_eq!(corr_file_name("a%2Fb"), "a%252Fb.npy");
        assert_ne!(corr_file_name("a/b"), corr_file_name("a%2Fb"));
        assert_eq!(corr_file_name("é"), "%C3%A9.npy");
    }
}
