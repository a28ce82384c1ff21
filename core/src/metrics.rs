//! The paper's accuracy metrics: RTE = ‖t̂ − t‖, RRE = arccos((tr(R̂ᵀR) − 1)/2),
//! registration recall at thresholds — in 3-D and in the ground plane (RTE on
//! x, y; RRE on yaw), because KITTI's ground truth drifts vertically.

use serde::Serialize;

use crate::object::Pose;
use crate::registration::yaw_rad;

/// Errors of one estimate against ground truth.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PoseError {
    /// ‖t̂ − t‖, metres.
    pub rte_3d_m: f64,
    /// Geodesic rotation error, degrees.
    pub rre_3d_deg: f64,
    /// ‖(t̂ − t)_xy‖, metres.
    pub rte_planar_m: f64,
    /// |yaw(R̂) − yaw(R)| wrapped to [0°, 180°].
    pub rre_yaw_deg: f64,
}

/// `estimate` against `truth` (both `t_map_from_query`).
pub fn pose_error(estimate: &Pose, truth: &Pose) -> PoseError {
    let dt = estimate.translation.vector - truth.translation.vector;
    let r = estimate.rotation.to_rotation_matrix().matrix().transpose() * truth.rotation.to_rotation_matrix().matrix();
    let cos = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let mut dyaw = (yaw_rad(estimate) - yaw_rad(truth)).to_degrees().rem_euclid(360.0);
    if dyaw > 180.0 {
        dyaw = 360.0 - dyaw;
    }
    PoseError {
        rte_3d_m: dt.norm(),
        rre_3d_deg: cos.acos().to_degrees(),
        rte_planar_m: (dt.x * dt.x + dt.y * dt.y).sqrt(),
        rre_yaw_deg: dyaw,
    }
}

/// The paper's three recall thresholds (metres, degrees) and their JSON keys.
pub const THRESHOLDS: [(f64, f64, &str); 3] = [(0.3, 1.0, "0.3m_1deg"), (0.5, 5.0, "0.5m_5deg"), (2.0, 5.0, "2m_5deg")];

/// The wrong-answer rule, defined once: a localised answer farther than
/// this from the truth (metres, degrees) is a confident wrong answer.
pub const WRONG_ANSWER_M_DEG: (f64, f64) = (2.0, 5.0);

impl PoseError {
    /// A confident wrong answer in 3-D ([`WRONG_ANSWER_M_DEG`]; `eval`'s `wrong_confident`).
    pub fn is_wrong_3d(&self) -> bool {
        !self.within_3d(WRONG_ANSWER_M_DEG.0, WRONG_ANSWER_M_DEG.1)
    }

    /// A confident wrong answer in the ground plane (`eval-map`, the demo
    /// and the end-to-end tests, whose ground truth is planar).
    pub fn is_wrong_planar(&self) -> bool {
        !self.within_planar(WRONG_ANSWER_M_DEG.0, WRONG_ANSWER_M_DEG.1)
    }

    /// Within (rte, rre) in 3-D.
    pub fn within_3d(&self, rte_m: f64, rre_deg: f64) -> bool {
        self.rte_3d_m <= rte_m && self.rre_3d_deg <= rre_deg
    }

    /// Within (rte, rre) in the ground plane.
    pub fn within_planar(&self, rte_m: f64, rre_deg: f64) -> bool {
        self.rte_planar_m <= rte_m && self.rre_yaw_deg <= rre_deg
    }
}

/// Registration recall in percent of `total` pairs at each threshold;
/// `errors` holds the localised pairs only (the rest count as misses).
pub fn recall(errors: &[PoseError], total: usize, planar: bool) -> [f64; 3] {
    THRESHOLDS.map(|(t, r, _)| {
        let hits = errors.iter().filter(|e| if planar { e.within_planar(t, r) } else { e.within_3d(t, r) }).count();
        if total == 0 {
            0.0
        } else {
            100.0 * hits as f64 / total as f64
        }
    })
}

/// Median distance of each mapped query centroid to the nearest same-class
/// source centroid under `t_src_from_que`: how well two views' objects agree
/// (the data README's residual measure).
pub fn centroid_agreement_m(src: &crate::ObjectSet, que: &crate::ObjectSet, t_src_from_que: &Pose) -> f64 {
    let d: Vec<f64> =
        centroid_residuals(src, que, t_src_from_que, f64::INFINITY).iter().map(|(_, _, r)| r.norm()).collect();
    median(&d)
}

/// Per query object, the class, the query centroid mapped into the source
/// frame, and the residual (nearest same-class source centroid − mapped
/// query centroid, in the source frame, metres) under
/// `t_src_from_que`, for objects with a partner within `gate_m`: the noise of
/// one object seen from two places (centroid shift between viewpoints and
/// ground-truth error together, as a registration sees them).
pub fn centroid_residuals(
    src: &crate::ObjectSet,
    que: &crate::ObjectSet,
    t_src_from_que: &Pose,
    gate_m: f64,
) -> Vec<(crate::Class, nalgebra::Point3<f64>, nalgebra::Vector3<f64>)> {
    let moved = que.transformed(t_src_from_que);
    moved
        .objects
        .iter()
        .filter_map(|q| {
            src.objects
                .iter()
                .filter(|s| s.class == q.class)
                .map(|s| s.point() - q.point())
                .min_by(|a, b| a.norm().total_cmp(&b.norm()))
                .filter(|r| r.norm() <= gate_m)
                .map(|r| (q.class, q.point(), r))
        })
        .collect()
}

/// A robust σ: 1.4826 × the median absolute deviation from the median (σ of
/// a normal distribution; NaN when empty).
pub fn robust_sigma(v: &[f64]) -> f64 {
    let m = median(v);
    let dev: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
    1.4826 * median(&dev)
}

/// Median of `v` (NaN when empty).
pub fn median(v: &[f64]) -> f64 {
    percentile(v, 50.0)
}

/// The `p`-th percentile (nearest rank) of `v` (NaN when empty).
pub fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * s.len() as f64).ceil().max(1.0) as usize;
    s[rank.min(s.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn errors_of_known_offsets() {
        let truth = Pose::new(Vector3::new(1.0, 2.0, 0.0), Vector3::new(0.0, 0.0, 0.5));
        let est = Pose::new(Vector3::new(1.3, 2.4, 1.0), Vector3::new(0.0, 0.0, 0.5 + 2f64.to_radians()));
        let e = pose_error(&est, &truth);
        assert!((e.rte_planar_m - 0.5).abs() < 1e-12);
        assert!((e.rte_3d_m - (0.25f64 + 1.0).sqrt()).abs() < 1e-12);
        assert!((e.rre_3d_deg - 2.0).abs() < 1e-9);
        assert!((e.rre_yaw_deg - 2.0).abs() < 1e-9);
        assert!(e.within_planar(0.5, 5.0) && !e.within_3d(0.5, 5.0));
        assert_eq!(recall(&[e], 2, true), [0.0, 50.0, 50.0]);
    }

    #[test]
    fn yaw_error_wraps() {
        let a = Pose::new(Vector3::zeros(), Vector3::new(0.0, 0.0, 179f64.to_radians()));
        let b = Pose::new(Vector3::zeros(), Vector3::new(0.0, 0.0, -179f64.to_radians()));
        assert!((pose_error(&a, &b).rre_yaw_deg - 2.0).abs() < 1e-9);
    }

    #[test]
    fn percentiles() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0], 99.0), 4.0);
        assert!(median(&[]).is_nan());
    }
}
