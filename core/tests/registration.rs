//! Registration on real data: fixture object sets with ground truth, raw
//! scans end to end, negatives, bad input — forward and inverse, under
//! seeded random yaw.

mod common;

use nalgebra::Vector3;
use objloc_core::extract::ExtractParams;
use objloc_core::io::{read_frame_csv, Dataset};
use objloc_core::metrics::pose_error;
use objloc_core::registration::{register, GeometricMatcher, NotLocalised, PreparedSet, RegistrationParams};
use objloc_core::{Class, ClassFilter, Object, ObjectSet, Pose};
use rand::{Rng, SeedableRng};

fn yaw(deg: f64) -> Pose {
    Pose::new(Vector3::zeros(), Vector3::z() * deg.to_radians())
}

/// Registers `que` against `src` with the query turned by `yaw_deg`; returns
/// the error against `t_src_from_que`, or the reason it did not localise.
fn run(
    src: &ObjectSet,
    que: &ObjectSet,
    t_src_from_que: &Pose,
    yaw_deg: f64,
) -> Result<(f64, f64, f64, f64), NotLocalised> {
    let turn = yaw(yaw_deg);
    let reg = register(
        &PreparedSet::new(&que.transformed(&turn)),
        &PreparedSet::new(src),
        &GeometricMatcher::default(),
        &RegistrationParams::default(),
    )
    .expect("the geometric matcher cannot fail");
    if let Some(r) = reg.not_localised {
        return Err(r);
    }
    let e = pose_error(&reg.t_map_from_query.unwrap(), &(t_src_from_que * turn.inverse()));
    Ok((e.rte_3d_m, e.rre_3d_deg, e.rte_planar_m, e.rre_yaw_deg))
}

#[test]
fn raw_reverse_revisit_kitti08_forward_and_inverse() {
    let p = ExtractParams::default();
    let (a, b) = (common::objects("kitti08", "000720", &p), common::objects("kitti08", "001500", &p));
    let gt = common::read_gt("kitti08/T_720_1500_icp_refined.txt");
    for yaw_deg in [0.0, 77.0, -140.0, 179.0] {
        let (rte, rre, rte_xy, _) = run(&a, &b, &gt, yaw_deg).unwrap();
        // Measured: 0.12 m / 0.34° (planar 0.10 m) for the static set.
        assert!(rte < 0.25 && rre < 0.8 && rte_xy < 0.2, "forward yaw {yaw_deg}: {rte:.3} m {rre:.3}°");
        let (rte, rre, _, _) = run(&b, &a, &gt.inverse(), yaw_deg).unwrap();
        assert!(rte < 0.25 && rre < 0.8, "inverse yaw {yaw_deg}: {rte:.3} m {rre:.3}°");
    }
}

#[test]
fn raw_revisit_kitti00_and_predicted_labels() {
    let all = ExtractParams { classes: ClassFilter::All, ..ExtractParams::default() };
    let (a, b) = (common::objects("kitti00", "000052", &all), common::objects("kitti00", "004501", &all));
    // Ground truth from the unrefined KITTI 00 poses, ~1 m off vertically
    // at revisits: judge in the plane. Measured 0.06 m / 0.53° yaw.
    let (_, _, rte_xy, yaw_err) = run(&a, &b, &common::read_gt("kitti00/T_52_4501_kitti_gt.txt"), 33.0).unwrap();
    assert!(rte_xy < 0.2 && yaw_err < 1.0, "kitti00: {rte_xy:.3} m {yaw_err:.3}°");
    // Network-predicted labels (0–18 training ids, auto-detected), 11 m apart.
    // Measured against the KITTI poses: 1.44 m planar, 0.9° yaw — the poses,
    // not the registration, dominate that (see the data README).
    let p = ExtractParams::default();
    let (c, d) =
        (common::objects("kitti00-predicted", "000000", &p), common::objects("kitti00-predicted", "004413", &p));
    // Under NFA ≤ 1 its support is refused as possible chance (measured
    // log₁₀ NFA 0.56: 3.6 false alarms expected); a pose it gives must be right.
    match run(&c, &d, &common::read_gt("kitti00-predicted/T_0_4413_kitti_gt.txt"), -60.0) {
        Ok((_, _, rte_xy, yaw_err)) => assert!(rte_xy < 2.0 && yaw_err < 2.0, "predicted: {rte_xy:.3} m {yaw_err:.3}°"),
        Err(r) => assert!(matches!(r, NotLocalised::NotSignificant { .. }), "predicted: {r}"),
    }
}

