//! Weighted Kabsch / Umeyama without scale: the rigid transform minimising
//! Σ wᵢ ‖R·qᵢ + t − mᵢ‖² (Kabsch 1976; the reflection fix of Umeyama 1991,
//! eq. 39), plus its 4-DoF planar variant (yaw and x, y, z) for ground vehicles.

use nalgebra::{Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::object::Pose;

/// `t_map_from_query` from weighted point pairs (query, map, weight); `None`
/// when fewer than 3 pairs (2 in planar mode) or the total weight is zero.
pub fn kabsch_weighted(pairs: &[(Point3<f64>, Point3<f64>, f64)]) -> Option<Pose> {
    let wsum: f64 = pairs.iter().map(|p| p.2).sum();
    if pairs.len() < 3 || wsum <= 0.0 {
        return None;
    }
    let (cq, cm) = centroids(pairs, wsum);
    let mut h = Matrix3::zeros();
    for (q, m, w) in pairs {
        h += *w * (q - cq) * (m - cm).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let v = v_t.transpose();
    // Reflection-safe: flip the axis of the smallest singular value if det < 0.
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cm.coords - rot * cq.coords;
    Some(Pose::from_parts(Translation3::from(t), rot))
}

/// 4-DoF `t_map_from_query`: yaw about z and a translation, roll and pitch
/// zero. Right for a gravity-aligned sensor when roll/pitch differences are
/// below what the object centroids can resolve.
pub fn kabsch_planar_weighted(pairs: &[(Point3<f64>, Point3<f64>, f64)]) -> Option<Pose> {
    let wsum: f64 = pairs.iter().map(|p| p.2).sum();
    if pairs.len() < 2 || wsum <= 0.0 {
        return None;
    }
    let (cq, cm) = centroids(pairs, wsum);
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (q, m, w) in pairs {
        let (a, b) = (q - cq, m - cm);
        sxx += w * (a.x * b.x + a.y * b.y);
        sxy += w * (a.x * b.y - a.y * b.x);
    }
    if sxx == 0.0 && sxy == 0.0 {
        return None;
    }
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), sxy.atan2(sxx));
    let t = cm.coords - rot * cq.coords;
    Some(Pose::from_parts(Translation3::from(t), rot))
}

/// Angle between a pose's z axis and the vertical, degrees.
pub fn tilt_deg(pose: &Pose) -> f64 {
    let z = pose.rotation * Vector3::z();
    z.z.clamp(-1.0, 1.0).acos().to_degrees()
}

/// For a level sensor: the 6-DoF fit when its tilt is plausible (≤
/// `max_tilt_deg`), else the 4-DoF fit. Nearly coplanar objects (a row of
/// parked cars) admit an upside-down 6-DoF solution; the fallback removes it
/// while keeping the roll/pitch that well-spread objects do resolve.
pub fn kabsch_level(pairs: &[(Point3<f64>, Point3<f64>, f64)], max_tilt_deg: f64) -> Option<Pose> {
    match kabsch_weighted(pairs) {
        Some(p) if tilt_deg(&p) <= max_tilt_deg => Some(p),
        _ => kabsch_planar_weighted(pairs),
    }
}

fn centroids(pairs: &[(Point3<f64>, Point3<f64>, f64)], wsum: f64) -> (Point3<f64>, Point3<f64>) {
    let mut cq = Vector3::zeros();
    let mut cm = Vector3::zeros();
    for (q, m, w) in pairs {
        cq += *w * q.coords;
        cm += *w * m.coords;
    }
    (Point3::from(cq / wsum), Point3::from(cm / wsum))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_pose(rng: &mut impl Rng) -> Pose {
        Pose::new(
            Vector3::new(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0), rng.random_range(-1.0..1.0)),
            Vector3::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5), rng.random_range(-3.1..3.1)),
        )
    }

    #[test]
    fn recovers_random_rigid_transforms() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..100 {
            let t = random_pose(&mut rng);
            let pairs: Vec<_> = (0..10)
                .map(|_| {
                    let q = Point3::new(
                        rng.random_range(-30.0..30.0),
                        rng.random_range(-30.0..30.0),
                        rng.random_range(-2.0..2.0),
                    );
                    (q, t * q, rng.random_range(0.1..2.0))
                })
                .collect();
            let est = kabsch_weighted(&pairs).unwrap();
            assert!((est.translation.vector - t.translation.vector).norm() < 1e-9);
            assert!(est.rotation.angle_to(&t.rotation) < 1e-9);
            // Never a reflection.
            assert!(est.rotation.to_rotation_matrix().matrix().determinant() > 0.0);
        }
    }

    #[test]
    fn planar_recovers_yaw_and_translation() {
        let t = Pose::new(Vector3::new(3.0, -2.0, 0.4), Vector3::new(0.0, 0.0, 2.6));
        let pairs: Vec<_> = [[1.0, 2.0, 0.0], [-5.0, 3.0, 1.0], [4.0, -7.0, 0.5]]
            .iter()
            .map(|p| {
                let q = Point3::new(p[0], p[1], p[2]);
                (q, t * q, 1.0)
            })
            .collect();
        let est = kabsch_planar_weighted(&pairs).unwrap();
        assert!((est.translation.vector - t.translation.vector).norm() < 1e-9);
        assert!(est.rotation.angle_to(&t.rotation) < 1e-9);
    }

    #[test]
    fn degenerate_inputs_give_none() {
        let p = Point3::origin();
        assert!(kabsch_weighted(&[(p, p, 1.0), (p, p, 1.0)]).is_none());
        assert!(kabsch_weighted(&[(p, p, 0.0); 4]).is_none());
    }
}
