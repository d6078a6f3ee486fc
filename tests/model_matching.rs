//! The non-learned middle of the model against brute force on seeded random inputs:
//! patch-pair overlaps (candidate pairs first) against the dense search over every pair of
//! valid patches, coarse and fine matching against naive sort-everything references, and the
//! guards (no candidate pairs, no valid depth, fewer valid nodes than k, empty inputs).
//!
//! Features are dyadic (multiples of 1/64 over few channels), so every dot product is exact in
//! f32 whatever the summation order: both sides see the same bits, and the remaining exact ties
//! exercise the tie rule (lower index first) instead of being avoided.

#[path = "shared_data/mod.rs"]
mod shared_data;

use std::collections::BTreeMap;

use autodiff::Tensor;
use matr::geometry::{partition_points, PointPatches};
use matr::model::matching::{coarse_matching, fine_matching, CoarsePair, FineMatch};
use matr::model::patches::{
    back_project, pair_d2, patch_overlaps, project_points, CameraPoints, ImagePatches,
    OverlapRadii, PatchOverlap,
};
use matr::model::preset::MatchingConfig;
use matr::rng::SplitMix64;

const RADII: OverlapRadii = OverlapRadii {
    radius_3d: 0.0375,
    radius_2d: 8.0,
};

/// A small camera looking at a tilted plane with a box, depth with holes; the cloud is the
/// surface sampled again (jittered), moved to a random fragment frame, plus a far cluster whose
/// patches can have no candidate pair.
struct Scene {
    patches: ImagePatches,
    depth_mm: Vec<f32>,
    k: [f32; 4],
    points: Vec<[f32; 3]>,
    transform: [f32; 16],
    nodes: Vec<[f32; 3]>,
}

fn rotation(rng: &mut SplitMix64, max_angle: f64) -> [[f64; 3]; 3] {
    let axis = [rng.normal(), rng.normal(), rng.normal()];
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let a = axis.map(|v| v / n);
    let t = rng.range(-max_angle, max_angle);
    let (s, c) = (t.sin(), t.cos());
    let k = [[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]];
    std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            let kk: f64 = (0..3).map(|m| k[i][m] * k[m][j]).sum();
            (i == j) as u8 as f64 + s * k[i][j] + (1.0 - c) * kk
        })
    })
}

fn scene(seed: u64, hole_rate: f64) -> Scene {
    let mut rng = SplitMix64::new(seed);
    let (h, w) = (48, 64);
    let patches = ImagePatches::new(h, w, [4, 8]).unwrap();
    let k = [50.0f32, 52.0, 31.5, 23.5];
    let base = rng.range(1.2, 2.5);
    let (gr, gc) = (rng.range(-0.01, 0.01), rng.range(-0.01, 0.01));
    let depth_mm: Vec<f32> = (0..h * w)
        .map(|i| {
            let (r, c) = ((i / w) as f64, (i % w) as f64);
            let mut z = base + gr * r + gc * c;
            if (20.0..34.0).contains(&r) && (10.0..30.0).contains(&c) {
                z -= 0.3; // a box in front
            }
            if rng.chance(hole_rate) {
                0.0
            } else {
                (z * 1000.0 + rng.range(-5.0, 5.0)).round() as f32
            }
        })
        .collect();
    // Camera-frame samples of the surface (f64), then to the fragment frame by T⁻¹.
    let mut camera = Vec::new();
    for _ in 0..1500 {
        let (r, c) = (rng.range(-4.0, 52.0), rng.range(-4.0, 68.0));
        let mut z = base + gr * r + gc * c;
        if (20.0..34.0).contains(&r) && (10.0..30.0).contains(&c) {
            z -= 0.3;
        }
        let p = [
            (c - k[2] as f64) * z / k[0] as f64 + rng.range(-0.01, 0.01),
            (r - k[3] as f64) * z / k[1] as f64 + rng.range(-0.01, 0.01),
            z + rng.range(-0.01, 0.01),
        ];
        camera.push(p);
    }
    for _ in 0..120 {
        camera.push([
            3.0 + rng.range(0.0, 0.3),
            rng.range(0.0, 0.3),
            4.0 + rng.range(0.0, 0.3),
        ]);
    }
    let r = rotation(&mut rng, 0.5);
    let t = [
        rng.range(-1.0, 1.0),
        rng.range(-1.0, 1.0),
        rng.range(-1.0, 1.0),
    ];
    // x_cam = R x + t  ⇒  x = Rᵀ (x_cam − t).
    let points: Vec<[f32; 3]> = camera
        .iter()
        .map(|p| {
            let d = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
            std::array::from_fn(|a| (r[0][a] * d[0] + r[1][a] * d[1] + r[2][a] * d[2]) as f32)
        })
        .collect();
    let mut transform = [0f32; 16];
    for a in 0..3 {
        for b in 0..3 {
            transform[4 * a + b] = r[a][b] as f32;
        }
        transform[4 * a + 3] = t[a] as f32;
    }
    transform[15] = 1.0;
    let order = rng.permutation(points.len());
    let nodes = order[..40].iter().map(|&i| points[i]).collect();
    Scene {
        patches,
        depth_mm,
        k,
        points,
        transform,
        nodes,
    }
}

