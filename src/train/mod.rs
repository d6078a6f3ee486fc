//! Training (docs/method/10-training.md): Adam with L2 weight decay, StepLR after every epoch,
//! one pair per step, the loader with augmentation on a background thread, neighbour-limit
//! calibration at the start (stored with the weights), validation after every epoch (losses and
//! the paper's metrics, [`crate::eval`]),
//! `log.jsonl`, and checkpoints that resume exactly.
//!
//! Layout of the output folder:
//! - `log.jsonl`: one line per step (`{"kind":"step", "epoch", "step", "loss", "coarse", "fine",
//!   "lr", "ms"}` or `"skipped"` with its reason) and one per epoch (`{"kind":"epoch", ...}` with
//!   the validation losses and `val_pir`, `val_ir`, `val_fmr`, `val_rr`, `val_rre`, `val_rte`);
//! - `checkpoint/`: `weights-<step>.npz` (preset and calibrated limits inside),
//!   `optimizer-<step>.npz` (Adam moments by parameter name and its step count) and `state.json`
//!   (epoch, position in the epoch's order, counters), written in that order, each atomically;
//!   `state.json` names the files, so a run stopped at any moment resumes from the last complete
//!   checkpoint;
//! - `weights.npz`: the weights after the last finished epoch (no optimiser state);
//! - `curves.png`: the log drawn ([`crate::viz::curves`]), after every epoch and on resume.
//!
//! Determinism: the epoch order, the augmentation and the fine loss's sampling are seeded per
//! (seed, epoch, record), so a resumed run reproduces the uninterrupted one bit for bit on the
//! same thread count.

use crate::data::loader::PreparedDataset;
use crate::data::loader::{epoch_order, load_sample, BackgroundLoader, LoaderConfig, Sample};
use crate::data::splits::Split;
use crate::data::DataError;
use crate::eval::metrics::{Figures, Summary};
use crate::eval::{evaluate_prepared, EvalError};
use crate::geometry::{calibrate_neighbor_limits, PyramidConfig};
use crate::model::input::Prepared;
use crate::model::network::forward_train;
use crate::model::{npz, weights, Model, ModelError, Preset};
use crate::pnp::RansacParams;
use crate::progress::Progress;
use crate::rng::SplitMix64;
use autodiff::{Adam, StepLr, Tape};
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What a training run is asked to do.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub data: Vec<PathBuf>,
    pub preset: Preset,
    pub out: PathBuf,
    pub epochs: usize,
    pub seed: u64,
    pub resume: bool,
    /// A checkpoint at least this often (and after every epoch).
    pub checkpoint_minutes: f64,
    /// At most this many training pairs per epoch (the first of each epoch's order; for tests
    /// and quick runs).
    pub max_pairs: Option<usize>,
    /// Validation pairs evaluated after each epoch (the first of the split, in file order).
    pub val_pairs: usize,
    /// Validate on the last this fraction of every sequence's frames instead of the prepared
    /// splits ([`PreparedDataset::hold_out_last_frames`]).
    pub val_last: Option<f64>,
    /// Prepared folders used only for validation (unseen scenes): every scene in them must have
    /// no training pair. After every epoch, `val_pairs` pairs of each (spread evenly over it) are
    /// validated beside the seen-scene split, logged per folder (`unseen_<folder>`) and as the
    /// mean over folders (`unseen_*`); the snapshot with the best mean unseen RR (then IR) is kept
    /// as `best.npz`.
    pub val_data: Vec<PathBuf>,
    /// Stop (with a checkpoint) after this many pairs of this invocation, as an interrupted run
    /// would; `--resume` continues. For runs that must end before a deadline, and for tests.
    pub stop_after: Option<usize>,
    /// Start a new run from these weights instead of a seeded random initialisation. Their
    /// preset may differ from `preset` in settings that shape no array (input size, point caps,
    /// ...; the differences are printed). When both presets declare the same shapes, an array
    /// whose shape differs (an architecture change in the code) starts from the seeded
    /// initialisation and is named on stderr; otherwise a misfit is refused.
    /// Their calibrated neighbour limits are kept unless the point settings differ, in which
    /// case they are calibrated anew.
    /// The optimiser starts fresh: for fine-tuning, and for continuing a run whose checkpoint is
    /// lost but whose shipped weights are not.
    pub init: Option<PathBuf>,
}

