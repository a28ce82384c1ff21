//! Localisation against a landmark region on one core: the first drive of
//! the kitti00 fixture fused into landmarks (as the server fuses an upload),
//! then every 10th on-map second-drive frame registered against the region
//! around a fix 2.5 m off its truth (and the 100 m widened stage around a
//! fix 20 m off) — region preparation included, as the
//! server prepares a region per query. Prints the region sizes and the
//! median time per query (criterion's figure is the mean over the cycle).
#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion};
use objloc_core::io::{read_poses_csv, Dataset};
use objloc_core::landmark::{fuse_pass, query_in_range, region_radius_m, served_mask, FusionParams, PosedFrame};
use objloc_core::metrics::median;
use objloc_core::registration::{
    register_gated, FixGate, GeometricMatcher, GeometricParams, PreparedSet, RegistrationParams,
};
use objloc_core::{Object, ObjectSet};

/// What the server's defaults are (settings: fix_gate_sigmas, landmark_range_m).
const GATE_SIGMAS: f64 = 3.5;
const RANGE_M: f64 = 50.0;

fn bench_region(c: &mut Criterion) {
    let dir = objloc_core::fixtures::fixtures_dir().join("objects/kitti00");
    let frames = Dataset::read_all_frames(&dir).expect("fixture frames");
    let poses = read_poses_csv(&dir.join("poses.csv")).expect("fixture poses");
    let map: Vec<u32> = frames.keys().copied().filter(|f| (628..=1424).contains(f) && poses.contains_key(f)).collect();
    let posed: Vec<PosedFrame> =
        map.iter().map(|f| PosedFrame { t_map_from_frame: poses[f], objects: &frames[f] }).collect();
    let params = FusionParams::default();
    let mut landmarks = Vec::new();
    fuse_pass(&mut landmarks, &posed, 1, &params);
    let served_by = |params: &FusionParams| -> Vec<_> {
        let mask = served_mask(&landmarks, params);
        landmarks.iter().zip(&mask).filter(|(_, s)| **s).map(|(l, _)| *l).collect()
    };
    let served = served_by(&params);
    // The same fusion with the served budget lifted: every landmark of the
    // first drive, a region of the bound (~500) around a σ 60 m fix.
    let dense = served_by(&FusionParams { serve_per_cell: usize::MAX, ..params.clone() });
    let near_map = |f: &u32| {
        let p = poses[f].translation.vector;
        map.iter().any(|m| (poses[m].translation.vector - p).xy().norm() <= 5.0)
    };
    let queries: Vec<u32> = frames
        .keys()
        .copied()
        .filter(|f| (3578..=4396).contains(f) && poses.contains_key(f))
        .filter(near_map)
        .step_by(10)
        .collect();
    let matcher = GeometricMatcher::new(GeometricParams::region());
    let reg = RegistrationParams::default();
    // σ 3 m (a good GNSS fix), 10 m (a city canyon), 30 m (a cell fix),
    // 60 m (a region of about the whole fixture map): bigger gates, bigger
    // regions; then σ 60 m on the unbudgeted map.
    // Then the server's widened stage for a fix that lies (20 m off while
    // stating 3 m): the 100 m gate around the fix (issue 23).
    for (gps_sigma_m, served, label, id) in [
        (3.0, &served, "", ""),
        (10.0, &served, "", ""),
        (30.0, &served, "", ""),
        (60.0, &served, "", ""),
        (60.0, &dense, ", budget lifted", "_unbudgeted"),
        (100.0 / GATE_SIGMAS, &served, ", widened stage, fix 20 m off", "_widened_fix20m"),
    ] {
        let gate_m = GATE_SIGMAS * gps_sigma_m;
        let widened = id == "_widened_fix20m";
        let off = if widened { (16.0, 12.0) } else { (2.0, 1.5) };
        let name =
            if widened { "fix 20 m off, 100 m stage".to_string() } else { format!("GPS σ {gps_sigma_m} m{label}") };
        let cases: Vec<(ObjectSet, ObjectSet, FixGate)> = queries
            .iter()
            .map(|f| {
                let t = poses[f].translation.vector;
                let gate = FixGate::new(t.x + off.0, t.y + off.1, gate_m);
                let (query, extent) = query_in_range(&frames[f], RANGE_M, &params.viewpoint);
                let r = region_radius_m(gate_m, extent, params.max_radius_m);
                let region = served
                    .iter()
                    .filter(|l| (l.position.x - gate.x).hypot(l.position.y - gate.y) <= r)
                    .map(|l| Object {
                        position_m: [l.position.x as f32, l.position.y as f32, l.position.z as f32],
                        class: l.class,
                    })
                    .collect();
                (query, ObjectSet::new(region), gate)
            })
            .collect();
        let sizes: Vec<f64> = cases.iter().map(|c| c.1.len() as f64).collect();
        println!(
            "{name}: {} queries; region landmarks median {:.0}, max {:.0} (of {} served)",
            cases.len(),
            median(&sizes),
            sizes.iter().copied().fold(0.0, f64::max),
            served.len()
        );
        // The figure is a median per query: each query's own time
        // (median of 30 runs), then the median over the queries.
        let per_query: Vec<f64> = cases
            .iter()
            .map(|(q, m, gate)| {
                let runs: Vec<f64> = (0..30)
                    .map(|_| {
                        let t = std::time::Instant::now();
                        let map = PreparedSet::new(m);
                        register_gated(&PreparedSet::new(q), &map, &matcher, &reg, Some(gate)).expect("geometric");
                        t.elapsed().as_secs_f64() * 1e3
                    })
                    .collect();
                median(&runs)
            })
            .collect();
        println!(
            "{name}: per query {:.2} ms median, {:.2} ms max (median of 30 runs each)",
            median(&per_query),
            per_query.iter().copied().fold(0.0, f64::max)
        );
        let bench_id = if widened {
            format!("region/kitti00_landmarks{id}")
        } else {
            format!("region/kitti00_landmarks{id}_gps{gps_sigma_m}m")
        };
        c.bench_function(&bench_id, |b| {
            let mut i = 0;
            b.iter(|| {
                let (q, m, gate) = &cases[i % cases.len()];
                i += 1;
                let map = PreparedSet::new(m);
                register_gated(&PreparedSet::new(q), &map, &matcher, &reg, Some(gate)).expect("geometric")
            })
        });
    }
}

criterion_group!(benches, bench_region);
criterion_main!(benches);
