//! The 2D3D-MATR network (docs/method/): one file per part, each a struct of parameter ids
//! declared under the official PyTorch names and a `forward` on an engine tape.
//!
//! - [`preset`]: every constant of a model, from `presets/`;
//! - [`weights`] and [`npz`]: parameters and buffers, `.npz` files with a `matr_config` entry;
//! - [`layers`]: convolutions, linear maps, group norms, BasicBlock, Unary;
//! - [`loss`]: the circle losses (coarse, overlap-scaled; fine, on sampled pairs);
//! - [`image_backbone`]: ResNet-FPN → L4 and F_img;
//! - [`kpconv`] and [`point_backbone`]: rigid KPConv, KPFCNN → S1..S4 and F_pcd;
//! - [`transformer`]: the fusion transformer;
//! - [`patch_pyramid`]: the three-level image node features;
//! - [`patches`]: back-projection, projection, image and point patches, patch-pair overlaps
//!   (no parameters);
//! - [`matching`]: coarse and fine matching at test time (no parameters);
//! - [`input`]: an image, depth and cloud prepared for the network (resize, pyramid);
//! - [`dump`]: every input and output of one pair as named arrays (`matr features`);
//! - [`network`]: the whole model on one pair, `forward_train` (losses) and `forward_eval`
//!   (matching).

pub mod dump;
pub mod image_backbone;
pub mod input;
pub mod kpconv;
pub mod layers;
pub mod loss;
pub mod matching;
pub mod network;
pub mod npz;
pub mod patch_pyramid;
pub mod patches;
pub mod point_backbone;
pub mod preset;
pub mod transformer;
pub mod weights;

use std::fmt;
use std::path::{Path, PathBuf};

use crate::rng::SplitMix64;
pub use image_backbone::{FinePixels, ImageBackbone, ImageFeatures};
pub use patch_pyramid::PatchPyramid;
pub use point_backbone::{PointBackbone, PointFeatures, PointGraph};
pub use preset::Preset;
pub use transformer::FusionTransformer;
pub use weights::{Builder, Weights};

/// Everything that can go wrong building, loading or saving a model.
#[derive(Debug)]
pub enum ModelError {
    Preset(preset::PresetError),
    Npz(npz::NpzError),
    /// A weights file that does not fit its preset (the message names the tensor and shapes).
    Weights {
        path: PathBuf,
        problem: String,
    },
    /// A weights file without its `matr_config` entry (e.g. a converted checkpoint) and no
    /// preset given to read it with.
    NoConfig {
        path: PathBuf,
    },
    /// An engine error inside a forward pass (names the op and shapes).
    Engine(autodiff::Error),
    Patches(patches::PatchError),
    Matching(matching::MatchingError),
    /// The pair given to the network does not fit it (the message says how).
    Input(String),
}

