//! Where the real 7-Scenes excerpt lives, for the tests and benches that use it (benches include
//! this file by path). Never copied into the repository.

use std::path::{Path, PathBuf};

/// The redkitchen seq-01 folder: under `$MATR_DATA` when set, else under `../shared/data` next
/// to the repository or `/work/shared/data`; `None` (after saying so on stderr) when absent.
pub fn redkitchen_seq01() -> Option<PathBuf> {
    // MATR_DATA, when set, replaces the default locations rather than adding to them.
    let roots = match std::env::var_os("MATR_DATA") {
        Some(dir) => vec![PathBuf::from(dir)],
        None => vec![
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
            PathBuf::from("/work/shared/data"),
        ],
    };
    let found = roots
        .into_iter()
        .map(|r| r.join("7scenes/redkitchen/seq-01"))
        .find(|s| s.join("frame-000000.depth.png").is_file());
    if found.is_none() {
        eprintln!(
            "SKIPPED: 7-Scenes redkitchen/seq-01 not found (set MATR_DATA to the folder holding 7scenes/)"
        );
    }
    found
}
