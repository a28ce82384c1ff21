//! Shared helpers of the real-data tests: the fixtures are zstd-compressed
//! KITTI scans and plain object-set CSVs under `tests/fixtures/`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use objloc_core::extract::{extract_objects, ExtractParams};
use objloc_core::io::{parse_labels, parse_scan, LabelFormat, Labels, Scan};
use objloc_core::ObjectSet;

pub fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn unzstd(path: &Path) -> Vec<u8> {
    zstd::decode_all(std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A fixture scan and its labels, e.g. `("kitti08", "000720")`.
pub fn scan(seq: &str, frame: &str) -> (Scan, Labels) {
    let base = fixtures().join("scans").join(seq).join(frame);
    let bin = base.with_extension("bin.zst");
    let scan = parse_scan(&bin, &unzstd(&bin)).unwrap();
    let lab = base.with_extension("label.zst");
    let labels = parse_labels(&lab, &unzstd(&lab), scan.points_m.len(), LabelFormat::Auto).unwrap();
    (scan, labels)
}

pub fn objects(seq: &str, frame: &str, params: &ExtractParams) -> ObjectSet {
    let (s, l) = scan(seq, frame);
    extract_objects(&s, &l, params)
}

/// A fixture ground-truth transform, e.g. `"kitti08/T_720_1500_icp_refined.txt"`.
pub fn read_gt(rel: &str) -> objloc_core::Pose {
    objloc_core::io::read_transform(&fixtures().join("scans").join(rel)).unwrap()
}