/// §6.5 for one pair, written plainly: every image member's nearest point member and every
/// point member's nearest image member over the whole d² matrix (first minimum).
fn dense_pair(
    pixels: &[u32],
    width: usize,
    depth: &matr::geometry::BackProjection,
    row: &[u32],
    mask: &[bool],
    camera: &CameraPoints,
) -> (f32, f32) {
    let img: Vec<[f32; 3]> = pixels.iter().map(|&p| depth.points[p as usize]).collect();
    let pcd: Vec<([f32; 3], [f32; 2])> = row
        .iter()
        .map(|&q| match camera.points.get(q as usize) {
            Some(&p) => (p, camera.pixels[q as usize]),
            None => ([1e10; 3], [1e10; 2]),
        })
        .collect();
    let sq = |p: &[f32; 3]| p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
    let d2: Vec<Vec<f32>> = img
        .iter()
        .map(|x| {
            pcd.iter()
                .map(|(y, _)| pair_d2(sq(x), x, sq(y), y))
                .collect()
        })
        .collect();
    let argmin = |v: &mut dyn Iterator<Item = f32>| {
        v.enumerate().fold(
            (0, f32::INFINITY),
            |b, (i, d)| if d < b.1 { (i, d) } else { b },
        )
    };
    let hit = |i: usize, j: usize, d: f32| {
        let p = pixels[i] as usize;
        let (pr, pc) = ((p / width) as f32, (p % width) as f32);
        let (qr, qc) = (pcd[j].1[0], pcd[j].1[1]);
        let pix = ((pr - qr) * (pr - qr) + (pc - qc) * (pc - qc)).sqrt();
        depth.valid[p] && mask[j] && d.sqrt() < 0.0375 && pix < 8.0
    };
    let mut ov_img = 0;
    for (i, row) in d2.iter().enumerate() {
        let (j, d) = argmin(&mut row.iter().copied());
        ov_img += hit(i, j, d) as usize;
    }
    let mut ov_pcd = 0;
    for j in 0..pcd.len() {
        let (i, d) = argmin(&mut d2.iter().map(|r| r[j]));
        ov_pcd += hit(i, j, d) as usize;
    }
    let valid_img = pixels.iter().filter(|&&p| depth.valid[p as usize]).count();
    let valid_pcd = mask.iter().filter(|&&m| m).count();
    (
        ov_img as f32 / valid_img as f32,
        ov_pcd as f32 / valid_pcd as f32,
    )
}

