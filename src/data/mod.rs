//! Dataset readers, the benchmark builder (`matr prepare`) and the training / evaluation loader.
//!
//! - [`sequence`]: 7-Scenes-style RGB-D sequences (also SUN3D / 3DMatch frames) and RGB-D Scenes V2;
//! - [`tum`]: TUM RGB-D sequences (listed by timestamp, associated, poses interpolated);
//! - [`poses`]: users' own captures (image and depth folders, a pose per line, a K file);
//! - [`splits`]: the official 7-Scenes sequence split and the train / val rule;
//! - [`colour`]: the 7-Scenes 585/525 colour zoom and the grayscale conversion of
//!   docs/method/01-data.md §1.2;
//! - [`metadata`]: the `metadata.jsonl` records of docs/conventions.md;
//! - [`prepare`]: fragments, overlaps, pairs and the prepared folder;
//! - [`loader`]: prepared folder → training / evaluation samples, in the background;
//! - [`augment`]: the training-time image augmentation (photometric changes, zoom and crop);

pub mod augment;
pub mod colour;
pub mod loader;
pub mod metadata;
pub mod poses;
pub mod prepare;
pub mod sequence;
pub mod splits;
pub mod tum;

use std::fmt;
use std::path::{Path, PathBuf};

/// Everything that can go wrong while reading a dataset or writing a prepared folder.
/// Every variant names the file (or folder) it is about, or the option at fault.
#[derive(Debug)]
pub enum DataError {
    /// The operating system refused to read, write, list or rename a path.
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The file exists but its content is not what the format says.
    Format { path: PathBuf, problem: String },
    /// A frame lacks one of its files (colour, depth or pose).
    MissingFile { path: PathBuf, frame: u32 },
    /// A pose that is not a rigid 4×4 transform.
    NotRigid { path: PathBuf, problem: String },
    /// Colour and depth (or two frames of one sequence) differ in size.
    SizeMismatch {
        path: PathBuf,
        expected: (u32, u32),
        found: (u32, u32),
    },
    /// A folder with no usable frames / records.
    Empty { path: PathBuf, what: String },
    /// The output exists and `force` was not set.
    OutputExists { path: PathBuf },
    /// An option is out of range (its field name and why); no file is involved.
    InvalidOption { name: &'static str, problem: String },
    /// A sequence's fused fragments disagree with its images' depth under the ground truth
    /// (`prepare`'s label check): its poses, depth scale or intrinsics are read wrong.
    LabelCheck {
        path: PathBuf,
        check: Box<prepare::LabelCheck>,
    },
}

impl DataError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn format(path: &Path, problem: impl Into<String>) -> Self {
        DataError::Format {
            path: path.to_path_buf(),
            problem: problem.into(),
        }
    }

    /// Wraps an error of the geometry layer about `path`; their messages already start with the
    /// path, which is kept once.
    pub(crate) fn about(path: &Path, error: impl fmt::Display) -> Self {
        let message = error.to_string();
        let prefix = format!("{}: ", path.display());
        let problem = message
            .strip_prefix(&prefix)
            .unwrap_or(&message)
            .to_string();
        DataError::Format {
            path: path.to_path_buf(),
            problem,
        }
    }
}

impl fmt::Display for DataError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DataError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            DataError::Format { path, problem } => write!(f, "{}: {problem}", path.display()),
            DataError::MissingFile { path, frame } => {
                write!(f, "{}: missing (needed by frame {frame})", path.display())
            }
            DataError::NotRigid { path, problem } => {
                write!(
                    f,
                    "{}: not a rigid 4x4 transform ({problem})",
                    path.display()
                )
            }
            DataError::SizeMismatch {
                path,
                expected,
                found,
            } => write!(
                f,
                "{}: image is {}x{} but {}x{} was expected",
                path.display(),
                found.0,
                found.1,
                expected.0,
                expected.1
            ),
            DataError::Empty { path, what } => write!(f, "{}: {what}", path.display()),
            DataError::OutputExists { path } => write!(
                f,
                "{}: already exists (set `force` to replace it)",
                path.display()
            ),
            DataError::InvalidOption { name, problem } => write!(f, "option {name}: {problem}"),
            DataError::LabelCheck { path, check } => write!(
                f,
                "{}: label check failed for {}: {check}; the fragments do not fit the images' \
                 depth under the ground truth: check the pose direction, the depth scale and the \
                 intrinsics (a negative focal length included)",
                path.display(),
                check.sequence
            ),
        }
    }
}

impl std::error::Error for DataError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            DataError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