#[derive(Debug)]
pub enum TrainError {
    Data(DataError),
    Model(ModelError),
    /// Validation's PnP failed on a pair (named by its id).
    Eval {
        id: String,
        source: EvalError,
    },
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A checkpoint or log that cannot be resumed from (the message says why).
    Checkpoint {
        path: PathBuf,
        problem: String,
    },
    /// The output folder holds a run and `--resume` was not given.
    OutputExists {
        path: PathBuf,
    },
    /// A `--val-data` folder holds a scene that also has training pairs.
    SceneInTraining {
        path: PathBuf,
        scene: String,
    },
}

impl fmt::Display for TrainError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TrainError::Data(e) => write!(f, "{e}"),
            TrainError::Model(e) => write!(f, "{e}"),
            TrainError::Eval { id, source } => write!(f, "validation pair {id}: {source}"),
            TrainError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            TrainError::Checkpoint { path, problem } => write!(f, "{}: {problem}", path.display()),
            TrainError::OutputExists { path } => write!(
                f,
                "{}: holds a training run; resume it or choose another folder",
                path.display()
            ),
            TrainError::SceneInTraining { path, scene } => write!(
                f,
                "{}: scene '{scene}' also has training pairs; --val-data takes scenes never \
                 trained on",
                path.display()
            ),
        }
    }
}

impl std::error::Error for TrainError {}

impl From<DataError> for TrainError {
    fn from(e: DataError) -> Self {
        TrainError::Data(e)
    }
}

impl From<ModelError> for TrainError {
    fn from(e: ModelError) -> Self {
        TrainError::Model(e)
    }
}

/// Draws the log `log` ([`crate::viz::curves`]) into `out` (atomically); `pairs_per_epoch`
/// places the steps of an unfinished epoch.
pub fn write_curves(
    log: &Path,
    out: &Path,
    pairs_per_epoch: Option<usize>,
) -> Result<(), TrainError> {
    let text = std::fs::read_to_string(log).map_err(io(log))?;
    crate::viz::write_png(out, &crate::viz::curves::render(&text, pairs_per_epoch)).map_err(io(out))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Where a run stands: the position after the last finished step.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct State {
    /// 0-based epoch in progress.
    epoch: usize,
    /// Pairs of this epoch's order already consumed (trained or skipped).
    position: usize,
    /// Optimiser steps taken.
    steps: u64,
    /// Steps skipped for a missing or non-finite loss or gradient.
    skipped: u64,
    weights: String,
    optimizer: String,
    /// Length of `log.jsonl` at the checkpoint: a resumed run cuts the lines written after it,
    /// so the log equals an uninterrupted run's.
    log_bytes: u64,
    /// Unseen-scene (RR, IR) of `best.npz`, once an epoch has been validated on unseen scenes.
    #[serde(default)]
    best: Option<(f64, f64)>,
}

/// Outcome of a run.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    pub steps: u64,
    pub skipped: u64,
    pub epochs: usize,
}

/// The network input of one sample at the preset's size and the fine loss's pairs.
fn network_input(
    preset: &Preset,
    sample: &Sample,
    limits: &[usize],
    rng: &mut SplitMix64,
) -> Result<(Prepared, Vec<(u32, u32)>), TrainError> {
    let prepared = crate::eval::prepare_sample(preset, sample, limits)?;
    let samples = prepared.fine_samples(preset, &sample.transform, rng)?;
    Ok((prepared, samples))
}

