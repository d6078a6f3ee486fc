//! Point-cloud files: PLY (ascii / binary little / big endian), `.npy` (N×3 float32/float64) and
//! ascii PCD; writers for binary PLY and float32 `.npy`.
//!
//! Only x, y, z are read; other properties and elements (colours, normals, faces) are skipped.
//! Coordinates must be finite: a NaN or infinite point is an error naming its index, never
//! silently dropped (organized PCD files that mark holes with NaN must be cleaned first).
//! Binary PCD is not supported (a clear error says so).

use std::fmt;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use npyz::WriterBuilder;

use super::write_atomic;

/// What went wrong with a cloud file; every variant names the file.
#[derive(Debug)]
pub enum CloudError {
    /// The file could not be opened, read or written.
    Io { path: PathBuf, message: String },
    /// The header (PLY / PCD / npy) is malformed or lacks x, y, z.
    BadHeader { path: PathBuf, message: String },
    /// The body ends before all declared points were read, or holds a malformed value.
    BadBody { path: PathBuf, message: String },
    /// Point `index` has a NaN or infinite coordinate.
    NonFinite { path: PathBuf, index: usize },
    /// A valid file of a kind this reader does not handle (binary PCD, unknown extension, ...).
    Unsupported { path: PathBuf, message: String },
}

impl fmt::Display for CloudError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CloudError::Io { path, message } => write!(f, "{}: {message}", path.display()),
            CloudError::BadHeader { path, message } => {
                write!(f, "{}: bad header: {message}", path.display())
            }
            CloudError::BadBody { path, message } => {
                write!(f, "{}: bad body: {message}", path.display())
            }
            CloudError::NonFinite { path, index } => write!(
                f,
                "{}: point {index} has a NaN or infinite coordinate",
                path.display()
            ),
            CloudError::Unsupported { path, message } => {
                write!(f, "{}: unsupported: {message}", path.display())
            }
        }
    }
}

impl std::error::Error for CloudError {}

/// Reads `.ply`, `.npy` or `.pcd` (by extension, case-insensitive).
pub fn read_cloud(path: &Path) -> Result<Vec<[f32; 3]>, CloudError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("ply") => read_ply(path),
        Some("npy") => read_npy(path),
        Some("pcd") => read_pcd(path),
        _ => Err(CloudError::Unsupported {
            path: path.to_path_buf(),
            message: "expected a .ply, .npy or .pcd file".into(),
        }),
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, CloudError> {
    std::fs::read(path).map_err(|e| CloudError::Io {
        path: path.to_path_buf(),
        message: format!("cannot read: {e}"),
    })
}

fn check_finite(path: &Path, points: &[[f32; 3]]) -> Result<(), CloudError> {
    match points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        Some(index) => Err(CloudError::NonFinite {
            path: path.to_path_buf(),
            index,
        }),
        None => Ok(()),
    }
}

// ---------------------------------------------------------------------------------------------
// npy

/// Reads an (N, 3) float32 or float64 array (either byte order, C or Fortran layout).
pub fn read_npy(path: &Path) -> Result<Vec<[f32; 3]>, CloudError> {
    let bytes = read_bytes(path)?;
    let header_err = |message: String| CloudError::BadHeader {
        path: path.to_path_buf(),
        message,
    };
    let file = npyz::NpyFile::new(&bytes[..]).map_err(|e| header_err(e.to_string()))?;
    let shape = file.shape().to_vec();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(header_err(format!(
            "expected shape (N, 3), found {shape:?}"
        )));
    }
    let n = shape[0] as usize;
    let fortran = matches!(file.order(), npyz::Order::Fortran);
    let npyz::DType::Plain(type_str) = file.dtype() else {
        return Err(header_err(
            "expected a plain float array, found a structured dtype".into(),
        ));
    };
    let body_err = |e: std::io::Error| CloudError::BadBody {
        path: path.to_path_buf(),
        message: format!("{e} (file truncated?)"),
    };
    let flat: Vec<f32> = match (type_str.type_char(), type_str.size_field()) {
        (npyz::TypeChar::Float, 4) => file.into_vec::<f32>().map_err(body_err)?,
        (npyz::TypeChar::Float, 8) => file
            .into_vec::<f64>()
            .map_err(body_err)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        _ => {
            return Err(header_err(format!(
                "expected float32 or float64, found dtype {type_str}"
            )))
        }
    };
    if flat.len() != 3 * n {
        return Err(CloudError::BadBody {
            path: path.to_path_buf(),
            message: format!("expected {} values, found {}", 3 * n, flat.len()),
        });
    }
    let points: Vec<[f32; 3]> = if fortran {
        (0..n)
            .map(|i| [flat[i], flat[n + i], flat[2 * n + i]])
            .collect()
    } else {
        flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    };
    check_finite(path, &points)?;
    Ok(points)
}

