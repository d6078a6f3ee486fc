//! The graph pyramid, calibration and partition against the NumPy/SciPy reference of
//! fixtures/geometry/gen_pyramid.py (regenerate: /work/venv/bin/python fixtures/geometry/gen_pyramid.py).
//!
//! The reference stores subsampled levels in a shuffled order, so points are matched by their
//! exact f32 bits and tables are compared through that index mapping. (Exact ties in distance
//! would be broken by index in each program's own order; the random fixture cloud has none.)

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use matr::geometry::cloud_io::read_npy;
use matr::geometry::pyramid::{NeighborHistogram, MAX_PATCH_POINTS};
use matr::geometry::{
    build_pyramid, calibrate_neighbor_limits, partition_points, NeighborTable, PyramidConfig,
    PyramidError,
};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/geometry/pyramid")
        .join(name)
}

fn read_ints(name: &str) -> (Vec<u64>, Vec<i64>) {
    let bytes = std::fs::read(fixture(name)).unwrap();
    let file = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = file.shape().to_vec();
    let values = match file.dtype() {
        npyz::DType::Plain(t) if t.size_field() == 2 => file
            .into_vec::<i16>()
            .unwrap()
            .into_iter()
            .map(i64::from)
            .collect(),
        _ => file.into_vec::<i64>().unwrap(),
    };
    (shape, values)
}

/// Index of every reference point in our level, matched by exact bits.
fn mapping(reference: &[[f32; 3]], ours: &[[f32; 3]]) -> Vec<u32> {
    let key = |p: &[f32; 3]| p.map(f32::to_bits);
    let position: HashMap<[u32; 3], u32> = ours
        .iter()
        .enumerate()
        .map(|(i, p)| (key(p), i as u32))
        .collect();
    assert_eq!(position.len(), ours.len(), "duplicate points in a level");
    reference
        .iter()
        .map(|p| {
            *position
                .get(&key(p))
                .unwrap_or_else(|| panic!("{p:?} missing"))
        })
        .collect()
}

fn check_table(name: &str, ours: &NeighborTable, query_map: &[u32], support_map: &[u32]) {
    let (shape, values) = read_ints(&format!("{name}.npy"));
    let (rows, width) = (shape[0] as usize, shape[1] as usize);
    assert_eq!((ours.rows, ours.width), (rows, width), "{name} shape");
    assert_eq!(ours.sentinel as usize, support_map.len(), "{name} sentinel");
    for i in 0..rows {
        let want: Vec<u32> = values[i * width..(i + 1) * width]
            .iter()
            .map(|&s| {
                if s as usize == support_map.len() {
                    ours.sentinel
                } else {
                    support_map[s as usize]
                }
            })
            .collect();
        assert_eq!(ours.row(query_map[i] as usize), &want[..], "{name} row {i}");
    }
}

fn clouds() -> Vec<Vec<[f32; 3]>> {
    (0..3)
        .map(|i| read_npy(&fixture(&format!("cloud_{i}.npy"))).unwrap())
        .collect()
}

#[test]
fn calibration_matches_reference_histograms_and_limits() {
    let clouds = clouds();
    let geometry = PyramidConfig::with_limits(vec![0; 4]);
    assert_eq!(geometry.histogram_size(), 180);
    let mut histogram = NeighborHistogram::new(&geometry);
    for c in &clouds {
        histogram.add(c).unwrap();
    }
    let (shape, want) = read_ints("histograms.npy");
    assert_eq!(shape, [4, 180]);
    let ours: Vec<i64> = histogram
        .histograms()
        .iter()
        .flatten()
        .map(|&c| c as i64)
        .collect();
    assert_eq!(ours, want);
    let (_, limits) = read_ints("limits.npy");
    let limits: Vec<usize> = limits.iter().map(|&l| l as usize).collect();
    assert_eq!(histogram.limits(), limits);
    assert_eq!(
        calibrate_neighbor_limits(&clouds, &geometry).unwrap(),
        limits
    );
}

