//! `.npz` archives as NumPy writes them with `numpy.savez`: a ZIP of `.npy` members, stored
//! without compression. Reading parses the central directory (ZIP64 sizes included, as NumPy
//! forces them); writing produces plain ZIP entries that `numpy.load` reads. A compressed archive
//! (`numpy.savez_compressed`) is refused with a message saying so: a deflate decoder would be the
//! only reason for a ZIP dependency, and weights files are written uncompressed.

use std::fmt;
use std::path::{Path, PathBuf};

#[derive(Debug)]
pub enum NpzError {
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Not a ZIP archive, or one this reader does not take (the problem says which).
    Format { path: PathBuf, problem: String },
}

impl fmt::Display for NpzError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NpzError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            NpzError::Format { path, problem } => write!(f, "{}: {problem}", path.display()),
        }
    }
}

impl std::error::Error for NpzError {}

/// CRC-32 (IEEE, reflected), as ZIP requires.
fn crc32(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    !data.iter().fold(!0u32, |c, &b| {
        TABLE[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8)
    })
}

fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?))
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
}

/// The members of an archive, in directory order: (name without `.npy`, the `.npy` bytes).
pub fn read(path: &Path) -> Result<Vec<(String, Vec<u8>)>, NpzError> {
    let bytes = std::fs::read(path).map_err(|source| NpzError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_bytes(&bytes, path)
}

/// [`read`] of an archive already in memory (e.g. embedded with `include_bytes!`); `path` names
/// it in errors.
pub fn read_bytes(bytes: &[u8], path: &Path) -> Result<Vec<(String, Vec<u8>)>, NpzError> {
    parse(bytes).map_err(|problem| NpzError::Format {
        path: path.to_path_buf(),
        problem,
    })
}

fn parse(b: &[u8]) -> Result<Vec<(String, Vec<u8>)>, String> {
    let truncated = || "truncated or not a ZIP archive (.npz)".to_string();
    // End of central directory: the last signature within the final 64 KiB + 22 bytes.
    let tail_start = b.len().saturating_sub(65_557);
    let eocd = (tail_start..b.len().saturating_sub(21))
        .rev()
        .find(|&i| u32_at(b, i) == Some(0x0605_4b50))
        .ok_or_else(truncated)?;
    let mut count = u16_at(b, eocd + 10).ok_or_else(truncated)? as u64;
    let mut dir = u32_at(b, eocd + 16).ok_or_else(truncated)? as u64;
    if count == 0xFFFF || dir == 0xFFFF_FFFF {
        // ZIP64: the locator just before the EOCD points at the ZIP64 EOCD record.
        let locator = eocd.checked_sub(20).ok_or_else(truncated)?;
        if u32_at(b, locator) != Some(0x0706_4b50) {
            return Err("ZIP64 end-of-directory locator missing".into());
        }
        let rec = u64_at(b, locator + 8).ok_or_else(truncated)? as usize;
        if u32_at(b, rec) != Some(0x0606_4b50) {
            return Err("ZIP64 end-of-directory record missing".into());
        }
        count = u64_at(b, rec + 32).ok_or_else(truncated)?;
        dir = u64_at(b, rec + 48).ok_or_else(truncated)?;
    }
    let mut at = dir as usize;
    let mut members = Vec::new();
    for _ in 0..count {
        if u32_at(b, at) != Some(0x0201_4b50) {
            return Err(format!("central directory entry expected at byte {at}"));
        }
        let method = u16_at(b, at + 10).ok_or_else(truncated)?;
        let crc = u32_at(b, at + 16).ok_or_else(truncated)?;
        let mut packed = u32_at(b, at + 20).ok_or_else(truncated)? as u64;
        let mut size = u32_at(b, at + 24).ok_or_else(truncated)? as u64;
        let name_len = u16_at(b, at + 28).ok_or_else(truncated)? as usize;
        let extra_len = u16_at(b, at + 30).ok_or_else(truncated)? as usize;
        let comment_len = u16_at(b, at + 32).ok_or_else(truncated)? as usize;
        let mut offset = u32_at(b, at + 42).ok_or_else(truncated)? as u64;
        let name = b.get(at + 46..at + 46 + name_len).ok_or_else(truncated)?;
        let name = String::from_utf8(name.to_vec())
            .map_err(|_| "a member name is not UTF-8".to_string())?;
        // ZIP64 extra field: the 0xFFFFFFFF fields, in the order size, packed size, offset.
        let extra = b
            .get(at + 46 + name_len..at + 46 + name_len + extra_len)
            .ok_or_else(truncated)?;
        let mut e = 0;
        while e + 4 <= extra.len() {
            let (id, len) = (
                u16_at(extra, e).unwrap(),
                u16_at(extra, e + 2).unwrap() as usize,
            );
            if id == 1 {
                let mut f = e + 4;
                for field in [&mut size, &mut packed, &mut offset] {
                    if *field == 0xFFFF_FFFF {
                        *field = u64_at(extra, f).ok_or_else(truncated)?;
                        f += 8;
                    }
                }
            }
            e += 4 + len;
        }
        if method != 0 {
            return Err(format!(
                "member '{name}' is compressed (method {method}); write the archive with \
                 numpy.savez, not savez_compressed"
            ));
        }
        if packed != size {
            return Err(format!("member '{name}': stored sizes disagree"));
        }
        let local = offset as usize;
        if u32_at(b, local) != Some(0x0403_4b50) {
            return Err(format!("member '{name}': local header missing"));
        }
        let skip = 30
            + u16_at(b, local + 26).ok_or_else(truncated)? as usize
            + u16_at(b, local + 28).ok_or_else(truncated)? as usize;
        let data = b
            .get(local + skip..local + skip + size as usize)
            .ok_or_else(truncated)?;
        if crc32(data) != crc {
            return Err(format!("member '{name}' is corrupt (CRC mismatch)"));
        }
        let name = name.strip_suffix(".npy").unwrap_or(&name).to_string();
        members.push((name, data.to_vec()));
        at += 46 + name_len + extra_len + comment_len;
    }
    Ok(members)
}

/// The `.npy` bytes of `data` with `shape` (little-endian, C order), for archive members.
pub fn npy<T: npyz::AutoSerialize>(shape: &[usize], data: impl IntoIterator<Item = T>) -> Vec<u8> {
    use npyz::WriterBuilder;
    let shape: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
    let mut out = Vec::new();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(&mut out)
        .begin_nd()
        .expect("writing to memory");
    w.extend(data).expect("writing to memory");
    w.finish().expect("writing to memory");
    out
}

/// A ZIP archive of `members` (name without `.npy`, `.npy` bytes), uncompressed. Plain (not
/// ZIP64) headers: fine below 4 GiB, which any weights file here is.
pub fn encode(members: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut dir = Vec::new();
    for (name, data) in members {
        let file = format!("{name}.npy");
        let (crc, size, offset) = (crc32(data), data.len() as u32, out.len() as u32);
        // Version 2.0, no flags, stored, DOS time/date 1980-01-01 00:00 (reproducible bytes).
        let common = |v: &mut Vec<u8>| {
            v.extend_from_slice(&20u16.to_le_bytes());
            v.extend_from_slice(&0u16.to_le_bytes());
            v.extend_from_slice(&0u16.to_le_bytes());
            v.extend_from_slice(&0u16.to_le_bytes());
            v.extend_from_slice(&0x21u16.to_le_bytes());
            v.extend_from_slice(&crc.to_le_bytes());
            v.extend_from_slice(&size.to_le_bytes());
            v.extend_from_slice(&size.to_le_bytes());
            v.extend_from_slice(&(file.len() as u16).to_le_bytes());
            v.extend_from_slice(&0u16.to_le_bytes());
        };
        out.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        common(&mut out);
        out.extend_from_slice(file.as_bytes());
        out.extend_from_slice(data);
        dir.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        dir.extend_from_slice(&20u16.to_le_bytes());
        common(&mut dir);
        dir.extend_from_slice(&[0; 6]); // comment length, disk, internal attributes
        dir.extend_from_slice(&0u32.to_le_bytes()); // external attributes
        dir.extend_from_slice(&offset.to_le_bytes());
        dir.extend_from_slice(file.as_bytes());
    }
    let dir_offset = out.len() as u32;
    out.extend_from_slice(&dir);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    out.extend_from_slice(&(members.len() as u16).to_le_bytes());
    out.extend_from_slice(&(members.len() as u16).to_le_bytes());
    out.extend_from_slice(&(dir.len() as u32).to_le_bytes());
    out.extend_from_slice(&dir_offset.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out
}

/// Writes `members` to `path` atomically (a temporary file beside it, then a rename).
pub fn write(path: &Path, members: &[(String, Vec<u8>)]) -> Result<(), NpzError> {
    let io = |source| NpzError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, encode(members)).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_of_the_standard_check_string() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn round_trip_and_corruption() {
        let members = vec![
            ("a".to_string(), b"hello".to_vec()),
            ("b.c".to_string(), vec![0u8; 1000]),
        ];
        let bytes = encode(&members);
        assert_eq!(parse(&bytes).unwrap(), members);
        let mut bad = bytes.clone();
        bad[37] ^= 1; // inside member "a"'s data
        assert!(parse(&bad).unwrap_err().contains("CRC"));
        assert!(parse(&bytes[..bytes.len() - 30]).is_err());
        assert!(parse(b"not a zip").is_err());
    }
}
