//! `metadata.jsonl`: one image–fragment pair per line, every field of docs/conventions.md (plus
//! optional timestamps).

use super::DataError;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use std::path::Path;

/// One pair of a prepared folder. Paths are relative to the folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairRecord {
    /// `<scene>/<sequence>/img<frame>-frag<first frame>`, six-digit frame numbers.
    pub id: String,
    pub scene: String,
    pub sequence: String,
    pub image_frame: u32,
    pub fragment_first_frame: u32,
    pub fragment_last_frame: u32,
    pub image: String,
    pub depth: String,
    pub cloud: String,
    /// `[fx, fy, cx, cy]`, valid for both `image` and `depth`.
    pub intrinsics: [f64; 4],
    /// Fragment frame → image camera frame, row-major.
    pub cloud_to_image: [[f64; 4]; 4],
    pub overlap: f64,
    /// Capture times in seconds of the image and of the fragment's first and last frames, for
    /// datasets listed by time (TUM RGB-D); absent otherwise. Optional extensions of
    /// docs/conventions.md.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_timestamp: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fragment_first_timestamp: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fragment_last_timestamp: Option<f64>,
}

impl PairRecord {
    pub fn make_id(scene: &str, sequence: &str, image_frame: u32, fragment_first: u32) -> String {
        format!("{scene}/{sequence}/img{image_frame:06}-frag{fragment_first:06}")
    }
}

/// Reads every record of a `metadata.jsonl`; a malformed line is an error naming the line.
pub fn read_metadata(path: &Path) -> Result<Vec<PairRecord>, DataError> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut records = Vec::new();
    for (number, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|e| DataError::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        let record: PairRecord = serde_json::from_str(&line)
            .map_err(|e| DataError::format(path, format!("line {}: {e}", number + 1)))?;
        records.push(record);
    }
    Ok(records)
}

/// Writes records to `path` through a temporary sibling renamed at the end, so an interrupted
/// write never leaves a half-written file under the final name.
pub fn write_metadata(path: &Path, records: &[PairRecord]) -> Result<(), DataError> {
    let mut text = Vec::new();
    for record in records {
        serde_json::to_writer(&mut text, record)
            .map_err(|e| DataError::format(path, e.to_string()))?;
        text.push(b'\n');
    }
    write_atomically(path, &text)
}

/// Writes bytes to `path` via `path.tmp` and a rename.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let mut file = std::fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    file.write_all(bytes).map_err(|e| DataError::io(&tmp, e))?;
    file.sync_all().map_err(|e| DataError::io(&tmp, e))?;
    drop(file);
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}
