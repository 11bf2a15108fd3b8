//! Where the tests of the datasets crate find the full data sets.
#![allow(dead_code)]

use std::io::Write as _;
use std::path::{Path, PathBuf};

/// `$CDEQ_SHARED_DATA`, else `../shared/data` beside the repository.
pub fn shared() -> PathBuf {
    std::env::var_os("CDEQ_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"))
}

/// True when `needed` exists; otherwise false and a line saying that `test` was skipped
/// (written straight to stderr: the harness captures eprintln! of passing tests).
pub fn present(needed: &Path, test: &str) -> bool {
    let ok = needed.exists();
    if !ok {
        let _ = writeln!(
            std::io::stderr(),
            "skipped: {test} needs {} (set CDEQ_SHARED_DATA)",
            needed.display()
        );
    }
    ok
}

/// [`present`] for the full data sets (a fresh clone has only the fixtures of `tests/fixtures`).
pub fn have_full_data(test: &str) -> bool {
    present(&shared().join("mnist/train-images-idx3-ubyte.gz"), test)
}
