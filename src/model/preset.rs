//! Presets: every constant of a model (topology, widths, input size, matching and loss
//! constants, training schedule) in one serde-parsed file, chosen by `--preset NAME` (a file of
//! `presets/`, built into the binary) or `--preset path/to/file.json`.
//!
//! Files are JSON with whole-line `//` comments (the reasoning behind a preset's numbers lives
//! beside them). The paper presets follow docs/method/00-overview.md: `paper-7scenes` and
//! `paper-rgbdv2` differ only in the matching constants and the test point cap.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

/// The presets shipped in `presets/`, by name.
const BUILT_IN: &[(&str, &str)] = &[
    (
        "paper-7scenes",
        include_str!("../../presets/paper-7scenes.json"),
    ),
    (
        "paper-rgbdv2",
        include_str!("../../presets/paper-rgbdv2.json"),
    ),
    ("cpu", include_str!("../../presets/cpu.json")),
];

/// A complete model configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preset {
    pub name: String,
    pub image: ImageConfig,
    pub point: PointConfig,
    pub transformer: TransformerConfig,
    pub matching: MatchingConfig,
    pub loss: LossConfig,
    pub train: TrainConfig,
    /// Neighbour limits per pyramid level used when a weights file carries no calibrated ones
    /// (a converted official checkpoint); docs/method/03-point-backbone.md §3.1.
    pub default_neighbor_limits: Vec<usize>,
}

/// Image backbone (docs/method/02-image-backbone.md) and the image side of the patch pyramid.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageConfig {
    /// Input size the model is built for; other sizes are resized (intrinsics scaled).
    pub height: usize,
    pub width: usize,
    pub input_channels: usize,
    /// Width of E1/E2; E3 has twice, E4 (and L4) four times this.
    pub base_channels: usize,
    /// Channels of F_img, the fine image features.
    pub output_channels: usize,
    /// Grid the coarse map is resized to before the transformer (24×32); the patch pyramid
    /// halves it twice (docs/method/05-patch-pyramid.md).
    pub coarse_grid: [usize; 2],
}

/// Point backbone, KPFCNN (docs/method/03-point-backbone.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointConfig {
    pub num_stages: usize,
    /// Voxel size of level 0 (m).
    pub base_voxel: f32,
    pub kernel_points: usize,
    /// KPConv radius = radius_factor × voxel of the level.
    pub radius_factor: f32,
    /// Influence extent σ = sigma_factor × voxel of the level.
    pub sigma_factor: f32,
    pub input_dim: usize,
    /// Width of enc1_1; stage s (1-based) outputs init_dim·2^s channels.
    pub init_dim: usize,
    /// Channels of F_pcd, the fine point features.
    pub output_dim: usize,
    /// At most this many members per point patch (docs/method/06-patches.md §6.4).
    pub patch_points: usize,
    /// Training clouds are capped at this many points (random subset).
    pub max_points_train: usize,
    /// Test clouds are capped too when set.
    pub max_points_test: Option<usize>,
}

/// Fusion transformer (docs/method/04-transformer.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    pub hidden_dim: usize,
    pub output_dim: usize,
    pub num_heads: usize,
    /// The block schedule, each `"self"` or `"cross"`.
    pub blocks: Vec<BlockKind>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BlockKind {
    #[serde(rename = "self")]
    SelfAttention,
    Cross,
}

/// Coarse and fine matching (docs/method/07-coarse-matching.md, 08-fine-matching.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MatchingConfig {
    pub coarse_topk: usize,
    /// Feature-distance threshold on coarse pairs.
    pub coarse_threshold: f32,
    /// At least this many coarse pairs are kept (a floor, not a cap).
    pub min_coarse_pairs: usize,
    pub fine_topk: usize,
    /// Fine matches need (cos + 1)/2 above this.
    pub fine_score_threshold: f32,
    /// Pair filter of the dataset loader (metadata overlap).
    pub min_pair_overlap: Option<f32>,
}

/// Circle losses and ground-truth radii (docs/method/09-losses.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    pub positive_margin: f32,
    pub negative_margin: f32,
    pub positive_optimal: f32,
    pub negative_optimal: f32,
    pub coarse_log_scale: f32,
    pub fine_log_scale: f32,
    pub coarse_positive_overlap: f32,
    pub coarse_negative_overlap: f32,
    pub matching_radius_3d: f32,
    pub matching_radius_2d: f32,
    pub fine_negative_radius_3d: f32,
    pub fine_negative_radius_2d: f32,
    pub fine_max_correspondences: usize,
    pub coarse_weight: f32,
    pub fine_weight: f32,
}

/// Optimiser and schedule (docs/method/10-training.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub learning_rate: f32,
    pub weight_decay: f32,
    /// StepLR factor applied after every epoch.
    pub lr_decay: f32,
    pub epochs: usize,
    pub seed: u64,
}