/// The log's first line: what the run was asked to do and the augmentation it trains with.
fn config_line(opts: &TrainOptions, loader: &LoaderConfig) -> serde_json::Value {
    let paths =
        |p: &[PathBuf]| -> Vec<String> { p.iter().map(|p| p.display().to_string()).collect() };
    serde_json::json!({
        "kind": "config",
        "preset": opts.preset.name,
        "seed": opts.seed,
        "epochs": opts.epochs,
        "data": paths(&opts.data),
        "val_data": paths(&opts.val_data),
        "val_last": opts.val_last,
        "max_pairs": opts.max_pairs,
        "init": opts.init.as_ref().map(|p| p.display().to_string()),
        "augmentation": {
            "rigid": loader.augment.then_some(
                "rotation U(0, 1)·0.1π/√3 about a random axis, translation N(0, (0.1/√3)²) per \
                 axis, then point noise U(±0.0025) m"),
            "image": loader.image_augmentation,
        },
        "max_points": loader.max_points,
    })
}

/// Appends one JSON line to the log.
fn log_line(path: &Path, value: serde_json::Value) -> Result<(), TrainError> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io(path))?;
    writeln!(f, "{value}").map_err(io(path))
}

fn write_optimizer(path: &Path, model: &Model, adam: &Adam) -> Result<(), TrainError> {
    let mut members = Vec::new();
    let names: Vec<String> = model.weights.params.names().map(str::to_string).collect();
    for (name, (m, v)) in names.iter().zip(adam.moments()) {
        members.push((format!("m.{name}"), npz::npy(&[m.len()], m.iter().copied())));
        members.push((format!("v.{name}"), npz::npy(&[v.len()], v.iter().copied())));
    }
    members.push(("steps".into(), npz::npy(&[1], [adam.steps() as f32])));
    npz::write(path, &members).map_err(|e| TrainError::Model(ModelError::Npz(e)))
}

fn read_optimizer(
    path: &Path,
    model: &Model,
    adam: &mut Adam,
    steps: u64,
) -> Result<(), TrainError> {
    let bad = |problem: String| TrainError::Checkpoint {
        path: path.to_path_buf(),
        problem,
    };
    let members: std::collections::HashMap<String, Vec<u8>> = npz::read(path)
        .map_err(|e| TrainError::Model(ModelError::Npz(e)))?
        .into_iter()
        .collect();
    let read = |key: &str| -> Result<Vec<f32>, TrainError> {
        let bytes = members
            .get(key)
            .ok_or_else(|| bad(format!("no entry '{key}'")))?;
        npyz::NpyFile::new(&bytes[..])
            .and_then(|f| f.into_vec())
            .map_err(|e| bad(format!("'{key}': {e}")))
    };
    if steps == 0 {
        return Ok(());
    }
    let mut moments = Vec::new();
    for id in model.weights.params.ids() {
        let name = model.weights.params.name(id);
        let n = model.weights.params.value(id).numel();
        let (m, v) = (read(&format!("m.{name}"))?, read(&format!("v.{name}"))?);
        if m.len() != n || v.len() != n {
            return Err(bad(format!(
                "moments of '{name}' have {} / {} values, expected {n}",
                m.len(),
                v.len()
            )));
        }
        moments.push((m, v));
    }
    adam.restore(steps, moments);
    Ok(())
}

/// Writes a checkpoint of the state *after* `state.position` pairs of `state.epoch`.
fn checkpoint(
    dir: &Path,
    log: &Path,
    model: &Model,
    adam: &Adam,
    state: &mut State,
) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    state.log_bytes = std::fs::metadata(log).map(|m| m.len()).unwrap_or(0);
    let old = (state.weights.clone(), state.optimizer.clone());
    state.weights = format!("weights-{}.npz", state.steps);
    state.optimizer = format!("optimizer-{}.npz", state.steps);
    model.save(&dir.join(&state.weights))?;
    write_optimizer(&dir.join(&state.optimizer), model, adam)?;
    let json = serde_json::to_string_pretty(state).expect("state serialises");
    let path = dir.join("state.json");
    let tmp = dir.join("state.json.partial");
    std::fs::write(&tmp, json).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &path).map_err(io(&path))?;
    for file in [old.0, old.1] {
        if !file.is_empty() && file != state.weights && file != state.optimizer {
            let _ = std::fs::remove_file(dir.join(file));
        }
    }
    Ok(())
}

