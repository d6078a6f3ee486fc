//! The KPFCNN graph pyramid (docs/method/03-point-backbone.md §3.1), its neighbour-limit
//! calibration, and the point-to-node partition that turns the coarsest level into point patches
//! (docs/method/06-patches.md §6.4).

use std::fmt;

use super::grid::{grid_subsample, GridError};
use super::search::{NeighborTable, PointIndex, SearchError};

/// Geometry of the pyramid. Level 0 is the input; level l ≥ 1 is level l−1 grid-subsampled at
/// `base_voxel`·2^l; the search radius at level l is `base_radius`·2^l.
#[derive(Debug, Clone, PartialEq)]
pub struct PyramidConfig {
    pub num_levels: usize,
    /// Voxel size the input is assumed to have (0.025 m); level 1 uses twice this.
    pub base_voxel: f32,
    /// Radius at level 0 (0.0625 m = 2.5 × voxel).
    pub base_radius: f64,
    /// Neighbour limit per level (calibrated, see [`NeighborHistogram`]).
    pub neighbor_limits: Vec<usize>,
}

impl PyramidConfig {
    /// The paper's geometry (4 levels, 2.5 cm, 6.25 cm) with the given limits.
    pub fn with_limits(neighbor_limits: Vec<usize>) -> Self {
        PyramidConfig {
            num_levels: 4,
            base_voxel: 0.025,
            base_radius: 0.0625,
            neighbor_limits,
        }
    }

    /// Voxel size used to produce level `level` ≥ 1.
    pub fn voxel(&self, level: usize) -> f32 {
        self.base_voxel * (1u32 << level) as f32
    }

    /// Search radius of level `level`.
    pub fn radius(&self, level: usize) -> f64 {
        self.base_radius * (1u32 << level) as f64
    }

    /// Histogram size of the calibration: ceil(4/3·π·(r/v + 1)³), 180 for the paper's values
    /// (a bound on the neighbours a ball of radius r can hold at voxel spacing v).
    pub fn histogram_size(&self) -> usize {
        let ratio = self.base_radius / self.base_voxel as f64 + 1.0;
        (4.0 / 3.0 * std::f64::consts::PI * ratio.powi(3)).ceil() as usize
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum PyramidError {
    /// `neighbor_limits` does not have `num_levels` entries, or there are no levels.
    BadConfig(String),
    /// The input cloud is empty.
    EmptyCloud,
    Grid(GridError),
    Search(SearchError),
}

impl fmt::Display for PyramidError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PyramidError::BadConfig(m) => write!(f, "bad pyramid configuration: {m}"),
            PyramidError::EmptyCloud => write!(f, "cannot build a pyramid from an empty cloud"),
            PyramidError::Grid(e) => write!(f, "grid subsampling failed: {e}"),
            PyramidError::Search(e) => write!(f, "neighbour search failed: {e}"),
        }
    }
}

impl std::error::Error for PyramidError {}

impl From<GridError> for PyramidError {
    fn from(e: GridError) -> Self {
        PyramidError::Grid(e)
    }
}

impl From<SearchError> for PyramidError {
    fn from(e: SearchError) -> Self {
        PyramidError::Search(e)
    }
}

/// Points of every level and the KPConv neighbour tables between them
/// (docs/method/03-point-backbone.md §3.1 table). Every table pads with the sentinel = number of
/// *support* points of that table.
#[derive(Debug, Clone, PartialEq)]
pub struct Pyramid {
    /// `points[l]`; level 0 is the input in its order, levels ≥ 1 in grid-subsample order.
    pub points: Vec<Vec<[f32; 3]>>,
    /// `neighbors[l]`: level l → level l, radius r_l, limit `nl[l]`.
    pub neighbors: Vec<NeighborTable>,
    /// `subsampling[l]`: level l+1 → level l, radius r_l, limit `nl[l]`.
    pub subsampling: Vec<NeighborTable>,
    /// `upsampling[l]`: level l → level l+1, radius 2·r_l, limit `nl[l+1]` (empty from
    /// [`build_encoder_pyramid`]).
    pub upsampling: Vec<NeighborTable>,
}

/// Level 0 = `points`, level l = level l−1 grid-subsampled at `config.voxel(l)`.
fn subsample_levels(
    points: &[[f32; 3]],
    config: &PyramidConfig,
) -> Result<Vec<Vec<[f32; 3]>>, PyramidError> {
    let mut levels = vec![points.to_vec()];
    for l in 1..config.num_levels {
        let coarser = grid_subsample(&levels[l - 1], config.voxel(l))?;
        levels.push(coarser);
    }
    Ok(levels)
}

