//! Access to the bundled real-data fixtures (`tests/fixtures/`, see its
//! README for provenance and licences), for tests and benches only.

use std::path::PathBuf;

/// The workspace's `tests/fixtures` folder.
pub fn fixtures_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

/// A hand-made object set for tests: (x, y, z in metres, SemanticKITTI class name).
///
/// # Panics
/// A name the label set does not have.
pub fn object_set(objects: &[([f32; 3], &str)]) -> crate::ObjectSet {
    crate::ObjectSet::new(
        objects
            .iter()
            .map(|(p, c)| crate::Object {
                position_m: *p,
                class: crate::Class::from_name(c).unwrap_or_else(|| panic!("no class {c}")),
            })
            .collect(),
    )
}