fn dense_overlaps(
    s: &Scene,
    depth: &matr::geometry::BackProjection,
    pp: &PointPatches,
    camera: &CameraPoints,
) -> Vec<PatchOverlap> {
    let mut out = Vec::new();
    let image_valid = s.patches.node_validity(Some(depth)).unwrap();
    for (node, &node_valid) in image_valid.iter().enumerate() {
        for j in 0..pp.num_nodes {
            if !node_valid || !pp.node_valid[j] {
                continue;
            }
            let mask = &pp.mask[j * pp.width..(j + 1) * pp.width];
            let pixels = s.patches.members(node).unwrap();
            let (ri, rp) = dense_pair(pixels, s.patches.width, depth, pp.row(j), mask, camera);
            if ri > 0.0 && rp > 0.0 {
                out.push(PatchOverlap {
                    image_node: node as u32,
                    point_node: j as u32,
                    ratio_image: ri,
                    ratio_points: rp,
                });
            }
        }
    }
    out
}

#[test]
fn candidate_overlaps_equal_the_dense_search() {
    let mut total = 0;
    for seed in 0..12 {
        let s = scene(seed, [0.0, 0.2, 0.6][seed as usize % 3]);
        let depth = back_project(&s.depth_mm, 48, 64, s.k).unwrap();
        let pp = partition_points(&s.points, &s.nodes, 128).unwrap();
        let camera = project_points(&s.points, &s.transform, s.k).unwrap();
        let fast = patch_overlaps(&s.patches, &depth, &pp, &camera, RADII).unwrap();
        let dense = dense_overlaps(&s, &depth, &pp, &camera);
        assert_eq!(fast, dense, "seed {seed}");
        // Some valid point patches (the far cluster) take part in no pair at all.
        let lonely = (0..pp.num_nodes)
            .filter(|&j| pp.node_valid[j] && !fast.iter().any(|o| o.point_node as usize == j))
            .count();
        assert!(lonely > 0, "seed {seed}: every point patch overlaps");
        // Every level contributes.
        for range in [0..32, 32..40, 40..42] {
            assert!(
                fast.iter().any(|o| range.contains(&o.image_node)),
                "seed {seed}"
            );
        }
        total += fast.len();
    }
    assert!(total > 100, "{total} overlapping pairs in all");
}

#[test]
fn no_depth_means_no_overlap_and_valid_nodes_only_without_a_map() {
    let s = scene(3, 0.0);
    let depth = back_project(&vec![0.0; 48 * 64], 48, 64, s.k).unwrap();
    let pp = partition_points(&s.points, &s.nodes, 128).unwrap();
    let camera = project_points(&s.points, &s.transform, s.k).unwrap();
    assert!(patch_overlaps(&s.patches, &depth, &pp, &camera, RADII)
        .unwrap()
        .is_empty());
    assert!(s
        .patches
        .node_validity(Some(&depth))
        .unwrap()
        .iter()
        .all(|&v| !v));
    assert!(s.patches.node_validity(None).unwrap().iter().all(|&v| v));
    // Inputs that disagree are errors, not panics.
    let short = CameraPoints {
        points: camera.points[1..].to_vec(),
        pixels: camera.pixels[1..].to_vec(),
    };
    assert!(patch_overlaps(&s.patches, &depth, &pp, &short, RADII).is_err());
    let small = back_project(&[0.0; 4], 2, 2, s.k).unwrap();
    assert!(patch_overlaps(&s.patches, &small, &pp, &camera, RADII).is_err());
}

#[test]
fn a_cloud_out_of_reach_has_no_candidate_pair() {
    let s = scene(4, 0.1);
    let depth = back_project(&s.depth_mm, 48, 64, s.k).unwrap();
    let pp = partition_points(&s.points, &s.nodes, 128).unwrap();
    let mut far = s.transform;
    far[11] += 50.0; // 50 m further along the optical axis
    let camera = project_points(&s.points, &far, s.k).unwrap();
    assert!(patch_overlaps(&s.patches, &depth, &pp, &camera, RADII)
        .unwrap()
        .is_empty());
    assert!(dense_overlaps(&s, &depth, &pp, &camera).is_empty());
}