/// Builds the pyramid of `points` (each level searched with one k-d tree, queries in parallel).
pub fn build_pyramid(points: &[[f32; 3]], config: &PyramidConfig) -> Result<Pyramid, PyramidError> {
    build(points, config, true)
}

/// [`build_pyramid`] without the `upsampling` tables (left empty): what the point encoder
/// reads, for a coarse stage that does not decode; the other tables are the same.
pub fn build_encoder_pyramid(
    points: &[[f32; 3]],
    config: &PyramidConfig,
) -> Result<Pyramid, PyramidError> {
    build(points, config, false)
}

fn build(
    points: &[[f32; 3]],
    config: &PyramidConfig,
    with_upsampling: bool,
) -> Result<Pyramid, PyramidError> {
    let levels = config.num_levels;
    if levels == 0 || config.neighbor_limits.len() != levels {
        return Err(PyramidError::BadConfig(format!(
            "{} levels need as many neighbour limits, got {:?}",
            levels, config.neighbor_limits
        )));
    }
    if points.is_empty() {
        return Err(PyramidError::EmptyCloud);
    }
    let level_points = subsample_levels(points, config)?;
    let indexes: Vec<PointIndex> = level_points
        .iter()
        .map(|p| PointIndex::new(p))
        .collect::<Result<_, _>>()?;
    let limits = &config.neighbor_limits;
    let mut neighbors = Vec::with_capacity(levels);
    let mut subsampling = Vec::with_capacity(levels - 1);
    let mut upsampling = Vec::with_capacity(levels - 1);
    for l in 0..levels {
        let r = config.radius(l);
        neighbors.push(indexes[l].radius_table(&level_points[l], r, limits[l])?);
        if l + 1 < levels {
            subsampling.push(indexes[l].radius_table(&level_points[l + 1], r, limits[l])?);
            if with_upsampling {
                upsampling.push(indexes[l + 1].radius_table(
                    &level_points[l],
                    2.0 * r,
                    limits[l + 1],
                )?);
            }
        }
    }
    Ok(Pyramid {
        points: level_points,
        neighbors,
        subsampling,
        upsampling,
    })
}

/// Per-level histograms of neighbour counts for calibrating the limits
/// (docs/method/03-point-backbone.md §3.1).
///
/// Feed clouds in data-set order with [`add`](Self::add) until [`is_enough`](Self::is_enough)
/// (every level holds more than [`CALIBRATION_POINTS`] points), then read
/// [`limits`](Self::limits). If the data set ends first, the limits of what was seen are used,
/// as the reference does.
#[derive(Debug, Clone, PartialEq)]
pub struct NeighborHistogram {
    config: PyramidConfig,
    /// `counts[l][c]` = points of level l with exactly c neighbours (self included).
    counts: Vec<Vec<u64>>,
}

/// Calibration stops once every level's histogram holds more than this many points.
pub const CALIBRATION_POINTS: u64 = 2000;
/// The limit covers this fraction of the points' neighbour counts.
pub const CALIBRATION_QUANTILE: f64 = 0.8;

impl NeighborHistogram {
    /// `geometry` supplies levels, voxel and radius; its `neighbor_limits` are ignored.
    pub fn new(geometry: &PyramidConfig) -> Self {
        let size = geometry.histogram_size();
        let mut config = geometry.clone();
        config.neighbor_limits = vec![size; geometry.num_levels];
        NeighborHistogram {
            counts: vec![vec![0; size]; geometry.num_levels],
            config,
        }
    }

    /// Subsamples the cloud like [`build_pyramid`] and counts each point's same-level neighbours
    /// with every limit = histogram size; a count equal to the histogram size falls outside and
    /// is dropped (reference behaviour). Only the `neighbors` tables are needed here.
    pub fn add(&mut self, cloud: &[[f32; 3]]) -> Result<(), PyramidError> {
        if cloud.is_empty() {
            return Err(PyramidError::EmptyCloud);
        }
        let levels = subsample_levels(cloud, &self.config)?;
        for (l, (hist, points)) in self.counts.iter_mut().zip(&levels).enumerate() {
            let table = PointIndex::new(points)?.radius_table(
                points,
                self.config.radius(l),
                self.config.neighbor_limits[l],
            )?;
            for &c in &table.counts {
                if let Some(bin) = hist.get_mut(c as usize) {
                    *bin += 1;
                }
            }
        }
        Ok(())
    }

