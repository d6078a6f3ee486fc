//! 16-bit depth images in millimetres (the 7-Scenes / docs/conventions.md format).

use std::fmt;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageBuffer, ImageError, ImageFormat, ImageReader, Luma};

use super::write_atomic;

/// Raw depth in millimetres, row-major (`mm[row * width + col]`); 0 and 65535 mean "no depth".
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: usize,
    pub height: usize,
    pub mm: Vec<u16>,
}

#[derive(Debug)]
pub enum DepthError {
    /// The file could not be opened, decoded or written.
    Io { path: PathBuf, message: String },
    /// The PNG decoded, but is not single-channel 16-bit (`found` names what it is).
    NotSixteenBit { path: PathBuf, found: String },
    /// `mm.len()` differs from `width * height`.
    SizeMismatch {
        width: usize,
        height: usize,
        len: usize,
    },
}

impl fmt::Display for DepthError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DepthError::Io { path, message } => write!(f, "{}: {message}", path.display()),
            DepthError::NotSixteenBit { path, found } => write!(
                f,
                "{}: depth must be a 16-bit single-channel PNG, found {found}",
                path.display()
            ),
            DepthError::SizeMismatch { width, height, len } => {
                write!(f, "depth image is {width}×{height} but holds {len} values")
            }
        }
    }
}

impl std::error::Error for DepthError {}

impl DepthImage {
    pub fn new(width: usize, height: usize, mm: Vec<u16>) -> Result<Self, DepthError> {
        if mm.len() != width * height {
            return Err(DepthError::SizeMismatch {
                width,
                height,
                len: mm.len(),
            });
        }
        Ok(DepthImage { width, height, mm })
    }

    pub fn get(&self, row: usize, col: usize) -> u16 {
        self.mm[row * self.width + col]
    }

    /// Reads a 16-bit grayscale PNG; 8-bit or colour files are rejected rather than rescaled,
    /// since silently reading 8-bit values as millimetres would be garbage.
    pub fn read_png(path: &Path) -> Result<Self, DepthError> {
        let io = |message: String| DepthError::Io {
            path: path.to_path_buf(),
            message,
        };
        let reader = ImageReader::open(path)
            .map_err(|e| io(format!("cannot open: {e}")))?
            .with_guessed_format()
            .map_err(|e| io(format!("cannot read: {e}")))?;
        let decoded = reader.decode().map_err(|e| io(image_error_sentence(&e)))?;
        match decoded {
            DynamicImage::ImageLuma16(buffer) => {
                let (width, height) = (buffer.width() as usize, buffer.height() as usize);
                Ok(DepthImage {
                    width,
                    height,
                    mm: buffer.into_raw(),
                })
            }
            other => Err(DepthError::NotSixteenBit {
                path: path.to_path_buf(),
                found: format!("{:?}", other.color()),
            }),
        }
    }

    /// The depth as a borrowed 16-bit grey `image` buffer, for encoders. Fails only on a
    /// hand-built value whose `mm` does not match its size.
    pub fn as_image(&self) -> Result<ImageBuffer<Luma<u16>, &[u16]>, DepthError> {
        ImageBuffer::from_raw(self.width as u32, self.height as u32, &self.mm[..]).ok_or(
            DepthError::SizeMismatch {
                width: self.width,
                height: self.height,
                len: self.mm.len(),
            },
        )
    }

    /// Writes a 16-bit grayscale PNG (via a temporary file, so no partial file is left behind).
    pub fn write_png(&self, path: &Path) -> Result<(), DepthError> {
        let io = |message: String| DepthError::Io {
            path: path.to_path_buf(),
            message,
        };
        let buffer = self.as_image()?;
        let mut bytes = Cursor::new(Vec::new());
        buffer
            .write_to(&mut bytes, ImageFormat::Png)
            .map_err(|e| io(format!("cannot encode PNG: {e}")))?;
        write_atomic(path, bytes.get_ref()).map_err(|e| io(format!("cannot write: {e}")))
    }
}

/// An image decoder's error as a sentence, for every image reader (depth here, colour in
/// `data::colour`) (the decoders' own texts are debug dumps, such as
/// `Format error decoding Png: ChunkType { type: \0\0\0\0, … }`).
pub fn image_error_sentence(e: &ImageError) -> String {
    let kind = |format: Option<ImageFormat>| match format {
        Some(ImageFormat::Png) => "PNG",
        Some(ImageFormat::Jpeg) => "JPEG",
        _ => "PNG or JPEG",
    };
    match e {
        ImageError::IoError(io) if io.kind() == std::io::ErrorKind::NotFound => {
            "no such file".into()
        }
        ImageError::IoError(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            "is not a readable image: the file is truncated".into()
        }
        ImageError::IoError(io) => format!("cannot be read: {io}"),
        ImageError::Decoding(d) => {
            let format = match d.format_hint() {
                image::error::ImageFormatHint::Exact(f) => Some(f),
                _ => None,
            };
            format!(
                "is not a readable {}: the file is truncated or corrupt",
                kind(format)
            )
        }
        ImageError::Unsupported(_) => {
            "is not a PNG or JPEG image (an unknown or unsupported format)".into()
        }
        ImageError::Limits(_) => "is too large an image to decode".into(),
        ImageError::Parameter(_) | ImageError::Encoding(_) => {
            "is not a readable PNG or JPEG: the file is truncated or corrupt".into()
        }
    }
}
