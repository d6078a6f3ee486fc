//! Model weights: the trainable parameters (an engine [`ParamStore`]) and the fixed buffers
//! (KPConv kernel points), named exactly as the official PyTorch implementation's `state_dict`
//! so that a converted official checkpoint loads (docs/conventions.md, "Weights files").
//!
//! A weights file is an `.npz` of float32 arrays under those names plus one entry
//! `matr_config`: UTF-8 JSON bytes (uint8) holding the preset and the calibrated neighbour
//! limits, so a file describes itself. Loading checks every name, shape and dtype against the
//! preset and reports the first mismatch; saving is atomic.

use super::npz::{self, NpzError};
use super::preset::{Preset, PresetError};
use super::ModelError;
use crate::eval::verdict::VerdictRule;
use crate::rng::SplitMix64;
use autodiff::{ParamId, ParamStore, Tensor};
use std::collections::BTreeMap;
use std::path::Path;

/// Name of the self-description entry of a weights file.
pub const CONFIG_ENTRY: &str = "matr_config";

/// Handle to a buffer of [`Weights`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BufferId(usize);

/// Parameters and buffers in declaration order (the official `state_dict` order).
#[derive(Clone, Debug, Default)]
pub struct Weights {
    pub params: ParamStore,
    buffers: Vec<(String, Tensor)>,
    /// Every entry name in declaration order, with where it lives.
    order: Vec<Entry>,
}

#[derive(Clone, Copy, Debug)]
enum Entry {
    Param(ParamId),
    Buffer(BufferId),
}

impl Weights {
    pub fn buffer(&self, id: BufferId) -> &Tensor {
        &self.buffers[id.0].1
    }

    /// `(name, value, trainable)` of every entry, in declaration order.
    pub fn entries(&self) -> impl Iterator<Item = (&str, &Tensor, bool)> {
        self.order.iter().map(|e| match *e {
            Entry::Param(id) => (self.params.name(id), self.params.value(id), true),
            Entry::Buffer(id) => (self.buffers[id.0].0.as_str(), &self.buffers[id.0].1, false),
        })
    }

    /// Number of trainable scalars.
    pub fn num_parameters(&self) -> usize {
        self.params.num_scalars()
    }

    fn set_by_name(&mut self, name: &str, t: Tensor) {
        for e in &self.order {
            match *e {
                Entry::Param(id) if self.params.name(id) == name => {
                    self.params.set(id, t).expect("shape checked before");
                    return;
                }
                Entry::Buffer(id) if self.buffers[id.0].0 == name => {
                    self.buffers[id.0].1 = t;
                    return;
                }
                _ => {}
            }
        }
    }
}

/// Declares parameters under a dotted name prefix, initialised as PyTorch does by default
/// (docs/method/10-training.md): Kaiming-uniform with a = √5 (bound 1/√fan_in) for conv and
/// linear weights and their biases, ones / zeros for norms. Seeded.
pub struct Builder<'a> {
    weights: &'a mut Weights,
    rng: &'a mut SplitMix64,
    prefix: String,
}

impl<'a> Builder<'a> {
    pub fn new(weights: &'a mut Weights, rng: &'a mut SplitMix64) -> Self {
        Builder {
            weights,
            rng,
            prefix: String::new(),
        }
    }

