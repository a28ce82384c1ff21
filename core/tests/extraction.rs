//! Extraction on real labelled scans: object counts, agreement of the fast
//! (voxel + grid) DBSCAN with textbook DBSCAN, and revisit centroid agreement
//! under ground truth.

mod common;

use objloc_core::dbscan::{dbscan_grid, dbscan_plain};
use objloc_core::extract::{extract_objects, ExtractParams};
use objloc_core::metrics::centroid_agreement_m;
use objloc_core::{Class, ClassFilter};

fn centroids(points: &[[f32; 3]], labels: &[Option<u32>], min_points: usize) -> Vec<[f64; 3]> {
    let n = labels.iter().flatten().max().map_or(0, |m| *m as usize + 1);
    let mut acc = vec![([0f64; 3], 0usize); n];
    for (p, l) in points.iter().zip(labels) {
        if let Some(l) = l {
            for k in 0..3 {
                acc[*l as usize].0[k] += f64::from(p[k]);
            }
            acc[*l as usize].1 += 1;
        }
    }
    acc.into_iter().filter(|(_, c)| *c >= min_points).map(|(s, c)| s.map(|v| v / c as f64)).collect()
}

#[test]
fn object_counts_on_the_fixture_scans() {
    let statics = ExtractParams::default();
    let all = ExtractParams { classes: ClassFilter::All, ..ExtractParams::default() };
    for (seq, frame, lo, hi) in [
        ("kitti08", "000720", 15, 30),
        ("kitti08", "001500", 15, 35),
        ("kitti00", "000052", 15, 35),
        ("kitti00", "004501", 15, 35),
        ("kitti00-predicted", "000000", 15, 35),
        ("kitti00-predicted", "004413", 15, 35),
    ] {
        let s = common::objects(seq, frame, &statics);
        let a = common::objects(seq, frame, &all);
        eprintln!("{seq}/{frame}: {} static objects, {} with all classes", s.len(), a.len());
        assert!((lo..=hi).contains(&s.len()), "{seq}/{frame}: {} static objects", s.len());
        assert!(a.len() >= s.len());
        assert!(s.objects.iter().all(|o| o.class.info().is_static));
    }
}

#[test]
fn grid_dbscan_is_exact_on_a_real_scan() {
    let (scan, labels) = common::scan("kitti08", "000720");
    for (name, eps, min) in [("pole", 0.2, 50), ("trunk", 0.2, 50), ("fence", 0.5, 100), ("car", 0.5, 100)] {
        let class = Class::from_name(name).unwrap();
        let pts: Vec<[f32; 3]> =
            scan.points_m.iter().zip(&labels.classes).filter(|(_, c)| **c == Some(class)).map(|(p, _)| *p).collect();
        let g = dbscan_grid(&pts, eps, min);
        let p = dbscan_plain(&pts, eps, min);
        let (cg, cp) = (centroids(&pts, &g, min), centroids(&pts, &p, min));
        assert_eq!(cg.len(), cp.len(), "{name}: cluster count");
        for c in &cp {
            let d = cg
                .iter()
                .map(|o| ((o[0] - c[0]).powi(2) + (o[1] - c[1]).powi(2) + (o[2] - c[2]).powi(2)).sqrt())
                .fold(f64::MAX, f64::min);
            // Only border points shared by two clusters may differ.
            assert!(d < 0.02, "{name}: centroid {c:?} off by {d:.3} m");
        }
    }
}

#[test]
fn voxel_dbscan_centroids_agree_with_plain_dbscan() {
    // The extraction default: voxel side ε/3 before grid DBSCAN. Measured on
    // kitti08/000720 (all classes): 19 of 22 plain-DBSCAN clusters have a
    // fast-path centroid within 0.3·ε; the other three are building and
    // vegetation clusters that merge or split differently at the ε boundary
    // (nearest fast centroid 1.0–4.7 m away). Every compact-class cluster matches.
    let (scan, labels) = common::scan("kitti08", "000720");
    let params = ExtractParams { classes: ClassFilter::All, ..ExtractParams::default() };
    let fast = extract_objects(&scan, &labels, &params);
    let mut total = 0;
    let mut close = 0;
    for (name, cfg) in &params.clustering {
        let class = Class::from_name(name).unwrap();
        let pts: Vec<[f32; 3]> =
            scan.points_m.iter().zip(&labels.classes).filter(|(_, c)| **c == Some(class)).map(|(p, _)| *p).collect();
        let reference = centroids(&pts, &dbscan_plain(&pts, cfg.eps_m, cfg.min_points), cfg.min_points);
        for c in reference {
            total += 1;
            let d = fast
                .objects
                .iter()
                .filter(|o| o.class == class)
                .map(|o| (o.point().coords - nalgebra::Vector3::from(c)).norm())
                .fold(f64::MAX, f64::min);
            if d <= 0.3 * f64::from(cfg.eps_m) {
                close += 1;
            } else {
                eprintln!("{name}: reference centroid {c:.2?} nearest fast centroid {d:.2} m (ε {})", cfg.eps_m);
            }
        }
    }
    eprintln!("{close}/{total} reference clusters matched within 0.3·ε");
    assert!(total >= 15);
    assert!(close as f64 >= 0.85 * total as f64, "{close}/{total}");
}

#[test]
fn revisit_centroids_agree_under_ground_truth() {
    let all = ExtractParams { classes: ClassFilter::All, ..ExtractParams::default() };
    // kitti08 720 ↔ 1500, reverse revisit, ICP-refined ground truth.
    let a = common::objects("kitti08", "000720", &all);
    let b = common::objects("kitti08", "001500", &all);
    let refined = centroid_agreement_m(&a, &b, &common::read_gt("kitti08/T_720_1500_icp_refined.txt"));
    let kitti = centroid_agreement_m(&a, &b, &common::read_gt("kitti08/T_720_1500_kitti_gt.txt"));
    eprintln!("kitti08 720↔1500: median nearest same-class distance {refined:.3} m refined, {kitti:.3} m KITTI poses");
    assert!(refined < 1.3, "refined {refined:.3}");
    // kitti00 52 ↔ 4501 under the KITTI poses.
    let c = common::objects("kitti00", "000052", &all);
    let d = common::objects("kitti00", "004501", &all);
    let k00 = centroid_agreement_m(&c, &d, &common::read_gt("kitti00/T_52_4501_kitti_gt.txt"));
    eprintln!("kitti00 52↔4501: {k00:.3} m");
    assert!(k00 < 0.7, "kitti00 {k00:.3}");
}

#[test]
fn splitting_long_structures_bounds_segment_extent() {
    let mut params = ExtractParams::default();
    for name in ["building", "fence", "sidewalk", "vegetation"] {
        params.clustering.get_mut(name).unwrap().max_extent_m = Some(10.0);
    }
    let whole = common::objects("kitti00", "000052", &ExtractParams::default());
    let split = common::objects("kitti00", "000052", &params);
    eprintln!("kitti00/000052: {} objects whole, {} with 10 m segments", whole.len(), split.len());
    assert!(split.len() > whole.len());
}
