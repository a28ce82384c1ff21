//! Readers for the files objloc consumes: KITTI scans, labels, poses and
//! calibration, and the frames/pairs dataset layout of `docs/design.md`.
//!
//! Every reader reports *where* a file is wrong (path, byte offset or line)
//! and *what* is wrong, so a user can fix the file without a debugger.

mod dataset;
pub mod http_json;
mod kitti;

pub use dataset::{
    frame_path, read_frame_csv, read_pairs_csv, read_poses_csv, write_frame_csv, Dataset, Pair, FRAME_CSV_HEADER,
};
pub use kitti::{
    kitti_enu_from_lidar, parse_labels, parse_scan, pose_from_row_major, pose_to_row_major, read_calib_tr, read_labels,
    read_poses, read_scan, read_transform, LabelFormat, Labels, Scan,
};

use std::path::{Path, PathBuf};

/// A file that could not be read or parsed.
#[derive(Debug, thiserror::Error)]
#[error("{path}{}: {detail}", location.as_ref().map(|l| format!(" ({l})")).unwrap_or_default())]
pub struct ReadError {
    /// The file.
    pub path: PathBuf,
    /// Where in the file: "line 12", "byte 4096", … (absent for whole-file errors).
    pub location: Option<String>,
    /// What was wrong.
    pub detail: String,
}

impl ReadError {
    pub(crate) fn whole(path: &Path, detail: impl Into<String>) -> Self {
        ReadError { path: path.to_owned(), location: None, detail: detail.into() }
    }

    pub(crate) fn at_line(path: &Path, line: usize, detail: impl Into<String>) -> Self {
        ReadError { path: path.to_owned(), location: Some(format!("line {line}")), detail: detail.into() }
    }

    pub(crate) fn at_byte(path: &Path, byte: usize, detail: impl Into<String>) -> Self {
        ReadError { path: path.to_owned(), location: Some(format!("byte {byte}")), detail: detail.into() }
    }
}

pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>, ReadError> {
    std::fs::read(path).map_err(|e| ReadError::whole(path, format!("cannot read: {e}")))
}

pub(crate) fn read_text(path: &Path) -> Result<String, ReadError> {
    std::fs::read_to_string(path).map_err(|e| ReadError::whole(path, format!("cannot read: {e}")))
}