#[test]
fn negative_pairs_are_not_localised() {
    let neg = common::fixtures().join("objects/negatives");
    let a = read_frame_csv(&neg.join("000088.csv")).unwrap();
    let b = read_frame_csv(&neg.join("000850.csv")).unwrap();
    for yaw_deg in [0.0, 90.0, -45.0] {
        assert!(run(&a, &b, &Pose::identity(), yaw_deg).is_err(), "88↔850 at yaw {yaw_deg} localised");
        assert!(run(&b, &a, &Pose::identity(), yaw_deg).is_err(), "850↔88 at yaw {yaw_deg} localised");
    }
    // kitti07: frames of the 0–31 segment against frames of 641–745, 166 m apart.
    let frames = common::fixtures().join("objects/kitti07/frames");
    let mut localised = 0;
    let mut tried = 0;
    for f in (0..=30).step_by(6) {
        for g in (641..=745).step_by(26) {
            let a = read_frame_csv(&frames.join(format!("{f:06}.csv"))).unwrap();
            let b = read_frame_csv(&frames.join(format!("{g:06}.csv"))).unwrap();
            tried += 1;
            localised += usize::from(run(&a, &b, &Pose::identity(), 0.0).is_ok());
        }
    }
    assert_eq!(localised, 0, "{localised} of {tried} far-apart kitti07 pairs came back localised");
}

#[test]
fn kitti07_revisits_with_random_yaw() {
    let ds = Dataset::open(&common::fixtures().join("objects/kitti07"), std::path::Path::new("pairs.csv")).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let (mut fine, mut ok, mut n) = (0, 0, 0);
    for pair in ds.pairs.iter().step_by(15) {
        n += 1;
        let y = rng.random_range(-180.0..180.0);
        if let Ok((rte, rre, _, _)) =
            run(&ds.frames[&pair.src_frame], &ds.frames[&pair.que_frame], &pair.t_src_from_que, y)
        {
            assert!(
                rte < 2.0 && rre < 5.0,
                "wrong-confident on {}↔{}: {rte:.2} m {rre:.2}°",
                pair.src_frame,
                pair.que_frame
            );
            ok += usize::from(rte <= 0.5 && rre <= 5.0);
            fine += usize::from(rte <= 0.3 && rre <= 1.0);
        }
    }
    assert_eq!(ok, n, "0.5 m/5°: {ok}/{n}");
    assert!(fine as f64 >= 0.97 * n as f64, "0.3 m/1°: {fine}/{n}");
}

fn pole() -> Class {
    Class::from_name("pole").unwrap()
}

#[test]
fn bad_input_is_an_outcome_not_a_panic() {
    let real = read_frame_csv(&common::fixtures().join("objects/kitti07/frames/000700.csv")).unwrap();
    let empty = ObjectSet::default();
    assert_eq!(run(&real, &empty, &Pose::identity(), 0.0), Err(NotLocalised::EmptyInput));
    assert_eq!(run(&empty, &real, &Pose::identity(), 0.0), Err(NotLocalised::EmptyInput));
    let single = ObjectSet::new(vec![real.objects[0]]);
    assert!(run(&real, &single, &Pose::identity(), 0.0).is_err());
    // Duplicated points: the same object five times.
    let dup = ObjectSet::new(vec![real.objects[0]; 5]);
    assert!(run(&real, &dup, &Pose::identity(), 0.0).is_err());
    // All of one class on a regular grid, all at one height (repetitive, and
    // degenerate for a 6-DoF fit): shifts by one period are near-rivals.
    // Either refuse or be right — never a confident pose one period off.
    let grid = ObjectSet::new(
        (0..36)
            .map(|i| Object { position_m: [(i % 6) as f32 * 5.0, (i / 6) as f32 * 7.0, 0.0], class: pole() })
            .collect(),
    );
    for yaw_deg in [0.0, 30.0, 100.0] {
        if let Ok((rte, rre, _, _)) = run(&grid, &grid, &Pose::identity(), yaw_deg) {
            assert!(rte < 0.5 && rre < 1.0, "grid at yaw {yaw_deg}: confident but {rte:.2} m {rre:.2}° off");
        }
    }
}

#[test]
fn ten_thousand_objects_are_refused_with_the_limit() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let big = ObjectSet::new(
        (0..10_000)
            .map(|_| Object {
                position_m: [rng.random_range(-80.0..80.0), rng.random_range(-80.0..80.0), 0.0],
                class: pole(),
            })
            .collect(),
    );
    let real = read_frame_csv(&common::fixtures().join("objects/kitti07/frames/000700.csv")).unwrap();
    match run(&real, &big, &Pose::identity(), 0.0) {
        Err(NotLocalised::TooManyObjects { objects: 10_000, limit }) => assert!(limit < 10_000),
        other => panic!("expected TooManyObjects, got {other:?}"),
    }
    // Just under the limit it still finishes (bounded graph and clique search).
    let under = ObjectSet::new(big.objects[..1_999].to_vec());
    let _ = run(&real, &under, &Pose::identity(), 0.0);
}