/// Writes a little-endian float32 (N, 3) C-order array (atomically: temporary file + rename).
pub fn write_npy(path: &Path, points: &[[f32; 3]]) -> Result<(), CloudError> {
    let io = |e: std::io::Error| CloudError::Io {
        path: path.to_path_buf(),
        message: format!("cannot write: {e}"),
    };
    let mut bytes = Cursor::new(Vec::new());
    {
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[points.len() as u64, 3])
            .writer(&mut bytes)
            .begin_nd()
            .map_err(io)?;
        writer
            .extend(points.iter().flat_map(|p| p.iter().copied()))
            .map_err(io)?;
        writer.finish().map_err(io)?;
    }
    write_atomic(path, bytes.get_ref()).map_err(io)
}

// ---------------------------------------------------------------------------------------------
// PLY

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    /// Decodes one value from exactly `self.size()` bytes.
    fn decode(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty) => {{
                let arr = b.try_into().expect("slice length equals the scalar size");
                if big_endian {
                    <$t>::from_be_bytes(arr) as f64
                } else {
                    <$t>::from_le_bytes(arr) as f64
                }
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => num!(i16),
            Scalar::U16 => num!(u16),
            Scalar::I32 => num!(i32),
            Scalar::U32 => num!(u32),
            Scalar::F32 => num!(f32),
            Scalar::F64 => num!(f64),
        }
    }
}

#[derive(Debug, Clone)]
enum Property {
    Scalar { name: String, ty: Scalar },
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum PlyFormat {
    Ascii,
    BinaryLittle,
    BinaryBig,
}

/// Splits off the header (up to and including the `end_header` line) and parses it.
fn parse_ply_header(bytes: &[u8]) -> Result<(PlyFormat, Vec<Element>, usize), String> {
    if !bytes.starts_with(b"ply") {
        return Err("file does not start with 'ply'".into());
    }
    let marker = b"end_header";
    let end = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .ok_or("no 'end_header' line")?;
    let mut body_start = end + marker.len();
    if bytes.get(body_start) == Some(&b'\r') {
        body_start += 1;
    }
    if bytes.get(body_start) == Some(&b'\n') {
        body_start += 1;
    } else if body_start < bytes.len() {
        return Err("'end_header' is not followed by a newline".into());
    }
    let text = std::str::from_utf8(&bytes[..end]).map_err(|_| "header is not text")?;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (line_no, line) in text.lines().enumerate().skip(1) {
        let words: Vec<&str> = line.split_whitespace().collect();
        let at = |msg: &str| format!("line {}: {msg}: '{}'", line_no + 1, line.trim());
        match words.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", kind, _version] => {
                format = Some(match *kind {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::BinaryLittle,
                    "binary_big_endian" => PlyFormat::BinaryBig,
                    _ => return Err(at("unknown format")),
                })
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count.parse().map_err(|_| at("bad element count"))?,
                properties: Vec::new(),
            }),
            ["property", "list", count, item, _name] => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| at("property before any element"))?;
                let count = Scalar::parse(count).ok_or_else(|| at("unknown list count type"))?;
                let item = Scalar::parse(item).ok_or_else(|| at("unknown list item type"))?;
                if matches!(count, Scalar::F32 | Scalar::F64) {
                    return Err(at("list count must be an integer type"));
                }
                element.properties.push(Property::List { count, item });
            }
            ["property", ty, name] => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| at("property before any element"))?;
                let ty = Scalar::parse(ty).ok_or_else(|| at("unknown property type"))?;
                element.properties.push(Property::Scalar {
                    name: name.to_string(),
                    ty,
                });
            }
            _ => return Err(at("unrecognised header line")),
        }
    }
    let format = format.ok_or("no 'format' line")?;
    Ok((format, elements, body_start))
}