    pub fn is_enough(&self) -> bool {
        self.counts
            .iter()
            .all(|h| h.iter().sum::<u64>() > CALIBRATION_POINTS)
    }

    /// Per level, the number of bins whose cumulative count is < 80 % of the total, i.e. the
    /// smallest c such that ≥ 80 % of the points have at most c neighbours.
    pub fn limits(&self) -> Vec<usize> {
        self.counts
            .iter()
            .map(|hist| {
                let total: u64 = hist.iter().sum();
                let threshold = CALIBRATION_QUANTILE * total as f64;
                let mut cumulative = 0u64;
                hist.iter()
                    .filter(|&&n| {
                        cumulative += n;
                        (cumulative as f64) < threshold
                    })
                    .count()
            })
            .collect()
    }

    /// Raw histograms, `[level][count]`.
    pub fn histograms(&self) -> &[Vec<u64>] {
        &self.counts
    }
}

/// Runs the calibration over `clouds` in order, stopping as soon as there are enough points.
pub fn calibrate_neighbor_limits<C: AsRef<[[f32; 3]]>>(
    clouds: impl IntoIterator<Item = C>,
    geometry: &PyramidConfig,
) -> Result<Vec<usize>, PyramidError> {
    let mut histogram = NeighborHistogram::new(geometry);
    for cloud in clouds {
        histogram.add(cloud.as_ref())?;
        if histogram.is_enough() {
            break;
        }
    }
    Ok(histogram.limits())
}

/// Largest patch size the partition keeps (docs/method/06-patches.md §6.4).
pub const MAX_PATCH_POINTS: usize = 128;
/// A node is a valid patch only with more assigned points than this.
pub const MIN_NODE_SIZE: usize = 5;

/// Point patches: every point assigned to its nearest node (docs/method/06-patches.md §6.4).
#[derive(Debug, Clone, PartialEq)]
pub struct PointPatches {
    pub num_nodes: usize,
    /// K_p = min(largest node size, max patch size).
    pub width: usize,
    /// `num_nodes × width` point indices, row-major; each row sorted by distance to its node
    /// (ties by point index), padded with the sentinel = number of points.
    pub indices: Vec<u32>,
    /// Same shape: true for real members, false for padding.
    pub mask: Vec<bool>,
    /// All points assigned to each node (not only the kept ones).
    pub sizes: Vec<u32>,
    /// Node size > [`MIN_NODE_SIZE`].
    pub node_valid: Vec<bool>,
    /// Nearest node of every point (smallest node index on ties).
    pub point_to_node: Vec<u32>,
}

impl PointPatches {
    pub fn row(&self, node: usize) -> &[u32] {
        &self.indices[node * self.width..(node + 1) * self.width]
    }
}

/// Assigns every point to its nearest node (squared Euclidean) and lists each node's closest
/// members, at most `max_patch` of them.
pub fn partition_points(
    points: &[[f32; 3]],
    nodes: &[[f32; 3]],
    max_patch: usize,
) -> Result<PointPatches, PyramidError> {
    let index = PointIndex::new(nodes)?;
    let nearest = index.nearest_all(points)?;
    let mut members: Vec<Vec<(f64, u32)>> = vec![Vec::new(); nodes.len()];
    for (i, n) in nearest.iter().enumerate() {
        members[n.index as usize].push((n.dist2, i as u32));
    }
    let sizes: Vec<u32> = members.iter().map(|m| m.len() as u32).collect();
    let width = (sizes.iter().copied().max().unwrap_or(0) as usize).min(max_patch);
    let sentinel = points.len() as u32;
    let mut indices = vec![sentinel; nodes.len() * width];
    let mut mask = vec![false; nodes.len() * width];
    for (node, list) in members.iter_mut().enumerate() {
        list.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (k, &(_, point)) in list.iter().take(width).enumerate() {
            indices[node * width + k] = point;
            mask[node * width + k] = true;
        }
    }
    Ok(PointPatches {
        num_nodes: nodes.len(),
        width,
        indices,
        mask,
        node_valid: sizes.iter().map(|&s| s as usize > MIN_NODE_SIZE).collect(),
        sizes,
        point_to_node: nearest.iter().map(|n| n.index).collect(),
    })
}
