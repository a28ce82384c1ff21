//! Answers that can be trusted: the significance test refuses a real
//! negative pair and random sets and accepts real positives; the reported
//! covariance covers the real error about as often as 2σ should, on the
//! bundled kitti00 2–10 m and 10–20 m pairs (real data, random yaw).

mod common;

use nalgebra::Vector3;
use objloc_core::io::{read_frame_csv, Dataset};
use objloc_core::metrics::pose_error;
use objloc_core::registration::{
    register, GeometricMatcher, NotLocalised, PreparedSet, Registration, RegistrationParams,
};
use objloc_core::{Class, Object, ObjectSet, Pose};
use rand::{Rng, SeedableRng};

fn yaw(deg: f64) -> Pose {
    Pose::new(Vector3::zeros(), Vector3::z() * deg.to_radians())
}

fn reg(map: &ObjectSet, query: &ObjectSet) -> Registration {
    register(
        &PreparedSet::new(query),
        &PreparedSet::new(map),
        &GeometricMatcher::default(),
        &RegistrationParams::default(),
    )
    .unwrap()
}

#[test]
fn a_real_negative_pair_is_refused_and_its_best_pose_is_not_significant() {
    let neg = common::fixtures().join("objects/negatives");
    let (a, b) = (read_frame_csv(&neg.join("000088.csv")).unwrap(), read_frame_csv(&neg.join("000850.csv")).unwrap());
    let limit = RegistrationParams::default().significance.max_log10_nfa;
    for y in [0.0, 60.0, -120.0, 170.0] {
        for (m, q) in [(&a, &b), (&b, &a)] {
            let r = reg(m, &q.transformed(&yaw(y)));
            assert!(!r.is_localised(), "a negative pair localised at yaw {y}: {} inliers", r.inliers);
            // Whatever pose the search found, chance explains its support:
            // NFA ≥ 1 (expected at least once at random). The accepted limit
            // (`limit`, chosen on the training side) is more permissive, so
            // the rival and uncertainty checks share the work on this dense pair.
            println!(
                "yaw {y}: {} inliers, log10 NFA {:.2} (limit {limit}), {:?}",
                r.inliers, r.log10_nfa, r.not_localised
            );
            assert!(
                r.inliers < 4 || r.log10_nfa > 0.0,
                "yaw {y}: {} inliers at log10 NFA {:.1}",
                r.inliers,
                r.log10_nfa
            );
        }
    }
}

#[test]
fn random_sets_are_refused_as_chance() {
    let classes: Vec<Class> = ["car", "trunk", "pole"].iter().map(|n| Class::from_name(n).unwrap()).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let mut random_set = |n: usize| {
        ObjectSet::new(
            (0..n)
                .map(|_| Object {
                    // Along a 10 m wide street, as real objects are: the hard case for chance.
                    position_m: [
                        rng.random_range(-40.0..40.0),
                        rng.random_range(-5.0..5.0),
                        rng.random_range(-0.5..1.5),
                    ],
                    class: classes[rng.random_range(0..classes.len())],
                })
                .collect(),
        )
    };
    let mut localised = 0;
    for _ in 0..40 {
        let (m, q) = (random_set(20), random_set(20));
        localised += usize::from(reg(&m, &q).is_localised());
    }
    assert_eq!(localised, 0, "{localised} of 40 unrelated random streets localised");
}

#[test]
fn real_positives_are_accepted_and_significant() {
    let ds =
        Dataset::open(&common::fixtures().join("objects/kitti00"), std::path::Path::new("pairs_near.csv")).unwrap();
    let limit = RegistrationParams::default().significance.max_log10_nfa;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (mut accepted, mut n) = (0, 0);
    for p in ds.pairs.iter().step_by(4) {
        let turn = yaw(rng.random_range(-180.0..180.0));
        let r = reg(&ds.frames[&p.src_frame], &ds.frames[&p.que_frame].transformed(&turn));
        n += 1;
        if r.is_localised() {
            accepted += 1;
            assert!(r.log10_nfa <= limit);
            let e = pose_error(&r.t_map_from_query.unwrap(), &(p.t_src_from_que * turn.inverse()));
            assert!(e.rte_planar_m <= 2.0 && e.rre_yaw_deg <= 5.0, "{}↔{} wrong: {e:?}", p.src_frame, p.que_frame);
        } else {
            assert!(
                matches!(
                    r.not_localised,
                    Some(
                        NotLocalised::TooFewInliers { .. }
                            | NotLocalised::NoConsistentMatches
                            | NotLocalised::NotSignificant { .. }
                    )
                ) || r.inliers <= 5,
                "{:?}",
                r.not_localised
            );
        }
    }
    // Measured 46/50 under NFA ≤ 1 with cars counted one by one (issue 23),
    // 42/50 since a row of parked cars is one piece of evidence and residuals
    // grow as along a kerb line (issue 30/31: the price of not following
    // re-parked rows; a query window gets it back).
    assert!(accepted * 100 >= n * 80, "{accepted}/{n} bundled 2–10 m pairs accepted");
}

