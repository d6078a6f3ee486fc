//! Prepared folder → training / evaluation samples (docs/method/01-data.md §1.2,
//! docs/method/06-patches.md §6.6).
//!
//! A [`PreparedDataset`] is the list of pair records of a folder (optionally one split of it), or
//! of several folders concatenated.
//! [`load_sample`] turns record `i` into a [`Sample`]: grayscale image with its mean removed,
//! depth, intrinsics, cloud (capped at `max_points` by a seeded random permutation), ground truth,
//! the training-time augmentation, and the pixel–point ground-truth correspondences.
//! [`BackgroundLoader`] does the same (and the work that follows it) ahead on a thread.
//!
//! Determinism: every random choice of sample `i` in epoch `e` comes from a generator seeded by
//! (seed, e, i) alone, and the epoch's order from (seed, e); so the samples do not depend on timing,
//! threads or which samples were loaded before.

use super::augment::{ImageAugmentation, View};
use super::colour::{grayscale, remove_mean};
use super::metadata::{read_metadata, PairRecord};
use super::splits::Split;
use super::DataError;
use crate::geometry::{
    ground_truth_correspondences, DepthImage, GtCorrespondences, Intrinsics, Rigid,
};
use crate::rng::SplitMix64;
use nalgebra::{Matrix3, Vector3};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

/// The records of one or more prepared folders (7-Scenes, TUM, generated scenes … trained
/// together); the paths of a record are relative to its folder, [`Self::root_of`].
#[derive(Clone, Debug)]
pub struct PreparedDataset {
    /// The folders, in the order given (one for [`Self::open`]).
    pub roots: Vec<PathBuf>,
    /// The pairs, folder by folder in the order of `roots`. They may be edited in place; adding
    /// or removing goes through the methods here, which keep `folders` in step.
    pub records: Vec<PairRecord>,
    /// `records[i]` comes from `roots[folders[i]]`.
    folders: Vec<usize>,
}

