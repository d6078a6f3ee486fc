//! Cloud readers/writers: NumPy-written `.npy` fixtures, hand-built PLY (all three encodings,
//! extra properties, face lists before and after the vertices) and PCD files, error cases.

use std::path::{Path, PathBuf};

use matr::geometry::cloud_io::{read_npy, read_pcd, read_ply, write_npy, write_ply};
use matr::geometry::{read_cloud, CloudError};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/geometry/clouds")
        .join(name)
}

fn tmp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("matr-cloud-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The reference cloud decoded straight from the file's last bytes (17 little-endian f32
/// triples), independently of any npy reader.
fn reference() -> Vec<[f32; 3]> {
    let bytes = std::fs::read(fixture("reference_f4.npy")).unwrap();
    let body = &bytes[bytes.len() - 17 * 12..];
    body.chunks_exact(12)
        .map(|c| {
            let f = |k: usize| f32::from_le_bytes(c[4 * k..4 * k + 4].try_into().unwrap());
            [f(0), f(1), f(2)]
        })
        .collect()
}

#[test]
fn npy_reads_numpy_files_in_every_layout() {
    let want = reference();
    for name in [
        "reference_f4.npy",
        "c_f8.npy",
        "c_be_f8.npy",
        "fortran_f4.npy",
    ] {
        assert_eq!(read_cloud(&fixture(name)).unwrap(), want, "{name}");
    }
    assert!(read_npy(&fixture("empty_f4.npy")).unwrap().is_empty());
    for (name, needle) in [("bad_shape.npy", "shape"), ("bad_dtype.npy", "float32")] {
        let err = read_npy(&fixture(name)).unwrap_err();
        assert!(matches!(err, CloudError::BadHeader { .. }), "{err}");
        assert!(
            err.to_string().contains(name) && err.to_string().contains(needle),
            "{err}"
        );
    }
    assert!(matches!(
        read_npy(&fixture("nan_f4.npy")),
        Err(CloudError::NonFinite { index: 5, .. })
    ));
}

#[test]
fn npy_and_ply_writers_round_trip() {
    let dir = tmp_dir("write");
    let want = reference();
    write_npy(&dir.join("a.npy"), &want).unwrap();
    assert_eq!(read_cloud(&dir.join("a.npy")).unwrap(), want);
    // Same header length and data bytes as NumPy's own file (npyz spells the shape "(17, 3, )").
    let ours = std::fs::read(dir.join("a.npy")).unwrap();
    let numpy = std::fs::read(fixture("reference_f4.npy")).unwrap();
    assert_eq!(ours.len(), numpy.len());
    assert_eq!(ours[ours.len() - 204..], numpy[numpy.len() - 204..]);
    write_ply(&dir.join("a.PLY"), &want).unwrap();
    assert_eq!(read_cloud(&dir.join("a.PLY")).unwrap(), want);
    write_npy(&dir.join("e.npy"), &[]).unwrap();
    assert!(read_npy(&dir.join("e.npy")).unwrap().is_empty());
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        3,
        "temporary files left"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

/// A PLY with double x, y, z among other vertex properties, a vertex list property, and face
/// elements both before and after the vertices, in the given encoding.
fn rich_ply(points: &[[f32; 3]], format: &str) -> Vec<u8> {
    let header = format!(
        "ply\nformat {format} 1.0\ncomment test\nelement camera 2\nproperty list uchar int ids\n\
         property float f\nelement vertex {}\nproperty uchar red\nproperty double z\n\
         property float nx\nproperty double x\nproperty list uchar ushort tags\n\
         property double y\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n",
        points.len()
    );
    let mut out = header.into_bytes();
    if format == "ascii" {
        out.extend_from_slice(b"3 1 2 3 0.5\n0 7.25\n");
        for (i, p) in points.iter().enumerate() {
            let tags = if i % 2 == 0 { "2 9 8" } else { "0" };
            out.extend_from_slice(
                format!(
                    "{} {:e} 0.1 {:e} {tags} {:e}\n",
                    i % 256,
                    p[2] as f64,
                    p[0] as f64,
                    p[1] as f64
                )
                .as_bytes(),
            );
        }
        out.extend_from_slice(b"3 0 1 2\n");
        return out;
    }
    let big = format == "binary_big_endian";
    let i32b = |v: i32| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let u16b = |v: u16| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let f32b = |v: f32| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let f64b = |v: f64| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    for ids in [vec![1, 2, 3], vec![]] {
        out.push(ids.len() as u8);
        for id in ids {
            out.extend_from_slice(&i32b(id));
        }
        out.extend_from_slice(&f32b(0.5));
    }
    for (i, p) in points.iter().enumerate() {
        out.push((i % 256) as u8);
        out.extend_from_slice(&f64b(p[2] as f64));
        out.extend_from_slice(&f32b(0.1));
        out.extend_from_slice(&f64b(p[0] as f64));
        let tags: &[u16] = if i % 2 == 0 { &[9, 8] } else { &[] };
        out.push(tags.len() as u8);
        for &t in tags {
            out.extend_from_slice(&u16b(t));
        }
        out.extend_from_slice(&f64b(p[1] as f64));
    }
    out.push(3);
    for v in [0, 1, 2] {
        out.extend_from_slice(&i32b(v));
    }
    out
}

#[test]
fn ply_reads_all_encodings_and_skips_other_data() {
    let dir = tmp_dir("ply");
    let want = reference();
    for format in ["ascii", "binary_little_endian", "binary_big_endian"] {
        let path = dir.join(format!("{format}.ply"));
        let bytes = rich_ply(&want, format);
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(read_ply(&path).unwrap(), want, "{format}");

        // Truncated inside the vertices.
        let header_len = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        std::fs::write(&path, &bytes[..header_len + (bytes.len() - header_len) / 2]).unwrap();
        let err = read_ply(&path).unwrap_err();
        assert!(matches!(err, CloudError::BadBody { .. }), "{format}: {err}");
        assert!(err.to_string().contains(&format!("{format}.ply")), "{err}");
    }
    let bad_headers: [(&str, &str); 4] = [
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n0 0\n", "'z'"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty int x\nproperty float y\nproperty float z\nend_header\n0 0 0\n", "float or double"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "end_header"),
        ("ply\nformat weird 1.0\nelement vertex 0\nend_header\n", "unknown format"),
    ];
    for (text, needle) in bad_headers {
        let path = dir.join("bad.ply");
        std::fs::write(&path, text).unwrap();
        let err = read_ply(&path).unwrap_err();
        assert!(matches!(err, CloudError::BadHeader { .. }), "{err}");
        assert!(err.to_string().contains(needle), "{err} lacks {needle}");
    }
    let path = dir.join("nan.ply");
    std::fs::write(&path, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 nan 2\n").unwrap();
    assert!(matches!(
        read_ply(&path),
        Err(CloudError::NonFinite { index: 1, .. })
    ));
    // A header declaring billions of vertices must fail cleanly, not try to allocate them.
    std::fs::write(&path, "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n").unwrap();
    assert!(matches!(read_ply(&path), Err(CloudError::BadBody { .. })));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn pcd_ascii_with_extra_fields_any_order() {
    let dir = tmp_dir("pcd");
    let want = reference();
    let mut text = String::from(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS rgb z normal y x\nSIZE 4 4 4 4 4\nTYPE F F F F F\n\
         COUNT 1 1 3 1 1\nWIDTH 17\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 17\nDATA ascii\n",
    );
    for p in &want {
        text += &format!("4.2e6 {:e} 0 0 1 {:e} {:e}\n", p[2], p[1], p[0]);
    }
    let path = dir.join("a.pcd");
    std::fs::write(&path, &text).unwrap();
    assert_eq!(read_cloud(&path).unwrap(), want);

    std::fs::write(&path, &text[..text.len() - 40]).unwrap();
    assert!(matches!(read_pcd(&path), Err(CloudError::BadBody { .. })));

    let binary = text.replace("DATA ascii", "DATA binary");
    std::fs::write(&path, binary).unwrap();
    let err = read_pcd(&path).unwrap_err();
    assert!(matches!(err, CloudError::Unsupported { .. }), "{err}");
    assert!(err.to_string().contains("binary"), "{err}");

    let no_z = text.replace("rgb z normal", "rgb w normal");
    std::fs::write(&path, no_z).unwrap();
    assert!(matches!(read_pcd(&path), Err(CloudError::BadHeader { .. })));

    assert!(matches!(
        read_cloud(&dir.join("x.xyz")),
        Err(CloudError::Unsupported { .. })
    ));
    assert!(matches!(
        read_cloud(&dir.join("missing.ply")),
        Err(CloudError::Io { .. })
    ));
    std::fs::remove_dir_all(dir).unwrap();
}