/// The PnP-RANSAC of validation: LO-RANSAC (cheaper than the reference mode on the low inlier
/// ratios of an early model), seed 0, so that `matr eval --val-last F --max-pairs N --pnp lo`
/// reproduces a run's validation figures.
fn validation_pnp() -> RansacParams {
    RansacParams::default()
}

/// The validation sets: the seen-scene split (`--val-last` or the prepared splits: unseen
/// viewpoints of trained places) and each `--val-data` folder of unseen scenes, by name.
pub struct ValSets {
    pub seen: PreparedDataset,
    pub unseen: Vec<(String, PreparedDataset)>,
}

/// `n` of `len` pairs spread evenly (every scene and sequence part of a folder is drawn).
fn spread(n: usize, len: usize) -> Vec<usize> {
    let n = n.min(len);
    (0..n).map(|i| i * len / n).collect()
}

/// What validation found on a set of pairs.
struct Validation {
    /// Pairs with a loss, their mean coarse and fine losses, and pairs without one.
    counted: usize,
    coarse: f64,
    fine: f64,
    without: usize,
    /// The paper's metrics averaged per scene, then over scenes, as `matr eval` does.
    figures: Option<Figures>,
}

impl Validation {
    /// The log's keys, each `prefix` + name (`null` when undefined).
    fn line(&self, prefix: &str) -> serde_json::Map<String, serde_json::Value> {
        let mean = |s: f64| {
            if self.counted > 0 {
                serde_json::json!(s / self.counted as f64)
            } else {
                serde_json::Value::Null
            }
        };
        let figure =
            |f: fn(&Figures) -> Option<f64>| serde_json::json!(self.figures.as_ref().and_then(f));
        let mut line = serde_json::Map::new();
        for (key, value) in [
            ("pairs", serde_json::json!(self.counted)),
            ("without_loss", serde_json::json!(self.without)),
            ("coarse", mean(self.coarse)),
            ("fine", mean(self.fine)),
            ("pir", figure(|f| Some(f.pir))),
            ("ir", figure(|f| Some(f.ir))),
            ("fmr", figure(|f| Some(f.fmr))),
            ("rr", figure(|f| Some(f.rr))),
            ("rre", figure(|f| f.rre_mean)),
            ("rte", figure(|f| f.rte_mean)),
        ] {
            line.insert(format!("{prefix}{key}"), value);
        }
        line
    }

    /// Several folders' validations as one: losses over all their pairs, metrics as the mean
    /// over folders (each folder's own mean over its scenes), so that one folder of many
    /// generated rooms does not outweigh a folder of one real scene.
    fn over_folders(parts: &[Validation]) -> Validation {
        let figures: Vec<&Figures> = parts.iter().filter_map(|p| p.figures.as_ref()).collect();
        Validation {
            counted: parts.iter().map(|p| p.counted).sum(),
            coarse: parts.iter().map(|p| p.coarse).sum(),
            fine: parts.iter().map(|p| p.fine).sum(),
            without: parts.iter().map(|p| p.without).sum(),
            figures: Figures::mean_over(&figures),
        }
    }
}

