//! The estimators on a real object set (a kitti07 fixture frame) with a
//! known pose: RANSAC through 80 % wrong correspondences, ICP from 1 m / 5°
//! off, and the whole geometric registration on a yaw-rotated, shuffled copy
//! with 30 % spurious objects — each forward and inverse.

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use objloc_core::fixtures::fixtures_dir;
use objloc_core::io::read_frame_csv;
use objloc_core::metrics::pose_error;
use objloc_core::registration::{
    estimate_pose_ransac, refine_icp, register, Correspondence, GeometricMatcher, IcpParams, PreparedSet, RansacParams,
    RegistrationParams,
};
use objloc_core::{Object, ObjectSet, Pose};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn real_set() -> ObjectSet {
    read_frame_csv(&fixtures_dir().join("objects/kitti07/frames/000000.csv")).unwrap()
}

fn pose(x: f64, y: f64, yaw_deg: f64) -> Pose {
    Pose::from_parts(
        Translation3::new(x, y, 0.2),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians()),
    )
}

/// `truth` maps query points into the map: the query is the map seen from `truth⁻¹`.
fn query_of(map: &ObjectSet, t_map_from_query: &Pose) -> ObjectSet {
    map.transformed(&t_map_from_query.inverse())
}

#[test]
fn ransac_finds_the_pose_with_80_percent_outliers() {
    let map_set = real_set();
    let n = map_set.len();
    assert!(n >= 40, "fixture frame has {n} objects");
    for (seed, truth) in [(1, pose(4.0, -2.5, 37.0)), (2, pose(-6.0, 1.0, -150.0))] {
        let (query, map) = (PreparedSet::new(&query_of(&map_set, &truth)), PreparedSet::new(&map_set));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // 20 % right (i ↔ i), 80 % wrong (i ↔ a random other object).
        let mut corr: Vec<Correspondence> = (0..n)
            .map(|i| {
                let j = if i % 5 == 0 { i } else { (i + rng.random_range(1..n)) % n };
                Correspondence { query: i as u32, map: j as u32, score: 1.0 }
            })
            .collect();
        corr.shuffle(&mut rng);
        let params = RansacParams { max_iterations: 5_000, ..RansacParams::default() };
        let r = estimate_pose_ransac(&query, &map, &corr, &params, Some(10.0), seed).expect("a pose");
        let e = pose_error(&r.pose, &truth);
        assert!(e.rte_3d_m < 0.05 && e.rre_3d_deg < 0.5, "seed {seed}: {e:?}");
        let right = corr.iter().filter(|c| c.query == c.map).count();
        assert!(r.inliers.len() >= right, "{} inliers of {right} right", r.inliers.len());
    }
}

#[test]
fn icp_converges_from_1_m_and_5_degrees_off() {
    let map_set = real_set();
    let map = PreparedSet::new(&map_set);
    for truth in [pose(3.0, 1.0, 20.0), pose(-2.0, -4.0, -110.0)] {
        let query = PreparedSet::new(&query_of(&map_set, &truth));
        for (dx, dy, dyaw) in [(1.0, 0.0, 5.0), (0.0, -1.0, -5.0), (0.7, 0.7, 5.0)] {
            let off = Pose::from_parts(
                Translation3::new(dx, dy, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), f64::to_radians(dyaw)),
            );
            let initial = off * truth;
            let r = refine_icp(&query, &map, &initial, &IcpParams::default());
            let e = pose_error(&r.pose, &truth);
            assert!(r.converged, "from {dx} m, {dy} m, {dyaw}°: not converged after {} iterations", r.iterations);
            assert!(e.rte_3d_m < 0.02 && e.rre_3d_deg < 0.2, "from {dx} m, {dy} m, {dyaw}°: {e:?}");
            assert!(r.correspondences * 10 >= query.len() * 9, "{} of {}", r.correspondences, query.len());
        }
    }
}

#[test]
fn geometric_registration_of_a_rotated_shuffled_copy_with_30_percent_spurious_objects() {
    let map_set = real_set();
    let lo = map_set.objects.iter().fold([f32::MAX; 3], |a, o| std::array::from_fn(|k| a[k].min(o.position_m[k])));
    let hi = map_set.objects.iter().fold([f32::MIN; 3], |a, o| std::array::from_fn(|k| a[k].max(o.position_m[k])));
    for (seed, truth) in [(3u64, pose(5.0, 2.0, 137.0)), (4, pose(-3.0, -7.0, -64.0))] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut objects = query_of(&map_set, &truth).objects;
        // Spurious objects, 30 % of the set, anywhere in the map's box (in the
        // map frame, then seen from the query), with the set's classes.
        let t_query_from_map = truth.inverse();
        for _ in 0..(map_set.len() * 3 / 10) {
            let p = nalgebra::Point3::new(
                f64::from(rng.random_range(lo[0]..hi[0])),
                f64::from(rng.random_range(lo[1]..hi[1])),
                f64::from(rng.random_range(lo[2]..hi[2])),
            );
            let q = t_query_from_map * p;
            let class = map_set.objects[rng.random_range(0..map_set.len())].class;
            objects.push(Object { position_m: [q.x as f32, q.y as f32, q.z as f32], class });
        }
        objects.shuffle(&mut rng);
        let query = ObjectSet::new(objects);
        for (q, m, t) in [(&query, &map_set, truth), (&map_set, &query, truth.inverse())] {
            let reg = register(
                &PreparedSet::new(q),
                &PreparedSet::new(m),
                &GeometricMatcher::default(),
                &RegistrationParams::default(),
            )
            .unwrap();
            assert!(reg.is_localised(), "seed {seed}: {:?}", reg.not_localised);
            let e = pose_error(&reg.t_map_from_query.unwrap(), &t);
            assert!(e.rte_3d_m < 0.05 && e.rre_3d_deg < 0.5, "seed {seed}: {e:?}");
            assert!(reg.inliers >= map_set.len() * 9 / 10, "{} inliers of {}", reg.inliers, map_set.len());
        }
    }
}

/// A matcher that cannot run (as an ONNX inference can fail).
struct Broken;

impl objloc_core::registration::Matcher for Broken {
    fn name(&self) -> &'static str {
        "broken"
    }

    fn match_objects(
        &self,
        _: &PreparedSet,
        _: &PreparedSet,
    ) -> Result<objloc_core::registration::Matches, objloc_core::registration::MatchError> {
        Err(objloc_core::registration::MatchError { matcher: "broken", detail: "inference failed".into() })
    }
}

#[test]
fn a_matcher_failure_is_an_error_never_a_refusal() {
    let set = PreparedSet::new(&real_set());
    let e = register(&set, &set, &Broken, &RegistrationParams::default()).unwrap_err();
    assert_eq!(e.to_string(), "matcher broken failed: inference failed");
    // Expected outcomes stay answers: an empty set is refused without asking the matcher.
    let empty = PreparedSet::new(&ObjectSet::new(Vec::new()));
    let r = register(&empty, &set, &Broken, &RegistrationParams::default()).unwrap();
    assert_eq!(r.not_localised, Some(objloc_core::registration::NotLocalised::EmptyInput));
}
