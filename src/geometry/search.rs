//! Exact nearest-neighbour, k-nearest and radius search over a fixed set of support points
//! (kiddo k-d tree, queries in parallel with rayon).
//!
//! **One metric, one tie rule.** Distances are squared Euclidean computed in f64 from the f32
//! coordinates ([`dist2`]); results are ordered by (distance, support index), so equal distances
//! go to the smaller index. kiddo (which works in f32) only proposes candidates: every query asks
//! it for a slightly enlarged radius and the exact f64 rule then decides membership and order.
//! The results are therefore exactly those of a brute-force search with the same rule, whatever
//! the tree layout or thread count. Radius membership is inclusive: d ≤ r.

use std::fmt;
use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// Relative enlargement of kiddo's f32 search radius; f32 rounding of a squared distance is
/// ~1e-7 relative, so 1e-5 safely over-covers and the exact f64 test then filters.
const CANDIDATE_MARGIN: f64 = 1e-5;

/// Squared Euclidean distance in f64: the metric of every query in this module.
#[inline]
pub fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    let dx = a[0] as f64 - b[0] as f64;
    let dy = a[1] as f64 - b[1] as f64;
    let dz = a[2] as f64 - b[2] as f64;
    dx * dx + dy * dy + dz * dz
}

#[derive(Debug, Clone, PartialEq)]
pub enum SearchError {
    /// An index needs at least one support point.
    NoSupports,
    /// Support point `index` has a NaN or infinite coordinate.
    NonFiniteSupport { index: usize },
    /// Query point `index` has a NaN or infinite coordinate.
    NonFiniteQuery { index: usize },
    /// Radius must be finite and ≥ 0.
    BadRadius(f64),
    /// More supports than a `u32` index can address.
    TooManySupports(usize),
}

impl fmt::Display for SearchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SearchError::NoSupports => write!(f, "cannot search an empty point set"),
            SearchError::NonFiniteSupport { index } => {
                write!(f, "support point {index} has a NaN or infinite coordinate")
            }
            SearchError::NonFiniteQuery { index } => {
                write!(f, "query point {index} has a NaN or infinite coordinate")
            }
            SearchError::BadRadius(r) => write!(f, "search radius {r} must be finite and ≥ 0"),
            SearchError::TooManySupports(n) => {
                write!(f, "{n} support points exceed the u32 index range")
            }
        }
    }
}

impl std::error::Error for SearchError {}

/// One search result: a support index and its squared distance to the query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbor {
    pub index: u32,
    pub dist2: f64,
}

/// Sorts by (distance, index): the module's tie rule. (Distances are ≥ 0, where the f64 bit
/// pattern orders like the value, so the key is a cheap integer pair.)
fn sort_neighbors(list: &mut [Neighbor]) {
    list.sort_unstable_by_key(neighbor_order);
}

/// The order of results: (distance, support index), a total order (indices are unique).
fn neighbor_order(n: &Neighbor) -> (u64, u32) {
    (n.dist2.to_bits(), n.index)
}

/// The first `limit` of `list` in [`neighbor_order`], sorted: the rest is cut by a selection
/// first, so only what is kept gets sorted.
fn keep_nearest(list: &mut Vec<Neighbor>, limit: usize) {
    if limit < list.len() {
        list.select_nth_unstable_by_key(limit, neighbor_order);
        list.truncate(limit);
    }
    sort_neighbors(list);
}

/// An M × `width` table of support indices, row-major; row i holds the neighbours of query i in
/// order, `counts[i]` of them, then the sentinel (= number of supports) as padding.
#[derive(Debug, Clone, PartialEq)]
pub struct NeighborTable {
    pub rows: usize,
    pub width: usize,
    pub sentinel: u32,
    pub indices: Vec<u32>,
    pub counts: Vec<u32>,
}

impl NeighborTable {
    /// Builds the table from per-query sorted index lists; width = longest list.
    fn from_lists(lists: Vec<Vec<u32>>, sentinel: u32) -> Self {
        let width = lists.iter().map(Vec::len).max().unwrap_or(0);
        let mut indices = vec![sentinel; lists.len() * width];
        for (i, list) in lists.iter().enumerate() {
            indices[i * width..i * width + list.len()].copy_from_slice(list);
        }
        let counts = lists.iter().map(|list| list.len() as u32).collect();
        NeighborTable {
            rows: lists.len(),
            width,
            sentinel,
            indices,
            counts,
        }
    }

    /// Row `i` including padding.
    pub fn row(&self, i: usize) -> &[u32] {
        &self.indices[i * self.width..(i + 1) * self.width]
    }

    /// The real (non-sentinel) neighbours of query `i`.
    pub fn neighbors(&self, i: usize) -> &[u32] {
        &self.row(i)[..self.counts[i] as usize]
    }
}