/// Over the validation pairs `indices` (no augmentation): the summed losses of the pairs that
/// have one, and the paper's metrics ([`crate::eval`]).
fn validate(
    model: &Model,
    val: &PreparedDataset,
    indices: &[usize],
    seed: u64,
) -> Result<Validation, TrainError> {
    let config = LoaderConfig::evaluation(model.preset.point.max_points_test);
    let (mut coarse, mut fine, mut counted, mut without) = (0.0f64, 0.0f64, 0usize, 0usize);
    let mut metrics = Vec::new();
    for &index in indices {
        let sample = load_sample(val, index, &config, 0)?;
        let mut rng = SplitMix64::for_item(seed ^ 0x76_61_6c, 0, index as u64);
        let (prepared, samples) = network_input(&model.preset, &sample, model.limits(), &mut rng)?;
        let mut tape = Tape::inference();
        match forward_train(
            &mut tape,
            model,
            &prepared.pair(Some(sample.transform.to_f32_row_major())),
            &samples,
        )? {
            Some(step) if step.coarse.is_finite() && step.fine.is_finite() => {
                coarse += step.coarse as f64;
                fine += step.fine as f64;
                counted += 1;
            }
            _ => without += 1,
        }
        drop(tape);
        let evaluation = evaluate_prepared(
            model,
            &prepared,
            &sample.intrinsics,
            &sample.transform,
            &validation_pnp(),
        )
        .map_err(|e| match e {
            EvalError::Model(e) => TrainError::Model(e),
            other => TrainError::Eval {
                id: sample.id.clone(),
                source: other,
            },
        })?;
        metrics.push((val.records[index].scene.as_str(), evaluation.metrics));
    }
    Ok(Validation {
        counted,
        coarse,
        fine,
        without,
        figures: Summary::new(metrics).mean,
    })
}