/// Positions of x, y, z among the vertex element's properties (float or double only).
fn xyz_slots(vertex: &Element) -> Result<[usize; 3], String> {
    let find = |axis: &str| -> Result<usize, String> {
        let slot = vertex
            .properties
            .iter()
            .position(|p| matches!(p, Property::Scalar { name, .. } if name == axis))
            .ok_or_else(|| format!("vertex element has no '{axis}' property"))?;
        match vertex.properties[slot] {
            Property::Scalar {
                ty: Scalar::F32 | Scalar::F64,
                ..
            } => Ok(slot),
            _ => Err(format!("vertex property '{axis}' must be float or double")),
        }
    };
    Ok([find("x")?, find("y")?, find("z")?])
}

/// Reads the vertices of a PLY file (ascii or binary, either endianness).
pub fn read_ply(path: &Path) -> Result<Vec<[f32; 3]>, CloudError> {
    let bytes = read_bytes(path)?;
    let (format, elements, body_start) =
        parse_ply_header(&bytes).map_err(|message| CloudError::BadHeader {
            path: path.to_path_buf(),
            message,
        })?;
    let vertex_pos = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| CloudError::BadHeader {
            path: path.to_path_buf(),
            message: "no 'vertex' element".into(),
        })?;
    let slots = xyz_slots(&elements[vertex_pos]).map_err(|message| CloudError::BadHeader {
        path: path.to_path_buf(),
        message,
    })?;
    let body = &bytes[body_start..];
    let points =
        read_ply_body(body, format, &elements[..=vertex_pos], slots).map_err(|message| {
            CloudError::BadBody {
                path: path.to_path_buf(),
                message,
            }
        })?;
    check_finite(path, &points)?;
    Ok(points)
}

/// Where a value sits, for error messages: element name, record index, record count.
fn record_name(element: &Element, i: usize) -> String {
    format!("{} {i} of {}", element.name, element.count)
}

/// A read position in a binary PLY body.
struct BinaryBody<'a> {
    bytes: &'a [u8],
    at: usize,
    big_endian: bool,
}

impl BinaryBody<'_> {
    fn take(&mut self, size: usize, element: &Element, i: usize) -> Result<&[u8], String> {
        let chunk = self
            .bytes
            .get(self.at..self.at + size)
            .ok_or_else(|| format!("file ends inside {} (truncated)", record_name(element, i)))?;
        self.at += size;
        Ok(chunk)
    }

    /// Reads record `i` of `element`, storing scalar property values in `values` (lists skipped).
    fn record(&mut self, element: &Element, i: usize, values: &mut [f64]) -> Result<(), String> {
        let big_endian = self.big_endian;
        for (slot, property) in element.properties.iter().enumerate() {
            match *property {
                Property::Scalar { ty, .. } => {
                    values[slot] = ty.decode(self.take(ty.size(), element, i)?, big_endian);
                }
                Property::List { count, item } => {
                    let n = count.decode(self.take(count.size(), element, i)?, big_endian);
                    if n < 0.0 {
                        return Err(format!(
                            "negative list length in {}",
                            record_name(element, i)
                        ));
                    }
                    self.take(n as usize * item.size(), element, i)?;
                }
            }
        }
        Ok(())
    }
}

/// A token stream over an ascii PLY body; records are whitespace-separated numbers and line
/// breaks carry no extra meaning.
struct AsciiBody<'a> {
    tokens: std::str::SplitAsciiWhitespace<'a>,
}

impl AsciiBody<'_> {
    fn number(&mut self, element: &Element, i: usize) -> Result<f64, String> {
        let token = self
            .tokens
            .next()
            .ok_or_else(|| format!("file ends inside {} (truncated)", record_name(element, i)))?;
        token
            .parse::<f64>()
            .map_err(|_| format!("'{token}' in {} is not a number", record_name(element, i)))
    }

    fn record(&mut self, element: &Element, i: usize, values: &mut [f64]) -> Result<(), String> {
        for (slot, property) in element.properties.iter().enumerate() {
            match property {
                Property::Scalar { .. } => values[slot] = self.number(element, i)?,
                Property::List { .. } => {
                    let n = self.number(element, i)?;
                    if n < 0.0 || n.fract() != 0.0 {
                        return Err(format!(
                            "bad list length {n} in {}",
                            record_name(element, i)
                        ));
                    }
                    for _ in 0..n as usize {
                        self.number(element, i)?;
                    }
                }
            }
        }
        Ok(())
    }
}