impl ModelError {
    pub(crate) fn weights(path: &Path, problem: impl Into<String>) -> Self {
        ModelError::Weights {
            path: path.to_path_buf(),
            problem: problem.into(),
        }
    }
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelError::Preset(e) => write!(f, "{e}"),
            ModelError::Npz(e) => write!(f, "{e}"),
            ModelError::Weights { path, problem } => write!(f, "{}: {problem}", path.display()),
            ModelError::NoConfig { path } => write!(
                f,
                "{}: no '{}' entry (a converted checkpoint?): its preset must be given",
                path.display(),
                weights::CONFIG_ENTRY
            ),
            ModelError::Engine(e) => write!(f, "{e}"),
            ModelError::Patches(e) => write!(f, "{e}"),
            ModelError::Matching(e) => write!(f, "{e}"),
            ModelError::Input(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for ModelError {}

impl From<autodiff::Error> for ModelError {
    fn from(e: autodiff::Error) -> Self {
        ModelError::Engine(e)
    }
}

/// The four top-level modules under their official prefixes, in `state_dict` order.
pub const MODULES: [&str; 4] = ["img_backbone", "pcd_backbone", "transformer", "img_pyramid"];

/// The whole network: its preset, weights and parts.
#[derive(Clone, Debug)]
pub struct Model {
    pub preset: Preset,
    pub weights: Weights,
    /// Calibrated neighbour limits, when known (stored with the weights).
    pub neighbor_limits: Option<Vec<usize>>,
    /// The scenes these weights were trained on, when recorded (`matr train` records them).
    pub trained_scenes: Option<Vec<String>>,
    /// The verdict's rule calibrated for these weights, when they carry one (docs/verdict.md).
    pub verdict: Option<crate::eval::verdict::VerdictRule>,
    pub image: ImageBackbone,
    pub point: PointBackbone,
    pub transformer: FusionTransformer,
    pub pyramid: PatchPyramid,
}

impl Model {
    /// A freshly initialised model (seeded, PyTorch's default initialisation).
    pub fn new(preset: &Preset, seed: u64) -> Model {
        let mut weights = Weights::default();
        let mut rng = SplitMix64::new(seed);
        let mut b = Builder::new(&mut weights, &mut rng);
        let image = ImageBackbone::new(&mut b.scope(MODULES[0]), preset);
        let point = PointBackbone::new(&mut b.scope(MODULES[1]), preset);
        let transformer = FusionTransformer::new(&mut b.scope(MODULES[2]), preset);
        let pyramid = PatchPyramid::new(&mut b.scope(MODULES[3]), preset);
        Model {
            preset: preset.clone(),
            weights,
            neighbor_limits: None,
            trained_scenes: None,
            verdict: None,
            image,
            point,
            transformer,
            pyramid,
        }
    }

    /// Loads a weights file; `preset` (a name or path) is needed only for files without a
    /// `matr_config` entry, and overrides the file's preset otherwise.
    pub fn load(path: &Path, preset: Option<&str>) -> Result<Model, ModelError> {
        Self::from_weights_file(path, weights::read(path, preset)?)
    }

    /// [`Model::load`] of a weights archive in memory (the weights `matr demo` embeds); `path`
    /// names it in errors.
    pub fn load_bytes(bytes: &[u8], path: &Path) -> Result<Model, ModelError> {
        Self::from_weights_file(path, weights::read_bytes(bytes, path, None)?)
    }

    /// The model `file` describes, with its arrays (read from `path`, named in errors).
    pub fn from_weights_file(path: &Path, file: weights::WeightsFile) -> Result<Model, ModelError> {
        Self::from_weights_file_reshaped(path, file, 0, weights::Reshaped::Refuse)
            .map(|(model, _)| model)
    }

    /// [`Model::from_weights_file`], with arrays whose shape changed handled by `reshaped`:
    /// those kept at the declared shape are initialised from `seed` and listed.
    pub fn from_weights_file_reshaped(
        path: &Path,
        file: weights::WeightsFile,
        seed: u64,
        reshaped: weights::Reshaped,
    ) -> Result<(Model, Vec<String>), ModelError> {
        let mut model = Model::new(&file.preset, seed);
        model.neighbor_limits = file.neighbor_limits.clone();
        model.trained_scenes = file.trained_scenes.clone();
        model.verdict = file.verdict.clone();
        let kept = file.load_into(path, &mut model.weights, reshaped)?;
        Ok((model, kept))
    }

    /// Saves the weights with the preset and neighbour limits (atomically).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        weights::save(
            path,
            &self.weights,
            &self.preset,
            self.neighbor_limits.as_deref(),
            self.trained_scenes.as_deref(),
        )
    }

    /// The verdict's rule: the calibrated one, else the documented default (`true` when it is the
    /// default, which callers say on stderr).
    pub fn verdict_rule(&self) -> (crate::eval::verdict::VerdictRule, bool) {
        match &self.verdict {
            Some(rule) => (rule.clone(), false),
            None => (crate::eval::verdict::VerdictRule::default(), true),
        }
    }

    /// The neighbour limits to build pyramids with: calibrated ones, else the preset's default.
    pub fn limits(&self) -> &[usize] {
        self.neighbor_limits
            .as_deref()
            .unwrap_or(&self.preset.default_neighbor_limits)
    }

    /// Trainable scalars per (module, part), in declaration order: the first two components of
    /// each parameter name (`img_backbone` / `encoder1`, …).
    pub fn parameter_table(&self) -> Vec<(String, String, usize)> {
        let mut rows: Vec<(String, String, usize)> = Vec::new();
        for (name, t, trainable) in self.weights.entries() {
            if !trainable {
                continue;
            }
            let mut parts = name.splitn(3, '.');
            let module = parts.next().unwrap_or_default().to_string();
            let part = parts.next().unwrap_or_default().to_string();
            match rows.last_mut() {
                Some(last) if last.0 == module && last.1 == part => last.2 += t.numel(),
                _ => rows.push((module, part, t.numel())),
            }
        }
        rows
    }
}
