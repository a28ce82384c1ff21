//! The vehicle's side of a local-map query (issue 30): one scan added to a
//! 30 m window and the window fused into the query set, on the kitti00
//! fixture's second drive (every other frame, ~15 scans in the window) — what
//! a vehicle pays per scan, on one core.
#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion};
use objloc_core::io::{read_poses_csv, Dataset};
use objloc_core::landmark::LocalMap;

fn bench_local_map(c: &mut Criterion) {
    let dir = objloc_core::fixtures::fixtures_dir().join("objects/kitti00");
    let frames = Dataset::read_all_frames(&dir).expect("fixture frames");
    let poses = read_poses_csv(&dir.join("poses.csv")).expect("fixture poses");
    let drive: Vec<u32> =
        frames.keys().copied().filter(|f| (3578..=4396).contains(f) && poses.contains_key(f)).collect();
    let mut map = LocalMap::new(30.0);
    let mut i = 0usize;
    // Warm the window to its steady size.
    for f in drive.iter().take(40) {
        map.add(&frames[f], poses[f]);
        i += 1;
    }
    eprintln!("window: {} scans, {} objects fused", map.scans(), map.query().len());
    c.bench_function("local_map/add_and_query_30m", |b| {
        b.iter(|| {
            let f = drive[i % drive.len()];
            i += 1;
            map.add(&frames[&f], poses[&f]);
            std::hint::black_box(map.query())
        })
    });
}

criterion_group!(benches, bench_local_map);
criterion_main!(benches);
