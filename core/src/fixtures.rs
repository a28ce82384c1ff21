//! Access to the bundled real-data fixtures (`tests/fixtures/`, see its
//! README for provenance and licences), for tests and benches only.

use std::path::PathBuf;

/// The workspace's `tests/fixtures` folder.
pub fn fixtures_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}