/// Reads the elements in order up to and including the vertices (the last of `elements`);
/// earlier elements are parsed only to be skipped.
fn read_ply_body(
    body: &[u8],
    format: PlyFormat,
    elements: &[Element],
    slots: [usize; 3],
) -> Result<Vec<[f32; 3]>, String> {
    enum Reader<'a> {
        Binary(BinaryBody<'a>),
        Ascii(AsciiBody<'a>),
    }
    let mut reader = match format {
        PlyFormat::Ascii => Reader::Ascii(AsciiBody {
            tokens: std::str::from_utf8(body)
                .map_err(|_| "ascii body is not text".to_string())?
                .split_ascii_whitespace(),
        }),
        PlyFormat::BinaryLittle | PlyFormat::BinaryBig => Reader::Binary(BinaryBody {
            bytes: body,
            at: 0,
            big_endian: format == PlyFormat::BinaryBig,
        }),
    };
    let mut read = |element: &Element, i: usize, values: &mut [f64]| match &mut reader {
        Reader::Binary(r) => r.record(element, i, values),
        Reader::Ascii(r) => r.record(element, i, values),
    };
    let (vertex, before) = elements.split_last().expect("vertex element present");
    for element in before {
        let mut values = vec![0f64; element.properties.len()];
        for i in 0..element.count {
            read(element, i, &mut values)?;
        }
    }
    // Never trust the declared count for the allocation: a vertex takes at least 2 bytes
    // (ascii "0 ") and at least 12 in binary (three floats).
    let mut points = Vec::with_capacity(vertex.count.min(body.len() / 2 + 1));
    let mut values = vec![0f64; vertex.properties.len()];
    for i in 0..vertex.count {
        read(vertex, i, &mut values)?;
        points.push(slots.map(|s| values[s] as f32));
    }
    Ok(points)
}

/// Writes a binary little-endian PLY with float x, y, z (atomically).
pub fn write_ply(path: &Path, points: &[[f32; 3]]) -> Result<(), CloudError> {
    write_ply_with(path, points, None)
}

/// [`write_ply`] with a uchar red, green, blue per point (`matr map`'s cloud, for viewers).
pub fn write_ply_coloured(
    path: &Path,
    points: &[[f32; 3]],
    colours: &[[u8; 3]],
) -> Result<(), CloudError> {
    if colours.len() != points.len() {
        return Err(CloudError::Io {
            path: path.to_path_buf(),
            message: format!("{} colours for {} points", colours.len(), points.len()),
        });
    }
    write_ply_with(path, points, Some(colours))
}

fn write_ply_with(
    path: &Path,
    points: &[[f32; 3]],
    colours: Option<&[[u8; 3]]>,
) -> Result<(), CloudError> {
    let rgb = if colours.is_some() {
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    } else {
        ""
    };
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by matr\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n{rgb}end_header\n",
        points.len()
    );
    let mut bytes = Vec::with_capacity(header.len() + 15 * points.len());
    bytes.extend_from_slice(header.as_bytes());
    for (i, p) in points.iter().enumerate() {
        for c in p {
            bytes.extend_from_slice(&c.to_le_bytes());
        }
        if let Some(colours) = colours {
            bytes.extend_from_slice(&colours[i]);
        }
    }
    write_atomic(path, &bytes).map_err(|e| CloudError::Io {
        path: path.to_path_buf(),
        message: format!("cannot write: {e}"),
    })
}

// ---------------------------------------------------------------------------------------------
// PCD