    /// A builder for the sub-module `name`.
    pub fn scope(&mut self, name: &str) -> Builder<'_> {
        Builder {
            prefix: format!("{}{name}.", self.prefix),
            weights: self.weights,
            rng: self.rng,
        }
    }

    pub fn rng(&mut self) -> &mut SplitMix64 {
        self.rng
    }

    fn add(&mut self, name: &str, t: Tensor) -> ParamId {
        let id = self
            .weights
            .params
            .add(&format!("{}{name}", self.prefix), t);
        self.weights.order.push(Entry::Param(id));
        id
    }

    /// A parameter uniform in ±bound.
    pub fn uniform(&mut self, name: &str, shape: &[usize], bound: f32) -> ParamId {
        let t = Tensor::uniform(shape, -bound, bound, self.rng);
        self.add(name, t)
    }

    pub fn filled(&mut self, name: &str, shape: &[usize], value: f32) -> ParamId {
        self.add(name, Tensor::full(shape, value))
    }

    pub fn buffer(&mut self, name: &str, t: Tensor) -> BufferId {
        let id = BufferId(self.weights.buffers.len());
        self.weights
            .buffers
            .push((format!("{}{name}", self.prefix), t));
        self.weights.order.push(Entry::Buffer(id));
        id
    }
}

/// What `matr_config` holds.
#[derive(serde::Serialize, serde::Deserialize)]
struct Config {
    preset: Preset,
    neighbor_limits: Option<Vec<usize>>,
    /// The scenes the weights were trained on (absent in files from before it was recorded):
    /// what `matr eval` tells seen from unseen scenes by.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    trained_scenes: Option<Vec<String>>,
    /// The verdict's rule fitted for these weights (`matr calibrate`; docs/verdict.md); absent
    /// until calibrated, and dropped by anything that saves new weights (training), since a
    /// calibration holds only for the weights it was fitted on. Always the last key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    verdict: Option<VerdictRule>,
}

/// Writes `weights` with their preset and neighbour limits to `path` (atomically).
pub fn save(
    path: &Path,
    weights: &Weights,
    preset: &Preset,
    neighbor_limits: Option<&[usize]>,
    trained_scenes: Option<&[String]>,
) -> Result<(), ModelError> {
    let mut members: Vec<(String, Vec<u8>)> = weights
        .entries()
        .map(|(name, t, _)| {
            (
                name.to_string(),
                npz::npy(t.shape(), t.data().iter().copied()),
            )
        })
        .collect();
    let config = Config {
        preset: preset.clone(),
        neighbor_limits: neighbor_limits.map(<[usize]>::to_vec),
        trained_scenes: trained_scenes.map(<[String]>::to_vec),
        verdict: None,
    };
    let json = serde_json::to_string(&config).expect("the config always serialises");
    members.push((
        CONFIG_ENTRY.to_string(),
        npz::npy(&[json.len()], json.bytes()),
    ));
    npz::write(path, &members).map_err(ModelError::Npz)
}

/// A weights file as read: its preset, its calibrated neighbour limits if it carries them, and
/// the raw members, before they are checked against a model.
pub struct WeightsFile {
    pub preset: Preset,
    pub neighbor_limits: Option<Vec<usize>>,
    pub trained_scenes: Option<Vec<String>>,
    pub verdict: Option<VerdictRule>,
    members: BTreeMap<String, Vec<u8>>,
}

/// Reads `path`. The preset comes from its `matr_config`, or from `preset` when the file has
/// none (a converted official checkpoint); when both exist, `preset` wins and the file's
/// arrays must fit it.
pub fn read(path: &Path, preset: Option<&str>) -> Result<WeightsFile, ModelError> {
    from_members(path, npz::read(path).map_err(ModelError::Npz)?, preset)
}

/// [`read`] of an archive in memory; `path` names it in errors.
pub fn read_bytes(
    bytes: &[u8],
    path: &Path,
    preset: Option<&str>,
) -> Result<WeightsFile, ModelError> {
    from_members(
        path,
        npz::read_bytes(bytes, path).map_err(ModelError::Npz)?,
        preset,
    )
}