/// `rows × cols` features, multiples of 1/64 in [−1, 1]: exact dot products.
fn dyadic(rng: &mut SplitMix64, rows: usize, cols: usize, levels: usize) -> Tensor {
    let data = (0..rows * cols)
        .map(|_| (rng.below(2 * levels + 1) as f32 - levels as f32) / 64.0)
        .collect();
    Tensor::new(&[rows, cols], data).unwrap()
}

fn config(k: usize, threshold: f32, floor: usize, fine_k: usize) -> MatchingConfig {
    MatchingConfig {
        coarse_topk: k,
        coarse_threshold: threshold,
        min_coarse_pairs: floor,
        fine_topk: fine_k,
        fine_score_threshold: 0.75,
        min_pair_overlap: None,
    }
}

fn dot(t: &Tensor, i: usize, u: &Tensor, j: usize) -> f32 {
    let d = t.shape()[1];
    (0..d)
        .map(|c| t.data()[i * d + c] * u.data()[j * d + c])
        .sum()
}

/// Positions of the k best by (key, position).
fn naive_top(keys: &[f32], k: usize, largest: bool) -> Vec<usize> {
    let mut order: Vec<usize> = (0..keys.len()).collect();
    order.sort_by(|&a, &b| {
        let c = keys[a].total_cmp(&keys[b]);
        (if largest { c.reverse() } else { c }).then(a.cmp(&b))
    });
    order.truncate(k);
    order
}

fn naive_coarse(
    f: &Tensor,
    g: &Tensor,
    fv: &[bool],
    gv: &[bool],
    c: &MatchingConfig,
) -> Vec<CoarsePair> {
    let rows: Vec<usize> = (0..fv.len()).filter(|&i| fv[i]).collect();
    let cols: Vec<usize> = (0..gv.len()).filter(|&j| gv[j]).collect();
    let dist =
        |i: usize, j: usize| ((2.0 - 2.0 * dot(f, rows[i], g, cols[j])).max(0.0) + 1e-8).sqrt();
    let mut survivors = Vec::new();
    for i in 0..rows.len() {
        let row: Vec<f32> = (0..cols.len()).map(|j| dist(i, j)).collect();
        for j in naive_top(&row, c.coarse_topk, false) {
            let col: Vec<f32> = (0..rows.len()).map(|r| dist(r, j)).collect();
            if naive_top(&col, c.coarse_topk, false).contains(&i) {
                survivors.push((i, j));
            }
        }
    }
    survivors.sort();
    let pairs: Vec<CoarsePair> = survivors
        .iter()
        .map(|&(i, j)| CoarsePair {
            image_node: rows[i] as u32,
            point_node: cols[j] as u32,
            distance: dist(i, j),
        })
        .collect();
    let n = c.min_coarse_pairs.min(pairs.len());
    let passing: Vec<CoarsePair> = pairs
        .iter()
        .copied()
        .filter(|p| p.distance <= c.coarse_threshold)
        .collect();
    if passing.len() >= n {
        return passing;
    }
    let mut sorted = pairs;
    sorted.sort_by(|a, b| a.distance.total_cmp(&b.distance));
    sorted.truncate(n);
    sorted
}