impl PreparedDataset {
    /// Every pair of `root/metadata.jsonl`.
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let records = read_metadata(&root.join("metadata.jsonl"))?;
        Ok(PreparedDataset {
            roots: vec![root.to_path_buf()],
            folders: vec![0; records.len()],
            records,
        })
    }

    /// The pairs listed in `root/splits/<split>.txt`, in metadata order. An id in the split file
    /// that the metadata lacks is an error.
    pub fn open_split(root: &Path, split: Split) -> Result<Self, DataError> {
        let mut dataset = Self::open(root)?;
        let path = root.join("splits").join(format!("{}.txt", split.name()));
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
        let listed: Vec<&str> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect();
        let known: HashSet<&str> = dataset.records.iter().map(|r| r.id.as_str()).collect();
        if let Some(id) = listed.iter().find(|id| !known.contains(*id)) {
            return Err(DataError::format(
                &path,
                format!("id {id} is not in metadata.jsonl"),
            ));
        }
        let ids: HashSet<&str> = listed.into_iter().collect();
        dataset.retain(|r| ids.contains(r.id.as_str()));
        Ok(dataset)
    }

    /// Every pair of several folders, one after the other. With more than one folder every id
    /// is prefixed by its folder's name, `<folder name>/<id>`, since two folders may hold the
    /// same scene names (two generated scenes are both `room/seq-01`); a folder given twice, or
    /// two folders of one name whose ids meet, is an error. A single folder keeps its ids.
    pub fn open_all(roots: &[PathBuf]) -> Result<Self, DataError> {
        Self::concat(
            roots
                .iter()
                .map(|r| Self::open(r))
                .collect::<Result<_, _>>()?,
        )
    }

    /// One split of several folders, one after the other, ids as in [`Self::open_all`].
    pub fn open_split_all(roots: &[PathBuf], split: Split) -> Result<Self, DataError> {
        Self::concat(
            roots
                .iter()
                .map(|r| Self::open_split(r, split))
                .collect::<Result<_, _>>()?,
        )
    }

    /// Single-folder datasets one after the other (see [`Self::open_all`]).
    fn concat(parts: Vec<PreparedDataset>) -> Result<Self, DataError> {
        let mut all = PreparedDataset {
            roots: Vec::new(),
            records: Vec::new(),
            folders: Vec::new(),
        };
        let several = parts.len() > 1;
        // Each id and the folder it came from.
        let mut seen: HashMap<String, PathBuf> = HashMap::new();
        for part in parts {
            let offset = all.roots.len();
            for (mut record, folder) in part.records.into_iter().zip(part.folders) {
                let root = &part.roots[folder];
                if several {
                    let name = root.file_name().map_or_else(
                        || root.display().to_string(),
                        |n| n.to_string_lossy().into_owned(),
                    );
                    record.id = format!("{name}/{}", record.id);
                }
                if let Some(other) = seen.insert(record.id.clone(), root.clone()) {
                    return Err(DataError::format(
                        &root.join("metadata.jsonl"),
                        format!(
                            "pair {} is also in {} (the same folder twice, or two folders of \
                             one name)",
                            record.id,
                            other.display()
                        ),
                    ));
                }
                all.records.push(record);
                all.folders.push(offset + folder);
            }
            all.roots.extend(part.roots);
        }
        Ok(all)
    }

    /// The folder the paths of record `index` are relative to.
    pub fn root_of(&self, index: usize) -> &Path {
        &self.roots[self.folders[index]]
    }

    /// Checks that every record's image, depth and cloud is a file, so that a run that needs
    /// them all fails before it starts instead of at the first pair whose file is lost.
    pub fn check_files(&self) -> Result<(), DataError> {
        for (index, record) in self.records.iter().enumerate() {
            for file in [&record.image, &record.depth, &record.cloud] {
                let path = self.root_of(index).join(file);
                match std::fs::metadata(&path) {
                    Ok(m) if m.is_file() => {}
                    Ok(_) => return Err(DataError::format(&path, "not a file")),
                    Err(e) => return Err(DataError::io(&path, e)),
                }
            }
        }
        Ok(())
    }

    /// Keeps the pairs with overlap ≥ `min_overlap` (the 7-Scenes loader's filter,
    /// docs/method/00-overview.md §0.2).
    pub fn filter_min_overlap(&mut self, min_overlap: f64) {
        self.retain(|r| r.overlap >= min_overlap);
    }

    /// Holds out the last `fraction` of every sequence's frames (the unseen viewpoints a
    /// validation should use): frame numbers ≥ ceil((1 − fraction)·n), n = the sequence's last
    /// fragment frame + 1. Returns (train, val): a pair is validation when its image and its whole
    /// fragment lie in the held-out frames, training when both lie before them; pairs that
    /// straddle the cut are in neither. A sequence with no validation pair is not cut (all its
    /// pairs train). Test pairs of the prepared splits are not taken here: call it on the train
    /// and val pairs.
    pub fn hold_out_last_frames(&self, fraction: f64) -> (PreparedDataset, PreparedDataset) {
        let key = |i: usize| {
            (
                self.folders[i],
                &self.records[i].scene,
                &self.records[i].sequence,
            )
        };
        let mut last: HashMap<(usize, &String, &String), u32> = HashMap::new();
        for (i, r) in self.records.iter().enumerate() {
            let e = last.entry(key(i)).or_insert(0);
            *e = (*e).max(r.fragment_last_frame).max(r.image_frame);
        }
        let cut = |i: usize| ((1.0 - fraction) * (last[&key(i)] as f64 + 1.0)).ceil() as u32;
        let side = |i: usize| {
            let r = &self.records[i];
            let c = cut(i);
            if r.image_frame >= c && r.fragment_first_frame >= c {
                Some(true)
            } else if r.image_frame < c && r.fragment_last_frame < c {
                Some(false)
            } else {
                None
            }
        };
        // A sequence too short for its tail to hold a whole validation pair (a generated room of
        // a few fragments) is not cut: all its pairs train rather than straddle the cut.
        let mut validates: HashMap<(usize, &String, &String), bool> = HashMap::new();
        for i in 0..self.records.len() {
            *validates.entry(key(i)).or_insert(false) |= side(i) == Some(true);
        }
        let sides: Vec<Option<bool>> = (0..self.records.len())
            .map(|i| {
                if validates[&key(i)] {
                    side(i)
                } else {
                    Some(false)
                }
            })
            .collect();
        let subset = |want: bool| {
            let mut d = self.clone();
            let mut sides = sides.iter();
            d.retain(|_| sides.next() == Some(&Some(want)));
            d
        };
        (subset(false), subset(true))
    }

    /// Keeps the pairs `keep` accepts, in order.
    pub(crate) fn retain(&mut self, mut keep: impl FnMut(&PairRecord) -> bool) {
        let records = std::mem::take(&mut self.records);
        let folders = std::mem::take(&mut self.folders);
        (self.records, self.folders) = records
            .into_iter()
            .zip(folders)
            .filter(|(r, _)| keep(r))
            .unzip();
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }
}