fn from_members(
    path: &Path,
    members: Vec<(String, Vec<u8>)>,
    preset: Option<&str>,
) -> Result<WeightsFile, ModelError> {
    let mut map = BTreeMap::new();
    for (name, bytes) in members {
        if map.insert(name.clone(), bytes).is_some() {
            return Err(ModelError::weights(
                path,
                format!("entry '{name}' appears twice"),
            ));
        }
    }
    let config = match map.remove(CONFIG_ENTRY) {
        Some(bytes) => {
            let file = npyz::NpyFile::new(&bytes[..])
                .map_err(|e| ModelError::weights(path, format!("{CONFIG_ENTRY}: {e}")))?;
            let raw: Vec<u8> = file
                .into_vec()
                .map_err(|e| ModelError::weights(path, format!("{CONFIG_ENTRY}: {e}")))?;
            let config: Config = serde_json::from_slice(&raw).map_err(|e| {
                ModelError::weights(
                    path,
                    format!("{CONFIG_ENTRY} is not a matr configuration: {e}"),
                )
            })?;
            Some(config)
        }
        None => None,
    };
    let trained_scenes = config.as_ref().and_then(|c| c.trained_scenes.clone());
    let verdict = config.as_ref().and_then(|c| c.verdict.clone());
    let (preset, neighbor_limits) = match (preset, config) {
        (Some(name), config) => (
            Preset::load(name).map_err(ModelError::Preset)?,
            config.and_then(|c| c.neighbor_limits),
        ),
        (None, Some(config)) => (config.preset, config.neighbor_limits),
        (None, None) => {
            return Err(ModelError::NoConfig {
                path: path.to_path_buf(),
            })
        }
    };
    if let Some(limits) = &neighbor_limits {
        if limits.len() != preset.point.num_stages || limits.contains(&0) {
            return Err(ModelError::weights(
                path,
                format!(
                    "neighbour limits {limits:?} do not fit {} stages",
                    preset.point.num_stages
                ),
            ));
        }
    }
    Ok(WeightsFile {
        preset,
        neighbor_limits,
        trained_scenes,
        verdict,
        members: map,
    })
}

/// Writes to `out` a copy of the weights file `path` with `rule` as its verdict (`matr
/// calibrate`): every member unchanged but `matr_config`, whose JSON keeps its bytes and gains
/// (or replaces) the last key `"verdict"`.
pub fn write_with_verdict(path: &Path, out: &Path, rule: &VerdictRule) -> Result<(), ModelError> {
    let mut members = npz::read(path)?;
    let Some(slot) = members.iter_mut().find(|m| m.0 == CONFIG_ENTRY) else {
        return Err(ModelError::NoConfig {
            path: path.to_path_buf(),
        });
    };
    let bad = |e: String| ModelError::weights(path, format!("{CONFIG_ENTRY}: {e}"));
    let raw: Vec<u8> = npyz::NpyFile::new(&slot.1[..])
        .and_then(|f| f.into_vec())
        .map_err(|e| bad(e.to_string()))?;
    let json = config_with_verdict(&raw, rule).map_err(bad)?;
    slot.1 = npz::npy(&[json.len()], json);
    npz::write(out, &members).map_err(ModelError::Npz)
}

/// `raw` (a `matr_config` JSON object) with `"verdict": rule` as its last key: the bytes before
/// it are `raw`'s own, without its earlier verdict if it has one (written by
/// [`write_with_verdict`], hence last: cut at its key, and checked by parsing what is left).
fn config_with_verdict(raw: &[u8], rule: &VerdictRule) -> Result<Vec<u8>, String> {
    const KEY: &str = ",\"verdict\":";
    let not_config = |e: serde_json::Error| format!("not a matr configuration: {e}");
    let config: Config = serde_json::from_slice(raw).map_err(not_config)?;
    let text = std::str::from_utf8(raw).map_err(|e| e.to_string())?;
    let body = match (&config.verdict, text.rfind(KEY)) {
        (None, _) => text
            .trim_end()
            .strip_suffix('}')
            .ok_or("not a JSON object")?,
        (Some(_), Some(at)) => {
            let rest: Config =
                serde_json::from_str(&format!("{}}}", &text[..at])).map_err(not_config)?;
            if rest.verdict.is_some() {
                return Err("its verdict is not its last key".into());
            }
            &text[..at]
        }
        (Some(_), None) => return Err("its verdict is not its last key".into()),
    };
    let rule = serde_json::to_string(rule).map_err(|e| e.to_string())?;
    Ok(format!("{body},\"verdict\":{rule}}}").into_bytes())
}