#[test]
fn coarse_matching_equals_the_naive_reference() {
    let mut rng = SplitMix64::new(91);
    let mut branches = [0usize; 2];
    for case in 0..60 {
        let (m, n, d) = (5 + rng.below(60), 1 + rng.below(40), 1 + rng.below(6));
        let levels = 8 + rng.below(56);
        let f = dyadic(&mut rng, m, d, levels);
        let levels = 8 + rng.below(56);
        let g = dyadic(&mut rng, n, d, levels);
        let p_valid = [1.0, 0.8, 0.3, 0.05][case % 4];
        let fv: Vec<bool> = (0..m).map(|_| rng.chance(p_valid)).collect();
        let gv: Vec<bool> = (0..n).map(|_| rng.chance(p_valid)).collect();
        let c = config(
            [1, 3, 5, 8][rng.below(4)],
            rng.uniform(0.2, 1.6),
            [0, 4, 20, 96][rng.below(4)],
            1,
        );
        let got = coarse_matching(&f, &g, &fv, &gv, &c).unwrap();
        let want = naive_coarse(&f, &g, &fv, &gv, &c);
        assert_eq!(got, want, "case {case}: {m}×{n}×{d}, {c:?}");
        if !got.is_empty() {
            branches[got.iter().all(|p| p.distance <= c.coarse_threshold) as usize] += 1;
        }
    }
    assert!(branches.iter().all(|&b| b > 3), "branches {branches:?}");
}

#[test]
fn coarse_matching_guards() {
    let mut rng = SplitMix64::new(5);
    let f = dyadic(&mut rng, 10, 4, 64);
    let g = dyadic(&mut rng, 3, 4, 64);
    let c = config(5, 0.75, 96, 1);
    // Fewer valid nodes than k on a side: k clamps to 2 there, so each valid point node keeps
    // its 5 closest image nodes and every one of them is mutual.
    let got = coarse_matching(&f, &g, &[true; 10], &[true, false, true], &c).unwrap();
    assert_eq!(
        got,
        naive_coarse(&f, &g, &[true; 10], &[true, false, true], &c)
    );
    assert_eq!(got.len(), 2 * 5);
    assert!(coarse_matching(&f, &g, &[false; 10], &[true; 3], &c)
        .unwrap()
        .is_empty());
    let empty = Tensor::new(&[0, 4], vec![]).unwrap();
    assert!(coarse_matching(&f, &empty, &[true; 10], &[], &c)
        .unwrap()
        .is_empty());
    assert!(coarse_matching(&f, &g, &[true; 9], &[true; 3], &c).is_err());
    let g5 = dyadic(&mut rng, 3, 5, 64);
    assert!(coarse_matching(&f, &g5, &[true; 10], &[true; 3], &c).is_err());
    let mut bad = g.clone();
    bad.data_mut()[2] = f32::NAN;
    assert!(coarse_matching(&f, &bad, &[true; 10], &[true; 3], &c).is_err());
}

struct FineCase {
    patches: ImagePatches,
    pp: PointPatches,
    pixel_features: Tensor,
    point_features: Tensor,
    pairs: Vec<CoarsePair>,
}

fn fine_case(rng: &mut SplitMix64) -> FineCase {
    let patches = ImagePatches::new(16, 32, [4, 8]).unwrap();
    let n0 = 20 + rng.below(200);
    let points: Vec<[f32; 3]> = (0..n0)
        .map(|_| {
            [
                rng.uniform(0.0, 1.0),
                rng.uniform(0.0, 1.0),
                rng.uniform(0.0, 1.0),
            ]
        })
        .collect();
    let nodes: Vec<[f32; 3]> = points[..1 + rng.below(12)].to_vec();
    let pp = partition_points(&points, &nodes, [4, 16, 128][rng.below(3)]).unwrap();
    let c = 1 + rng.below(5);
    let levels = 8 + rng.below(56);
    // Features of the patches' pixels only, as fine matching reads them.
    let pixel_features = dyadic(rng, patches.sampled_pixels().len(), c, levels);
    let levels = 8 + rng.below(56);
    let point_features = dyadic(rng, n0, c, levels);
    let pairs = (0..rng.below(30))
        .map(|_| CoarsePair {
            image_node: rng.below(patches.num_nodes()) as u32,
            point_node: rng.below(nodes.len()) as u32,
            distance: 0.5,
        })
        .collect();
    FineCase {
        patches,
        pp,
        pixel_features,
        point_features,
        pairs,
    }
}