#[test]
fn pyramid_and_partition_match_reference() {
    let cloud = &clouds()[0];
    let (_, limits) = read_ints("limits.npy");
    let config = PyramidConfig::with_limits(limits.iter().map(|&l| l as usize).collect());
    let pyramid = build_pyramid(cloud, &config).unwrap();
    assert_eq!(pyramid.points[0], *cloud);
    let mut maps = vec![(0..cloud.len() as u32).collect::<Vec<_>>()];
    for l in 1..4 {
        let reference = read_npy(&fixture(&format!("points_{l}.npy"))).unwrap();
        assert_eq!(reference.len(), pyramid.points[l].len(), "level {l} size");
        maps.push(mapping(&reference, &pyramid.points[l]));
    }
    for l in 0..4 {
        check_table(
            &format!("neighbors_{l}"),
            &pyramid.neighbors[l],
            &maps[l],
            &maps[l],
        );
        if l < 3 {
            check_table(
                &format!("subsampling_{l}"),
                &pyramid.subsampling[l],
                &maps[l + 1],
                &maps[l],
            );
            check_table(
                &format!("upsampling_{l}"),
                &pyramid.upsampling[l],
                &maps[l],
                &maps[l + 1],
            );
        }
    }
    // The limits really truncate (the table is not just the full ball).
    assert_eq!(pyramid.neighbors[0].width, config.neighbor_limits[0]);

    let patches =
        partition_points(&pyramid.points[0], &pyramid.points[3], MAX_PATCH_POINTS).unwrap();
    let (shape, want) = read_ints("patches.npy");
    let (_, sizes) = read_ints("patch_sizes.npy");
    let width = shape[1] as usize;
    assert_eq!(
        (patches.num_nodes, patches.width),
        (shape[0] as usize, width)
    );
    for (n, &ours) in maps[3].iter().enumerate() {
        let ours = ours as usize;
        let row: Vec<u32> = want[n * width..(n + 1) * width]
            .iter()
            .map(|&v| v as u32)
            .collect();
        assert_eq!(patches.row(ours), &row[..], "node {n}");
        assert_eq!(patches.sizes[ours] as i64, sizes[n]);
        assert_eq!(patches.node_valid[ours], sizes[n] > 5);
        for (k, &member) in row.iter().enumerate() {
            assert_eq!(patches.mask[ours * width + k], member != cloud.len() as u32);
        }
    }
    for (i, &node) in patches.point_to_node.iter().enumerate() {
        assert!(
            patches.row(node as usize).contains(&(i as u32))
                || patches.sizes[node as usize] as usize > width
        );
    }
}

#[test]
fn partition_caps_patches_at_the_maximum() {
    // 300 points around one node and 3 around another: width 128, second node invalid (size ≤ 5).
    let mut points: Vec<[f32; 3]> = (0..300).map(|i| [i as f32 * 1e-3, 0.0, 0.0]).collect();
    points.extend([[10.0, 0.0, 0.0], [10.1, 0.0, 0.0], [10.2, 0.0, 0.0]]);
    let nodes = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
    let patches = partition_points(&points, &nodes, MAX_PATCH_POINTS).unwrap();
    assert_eq!(patches.width, 128);
    assert_eq!(patches.sizes, [300, 3]);
    assert_eq!(patches.node_valid, [true, false]);
    assert_eq!(patches.row(0), &(0..128).collect::<Vec<u32>>()[..]);
    assert_eq!(&patches.row(1)[..4], &[300, 301, 302, 303]);
    assert!(patches.row(1)[3..].iter().all(|&s| s == 303));
}

#[test]
fn calibration_stops_once_every_level_has_enough_points() {
    // Two levels; a 2.5 m plane at 2.5 cm has 10 000 points and 2 500 at level 1 (> 2000).
    let plane: Vec<[f32; 3]> = (0..100)
        .flat_map(|i| {
            (0..100).map(move |j| [i as f32 * 0.025 + 0.0125, j as f32 * 0.025 + 0.0125, 0.0])
        })
        .collect();
    let mut geometry = PyramidConfig::with_limits(vec![0; 2]);
    geometry.num_levels = 2;
    let mut consumed = 0;
    let limits = calibrate_neighbor_limits(
        std::iter::repeat_with(|| {
            consumed += 1;
            plane.clone()
        })
        .take(5),
        &geometry,
    )
    .unwrap();
    assert_eq!(consumed, 1);
    // On a regular grid of spacing 2.5 cm, a 6.25 cm ball holds 21 lattice points (|i|²+|j|² ≤ 6.25):
    // interior points dominate, so the 80 % limit is 21.
    assert_eq!(limits[0], 21);
}

#[test]
fn pyramid_rejects_bad_input() {
    let config = PyramidConfig::with_limits(vec![10; 4]);
    assert_eq!(build_pyramid(&[], &config), Err(PyramidError::EmptyCloud));
    let short = PyramidConfig::with_limits(vec![10; 3]);
    assert!(matches!(
        build_pyramid(&[[0.0; 3]], &short),
        Err(PyramidError::BadConfig(_))
    ));
    assert!(matches!(
        build_pyramid(&[[f32::NAN, 0.0, 0.0]], &config),
        Err(PyramidError::Grid(_))
    ));
    // A single point is a valid (degenerate) pyramid.
    let one = build_pyramid(&[[1.0, 2.0, 3.0]], &config).unwrap();
    assert!(one.points.iter().all(|p| p.len() == 1));
    assert_eq!(one.neighbors[3].row(0), &[0]);
}
