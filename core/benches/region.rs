//! Localisation against a landmark region on one core: the first drive of
//! the kitti00 fixture fused into landmarks (as the server fuses an upload),
//! then every 10th on-map second-drive frame registered against the region
//! around a fix 2.5 m off its truth (and the 100 m widened stage around a
//! fix 20 m off) — region preparation included, as the
//! server prepares a region per query; and the same queries sent as the
//! vehicle's 30 m local map (issue 30: `LocalMap` over the drive's frames
//! before each, 1 % odometry σ, the window's objects centred and carrying
//! that σ as the server takes them). Prints the region sizes and the
//! median time per query (criterion's figure is the mean over the cycle).
#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion};
use objloc_core::io::{read_poses_csv, Dataset};
use objloc_core::landmark::{
    fuse_pass, query_in_range, region_radius_m, served_mask, FusionParams, LocalMap, PosedFrame, ViewpointModel,
};
use objloc_core::metrics::median;
use objloc_core::registration::{
    register_gated, CentroidNoise, FixGate, GeometricMatcher, GeometricParams, PreparedSet, RegistrationParams,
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
    // Each query's 30 m window: the drive's frames up to it.
    let drive: Vec<u32> =
        frames.keys().copied().filter(|f| (3578..=4396).contains(f) && poses.contains_key(f)).collect();
    let window_of = |f: u32| {
        let mut local = LocalMap::new(30.0).with_odometry_sigma_pct(1.0);
        for g in drive.iter().filter(|&&g| g <= f) {
            local.add(&frames[g], poses[g]);
        }
        (local.query(), local.window())
    };
    for (gps_sigma_m, served, label, id) in [
        (3.0, &served, "", ""),
        (3.0, &served, ", 30 m window", "_window30m"),
        (10.0, &served, "", ""),
        (30.0, &served, "", ""),
        (60.0, &served, "", ""),
        (60.0, &dense, ", budget lifted", "_unbudgeted"),
        (100.0 / GATE_SIGMAS, &served, ", widened stage, fix 20 m off", "_widened_fix20m"),
    ] {
        let gate_m = GATE_SIGMAS * gps_sigma_m;
        let widened = id == "_widened_fix20m";
        let windowed = id == "_window30m";
        let off = if widened { (16.0, 12.0) } else { (2.0, 1.5) };
        let name =
            if widened { "fix 20 m off, 100 m stage".to_string() } else { format!("GPS σ {gps_sigma_m} m{label}") };
        let cases: Vec<(ObjectSet, CentroidNoise, ObjectSet, FixGate)> = queries
            .iter()
            .map(|f| {
                let t = poses[f].translation.vector;
                let gate = FixGate::new(t.x + off.0, t.y + off.1, gate_m);
                // The query in the map frame's orientation at the scan's
                // position (the region is centred on the fix, not turned).
                let (query, extent, noise) = if windowed {
                    let (set, window) = window_of(*f);
                    let centred = ViewpointModel { boxes: Default::default(), gain: 0.0 };
                    let (q, extent) = query_in_range(&set, RANGE_M + window.window_m, &centred);
                    (q, extent, CentroidNoise::standard().with_extra_sigma(window.odometry_sigma_m()))
                } else {
                    let (q, extent) = query_in_range(&frames[f], RANGE_M, &params.viewpoint);
                    (q, extent, CentroidNoise::standard().clone())
                };
                let r = region_radius_m(gate_m, extent, params.max_radius_m);
                let region = served
                    .iter()
                    .filter(|l| (l.position.x - gate.x).hypot(l.position.y - gate.y) <= r)
                    .map(|l| Object {
                        position_m: [l.position.x as f32, l.position.y as f32, l.position.z as f32],
                        class: l.class,
                    })
                    .collect();
                (query, noise, ObjectSet::new(region), gate)
            })
            .collect();
        let sizes: Vec<f64> = cases.iter().map(|c| c.2.len() as f64).collect();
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
            .map(|(q, noise, m, gate)| {
                let runs: Vec<f64> = (0..30)
                    .map(|_| {
                        let t = std::time::Instant::now();
                        let map = PreparedSet::region(m, CentroidNoise::standard());
                        register_gated(&PreparedSet::with_noise(q, noise), &map, &matcher, &reg, Some(gate))
                            .expect("geometric");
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
                let (q, noise, m, gate) = &cases[i % cases.len()];
                i += 1;
                let map = PreparedSet::region(m, CentroidNoise::standard());
                register_gated(&PreparedSet::with_noise(q, noise), &map, &matcher, &reg, Some(gate)).expect("geometric")
            })
        });
    }
}

criterion_group!(benches, bench_region);
criterion_main!(benches);
