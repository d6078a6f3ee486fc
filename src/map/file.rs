//! The map file (`matr map --out MAP`), binary little endian:
//!
//! ```text
//! magic     8 bytes  "MATRMAP\0"
//! version   u32      FORMAT_VERSION
//! header    u64 length, then UTF-8 JSON: {"voxel", "crop_size", "points": N,
//!                    "frames": [{"scene", "sequence", "number"}], "crops": [{"points": n_c, "cameras": m_c}]}
//! poses     per frame 12 f64: its camera-to-world, rows 0–2 of the 4×4, row-major
//! points    N × 3 f32, world frame
//! colours   N × 3 u8, RGB
//! crops     per crop 16 f64: centre (3), half size, crop_to_world rows 0–2 (12)
//! cameras   per crop m_c × (u32 frame index, u32 voxels)
//! indices   per crop n_c × u32 point indices, ascending
//! checksum  u64 FNV-1a of every byte before it
//! ```
//!
//! Numbers that must round-trip exactly (poses, points) are binary; the JSON holds names and
//! counts only. Reading checks the magic, the version, the length the header implies (a
//! truncated file says how many bytes it lacks), the checksum, and then the content itself (rigid
//! poses, finite points, indices in range), so a bad file is one line naming it, never a panic.

use super::{Crop, Map, MapError, MapFrame};
use crate::geometry::Rigid;
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"MATRMAP\0";
/// Bumped whenever the layout changes; other versions are refused.
pub const FORMAT_VERSION: u32 = 1;

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    voxel: f64,
    crop_size: f64,
    points: usize,
    frames: Vec<FrameName>,
    crops: Vec<CropCounts>,
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameName {
    scene: String,
    sequence: String,
    number: u32,
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CropCounts {
    points: usize,
    cameras: usize,
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

fn put_rigid(out: &mut Vec<u8>, t: &Rigid) {
    for row in &t.to_rows()[..3] {
        for v in row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

/// The map's bytes (see the module doc).
pub fn to_bytes(map: &Map) -> Vec<u8> {
    let header = Header {
        voxel: map.voxel,
        crop_size: map.crop_size,
        points: map.points.len(),
        frames: map
            .frames
            .iter()
            .map(|f| FrameName {
                scene: f.scene.clone(),
                sequence: f.sequence.clone(),
                number: f.number,
            })
            .collect(),
        crops: map
            .crops
            .iter()
            .map(|c| CropCounts {
                points: c.points.len(),
                cameras: c.cameras.len(),
            })
            .collect(),
    };
    let json = serde_json::to_vec(&header).expect("plain data serialises");
    let mut out = Vec::with_capacity(json.len() + 16 * map.points.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    for f in &map.frames {
        put_rigid(&mut out, &f.camera_to_world);
    }
    for p in &map.points {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    for c in &map.colours {
        out.extend_from_slice(c);
    }
    for crop in &map.crops {
        for v in crop.centre.iter().chain([&crop.half_size]) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        put_rigid(&mut out, &crop.crop_to_world);
    }
    for crop in &map.crops {
        for (frame, count) in &crop.cameras {
            out.extend_from_slice(&frame.to_le_bytes());
            out.extend_from_slice(&count.to_le_bytes());
        }
    }
    for crop in &map.crops {
        for i in &crop.points {
            out.extend_from_slice(&i.to_le_bytes());
        }
    }
    let sum = fnv1a(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    out
}

/// Writes the map file atomically.
pub fn write_map(path: &Path, map: &Map) -> Result<(), MapError> {
    crate::geometry::write_atomic(path, &to_bytes(map)).map_err(|e| MapError::Io {
        path: path.to_path_buf(),
        message: format!("cannot write: {e}"),
    })
}

/// Reads and checks a map file.
pub fn read_map(path: &Path) -> Result<Map, MapError> {
    let bytes = std::fs::read(path).map_err(|e| MapError::Io {
        path: path.to_path_buf(),
        message: format!("cannot read: {e}"),
    })?;
    from_bytes(&bytes).map_err(|problem| MapError::Format {
        path: path.to_path_buf(),
        problem,
    })
}

/// A cursor over the bytes whose reads cannot run past the end (the length is checked first).
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> &[u8] {
        let s = &self.bytes[self.at..self.at + n];
        self.at += n;
        s
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take(4).try_into().expect("4 bytes"))
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take(4).try_into().expect("4 bytes"))
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take(8).try_into().expect("8 bytes"))
    }
    fn rigid(&mut self, what: &str) -> Result<Rigid, String> {
        let mut rows = [[0.0, 0.0, 0.0, 1.0]; 4];
        for row in rows.iter_mut().take(3) {
            for v in row.iter_mut() {
                *v = self.f64();
            }
        }
        Rigid::from_rows(&rows).map_err(|e| format!("{what}: not a rigid transform: {e}"))
    }
}

/// Parses the bytes of a map file; the error is the problem, without the path.
pub fn from_bytes(bytes: &[u8]) -> Result<Map, String> {
    const PREAMBLE: usize = 8 + 4 + 8;
    let head = bytes.len().min(MAGIC.len());
    if bytes[..head] != MAGIC[..head] {
        return Err("no MATRMAP magic (not a map file written by `matr map`)".into());
    }
    if bytes.len() < PREAMBLE {
        return Err(format!("truncated ({} bytes)", bytes.len()));
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version != FORMAT_VERSION {
        return Err(format!(
            "format version {version}, this matr reads version {FORMAT_VERSION} (rebuild the map \
             with this matr's `matr map`)"
        ));
    }
    let header_len = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
    let header_end = (header_len as usize)
        .checked_add(PREAMBLE)
        .filter(|&e| e <= bytes.len() && header_len < u32::MAX as u64)
        .ok_or_else(|| format!("truncated ({} bytes, inside the header)", bytes.len()))?;
    let header: Header = serde_json::from_slice(&bytes[PREAMBLE..header_end])
        .map_err(|e| format!("bad header: {e}"))?;
    let n = header.points;
    let index_count: usize = header.crops.iter().map(|c| c.points).sum();
    let camera_count: usize = header.crops.iter().map(|c| c.cameras).sum();
    let expected = [
        header.frames.len() * 96,
        n * 15,
        header.crops.len() * 128,
        camera_count * 8,
        index_count * 4,
        8,
    ]
    .iter()
    .try_fold(header_end, |acc, &s| acc.checked_add(s))
    .ok_or("the header's counts overflow")?;
    if bytes.len() != expected {
        return Err(if bytes.len() < expected {
            format!(
                "truncated ({} bytes, the header announces {expected})",
                bytes.len()
            )
        } else {
            format!(
                "{} bytes after the end the header announces",
                bytes.len() - expected
            )
        });
    }
    let body = &bytes[..expected - 8];
    let stored = u64::from_le_bytes(bytes[expected - 8..].try_into().expect("8 bytes"));
    if fnv1a(body) != stored {
        return Err("checksum mismatch (the file is damaged)".into());
    }
    if !(header.voxel.is_finite() && header.voxel > 0.0 && header.crop_size.is_finite()) {
        return Err(format!(
            "bad voxel {} or crop size {}",
            header.voxel, header.crop_size
        ));
    }
    let mut r = Reader {
        bytes,
        at: header_end,
    };
    let mut frames = Vec::with_capacity(header.frames.len());
    for f in header.frames {
        let camera_to_world = r.rigid(&format!("pose of frame {}", f.number))?;
        frames.push(MapFrame {
            scene: f.scene,
            sequence: f.sequence,
            number: f.number,
            camera_to_world,
        });
    }
    let mut points = Vec::with_capacity(n);
    for i in 0..n {
        let p = [r.f32(), r.f32(), r.f32()];
        if p.iter().any(|c| !c.is_finite()) {
            return Err(format!("point {i} is not finite"));
        }
        points.push(p);
    }
    let colours: Vec<[u8; 3]> = r
        .take(3 * n)
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let mut crops = Vec::with_capacity(header.crops.len());
    for (c, counts) in header.crops.iter().enumerate() {
        let centre = [r.f64(), r.f64(), r.f64()];
        let half_size = r.f64();
        if centre.iter().chain([&half_size]).any(|v| !v.is_finite()) {
            return Err(format!("crop {c}: centre or size not finite"));
        }
        let crop_to_world = r.rigid(&format!("frame of crop {c}"))?;
        crops.push(Crop {
            centre,
            half_size,
            points: Vec::with_capacity(counts.points),
            cameras: Vec::with_capacity(counts.cameras),
            crop_to_world,
        });
    }
    for (c, (crop, counts)) in crops.iter_mut().zip(&header.crops).enumerate() {
        for _ in 0..counts.cameras {
            let (frame, count) = (r.u32(), r.u32());
            if frame as usize >= frames.len() {
                return Err(format!(
                    "crop {c}: camera {frame} of {} frames",
                    frames.len()
                ));
            }
            crop.cameras.push((frame, count));
        }
    }
    for (c, (crop, counts)) in crops.iter_mut().zip(&header.crops).enumerate() {
        for _ in 0..counts.points {
            let i = r.u32();
            if i as usize >= n || crop.points.last().is_some_and(|&last| last >= i) {
                return Err(format!(
                    "crop {c}: point index {i} out of range or out of order"
                ));
            }
            crop.points.push(i);
        }
    }
    Ok(Map {
        voxel: header.voxel,
        crop_size: header.crop_size,
        frames,
        points,
        colours,
        crops,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_map() -> Map {
        let mut pose = Rigid::identity();
        pose.translation = [0.1, -0.2, 0.3].into();
        Map {
            voxel: 0.025,
            crop_size: 3.0,
            frames: vec![MapFrame {
                scene: "room".into(),
                sequence: "seq-01".into(),
                number: 4,
                camera_to_world: pose,
            }],
            points: vec![[0.0, 1.0, 2.0], [0.5, -1.25, 3.0], [1e-7, 2.0, -0.1]],
            colours: vec![[1, 2, 3], [4, 5, 6], [255, 0, 7]],
            crops: vec![Crop {
                centre: [0.0, 1.5, 1.5],
                half_size: 1.5,
                points: vec![0, 2],
                cameras: vec![(0, 2)],
                crop_to_world: pose,
            }],
        }
    }

    #[test]
    fn a_map_round_trips_bit_for_bit() {
        let map = small_map();
        let bytes = to_bytes(&map);
        assert_eq!(from_bytes(&bytes).unwrap(), map);
        assert_eq!(to_bytes(&from_bytes(&bytes).unwrap()), bytes);
    }

    #[test]
    fn truncated_other_versions_and_damaged_files_are_refused() {
        let bytes = to_bytes(&small_map());
        for cut in [0, 5, 19, 40, bytes.len() - 1] {
            let e = from_bytes(&bytes[..cut]).unwrap_err();
            assert!(e.contains("truncated") || e.contains("magic"), "{cut}: {e}");
        }
        let mut other = bytes.clone();
        other[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
        assert!(from_bytes(&other).unwrap_err().contains("format version 2"));
        let mut damaged = bytes.clone();
        let at = damaged.len() - 20;
        damaged[at] ^= 1;
        assert!(from_bytes(&damaged).unwrap_err().contains("checksum"));
        assert!(from_bytes(b"ply\nformat binary_little_endian 1.0\n")
            .unwrap_err()
            .contains("magic"));
    }
}