/// How samples are made.
#[derive(Clone, Debug, PartialEq)]
pub struct LoaderConfig {
    /// Random subset of at most this many cloud points (training: 30000;
    /// docs/method/00-overview.md §0.3).
    pub max_points: Option<usize>,
    /// Apply the training-time rigid augmentation and noise (docs/method/01-data.md §1.2 step 6).
    pub augment: bool,
    /// The training-time image augmentation ([`super::augment`]), none for evaluation.
    pub image_augmentation: Option<ImageAugmentation>,
    /// Shuffle the order every epoch.
    pub shuffle: bool,
    pub seed: u64,
    /// Ground-truth correspondence radii (docs/method/00-overview.md §0.3: 0.0375 m, 8 px).
    pub matching_radius_3d: f64,
    pub matching_radius_2d: f64,
}

/// The global seed of the reference configuration.
pub const DEFAULT_SEED: u64 = 7351;

impl LoaderConfig {
    /// Training: 30000 points, augmentation, shuffled.
    pub fn training(seed: u64) -> Self {
        LoaderConfig {
            max_points: Some(30_000),
            augment: true,
            image_augmentation: Some(ImageAugmentation::default()),
            shuffle: true,
            seed,
            matching_radius_3d: 0.0375,
            matching_radius_2d: 8.0,
        }
    }

    /// Validation / test: no augmentation, file order, `max_points` as the preset says.
    pub fn evaluation(max_points: Option<usize>) -> Self {
        LoaderConfig {
            max_points,
            augment: false,
            image_augmentation: None,
            shuffle: false,
            seed: DEFAULT_SEED,
            matching_radius_3d: 0.0375,
            matching_radius_2d: 8.0,
        }
    }
}

/// One training / evaluation sample.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub id: String,
    /// Index of the record in the dataset.
    pub index: usize,
    pub height: usize,
    pub width: usize,
    /// Grayscale in [0, 1] minus its mean, row-major H·W.
    pub image: Vec<f32>,
    /// Raw depth in millimetres, row-major H·W (0 / 65535 invalid, as in the file).
    pub depth: Vec<f32>,
    pub intrinsics: Intrinsics,
    /// Fragment points after the cap and (training) augmentation.
    pub points: Vec<[f32; 3]>,
    /// Fragment frame → camera, consistent with `points` (up to the augmentation noise).
    pub transform: Rigid,
    pub correspondences: GtCorrespondences,
    pub overlap: f64,
}

