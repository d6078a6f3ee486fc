//! Spatial search (the k-d tree's queries, the cell grid's radius tables) against brute force:
//! exact neighbour sets AND order (ties by index), on seeded random clouds, including clouds on an
//! integer lattice where distance ties are everywhere.

use matr::geometry::search::dist2;
use matr::geometry::{Neighbor, PointIndex, SearchError};
use matr::rng::SplitMix64;

/// Test randomness: the project's seeded SplitMix64 with the helpers these tests use.
struct Rng(SplitMix64);
impl Rng {
    fn new(seed: u64) -> Self {
        Rng(SplitMix64::new(seed))
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f32 {
        self.0.range(lo, hi) as f32
    }
}

/// Random cloud; `lattice` snaps coordinates to multiples of 1/16 m (exact in f32) so that many
/// distances tie exactly, and duplicates occur.
fn cloud(rng: &mut Rng, n: usize, lattice: bool) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            let p = [
                rng.uniform(-1.0, 1.0),
                rng.uniform(-0.5, 0.5),
                rng.uniform(0.0, 0.8),
            ];
            if lattice {
                p.map(|c| (c * 16.0).round() / 16.0)
            } else {
                p
            }
        })
        .collect()
}

/// All supports sorted by (d², index): the reference every query is checked against.
fn brute_sorted(supports: &[[f32; 3]], q: &[f32; 3]) -> Vec<Neighbor> {
    let mut all: Vec<Neighbor> = supports
        .iter()
        .enumerate()
        .map(|(i, s)| Neighbor {
            index: i as u32,
            dist2: dist2(q, s),
        })
        .collect();
    all.sort_by(|a, b| a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index)));
    all
}

fn check_case(seed: u64, n_sup: usize, n_q: usize, lattice: bool, radius: f64, limit: usize) {
    let mut rng = Rng::new(seed);
    let supports = cloud(&mut rng, n_sup, lattice);
    let queries = cloud(&mut rng, n_q, lattice);
    let index = PointIndex::new(&supports).unwrap();
    let nearest = index.nearest_all(&queries).unwrap();
    let table = index.radius_table(&queries, radius, limit).unwrap();
    let knn = index.knn_table(&queries, 7).unwrap();
    let any = index.count_within(&queries, radius).unwrap();

    let mut expected_width = 0;
    let mut expected_any = 0;
    for (i, q) in queries.iter().enumerate() {
        let all = brute_sorted(&supports, q);
        let ctx = format!("seed {seed} n {n_sup} lattice {lattice} r {radius} query {i}");
        assert_eq!(nearest[i], all[0], "{ctx}");
        let in_ball: Vec<u32> = all
            .iter()
            .take_while(|n| n.dist2 <= radius * radius)
            .map(|n| n.index)
            .collect();
        expected_any += usize::from(!in_ball.is_empty());
        assert_eq!(index.any_within(q, radius).unwrap(), !in_ball.is_empty());
        match index.some_within(q, radius).unwrap() {
            Some(j) => assert!(in_ball.contains(&j), "{ctx}: {j} is not within the radius"),
            None => assert!(in_ball.is_empty(), "{ctx}: missed {in_ball:?}"),
        }
        let capped = &in_ball[..in_ball.len().min(limit)];
        expected_width = expected_width.max(capped.len());
        assert_eq!(table.neighbors(i), capped, "{ctx}");
        let knn_want: Vec<u32> = all.iter().take(7).map(|n| n.index).collect();
        assert_eq!(knn.neighbors(i), &knn_want[..], "{ctx}");
    }
    assert_eq!(table.width, expected_width);
    assert_eq!(any, expected_any);
    assert_eq!(table.sentinel, n_sup as u32);
    for i in 0..queries.len() {
        assert!(table.row(i)[table.counts[i] as usize..]
            .iter()
            .all(|&s| s == table.sentinel));
    }
}

#[test]
fn search_matches_brute_force_over_seeds_sizes_and_radii() {
    let mut case = 0;
    for &(n_sup, n_q) in &[(1, 20), (5, 50), (300, 200), (2000, 300)] {
        // 0.01 makes the radius table's grid widen its cells past the radius; 3.0 covers all.
        for &radius in &[0.0, 0.01, 0.0625, 0.125, 0.3, 3.0] {
            for lattice in [false, true] {
                for limit in [1, 12, 1000] {
                    check_case(case, n_sup, n_q, lattice, radius, limit);
                    case += 1;
                }
            }
        }
    }
}

#[test]
fn radius_tables_of_queries_beyond_the_supports_are_exact() {
    let mut rng = Rng::new(7);
    let supports = cloud(&mut rng, 500, true);
    let index = PointIndex::new(&supports).unwrap();
    // Far on every side, just past the bounding box, and on its faces.
    let mut queries = vec![[100.0, 0.0, 0.0], [0.0, -100.0, 0.0], [0.0, 0.0, 1e4]];
    queries.extend([[1.05f32, 0.0, 0.4], [-1.05, 0.5, 0.0], [0.0, 0.55, 0.85]]);
    queries.extend(supports.iter().take(20).map(|p| [p[0], p[1], 0.0]));
    for radius in [0.0, 0.06, 0.2] {
        let table = index.radius_table(&queries, radius, 1000).unwrap();
        for (i, q) in queries.iter().enumerate() {
            let want: Vec<u32> = brute_sorted(&supports, q)
                .iter()
                .take_while(|n| n.dist2 <= radius * radius)
                .map(|n| n.index)
                .collect();
            assert_eq!(table.neighbors(i), &want[..], "r {radius} query {q:?}");
        }
    }
}

#[test]
fn self_queries_find_themselves_first() {
    let mut rng = Rng::new(99);
    let points = cloud(&mut rng, 1000, false);
    let index = PointIndex::new(&points).unwrap();
    let table = index.radius_table(&points, 0.1, 30).unwrap();
    for i in 0..points.len() {
        assert_eq!(table.neighbors(i)[0], i as u32);
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    assert_eq!(PointIndex::new(&[]).unwrap_err(), SearchError::NoSupports);
    assert_eq!(
        PointIndex::new(&[[0.0; 3], [f32::INFINITY, 0.0, 0.0]]).unwrap_err(),
        SearchError::NonFiniteSupport { index: 1 }
    );
    let index = PointIndex::new(&[[0.0; 3]]).unwrap();
    assert_eq!(
        index.nearest_all(&[[0.0; 3], [0.0, f32::NAN, 0.0]]),
        Err(SearchError::NonFiniteQuery { index: 1 })
    );
    assert_eq!(
        index.radius_table(&[[0.0; 3]], -1.0, 4),
        Err(SearchError::BadRadius(-1.0))
    );
    // No query at all: an empty table.
    let empty = index.radius_table(&[], 0.1, 4).unwrap();
    assert_eq!((empty.rows, empty.width), (0, 0));
}