fn naive_fine(f: &FineCase, k: usize) -> Vec<FineMatch> {
    let n0 = f.pp.point_to_node.len();
    let mut found = BTreeMap::new();
    for pair in &f.pairs {
        let pixels = f.patches.members(pair.image_node as usize).unwrap();
        let node = pair.point_node as usize;
        let points = f.pp.row(node);
        let mask = &f.pp.mask[node * f.pp.width..(node + 1) * f.pp.width];
        let cos = |i: usize, j: usize| {
            if mask[j] {
                dot(
                    &f.pixel_features,
                    f.patches.sample_index(pixels[i]).unwrap(),
                    &f.point_features,
                    points[j] as usize,
                )
            } else {
                0.0
            }
        };
        let s = |i: usize, j: usize| 0.5 * (1.0 + cos(i, j));
        for i in 0..pixels.len() {
            let row: Vec<f32> = (0..points.len()).map(|j| s(i, j)).collect();
            for j in naive_top(&row, k, true) {
                let col: Vec<f32> = (0..pixels.len()).map(|r| s(r, j)).collect();
                if mask[j] && s(i, j) > 0.75 && naive_top(&col, k, true).contains(&i) {
                    let p = pixels[i];
                    found.insert(
                        p as u64 * n0 as u64 + points[j] as u64,
                        FineMatch {
                            pixel: [p / 32, p % 32],
                            point: points[j],
                            score: cos(i, j),
                        },
                    );
                }
            }
        }
    }
    found.into_values().collect()
}

#[test]
fn fine_matching_equals_the_naive_reference() {
    let mut rng = SplitMix64::new(17);
    let mut total = 0;
    for case in 0..40 {
        let f = fine_case(&mut rng);
        let k = [1, 2, 3, 500][case % 4];
        let got = fine_matching(
            &f.pairs,
            &f.patches,
            &f.pp,
            &f.pixel_features,
            &f.point_features,
            &config(3, 0.75, 96, k),
        )
        .unwrap();
        assert_eq!(got, naive_fine(&f, k), "case {case}, k {k}");
        total += got.len();
    }
    assert!(total > 200, "{total} correspondences in all");
}

#[test]
fn fine_matching_guards() {
    let mut rng = SplitMix64::new(8);
    let mut f = fine_case(&mut rng);
    let c = config(3, 0.75, 96, 1);
    let run = |f: &FineCase| {
        fine_matching(
            &f.pairs,
            &f.patches,
            &f.pp,
            &f.pixel_features,
            &f.point_features,
            &c,
        )
    };
    f.pairs.clear();
    assert!(run(&f).unwrap().is_empty());
    f.pairs.push(CoarsePair {
        image_node: 9999,
        point_node: 0,
        distance: 0.0,
    });
    assert!(run(&f).is_err());
    f.pairs[0].image_node = 0;
    f.pairs[0].point_node = f.pp.num_nodes as u32;
    assert!(run(&f).is_err());
    f.pairs[0].point_node = 0;
    assert!(run(&f).is_ok());
    f.point_features = Tensor::zeros(&[3, f.pixel_features.shape()[1]]);
    assert!(run(&f).is_err());
}

/// The arrays of an `.npz` of `fixtures/model/matching/`: floats as f32, integers as i64.
struct Npz {
    floats: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    ints: BTreeMap<String, (Vec<usize>, Vec<i64>)>,
}