/// A k-d tree over support points; build once, query many times (`Sync`, queries in parallel).
pub struct PointIndex {
    tree: ImmutableKdTree<f32, 3>,
    points: Vec<[f32; 3]>,
}

impl fmt::Debug for PointIndex {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "PointIndex({} points)", self.points.len())
    }
}

fn check_queries(queries: &[[f32; 3]]) -> Result<(), SearchError> {
    match queries
        .iter()
        .position(|q| q.iter().any(|c| !c.is_finite()))
    {
        Some(index) => Err(SearchError::NonFiniteQuery { index }),
        None => Ok(()),
    }
}

fn check_radius(radius: f64) -> Result<(), SearchError> {
    if radius.is_finite() && radius >= 0.0 {
        Ok(())
    } else {
        Err(SearchError::BadRadius(radius))
    }
}

impl PointIndex {
    /// Indexes `points` (copied); they must be finite and non-empty.
    pub fn new(points: &[[f32; 3]]) -> Result<Self, SearchError> {
        if points.is_empty() {
            return Err(SearchError::NoSupports);
        }
        if points.len() >= u32::MAX as usize {
            return Err(SearchError::TooManySupports(points.len()));
        }
        if let Some(index) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
            return Err(SearchError::NonFiniteSupport { index });
        }
        let tree = ImmutableKdTree::new_from_slice(points)
            .map_err(|_| SearchError::TooManySupports(points.len()))?;
        Ok(PointIndex {
            tree,
            points: points.to_vec(),
        })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false (an index is never empty); present for clippy's `len` convention.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// The sentinel index used for padding: the number of supports.
    pub fn sentinel(&self) -> u32 {
        self.points.len() as u32
    }

    /// Calls `found` for every support with d² ≤ `r2`, in no particular order (q finite).
    fn visit_within(&self, q: &[f32; 3], r2: f64, mut found: impl FnMut(Neighbor)) {
        let candidate_r2 = (r2 * (1.0 + CANDIDATE_MARGIN)) as f32 + f32::MIN_POSITIVE;
        self.tree
            .query(q)
            .within::<SquaredEuclidean<f32>>(candidate_r2)
            .unsorted()
            .visit(|hit| {
                let d2 = dist2(q, &self.points[hit.item as usize]);
                if d2 <= r2 {
                    found(Neighbor {
                        index: hit.item,
                        dist2: d2,
                    });
                }
            });
    }

    fn collect_within(&self, q: &[f32; 3], r2: f64, out: &mut Vec<Neighbor>) {
        self.visit_within(q, r2, |n| out.push(n));
    }

    fn nearest_unchecked(&self, q: &[f32; 3]) -> Neighbor {
        let guess = self
            .tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        // kiddo's f32 answer bounds the true nearest distance; rescan that ball exactly for ties
        // and f32 rounding.
        let mut best = Neighbor {
            index: guess.item,
            dist2: dist2(q, &self.points[guess.item as usize]),
        };
        self.visit_within(q, best.dist2, |n| {
            if (n.dist2, n.index) < (best.dist2, best.index) {
                best = n;
            }
        });
        best
    }

    fn knn_unchecked(&self, q: &[f32; 3], k: usize) -> Vec<Neighbor> {
        let k = k.min(self.len());
        let Some(k_nz) = NonZeroUsize::new(k) else {
            return Vec::new();
        };
        let guesses = self
            .tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f32>>(k_nz)
            .execute();
        // The k-th guess bounds the true k-th distance from above (k real points lie within it).
        let bound = guesses
            .iter()
            .map(|g| dist2(q, &self.points[g.item as usize]))
            .fold(0.0, f64::max);
        let mut ball = Vec::new();
        self.collect_within(q, bound, &mut ball);
        sort_neighbors(&mut ball);
        ball.truncate(k);
        ball
    }

    /// Sorted neighbours within `radius`, truncated to `limit`, using `scratch` as work space.
    fn within_into(&self, q: &[f32; 3], radius: f64, limit: usize, scratch: &mut Vec<Neighbor>) {
        scratch.clear();
        self.collect_within(q, radius * radius, scratch);
        keep_nearest(scratch, limit);
    }

    /// Some support within √r2 of `q` (kiddo's nearest when it qualifies), or `None`.
    fn some_within_unchecked(&self, q: &[f32; 3], r2: f64) -> Option<u32> {
        let guess = self
            .tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        let d2 = dist2(q, &self.points[guess.item as usize]);
        if d2 <= r2 {
            return Some(guess.item);
        }
        // kiddo ranks in f32; only when its nearest is within rounding of the radius can another
        // support be exactly inside, so only then rescan (exactly, without allocating).
        if d2 > r2 * (1.0 + CANDIDATE_MARGIN) + f64::from(f32::MIN_POSITIVE) {
            return None;
        }
        let mut any = None;
        self.visit_within(q, r2, |n| any = any.or(Some(n.index)));
        any
    }

