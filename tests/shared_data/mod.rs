//! Where the real data samples live (the 7-Scenes excerpt, the TUM RGB-D `fr1_rpy` excerpt), for
//! the tests and benches that use them (benches include this file by path). Never copied into
//! the repository.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// Set to `1` (`.ci/run` does) to make a missing sample a failure rather than a skip (the test
/// passes either way otherwise, and libtest hides its "SKIPPED" line).
pub const REQUIRE_DATA_VAR: &str = "MATR_REQUIRE_DATA";

/// The redkitchen seq-01 folder (see [`find`]).
pub fn redkitchen_seq01() -> Option<PathBuf> {
    find(
        "7scenes/redkitchen/seq-01",
        "frame-000000.depth.png",
        "7-Scenes redkitchen/seq-01",
    )
}

/// The TUM RGB-D fr1_rpy folder (see [`find`]).
pub fn tum_fr1_rpy() -> Option<PathBuf> {
    find("tum/fr1_rpy", "groundtruth.txt", "TUM RGB-D tum/fr1_rpy")
}

/// `sub` (a folder holding `marker`) under `$MATR_DATA` when set, else under `../shared/data`
/// next to the repository or `/work/shared/data`; `None` (after saying so on stderr) when absent,
/// or a panic when `MATR_REQUIRE_DATA=1`.
fn find(sub: &str, marker: &str, what: &str) -> Option<PathBuf> {
    // MATR_DATA, when set, replaces the default locations rather than adding to them.
    let roots = match std::env::var_os("MATR_DATA") {
        Some(dir) => vec![PathBuf::from(dir)],
        None => vec![
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
            PathBuf::from("/work/shared/data"),
        ],
    };
    let searched: Vec<PathBuf> = roots.into_iter().map(|r| r.join(sub)).collect();
    let found = searched.iter().find(|s| s.join(marker).is_file()).cloned();
    if found.is_none() {
        let places = searched
            .iter()
            .map(|s| s.display().to_string())
            .collect::<Vec<_>>()
            .join(", ");
        let hint = format!("set MATR_DATA to the folder holding {sub}");
        if std::env::var_os(REQUIRE_DATA_VAR).is_some_and(|v| v == "1") {
            panic!("{REQUIRE_DATA_VAR}=1 but {what} is not in {places} ({hint})");
        }
        eprintln!("SKIPPED: {what} not in {places} ({hint})");
    }
    found
}
