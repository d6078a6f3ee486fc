//! Which pairs train, validate and test.
//!
//! 7-Scenes: the official split is by sequence (the dataset's `TrainSplit.txt` / `TestSplit.txt`).
//! The table below is docs/method/14-dataset-preparation.md §14.2, which gives it **[UNVERIFIED,
//! from memory]**; it has not been checked against the files of a 7-Scenes download. A sequence
//! absent from the table (another dataset laid out like 7-Scenes) counts as training data.
//!
//! The paper splits the official training data 80 % / 20 % into train / val without saying how.
//! Decision: by fragment, so that no fragment appears in both: a pair goes to val iff its fragment is
//! the 5th, 10th, 15th, … of its sequence (run index ≡ 4 mod 5). Deterministic, needs no seed,
//! and val fragments are spread over the whole trajectory.
//!
//! RGB-D Scenes V2 (docs/method/14-dataset-preparation.md §14.1): by scene, 1–8 train, 9–10 val,
//! 11–14 test.
//!
//! TUM RGB-D has no registration split: its sequences train, with val by the fragment rule above
//! (so nothing goes to test; evaluate on another dataset or prepare a held-out sequence apart).

/// A pair's split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The split file's stem: `splits/<name>.txt`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// Official 7-Scenes split: (scene, training sequence numbers, test sequence numbers).
/// Source: docs/method/14-dataset-preparation.md §14.2 (the dataset's TrainSplit/TestSplit files)
/// **[UNVERIFIED]**.
pub const SEVEN_SCENES_SPLIT: [(&str, &[u32], &[u32]); 7] = [
    ("chess", &[1, 2, 4, 6], &[3, 5]),
    ("fire", &[1, 2], &[3, 4]),
    ("heads", &[2], &[1]),
    ("office", &[1, 3, 4, 5, 8, 10], &[2, 6, 7, 9]),
    ("pumpkin", &[2, 3, 6, 8], &[1, 7]),
    ("redkitchen", &[1, 2, 4, 6, 8, 11, 13], &[3, 5, 7, 12, 14]),
    ("stairs", &[2, 3, 5, 6], &[1, 4]),
];

/// Every how many fragments one goes to val (see the module doc).
pub const VAL_EVERY_NTH_FRAGMENT: usize = 5;

/// True iff `sequence` (a folder name like `seq-03`) of `scene` is an official 7-Scenes test sequence.
pub fn is_seven_scenes_test(scene: &str, sequence: &str) -> bool {
    let Some(number) = sequence_number(sequence) else {
        return false;
    };
    SEVEN_SCENES_SPLIT
        .iter()
        .any(|(s, _, test)| *s == scene && test.contains(&number))
}

/// The 7-Scenes split of a pair whose fragment is the `fragment_index`-th (from 0) of its sequence.
pub fn seven_scenes_split(scene: &str, sequence: &str, fragment_index: usize) -> Split {
    if is_seven_scenes_test(scene, sequence) {
        Split::Test
    } else {
        train_or_val(fragment_index)
    }
}

/// The split of a TUM RGB-D pair whose fragment is the `fragment_index`-th of its sequence.
pub fn tum_split(fragment_index: usize) -> Split {
    train_or_val(fragment_index)
}

/// The train / val rule of the module doc.
fn train_or_val(fragment_index: usize) -> Split {
    if fragment_index % VAL_EVERY_NTH_FRAGMENT == VAL_EVERY_NTH_FRAGMENT - 1 {
        Split::Val
    } else {
        Split::Train
    }
}

/// The RGB-D Scenes V2 split of a scene folder `scene_XX` (unknown names count as training data).
pub fn rgbd_v2_split(scene: &str) -> Split {
    match sequence_number(scene) {
        Some(9..=10) => Split::Val,
        Some(11..) => Split::Test,
        _ => Split::Train,
    }
}

/// The trailing number of a folder name: `seq-03` → 3, `scene_11` → 11.
fn sequence_number(name: &str) -> Option<u32> {
    let digits = name.trim_end_matches(|c: char| !c.is_ascii_digit());
    let start = digits
        .rfind(|c: char| !c.is_ascii_digit())
        .map_or(0, |i| i + 1);
    digits[start..].parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_split_and_val_rule() {
        assert_eq!(seven_scenes_split("redkitchen", "seq-01", 0), Split::Train);
        assert_eq!(seven_scenes_split("redkitchen", "seq-01", 4), Split::Val);
        assert_eq!(seven_scenes_split("redkitchen", "seq-03", 4), Split::Test);
        assert_eq!(seven_scenes_split("heads", "seq-01", 0), Split::Test);
        assert_eq!(seven_scenes_split("unknown", "seq-01", 1), Split::Train);
        assert_eq!(rgbd_v2_split("scene_08"), Split::Train);
        assert_eq!(rgbd_v2_split("scene_10"), Split::Val);
        assert_eq!(rgbd_v2_split("scene_14"), Split::Test);
        assert_eq!(tum_split(3), Split::Train);
        assert_eq!(tum_split(9), Split::Val);
        // Every sequence number appears once per scene.
        for (scene, train, test) in SEVEN_SCENES_SPLIT {
            assert!(train.iter().all(|s| !test.contains(s)), "{scene}");
        }
    }
}