fn read_npz(name: &str) -> Npz {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/model/matching")
        .join(name);
    let mut out = Npz {
        floats: BTreeMap::new(),
        ints: BTreeMap::new(),
    };
    for (key, bytes) in matr::model::npz::read(&path).unwrap_or_else(|e| panic!("{e}")) {
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        let shape: Vec<usize> = file.shape().iter().map(|&s| s as usize).collect();
        let npyz::DType::Plain(t) = file.dtype() else {
            panic!("{key}: structured dtype")
        };
        let ints: Vec<i64> = match (t.type_char(), t.size_field()) {
            (npyz::TypeChar::Float, 4) => {
                out.floats.insert(key, (shape, file.into_vec().unwrap()));
                continue;
            }
            (npyz::TypeChar::Uint, 1) => file
                .into_vec::<u8>()
                .unwrap()
                .into_iter()
                .map(i64::from)
                .collect(),
            (npyz::TypeChar::Uint, 2) => file
                .into_vec::<u16>()
                .unwrap()
                .into_iter()
                .map(i64::from)
                .collect(),
            (npyz::TypeChar::Int, 4) => file
                .into_vec::<i32>()
                .unwrap()
                .into_iter()
                .map(i64::from)
                .collect(),
            (npyz::TypeChar::Int, 8) => file.into_vec::<i64>().unwrap(),
            other => panic!("{key}: dtype {other:?}"),
        };
        out.ints.insert(key, (shape, ints));
    }
    out
}

fn points3(v: &[f32]) -> Vec<[f32; 3]> {
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn tensor(n: &Npz, key: &str) -> Tensor {
    let (shape, data) = &n.floats[key];
    Tensor::new(shape, data.clone()).unwrap()
}

fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol, "{what}[{i}]: {g} vs {w}");
    }
}