/// Runs (or resumes) a training run; returns when `epochs` epochs are done.
pub fn train(opts: &TrainOptions) -> Result<TrainSummary, TrainError> {
    let preset = &opts.preset;
    let (train_set, val_set) = match opts.val_last {
        None => (
            PreparedDataset::open_split_all(&opts.data, Split::Train)?,
            PreparedDataset::open_split_all(&opts.data, Split::Val)?,
        ),
        Some(fraction) => {
            let mut all = PreparedDataset::open_all(&opts.data)?;
            let test = PreparedDataset::open_split_all(&opts.data, Split::Test)?;
            let test: std::collections::HashSet<String> =
                test.records.into_iter().map(|r| r.id).collect();
            all.retain(|r| !test.contains(&r.id));
            all.hold_out_last_frames(fraction)
        }
    };
    let trained: std::collections::BTreeSet<&str> =
        train_set.records.iter().map(|r| r.scene.as_str()).collect();
    let mut unseen = Vec::new();
    for root in &opts.val_data {
        let folder = PreparedDataset::open(root)?;
        if let Some(r) = folder
            .records
            .iter()
            .find(|r| trained.contains(r.scene.as_str()))
        {
            return Err(TrainError::SceneInTraining {
                path: root.clone(),
                scene: r.scene.clone(),
            });
        }
        folder.check_files()?;
        let name = root.file_name().map_or_else(
            || root.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        if unseen.iter().any(|(n, _)| *n == name) {
            return Err(TrainError::Data(DataError::format(
                root,
                format!("a second --val-data folder named '{name}'"),
            )));
        }
        unseen.push((name, folder));
    }
    train_set.check_files()?;
    val_set.check_files()?;
    eprintln!(
        "{} training pairs, {} validation pairs of trained scenes, {} of unseen scenes",
        train_set.len(),
        val_set.len(),
        unseen.iter().map(|(_, f)| f.len()).sum::<usize>()
    );
    let val_set = ValSets {
        seen: val_set,
        unseen,
    };
    let train_set = std::sync::Arc::new(train_set);
    if train_set.is_empty() {
        return Err(TrainError::Data(DataError::Empty {
            path: opts.data[0].clone(),
            what: "training pairs".into(),
        }));
    }
    let ckpt_dir = opts.out.join("checkpoint");
    let state_path = ckpt_dir.join("state.json");
    let log = opts.out.join("log.jsonl");
    let mut config = LoaderConfig::training(opts.seed);
    config.max_points = Some(preset.point.max_points_train);
    let mut adam = Adam::new(preset.train.learning_rate, preset.train.weight_decay);
    let (model, state) = if opts.resume && state_path.is_file() {
        let text = std::fs::read_to_string(&state_path).map_err(io(&state_path))?;
        let state: State = serde_json::from_str(&text).map_err(|e| TrainError::Checkpoint {
            path: state_path.clone(),
            problem: e.to_string(),
        })?;
        let model = Model::load(&ckpt_dir.join(&state.weights), None)?;
        if model.preset != *preset {
            return Err(TrainError::Checkpoint {
                path: ckpt_dir.join(&state.weights),
                problem: format!(
                    "was trained with preset '{}', not '{}'",
                    model.preset.name, preset.name
                ),
            });
        }
        read_optimizer(
            &ckpt_dir.join(&state.optimizer),
            &model,
            &mut adam,
            state.steps,
        )?;
        let file = std::fs::OpenOptions::new()
            .write(true)
            .open(&log)
            .map_err(io(&log))?;
        file.set_len(state.log_bytes).map_err(io(&log))?;
        let pairs = opts
            .max_pairs
            .map_or(train_set.len(), |n| n.min(train_set.len()));
        write_curves(&log, &opts.out.join("curves.png"), Some(pairs))?;
        eprintln!(
            "resuming epoch {} after {} pairs ({} steps) from {}",
            state.epoch + 1,
            state.position,
            state.steps,
            state_path.display()
        );
        (model, state)
    } else {
        if opts.out.join("log.jsonl").exists() || state_path.exists() {
            return Err(TrainError::OutputExists {
                path: opts.out.clone(),
            });
        }
        if let Some(path) = &opts.init {
            let mut file = weights::read(path, None).map_err(|e| match e {
                ModelError::NoConfig { path } => TrainError::Checkpoint {
                    path,
                    problem: "no 'matr_config' entry (a converted checkpoint?): --init takes \
                              weights written by matr"
                        .into(),
                },
                other => other.into(),
            })?;
            // Weights of another preset whose arrays fit this one's (an input size or a point
            // cap changed, say) go on training under this preset; arrays whose shape changed (an
            // architecture change) start from the seeded initialisation, and are named.
            let changed = file.preset.differences(preset);
            if !changed.is_empty() {
                eprintln!(
                    "{}: made with preset '{}'; going on under '{}', which differs in {}",
                    path.display(),
                    file.preset.name,
                    preset.name,
                    changed.join(", ")
                );
            }
            // When both presets declare the same shapes, an array of another shape comes from
            // an architecture change in the code: it starts afresh. Otherwise the user asked
            // for other widths, and a misfit is refused.
            let shapes = |p: &Preset| -> Vec<Vec<usize>> {
                Model::new(p, 0)
                    .weights
                    .entries()
                    .map(|e| e.1.shape().to_vec())
                    .collect()
            };
            let reshaped = if shapes(&file.preset) == shapes(preset) {
                weights::Reshaped::KeepDeclared
            } else {
                weights::Reshaped::Refuse
            };
            let recalibrate = file.preset.point != preset.point;
            let made_with = std::mem::replace(&mut file.preset, preset.clone()).name;
            let (mut model, reinitialised) = Model::from_weights_file_reshaped(
                path, file, opts.seed, reshaped,
            )
            .map_err(|e| match e {
                ModelError::Weights { path, problem } => ModelError::Weights {
                    path,
                    problem: format!(
                        "made with preset '{made_with}', whose arrays do not fit '{}': {problem}",
                        preset.name
                    ),
                },
                other => other,
            })?;
            for line in &reinitialised {
                eprintln!(
                    "{}: shape changed, initialised afresh: {line}",
                    path.display()
                );
            }
            if recalibrate {
                // The neighbour counts follow the point settings (density, radii), so the
                // limits are calibrated anew, as a fresh run would.
                let limits = calibrate(&train_set, &config, preset)?;
                eprintln!("calibrated neighbour limits: {limits:?}");
                model.neighbor_limits = Some(limits);
            }
            std::fs::create_dir_all(&opts.out).map_err(io(&opts.out))?;
            eprintln!(
                "initialised from {} (neighbour limits {:?})",
                path.display(),
                model.limits()
            );
            return train_from(opts, &train_set, &val_set, model, State::default(), adam);
        }
        let mut model = Model::new(preset, opts.seed);
        let limits = calibrate(&train_set, &config, preset)?;
        eprintln!("calibrated neighbour limits: {limits:?}");
        model.neighbor_limits = Some(limits);
        std::fs::create_dir_all(&opts.out).map_err(io(&opts.out))?;
        (model, State::default())
    };
    train_from(opts, &train_set, &val_set, model, state, adam)
}

/// Neighbour limits from the first 200 augmented training samples of epoch 0's order, as the
/// reference calibrates.
fn calibrate(
    train_set: &PreparedDataset,
    config: &LoaderConfig,
    preset: &Preset,
) -> Result<Vec<usize>, TrainError> {
    let geometry = PyramidConfig::with_limits(vec![1; preset.point.num_stages]);
    let order = epoch_order(train_set.len(), config, 0);
    let clouds = order
        .iter()
        .take(200)
        .map(|&i| load_sample(train_set, i, config, 0).map(|s| s.points));
    let clouds: Vec<Vec<[f32; 3]>> = clouds.collect::<Result<_, _>>()?;
    calibrate_neighbor_limits(&clouds, &geometry)
        .map_err(|e| TrainError::Model(ModelError::Input(format!("calibration: {e}"))))
}

/// The epoch loop, from `state` on.
fn train_from(
    opts: &TrainOptions,
    train_set: &std::sync::Arc<PreparedDataset>,
    val_set: &ValSets,
    mut model: Model,
    mut state: State,
    mut adam: Adam,
) -> Result<TrainSummary, TrainError> {
    let preset = &opts.preset;
    let ckpt_dir = opts.out.join("checkpoint");
    let log = opts.out.join("log.jsonl");
    let mut config = LoaderConfig::training(opts.seed);
    config.max_points = Some(preset.point.max_points_train);
    let schedule = StepLr::new(preset.train.learning_rate, 1, preset.train.lr_decay);
    if !log.exists() {
        log_line(&log, config_line(opts, &config))?;
    }
    // The weights record every scene they were trained on (those of --init weights too).
    let mut scenes: Vec<String> = model.trained_scenes.take().unwrap_or_default();
    scenes.extend(train_set.records.iter().map(|r| r.scene.clone()));
    scenes.sort();
    scenes.dedup();
    model.trained_scenes = Some(scenes);
    let mut last_checkpoint = Instant::now();
    let mut this_run = 0usize;
    while state.epoch < opts.epochs {
        let epoch = state.epoch;
        schedule.apply(&mut adam, epoch);
        let mut order = epoch_order(train_set.len(), &config, epoch as u64);
        if let Some(n) = opts.max_pairs {
            order.truncate(n);
        }
        let progress = Progress::new(
            format!(
                "epoch {}/{} (from pair {})",
                epoch + 1,
                opts.epochs,
                state.position
            ),
            order.len() - state.position.min(order.len()),
        );
        // The samples and the network's inputs (pyramid, fine ground-truth pairs) are built one
        // step ahead on a thread while the network trains on the current one.
        let (input_preset, limits, seed) = (preset.clone(), model.limits().to_vec(), opts.seed);
        let inputs = BackgroundLoader::new(
            train_set.clone(),
            config.clone(),
            epoch as u64,
            order[state.position..].to_vec(),
            1,
            move |index, sample| {
                let mut rng =
                    SplitMix64::for_item(seed ^ 0x66_69_6e_65, epoch as u64, index as u64);
                let (prepared, samples) = network_input(&input_preset, &sample, &limits, &mut rng)?;
                Ok::<_, TrainError>((sample, prepared, samples))
            },
        );
        for input in inputs {
            if opts.stop_after.is_some_and(|n| this_run >= n) {
                checkpoint(&ckpt_dir, &log, &model, &adam, &mut state)?;
                return Ok(TrainSummary {
                    steps: state.steps,
                    skipped: state.skipped,
                    epochs: state.epoch,
                });
            }
            this_run += 1;
            let start = Instant::now();
            let (sample, prepared, samples) = input?;
            let mut tape = Tape::new();
            let pair = prepared.pair(Some(sample.transform.to_f32_row_major()));
            let outcome = forward_train(&mut tape, &model, &pair, &samples)?;
            let mut line = serde_json::json!({"kind": "step", "epoch": epoch + 1, "id": sample.id});
            match outcome {
                Some(step) if step.coarse.is_finite() && step.fine.is_finite() => {
                    let loss = tape.value(step.loss).data()[0];
                    model.weights.params.zero_grad();
                    tape.backward(step.loss, &mut model.weights.params)
                        .map_err(ModelError::Engine)?;
                    let finite = model.weights.params.ids().all(|id| {
                        model
                            .weights
                            .params
                            .grad(id)
                            .data()
                            .iter()
                            .all(|g| g.is_finite())
                    });
                    if finite {
                        adam.step(&mut model.weights.params);
                        state.steps += 1;
                        line["step"] = serde_json::json!(state.steps);
                        line["loss"] = serde_json::json!(loss);
                        line["coarse"] = serde_json::json!(step.coarse);
                        line["fine"] = serde_json::json!(step.fine);
                        line["lr"] = serde_json::json!(adam.lr);
                        progress.set_message(format!(
                            "loss {loss:.4} (coarse {:.4}, fine {:.4})",
                            step.coarse, step.fine
                        ));
                    } else {
                        state.skipped += 1;
                        line["skipped"] = serde_json::json!("non-finite gradient");
                    }
                }
                Some(_) => {
                    state.skipped += 1;
                    line["skipped"] = serde_json::json!("non-finite loss");
                }
                None => {
                    state.skipped += 1;
                    line["skipped"] = serde_json::json!("no valid row or column in a circle loss");
                }
            }
            line["ms"] = serde_json::json!((start.elapsed().as_secs_f64() * 1e3).round());
            log_line(&log, line)?;
            state.position += 1;
            progress.tick(1);
            if last_checkpoint.elapsed().as_secs_f64() > opts.checkpoint_minutes * 60.0 {
                checkpoint(&ckpt_dir, &log, &model, &adam, &mut state)?;
                last_checkpoint = Instant::now();
            }
        }
        progress.finish();
        let seen: Vec<usize> = (0..opts.val_pairs.min(val_set.seen.len())).collect();
        let mut line = serde_json::Value::Object(
            validate(&model, &val_set.seen, &seen, opts.seed)?.line("val_"),
        );
        if !val_set.unseen.is_empty() {
            let mut parts = Vec::new();
            for (name, folder) in &val_set.unseen {
                let indices = spread(opts.val_pairs, folder.len());
                let part = validate(&model, folder, &indices, opts.seed)?;
                line[format!("unseen_{name}")] = serde_json::Value::Object(part.line(""));
                parts.push(part);
            }
            let unseen = Validation::over_folders(&parts);
            let rank = unseen
                .figures
                .as_ref()
                .map_or((-1.0, -1.0), |f| (f.rr, f.ir));
            if state.best.is_none_or(|b| rank > b) {
                state.best = Some(rank);
                model.save(&opts.out.join("best.npz"))?;
                line["best"] = serde_json::json!(true);
            }
            line.as_object_mut()
                .expect("a validation line is an object")
                .extend(unseen.line("unseen_"));
        }
        line["kind"] = serde_json::json!("epoch");
        line["epoch"] = serde_json::json!(epoch + 1);
        line["steps"] = serde_json::json!(state.steps);
        line["skipped"] = serde_json::json!(state.skipped);
        line["lr"] = serde_json::json!(adam.lr);
        log_line(&log, line)?;
        write_curves(&log, &opts.out.join("curves.png"), Some(order.len()))?;
        state.epoch += 1;
        state.position = 0;
        checkpoint(&ckpt_dir, &log, &model, &adam, &mut state)?;
        last_checkpoint = Instant::now();
        model.save(&opts.out.join("weights.npz"))?;
    }
    Ok(TrainSummary {
        steps: state.steps,
        skipped: state.skipped,
        epochs: state.epoch,
    })
}