impl WeightsFile {
    /// Copies the file's arrays into `weights` (declared for `self.preset`), checking that
    /// every name exists with the declared shape as float32 and that no name is left over.
    /// With [`Reshaped::KeepDeclared`], an array whose shape differs from the declared one is
    /// skipped (the declared, freshly initialised tensor stays) and named in the returned list
    /// as `name: file shape -> declared shape`; with [`Reshaped::Refuse`] it is an error.
    pub fn load_into(
        self,
        path: &Path,
        weights: &mut Weights,
        reshaped: Reshaped,
    ) -> Result<Vec<String>, ModelError> {
        let mut kept = Vec::new();
        let mut members = self.members;
        let preset = &self.preset.name;
        let expected: Vec<(String, Vec<usize>)> = weights
            .entries()
            .map(|(n, t, _)| (n.to_string(), t.shape().to_vec()))
            .collect();
        for (name, shape) in &expected {
            let Some(bytes) = members.remove(name) else {
                return Err(ModelError::weights(
                    path,
                    format!("missing tensor '{name}' (expected shape {shape:?}, preset {preset})"),
                ));
            };
            let file = npyz::NpyFile::new(&bytes[..])
                .map_err(|e| ModelError::weights(path, format!("'{name}': {e}")))?;
            let found: Vec<usize> = file.shape().iter().map(|&s| s as usize).collect();
            if &found != shape && reshaped == Reshaped::KeepDeclared {
                kept.push(format!("{name}: {found:?} -> {shape:?}"));
                continue;
            }
            if &found != shape {
                return Err(ModelError::weights(
                    path,
                    format!(
                        "'{name}': expected shape {shape:?}, found {found:?} (preset {preset})"
                    ),
                ));
            }
            let dtype_ok = matches!(file.dtype(), npyz::DType::Plain(t)
                if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4);
            if !dtype_ok || matches!(file.order(), npyz::Order::Fortran) {
                return Err(ModelError::weights(
                    path,
                    format!(
                        "'{name}': expected a C-order float32 array, found dtype {}{} (preset {preset})",
                        file.dtype().descr(),
                        if matches!(file.order(), npyz::Order::Fortran) { ", Fortran order" } else { "" }
                    ),
                ));
            }
            let data: Vec<f32> = file
                .into_vec()
                .map_err(|e| ModelError::weights(path, format!("'{name}': {e} (truncated?)")))?;
            let t = Tensor::new(shape, data)
                .map_err(|e| ModelError::weights(path, format!("'{name}': {e}")))?;
            if t.data().iter().any(|v| !v.is_finite()) {
                return Err(ModelError::weights(
                    path,
                    format!("'{name}' holds NaN or infinite values"),
                ));
            }
            weights.set_by_name(name, t);
        }
        if let Some(name) = members.keys().next() {
            return Err(ModelError::weights(
                path,
                format!("unknown tensor '{name}' (not in preset {preset})"),
            ));
        }
        Ok(kept)
    }
}

/// What [`WeightsFile::load_into`] does with an array whose shape differs from the declared one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reshaped {
    /// An error naming the array (loading a model).
    Refuse,
    /// Keep the declared tensor and report the array (`matr train --init` across an architecture
    /// change: the arrays that still fit are reused, the others start from the initialisation).
    KeepDeclared,
}

impl From<PresetError> for ModelError {
    fn from(e: PresetError) -> Self {
        ModelError::Preset(e)
    }
}

impl From<NpzError> for ModelError {
    fn from(e: NpzError) -> Self {
        ModelError::Npz(e)
    }
}