/// fixtures/reference/gen_matching.py on redkitchen frame 0 (depth) and frame 10 (fragment):
/// overlaps of the three levels, coarse pairs of both paper presets (one decided by the
/// 96-pair floor, one by the threshold) and their fine correspondences.
#[test]
fn parity_with_the_reference_on_a_real_pair() {
    let inputs = read_npz("inputs.npz");
    let expected = read_npz("expected.npz");
    let ints = |n: &Npz, k: &str| n.ints[k].1.clone();
    let k: [f32; 4] = inputs.floats["intrinsics"].1.clone().try_into().unwrap();
    let transform: [f32; 16] = inputs.floats["transform"].1.clone().try_into().unwrap();
    // The depth of redkitchen frame 0, read from the shared sample (never copied into the
    // repository).
    let Some(seq) = shared_data::redkitchen_seq01() else {
        return;
    };
    let depth = matr::geometry::DepthImage::read_png(&seq.join("frame-000000.depth.png")).unwrap();
    let depth_mm: Vec<f32> = depth.mm.iter().map(|&d| d as f32).collect();
    let points = points3(&inputs.floats["points"].1);
    let nodes = points3(&inputs.floats["nodes"].1);

    let depth = back_project(&depth_mm, 480, 640, k).unwrap();
    let patches = ImagePatches::new(480, 640, [24, 32]).unwrap();
    let image_valid = patches.node_validity(Some(&depth)).unwrap();
    let as_bools = |v: Vec<i64>| v.into_iter().map(|b| b != 0).collect::<Vec<_>>();
    assert_eq!(image_valid, as_bools(ints(&expected, "image_valid")));
    let pp = partition_points(&points, &nodes, 128).unwrap();
    let table: Vec<i64> = pp.indices.iter().map(|&i| i as i64).collect();
    assert_eq!(table, ints(&expected, "patch_table"));
    assert_eq!(pp.node_valid, as_bools(ints(&expected, "point_valid")));

    let camera = project_points(&points, &transform, k).unwrap();
    let start = std::time::Instant::now();
    let overlaps = patch_overlaps(&patches, &depth, &pp, &camera, RADII).unwrap();
    eprintln!(
        "overlaps: {} pairs, {} image × {} point patches, {} points, {:.1} ms",
        overlaps.len(),
        patches.num_nodes(),
        pp.num_nodes,
        points.len(),
        start.elapsed().as_secs_f64() * 1e3
    );
    let column = |f: fn(&PatchOverlap) -> i64| overlaps.iter().map(f).collect::<Vec<_>>();
    assert_eq!(
        column(|o| o.image_node as i64),
        ints(&expected, "overlap_image_node")
    );
    assert_eq!(
        column(|o| o.point_node as i64),
        ints(&expected, "overlap_point_node")
    );
    let ratios = |f: fn(&PatchOverlap) -> f32| overlaps.iter().map(f).collect::<Vec<_>>();
    assert_close(
        "ratio_image",
        &ratios(|o| o.ratio_image),
        &expected.floats["overlap_ratio_image"].1,
        1e-6,
    );
    assert_close(
        "ratio_points",
        &ratios(|o| o.ratio_points),
        &expected.floats["overlap_ratio_points"].1,
        1e-6,
    );

    let image_nodes = tensor(&inputs, "image_nodes");
    let point_nodes = tensor(&inputs, "point_nodes");
    let c = inputs.floats["pixel_features"].0[1];
    let sampled = patches.sampled_pixels().len();
    let mut rows = vec![0f32; sampled * c];
    for (n, &p) in ints(&inputs, "pixel_ids").iter().enumerate() {
        let i = patches
            .sample_index(p as u32)
            .expect("the fixture's pixels are patch pixels");
        rows[i * c..(i + 1) * c]
            .copy_from_slice(&inputs.floats["pixel_features"].1[n * c..(n + 1) * c]);
    }
    let pixel_features = Tensor::new(&[sampled, c], rows).unwrap();
    let point_features = tensor(&inputs, "point_features");
    for (name, preset) in [("7scenes", "paper-7scenes"), ("rgbdv2", "paper-rgbdv2")] {
        let config = matr::model::Preset::load(preset).unwrap().matching;
        let pairs = coarse_matching(
            &image_nodes,
            &point_nodes,
            &image_valid,
            &pp.node_valid,
            &config,
        )
        .unwrap();
        let key = |s: &str| format!("coarse_{name}_{s}");
        assert_eq!(
            pairs
                .iter()
                .map(|p| p.image_node as i64)
                .collect::<Vec<_>>(),
            ints(&expected, &key("image")),
            "{name}"
        );
        assert_eq!(
            pairs
                .iter()
                .map(|p| p.point_node as i64)
                .collect::<Vec<_>>(),
            ints(&expected, &key("point")),
            "{name}"
        );
        let distances: Vec<f32> = pairs.iter().map(|p| p.distance).collect();
        assert_close(
            &key("distance"),
            &distances,
            &expected.floats[&key("distance")].1,
            1e-6,
        );

        let fine = fine_matching(
            &pairs,
            &patches,
            &pp,
            &pixel_features,
            &point_features,
            &config,
        )
        .unwrap();
        let key = |s: &str| format!("fine_{name}_{s}");
        let pixels: Vec<i64> = fine.iter().flat_map(|m| m.pixel.map(i64::from)).collect();
        assert_eq!(pixels, ints(&expected, &key("pixel")), "{name}");
        assert_eq!(
            fine.iter().map(|m| m.point as i64).collect::<Vec<_>>(),
            ints(&expected, &key("point")),
            "{name}"
        );
        let scores: Vec<f32> = fine.iter().map(|m| m.score).collect();
        assert_close(
            &key("score"),
            &scores,
            &expected.floats[&key("score")].1,
            1e-6,
        );
        eprintln!(
            "{name}: {} coarse pairs, {} fine correspondences",
            pairs.len(),
            fine.len()
        );

        // Without a depth map (no pose either), every image node takes part.
        let all = patches.node_validity(None).unwrap();
        let blind =
            coarse_matching(&image_nodes, &point_nodes, &all, &pp.node_valid, &config).unwrap();
        assert!(
            blind.len() >= config.min_coarse_pairs,
            "{name}: {}",
            blind.len()
        );
    }
}