/// The augmentation's rigid motion A (docs/method/01-data.md §1.2 step 6) about `centroid`:
/// axis from φ ~ U(0, 2π), θ ~ U(0, π) (not area-uniform, as in the reference), angle
/// α ~ U(0, 1)·0.1π/√3, translation N(0, (0.1/√3)²) per axis; p ↦ R(p − c) + c + t.
pub fn random_rigid_motion(rng: &mut SplitMix64, centroid: [f64; 3]) -> Rigid {
    let phi = rng.range(0.0, std::f64::consts::TAU);
    let theta = rng.range(0.0, std::f64::consts::PI);
    let axis = Vector3::new(
        theta.sin() * phi.cos(),
        theta.sin() * phi.sin(),
        theta.cos(),
    );
    let angle = rng.next_f64() * 0.1 * std::f64::consts::PI / 3f64.sqrt();
    let k = Matrix3::new(
        0.0, -axis.z, axis.y, axis.z, 0.0, -axis.x, -axis.y, axis.x, 0.0,
    );
    let rotation = Matrix3::identity() + k * angle.sin() + k * k * (1.0 - angle.cos());
    let sigma = 0.1 / 3f64.sqrt();
    let shift = Vector3::new(
        rng.normal() * sigma,
        rng.normal() * sigma,
        rng.normal() * sigma,
    );
    let c = Vector3::from(centroid);
    Rigid {
        rotation,
        translation: c - rotation * c + shift,
    }
}

/// Half-width of the per-coordinate uniform noise added after the augmentation, metres.
pub const AUGMENTATION_NOISE: f64 = 0.0025;

/// Applies the augmentation in place: moves the points by a random A, sets T ← T ∘ A⁻¹, then adds
/// U(±0.0025) noise to every coordinate (not compensated in T). Returns A.
pub fn augment(points: &mut [[f32; 3]], transform: &mut Rigid, rng: &mut SplitMix64) -> Rigid {
    let n = points.len().max(1) as f64;
    let mut centroid = [0f64; 3];
    for p in points.iter() {
        for a in 0..3 {
            centroid[a] += p[a] as f64 / n;
        }
    }
    let motion = random_rigid_motion(rng, centroid);
    *transform = transform.compose(&motion.inverse());
    for p in points.iter_mut() {
        let q = motion.apply(&[p[0] as f64, p[1] as f64, p[2] as f64]);
        *p = std::array::from_fn(|a| {
            (q[a] + rng.range(-AUGMENTATION_NOISE, AUGMENTATION_NOISE)) as f32
        });
    }
    motion
}

/// Loads record `index` of `dataset` as it is seen in `epoch`.
pub fn load_sample(
    dataset: &PreparedDataset,
    index: usize,
    config: &LoaderConfig,
    epoch: u64,
) -> Result<Sample, DataError> {
    let record = &dataset.records[index];
    let root = dataset.root_of(index);
    let mut rng = SplitMix64::for_item(config.seed, epoch, index as u64);
    let image_path = root.join(&record.image);
    let depth_path = root.join(&record.depth);
    let cloud_path = root.join(&record.cloud);

    let mut intrinsics = Intrinsics::from_array(record.intrinsics).map_err(|e| {
        DataError::format(&root.join("metadata.jsonl"), format!("{}: {e}", record.id))
    })?;
    let mut transform =
        Rigid::from_rows(&record.cloud_to_image).map_err(|e| DataError::NotRigid {
            path: root.join("metadata.jsonl"),
            problem: format!("{}: {e}", record.id),
        })?;

    let mut depth =
        DepthImage::read_png(&depth_path).map_err(|e| DataError::about(&depth_path, e))?;
    let decoded = image::open(&image_path).map_err(|e| {
        DataError::format(
            &image_path,
            crate::geometry::depth::image_error_sentence(&e),
        )
    })?;
    let found = (decoded.width(), decoded.height());
    let expected = (depth.width as u32, depth.height as u32);
    if found != expected {
        return Err(DataError::SizeMismatch {
            path: image_path,
            expected,
            found,
        });
    }
    let mut image = grayscale(&decoded);

    let mut points = crate::geometry::cloud_io::read_npy(&cloud_path)
        .map_err(|e| DataError::about(&cloud_path, e))?;
    if let Some(cap) = config.max_points {
        if points.len() > cap {
            let order = rng.permutation(points.len());
            points = order[..cap].iter().map(|&i| points[i]).collect();
        }
    }
    if config.augment {
        augment(&mut points, &mut transform, &mut rng);
    }
    if let Some(augmentation) = &config.image_augmentation {
        let view = View {
            width: depth.width,
            height: depth.height,
            grey: image,
            depth: depth.mm,
            intrinsics,
        };
        let view = augmentation.apply(view, &mut rng);
        image = view.grey;
        intrinsics = view.intrinsics;
        depth = DepthImage::new(view.width, view.height, view.depth)
            .expect("the crop keeps one depth per pixel");
    }
    remove_mean(&mut image);
    let correspondences = ground_truth_correspondences(
        &depth,
        &intrinsics,
        &points,
        &transform,
        config.matching_radius_3d,
        config.matching_radius_2d,
    )
    .map_err(|e| DataError::format(&cloud_path, format!("ground truth: {e}")))?;
    Ok(Sample {
        id: record.id.clone(),
        index,
        height: depth.height,
        width: depth.width,
        image,
        depth: depth.mm.iter().map(|&d| d as f32).collect(),
        intrinsics,
        points,
        transform,
        correspondences,
        overlap: record.overlap,
    })
}