/// Reads an ascii PCD (`DATA ascii`): x, y, z wherever they are among the FIELDS (COUNT > 1
/// fields are allowed and skipped); `DATA binary` / `binary_compressed` are rejected.
pub fn read_pcd(path: &Path) -> Result<Vec<[f32; 3]>, CloudError> {
    let bytes = read_bytes(path)?;
    let header_err = |message: String| CloudError::BadHeader {
        path: path.to_path_buf(),
        message,
    };
    let mut fields: Vec<String> = Vec::new();
    let mut counts: Option<Vec<usize>> = None;
    let mut points_declared: Option<usize> = None;
    let mut offset = 0usize;
    let mut data_kind = None;
    while data_kind.is_none() {
        let rest = &bytes[offset..];
        let len = rest
            .iter()
            .position(|&b| b == b'\n')
            .map_or(rest.len(), |p| p + 1);
        if len == 0 {
            return Err(header_err("no DATA line".into()));
        }
        let line = std::str::from_utf8(&rest[..len])
            .map_err(|_| header_err("header is not text".into()))?;
        offset += len;
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.split_first() {
            None => {}
            Some((first, _)) if first.starts_with('#') => {}
            Some((&"FIELDS", rest)) => fields = rest.iter().map(|s| s.to_string()).collect(),
            Some((&"COUNT", rest)) => {
                counts = Some(
                    rest.iter()
                        .map(|s| {
                            s.parse()
                                .map_err(|_| header_err(format!("bad COUNT '{s}'")))
                        })
                        .collect::<Result<_, _>>()?,
                )
            }
            Some((&"POINTS", [n])) => {
                points_declared = Some(
                    n.parse()
                        .map_err(|_| header_err(format!("bad POINTS '{n}'")))?,
                )
            }
            Some((&"DATA", [kind])) => data_kind = Some(kind.to_string()),
            Some((
                &("VERSION" | "SIZE" | "TYPE" | "WIDTH" | "HEIGHT" | "VIEWPOINT" | "POINTS"),
                _,
            )) => {}
            Some((other, _)) => return Err(header_err(format!("unrecognised line '{other}'"))),
        }
    }
    let data_kind = data_kind.expect("loop ends on DATA");
    if data_kind != "ascii" {
        return Err(CloudError::Unsupported {
            path: path.to_path_buf(),
            message: format!(
                "PCD 'DATA {data_kind}' (only ascii PCD is read; convert to ascii, .ply or .npy)"
            ),
        });
    }
    let counts = counts.unwrap_or_else(|| vec![1; fields.len()]);
    if counts.len() != fields.len() {
        return Err(header_err(format!(
            "{} FIELDS but {} COUNT entries",
            fields.len(),
            counts.len()
        )));
    }
    let column_of = |axis: &str| -> Result<usize, CloudError> {
        let i = fields
            .iter()
            .position(|f| f == axis)
            .ok_or_else(|| header_err(format!("no '{axis}' field")))?;
        if counts[i] != 1 {
            return Err(header_err(format!(
                "field '{axis}' has COUNT {}",
                counts[i]
            )));
        }
        Ok(counts[..i].iter().sum())
    };
    let columns = [column_of("x")?, column_of("y")?, column_of("z")?];
    let width: usize = counts.iter().sum();
    let n = points_declared.ok_or_else(|| header_err("no POINTS line".into()))?;
    let text = std::str::from_utf8(&bytes[offset..]).map_err(|_| CloudError::BadBody {
        path: path.to_path_buf(),
        message: "ascii data is not text".into(),
    })?;
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let mut points = Vec::with_capacity(n.min(text.len() / 6 + 1));
    for i in 0..n {
        let body_err = |message: String| CloudError::BadBody {
            path: path.to_path_buf(),
            message,
        };
        let line = lines.next().ok_or_else(|| {
            body_err(format!(
                "{n} points declared, file ends after {i} (truncated)"
            ))
        })?;
        let values: Vec<&str> = line.split_whitespace().collect();
        if values.len() != width {
            return Err(body_err(format!(
                "point {i} has {} values, expected {width}",
                values.len()
            )));
        }
        let parse = |s: &str| {
            s.parse::<f32>()
                .map_err(|_| body_err(format!("'{s}' in point {i} is not a number")))
        };
        points.push([
            parse(values[columns[0]])?,
            parse(values[columns[1]])?,
            parse(values[columns[2]])?,
        ]);
    }
    check_finite(path, &points)?;
    Ok(points)
}