/// Share of localised pairs whose planar and yaw errors lie within 2σ.
fn calibration(pairs_file: &str) -> (f64, f64, f64, usize) {
    let ds = Dataset::open(&common::fixtures().join("objects/kitti00"), std::path::Path::new(pairs_file)).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut xy, mut yw, mut n, mut sigmas) = (0, 0, 0, Vec::new());
    for p in &ds.pairs {
        let turn = yaw(rng.random_range(-180.0..180.0));
        let r = reg(&ds.frames[&p.src_frame], &ds.frames[&p.que_frame].transformed(&turn));
        if !r.is_localised() {
            continue;
        }
        let e = pose_error(&r.t_map_from_query.unwrap(), &(p.t_src_from_que * turn.inverse()));
        n += 1;
        xy += usize::from(e.rte_planar_m <= 2.0 * r.sigma_position_m);
        yw += usize::from(e.rre_yaw_deg <= 2.0 * r.sigma_yaw_deg);
        sigmas.push(r.sigma_position_m);
    }
    let pct = |k: usize| 100.0 * k as f64 / n.max(1) as f64;
    (pct(xy), pct(yw), objloc_core::metrics::median(&sigmas), n)
}

#[test]
fn the_covariance_covers_the_error_about_as_often_as_2_sigma_should() {
    for (file, max_median_sigma_m) in [("pairs_near.csv", 0.2), ("pairs_far.csv", 0.4)] {
        let (xy, yw, median_sigma, n) = calibration(file);
        println!("{file}: {n} localised, within 2σ: planar {xy:.1} %, yaw {yw:.1} %, median σ_xy {median_sigma:.3} m");
        assert!(n >= 100, "{file}: {n}");
        assert!((88.0..=100.0).contains(&xy) && (88.0..=100.0).contains(&yw), "{file}: {xy:.1} % / {yw:.1} %");
        // Not covered by being vague: σ stays near what the data supports.
        assert!(median_sigma < max_median_sigma_m, "{file}: median σ_xy {median_sigma:.3} m");
    }
}

#[test]
fn a_re_parked_row_loses_to_the_poles_that_stayed() {
    // A street: eight cars parked at a real row's irregular gaps (5.2–7.3 m)
    // on one side, poles and trunks at irregular places on both. Weeks later
    // the whole row stands 2.6 m further along (re-parked together, the
    // world change `row_shift`): its cars explain more objects at the pose
    // 2.6 m off (eight, exactly) than the poles and trunks do at the truth (six).
    let class = |n: &str| Class::from_name(n).unwrap();
    let object = |x: f64, y: f64, c: &str| Object { position_m: [x as f32, y as f32, 0.8], class: class(c) };
    let row = [0.0, 5.2, 11.9, 17.3, 24.6, 30.1, 37.4, 42.9];
    let lasting =
        [(3.0, -5.5, "pole"), (11.5, 6.0, "trunk"), (19.0, -6.0, "pole"), (26.5, 6.5, "trunk"), (37.0, -5.0, "pole")];
    let street = |shift: f64| {
        let mut objects: Vec<Object> = row.iter().map(|x| object(x + shift, 3.5, "car")).collect();
        objects.extend(lasting.iter().map(|&(x, y, c)| object(x, y, c)).chain([object(44.5, 6.2, "trunk")]));
        ObjectSet::new(objects)
    };
    let turn = yaw(35.0);
    let r = reg(&street(0.0), &street(2.6).transformed(&turn));
    // Ranked by units of evidence (the row one, not eight), the poles' pose
    // is the best; the pose 2.6 m along explains more objects, but with the
    // row alone (fewer than three units), so it does not make it ambiguous.
    assert!(r.is_localised(), "refused: {:?} ({} inliers, log10 NFA {:.1})", r.not_localised, r.inliers, r.log10_nfa);
    let e = pose_error(&r.t_map_from_query.unwrap(), &turn.inverse());
    assert!(e.rte_planar_m < 0.3 && e.rre_yaw_deg < 1.0, "followed the row: {e:?} ({} inliers)", r.inliers);
    assert_eq!(r.lasting_inliers, 6);
}

#[test]
fn street_trees_a_planting_apart_are_not_an_answer_where_the_cars_say_otherwise() {
    // kitti00 3628 ↔ 3613 (19 m apart, bundled): regularly planted street
    // trees align 16.5 m along the street on centimetre residuals (six
    // units), while the truth explains more objects — mostly parked cars in
    // rows (three units). Each pose leads on one measure: ambiguous, never
    // the trees' pose.
    let ds = Dataset::open(&common::fixtures().join("objects/kitti00"), std::path::Path::new("pairs_far.csv")).unwrap();
    let p = ds.pairs.iter().find(|p| p.src_frame == 3628 && p.que_frame == 3613).expect("the bundled pair");
    for y in (0..36).map(|i| f64::from(i) * 10.0 - 180.0) {
        let turn = yaw(y);
        let r = reg(&ds.frames[&p.src_frame], &ds.frames[&p.que_frame].transformed(&turn));
        if r.is_localised() {
            let e = pose_error(&r.t_map_from_query.unwrap(), &(p.t_src_from_que * turn.inverse()));
            assert!(e.rte_planar_m <= 2.0 && e.rre_yaw_deg <= 5.0, "yaw {y}: wrong by {e:?}");
        }
    }
}