    fn any_within_unchecked(&self, q: &[f32; 3], r2: f64) -> bool {
        self.some_within_unchecked(q, r2).is_some()
    }

    /// The index of some support within `radius` of `q` (inclusive), which one unspecified;
    /// no allocation in the common case. For "is anything near, and what" hot loops.
    pub fn some_within(&self, q: &[f32; 3], radius: f64) -> Result<Option<u32>, SearchError> {
        check_queries(std::slice::from_ref(q))?;
        check_radius(radius)?;
        Ok(self.some_within_unchecked(q, radius * radius))
    }

    /// Whether some support lies within `radius` of `q` (inclusive); no allocation in the
    /// common case.
    pub fn any_within(&self, q: &[f32; 3], radius: f64) -> Result<bool, SearchError> {
        check_queries(std::slice::from_ref(q))?;
        check_radius(radius)?;
        Ok(self.any_within_unchecked(q, radius * radius))
    }

    /// How many queries have at least one support within `radius` (in parallel).
    pub fn count_within(&self, queries: &[[f32; 3]], radius: f64) -> Result<usize, SearchError> {
        check_queries(queries)?;
        check_radius(radius)?;
        let r2 = radius * radius;
        Ok(queries
            .par_iter()
            .filter(|q| self.any_within_unchecked(q, r2))
            .count())
    }

    /// The nearest support of `q` (smallest index on ties).
    pub fn nearest(&self, q: &[f32; 3]) -> Result<Neighbor, SearchError> {
        check_queries(std::slice::from_ref(q))?;
        Ok(self.nearest_unchecked(q))
    }

    /// Nearest support of every query, in parallel.
    pub fn nearest_all(&self, queries: &[[f32; 3]]) -> Result<Vec<Neighbor>, SearchError> {
        check_queries(queries)?;
        Ok(queries
            .par_iter()
            .map(|q| self.nearest_unchecked(q))
            .collect())
    }

    /// The `k` nearest supports of `q` (fewer if there are fewer supports), sorted.
    pub fn knn(&self, q: &[f32; 3], k: usize) -> Result<Vec<Neighbor>, SearchError> {
        check_queries(std::slice::from_ref(q))?;
        Ok(self.knn_unchecked(q, k))
    }

    /// k nearest supports of every query as a table of width min(k, supports).
    pub fn knn_table(&self, queries: &[[f32; 3]], k: usize) -> Result<NeighborTable, SearchError> {
        check_queries(queries)?;
        let lists = queries
            .par_iter()
            .map(|q| self.knn_unchecked(q, k).iter().map(|n| n.index).collect())
            .collect();
        Ok(NeighborTable::from_lists(lists, self.sentinel()))
    }

    /// Supports within `radius` of `q` (inclusive), sorted, the first `limit` kept.
    pub fn within(
        &self,
        q: &[f32; 3],
        radius: f64,
        limit: usize,
    ) -> Result<Vec<Neighbor>, SearchError> {
        check_queries(std::slice::from_ref(q))?;
        check_radius(radius)?;
        let mut found = Vec::new();
        self.within_into(q, radius, limit, &mut found);
        Ok(found)
    }

    /// The KPConv neighbour table (docs/method/03-point-backbone.md §3.1): for every query,
    /// supports within `radius` sorted by distance, truncated to `limit`, padded with the sentinel;
    /// width = the longest row (≤ `limit`). Queries and supports may be different sets. The
    /// candidates come from a [`CellGrid`] of the supports rather than the tree (a whole table's
    /// queries at one radius: a few cells each); the exact rule decides, as everywhere here.
    pub fn radius_table(
        &self,
        queries: &[[f32; 3]],
        radius: f64,
        limit: usize,
    ) -> Result<NeighborTable, SearchError> {
        check_queries(queries)?;
        check_radius(radius)?;
        let grid = CellGrid::new(&self.points, radius);
        let r2 = radius * radius;
        let lists = queries
            .par_iter()
            .map_init(Vec::new, |scratch, q| {
                scratch.clear();
                grid.visit_within(q, radius, |index, p| {
                    let d2 = dist2(q, p);
                    if d2 <= r2 {
                        scratch.push(Neighbor { index, dist2: d2 });
                    }
                });
                keep_nearest(scratch, limit);
                scratch.iter().map(|n| n.index).collect()
            })
            .collect();
        Ok(NeighborTable::from_lists(lists, self.sentinel()))
    }
}

