//! Extraction speed on real fixture scans (one core): per-class grid DBSCAN
#![allow(missing_docs)]
//! and centroids, reading excluded.

use criterion::{criterion_group, criterion_main, Criterion};
use objloc_core::extract::{extract_objects, ExtractParams};
use objloc_core::io::{parse_labels, parse_scan, LabelFormat};
use objloc_core::ClassFilter;

fn load(seq: &str, frame: &str) -> (objloc_core::io::Scan, objloc_core::io::Labels) {
    let base = objloc_core::fixtures::fixtures_dir().join("scans").join(seq).join(frame);
    let read = |ext: &str| {
        let p = base.with_extension(ext);
        (zstd::decode_all(std::fs::File::open(&p).expect("fixture")).expect("zstd"), p)
    };
    let (bin, bp) = read("bin.zst");
    let scan = parse_scan(&bp, &bin).expect("scan");
    let (lab, lp) = read("label.zst");
    let labels = parse_labels(&lp, &lab, scan.points_m.len(), LabelFormat::Auto).expect("labels");
    (scan, labels)
}

fn bench(c: &mut Criterion) {
    for (seq, frame) in [("kitti08", "000720"), ("kitti00", "000052"), ("kitti00-predicted", "000000")] {
        let (scan, labels) = load(seq, frame);
        for (name, classes) in [("static", ClassFilter::Static), ("all", ClassFilter::All)] {
            let params = ExtractParams { classes, ..ExtractParams::default() };
            c.bench_function(&format!("extract/{seq}_{frame}/{name}"), |b| {
                b.iter(|| extract_objects(&scan, &labels, &params))
            });
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