/// The order of the records in `epoch`: a seeded shuffle, or file order.
pub fn epoch_order(len: usize, config: &LoaderConfig, epoch: u64) -> Vec<usize> {
    if config.shuffle {
        SplitMix64::for_item(config.seed, epoch, u64::MAX).permutation(len)
    } else {
        (0..len).collect()
    }
}

/// Loads the samples `indices` of epoch `epoch` on a background thread and runs `work` on each
/// there (training builds the network's input from it), `capacity` results ahead of the consumer
/// (bounded channel). Yields exactly what sequential [`load_sample`] and `work` calls give, in the
/// order of `indices`; the first error ends it, and a panic of `work` is raised in the consumer.
/// Dropping it stops the thread.
pub struct BackgroundLoader<T, E> {
    receiver: Option<Receiver<Result<T, E>>>,
    worker: Option<JoinHandle<()>>,
}

impl<T: Send + 'static, E: From<DataError> + Send + 'static> BackgroundLoader<T, E> {
    pub fn new(
        dataset: Arc<PreparedDataset>,
        config: LoaderConfig,
        epoch: u64,
        indices: Vec<usize>,
        capacity: usize,
        work: impl Fn(usize, Sample) -> Result<T, E> + Send + 'static,
    ) -> Self {
        let (sender, receiver) = sync_channel(capacity.max(1));
        let worker = std::thread::spawn(move || {
            for index in indices {
                let item = load_sample(&dataset, index, &config, epoch)
                    .map_err(E::from)
                    .and_then(|sample| work(index, sample));
                let failed = item.is_err();
                // The consumer hung up, or the epoch cannot continue: stop.
                if sender.send(item).is_err() || failed {
                    return;
                }
            }
        });
        BackgroundLoader {
            receiver: Some(receiver),
            worker: Some(worker),
        }
    }
}

impl<T, E> Iterator for BackgroundLoader<T, E> {
    type Item = Result<T, E>;

    fn next(&mut self) -> Option<Self::Item> {
        match self.receiver.as_ref()?.recv() {
            Ok(item) => Some(item),
            Err(_) => {
                // The worker is done. A panic there is raised here, so that it cannot pass for
                // the end of the epoch.
                self.receiver = None;
                if let Some(Err(panic)) = self.worker.take().map(JoinHandle::join) {
                    std::panic::resume_unwind(panic);
                }
                None
            }
        }
    }
}

impl<T, E> Drop for BackgroundLoader<T, E> {
    fn drop(&mut self) {
        // Closing the channel first makes a blocked `send` fail, so the join cannot hang.
        drop(self.receiver.take());
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}