#[derive(Debug)]
pub enum PresetError {
    /// Neither a built-in name nor a readable file.
    Unknown { name: String },
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The text does not parse as a preset (serde's message names the field).
    Parse { source: String, problem: String },
    /// It parses, but the numbers are inconsistent.
    Invalid { source: String, problem: String },
}

impl fmt::Display for PresetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PresetError::Unknown { name } => {
                write!(
                f,
                "unknown preset '{name}': built-in presets are {}; or give a path to a .json file",
                BUILT_IN.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
            )
            }
            PresetError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            PresetError::Parse { source, problem } => {
                write!(f, "preset {source}: {problem}")
            }
            PresetError::Invalid { source, problem } => {
                write!(f, "preset {source}: {problem}")
            }
        }
    }
}

impl std::error::Error for PresetError {}

/// Drops whole-line `//` comments, keeping line numbers for serde's messages.
fn strip_comments(text: &str) -> String {
    text.lines()
        .map(|l| {
            if l.trim_start().starts_with("//") {
                ""
            } else {
                l
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

impl Preset {
    /// A built-in preset by name, or a preset file when `name_or_path` names an existing file
    /// (or contains a path separator or ends in `.json`).
    pub fn load(name_or_path: &str) -> Result<Preset, PresetError> {
        if let Some((_, text)) = BUILT_IN.iter().find(|(n, _)| *n == name_or_path) {
            return Preset::parse(text, &format!("'{name_or_path}'"));
        }
        let path = Path::new(name_or_path);
        let looks_like_path = name_or_path.contains(std::path::MAIN_SEPARATOR)
            || name_or_path.ends_with(".json")
            || path.is_file();
        if !looks_like_path {
            return Err(PresetError::Unknown {
                name: name_or_path.to_string(),
            });
        }
        let text = std::fs::read_to_string(path).map_err(|source| PresetError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Preset::parse(&text, &path.display().to_string())
    }

    /// Parses and validates preset text; `source` names it in errors.
    pub fn parse(text: &str, source: &str) -> Result<Preset, PresetError> {
        let preset: Preset =
            serde_json::from_str(&strip_comments(text)).map_err(|e| PresetError::Parse {
                source: source.to_string(),
                problem: e.to_string(),
            })?;
        preset.validate().map_err(|problem| PresetError::Invalid {
            source: source.to_string(),
            problem,
        })?;
        Ok(preset)
    }

    /// The names of the built-in presets.
    pub fn built_in_names() -> impl Iterator<Item = &'static str> {
        BUILT_IN.iter().map(|(n, _)| *n)
    }

    fn validate(&self) -> Result<(), String> {
        let img = &self.image;
        let [gh, gw] = img.coarse_grid;
        if img.height % 8 != 0 || img.width % 8 != 0 || img.height == 0 || img.width == 0 {
            return Err(format!(
                "image {}×{} must be a positive multiple of 8 on both axes (three stride-2 stages)",
                img.height, img.width
            ));
        }
        if gh % 4 != 0 || gw % 4 != 0 || img.height % gh != 0 || img.width % gw != 0 {
            return Err(format!(
                "coarse grid {gh}×{gw} must divide the image {}×{} and be a multiple of 4 (two halvings)",
                img.height, img.width
            ));
        }
        if (img.height / gh) % 2 != 0 || (img.width / gw) % 2 != 0 {
            return Err(format!(
                "coarse grid {gh}×{gw}: the finest patches ({}×{} px) must have even sides \
                 (patches sample the even rows and columns of their block)",
                img.height / gh,
                img.width / gw
            ));
        }
        for (what, c) in [
            ("image.base_channels", img.base_channels),
            ("image.output_channels", img.output_channels),
            ("point.init_dim", self.point.init_dim),
            ("point.output_dim", self.point.output_dim),
            ("transformer.hidden_dim", self.transformer.hidden_dim),
            ("transformer.output_dim", self.transformer.output_dim),
        ] {
            if c < 8 || c % 8 != 0 {
                return Err(format!(
                    "{what} = {c}: widths must be multiples of 8 (GroupNorm groups of ≥ 8 channels, docs/method/02-image-backbone.md)"
                ));
            }
        }
        if self.point.num_stages != 4 {
            return Err(format!(
                "point.num_stages = {}: the KPFCNN topology here has 4 stages",
                self.point.num_stages
            ));
        }
        if self.default_neighbor_limits.len() != self.point.num_stages
            || self.default_neighbor_limits.contains(&0)
        {
            return Err(format!(
                "default_neighbor_limits {:?} must hold one positive limit per stage ({})",
                self.default_neighbor_limits, self.point.num_stages
            ));
        }
        if self.point.kernel_points != super::kpconv::KERNEL_POINTS.len() {
            return Err(format!(
                "point.kernel_points = {}: only the {}-point disposition is tabulated",
                self.point.kernel_points,
                super::kpconv::KERNEL_POINTS.len()
            ));
        }
        let t = &self.transformer;
        if t.num_heads == 0 || t.hidden_dim % t.num_heads != 0 {
            return Err(format!(
                "transformer.hidden_dim {} is not divisible by num_heads {}",
                t.hidden_dim, t.num_heads
            ));
        }
        if t.output_dim != t.hidden_dim {
            return Err(format!(
                "transformer.output_dim {} must equal hidden_dim {} (the patch pyramid's blocks keep the width)",
                t.output_dim, t.hidden_dim
            ));
        }
        if self.point.input_dim != 1 {
            return Err("point.input_dim must be 1 (a column of ones)".into());
        }
        if self.image.input_channels != 1 {
            return Err("image.input_channels must be 1 (grey image)".into());
        }
        Ok(())
    }

    /// Channels of the image encoder stages E1–E2, E3, E4 (= L4).
    pub fn image_stage_channels(&self) -> [usize; 3] {
        let b = self.image.base_channels;
        [b, 2 * b, 4 * b]
    }

    /// Output channels of point stages 1..=4.
    pub fn point_stage_channels(&self) -> Vec<usize> {
        (1..=self.point.num_stages)
            .map(|s| self.point.init_dim << s)
            .collect()
    }

    /// The settings (dotted paths such as `image.height`) whose values differ from `other`'s,
    /// sorted; the name is not a setting.
    pub fn differences(&self, other: &Preset) -> Vec<String> {
        fn walk(a: &serde_json::Value, b: &serde_json::Value, path: &str, out: &mut Vec<String>) {
            match (a, b) {
                (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
                    for (key, value) in a {
                        let child = if path.is_empty() {
                            key.clone()
                        } else {
                            format!("{path}.{key}")
                        };
                        walk(value, &b[key], &child, out);
                    }
                }
                _ if a != b => out.push(path.to_string()),
                _ => {}
            }
        }
        let value = |preset: &Preset| {
            let mut v = serde_json::to_value(preset).expect("a preset always serialises");
            v["name"] = serde_json::Value::Null;
            v
        };
        let mut out = Vec::new();
        walk(&value(self), &value(other), "", &mut out);
        out
    }

    /// Canonical JSON (no comments), for the `matr_config` entry of weights files.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a preset always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn built_in_presets_parse_and_differ_only_where_documented() {
        let a = Preset::load("paper-7scenes").unwrap();
        let b = Preset::load("paper-rgbdv2").unwrap();
        Preset::load("cpu").unwrap();
        // The two paper presets share everything but matching constants and the test cap.
        let mut b_as_a = b.clone();
        b_as_a.name = a.name.clone();
        b_as_a.matching = a.matching.clone();
        b_as_a.point.max_points_test = a.point.max_points_test;
        assert_eq!(a, b_as_a);
        assert_ne!(a.matching, b.matching);
        assert_eq!(
            a.to_json(),
            Preset::parse(&a.to_json(), "round trip").unwrap().to_json()
        );
    }

    #[test]
    fn image_radii_are_the_references_scaled_to_the_input_width() {
        // The reference's 8 / 12 px are at 640 px wide; a preset at another width must scale
        // them, or its labels ask for matches looser (or tighter) than the PnP tolerance.
        for name in Preset::built_in_names() {
            let p = Preset::load(name).unwrap();
            let scale = p.image.width as f32 / 640.0;
            assert_eq!(p.loss.matching_radius_2d, 8.0 * scale, "{name}");
            assert_eq!(p.loss.fine_negative_radius_2d, 12.0 * scale, "{name}");
            assert_eq!(p.image.height * 4, p.image.width * 3, "{name}: 4:3 input");
        }
    }

    #[test]
    fn differences_name_the_settings_that_differ() {
        let a = Preset::load("paper-7scenes").unwrap();
        let b = Preset::load("paper-rgbdv2").unwrap();
        assert!(a.differences(&a).is_empty());
        let mut expected: Vec<String> = ["point.max_points_test"].map(String::from).to_vec();
        let (ma, mb) = (
            serde_json::to_value(&a.matching).unwrap(),
            serde_json::to_value(&b.matching).unwrap(),
        );
        for (key, value) in ma.as_object().unwrap() {
            if mb[key] != *value {
                expected.push(format!("matching.{key}"));
            }
        }
        expected.sort();
        assert!(expected.len() > 1);
        assert_eq!(a.differences(&b), expected);
        let mut c = a.clone();
        c.name = "renamed".into();
        c.image.height = 240;
        assert_eq!(c.differences(&a), ["image.height"]);
    }

    #[test]
    fn bad_presets_are_named_errors() {
        let e = Preset::load("no-such-preset").unwrap_err().to_string();
        assert!(
            e.contains("no-such-preset") && e.contains("paper-7scenes"),
            "{e}"
        );
        let text = include_str!("../../presets/paper-7scenes.json")
            .replace("\"height\": 480", "\"height\": 484");
        let e = Preset::parse(&text, "edited").unwrap_err().to_string();
        assert!(e.contains("edited") && e.contains("484"), "{e}");
        let text = include_str!("../../presets/paper-7scenes.json")
            .replace("\"num_heads\"", "\"num_hedas\"");
        assert!(Preset::parse(&text, "x").is_err());
    }
}