/// The most cells a [`CellGrid`] holds per support (and at least [`MIN_GRID_CELLS`]): a radius
/// small for the cloud's extent gets larger cells instead of a sparse array.
const CELLS_PER_SUPPORT: usize = 8;
const MIN_GRID_CELLS: usize = 4096;

/// Supports binned on a uniform grid of cubic cells at least the search radius wide, anchored at
/// their bounding box's lower corner: the ball of a query meets at most 3 cells per axis, whose
/// members are its candidates. Cells are x fastest; members keep ascending index in a cell.
struct CellGrid {
    origin: [f64; 3],
    cell: f64,
    dims: [usize; 3],
    /// Members of cell c: `members[starts[c]..starts[c + 1]]`.
    starts: Vec<u32>,
    /// (support index, coordinates), by cell.
    members: Vec<(u32, [f32; 3])>,
}

impl CellGrid {
    /// `points` finite and non-empty (a [`PointIndex`]'s), `radius` finite and ≥ 0.
    fn new(points: &[[f32; 3]], radius: f64) -> CellGrid {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a] as f64);
                hi[a] = hi[a].max(p[a] as f64);
            }
        }
        let budget = (CELLS_PER_SUPPORT * points.len()).max(MIN_GRID_CELLS) as f64;
        let extent: [f64; 3] = std::array::from_fn(|a| hi[a] - lo[a]);
        let cells_at =
            |cell: f64| -> f64 { extent.iter().map(|e| (e / cell).floor() + 1.0).product() };
        // Never narrower than the radius; widened until the array fits the budget.
        let mut cell = radius.max(extent.iter().fold(0.0, |m: f64, &e| m.max(e)) * 1e-6);
        if cell <= 0.0 {
            cell = 1.0;
        }
        while cells_at(cell) > budget {
            cell *= (cells_at(cell) / budget).cbrt().max(1.01);
        }
        let dims: [usize; 3] = std::array::from_fn(|a| (extent[a] / cell).floor() as usize + 1);
        let grid = CellGrid {
            origin: lo,
            cell,
            dims,
            starts: Vec::new(),
            members: Vec::new(),
        };
        let bins: Vec<usize> = points
            .iter()
            .map(|p| {
                let c = std::array::from_fn(|a| grid.axis_cell(p[a] as f64, a));
                grid.flat(c)
            })
            .collect();
        let mut starts = vec![0u32; dims.iter().product::<usize>() + 1];
        for &b in &bins {
            starts[b + 1] += 1;
        }
        for c in 1..starts.len() {
            starts[c] += starts[c - 1];
        }
        let mut fill = starts.clone();
        let mut members = vec![(0u32, [0.0f32; 3]); points.len()];
        for (i, (&b, p)) in bins.iter().zip(points).enumerate() {
            members[fill[b] as usize] = (i as u32, *p);
            fill[b] += 1;
        }
        CellGrid {
            starts,
            members,
            ..grid
        }
    }

    /// The cell along axis `a` of coordinate `x`, clamped to the grid.
    fn axis_cell(&self, x: f64, a: usize) -> usize {
        let c = ((x - self.origin[a]) / self.cell).floor();
        (c.max(0.0) as usize).min(self.dims[a] - 1)
    }

    fn flat(&self, [x, y, z]: [usize; 3]) -> usize {
        (z * self.dims[1] + y) * self.dims[0] + x
    }

    /// Calls `found(index, point)` for every support in the cells the ball of `radius` around
    /// `q` (finite) meets: a superset of the supports within `radius`. The range is taken over
    /// the radius enlarged by [`CANDIDATE_MARGIN`] (and a margin for the coordinates' rounding),
    /// so no support within `radius` by [`dist2`] is left out.
    fn visit_within(&self, q: &[f32; 3], radius: f64, mut found: impl FnMut(u32, &[f32; 3])) {
        let mut range = [(0usize, 0usize); 3];
        for (a, r) in range.iter_mut().enumerate() {
            let x = q[a] as f64;
            let reach = radius * (1.0 + CANDIDATE_MARGIN) + 1e-9 * (1.0 + x.abs());
            let (from, to) = (x - reach - self.origin[a], x + reach - self.origin[a]);
            let last = (self.dims[a] - 1) as f64;
            if to < 0.0 || (from / self.cell).floor() > last {
                return;
            }
            *r = (self.axis_cell(x - reach, a), self.axis_cell(x + reach, a));
        }
        for z in range[2].0..=range[2].1 {
            for y in range[1].0..=range[1].1 {
                let row = self.flat([0, y, z]);
                let (from, to) = (
                    self.starts[row + range[0].0] as usize,
                    self.starts[row + range[0].1 + 1] as usize,
                );
                for (index, p) in &self.members[from..to] {
                    found(*index, p);
                }
            }
        }
    }
}
