//! The fix as a prior: where a GPS fix puts the query's sensor in the map
//! set's frame, and how far it may be off. Against a landmark region
//! (hundreds of objects) it prunes correspondences before the consistency
//! graph, and it rejects poses the fix contradicts.
//!
//! A query object at horizontal range r from its sensor can only be a map
//! object whose horizontal distance from the true sensor position is r; the
//! fix is within `radius_m` of that position, so the map object's distance
//! from the fix is r ± `radius_m` (a ring) — whatever the unknown heading.

use nalgebra::Point3;

use crate::object::Pose;

/// A fix in the map set's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixGate {
    /// East (x) of the fix in the map set's frame, metres.
    pub x: f64,
    /// North (y) of the fix, metres.
    pub y: f64,
    /// How far from the fix the search looks, metres: correspondences must
    /// agree with a sensor within it (the ring), and poses within it are
    /// found — answers or rivals.
    pub radius_m: f64,
    /// How far from the fix an answer may lie, metres (≤ `radius_m`; a
    /// multiple of the fix's σ, or a widened search's stage). A pose beyond
    /// it is no answer, but it is a rival when it explains at least as many
    /// objects as the best answer: a better pose just outside the gate (the
    /// fix lies) makes an aliased one inside it ambiguous.
    pub answer_radius_m: f64,
    /// Two-correspondence poses the earlier stages of a widening search
    /// already tried (0 for the first): an answer of this stage is tested
    /// for significance against every pose the search could have produced.
    pub earlier_tests: f64,
}

impl FixGate {
    /// Whether query object `q` (sensor frame) may be map object `m`;
    /// `slack_m` covers their centroid noise.
    pub fn admits(&self, q: &Point3<f64>, m: &Point3<f64>, slack_m: f64) -> bool {
        self.admits_ranges(range_m(q), self.ring_m(m), slack_m)
    }

    /// Map object `m`'s horizontal distance from the fix, metres (what
    /// [`FixGate::admits_ranges`] takes, for a caller that asks about
    /// one map object many times).
    pub fn ring_m(&self, m: &Point3<f64>) -> f64 {
        (m.x - self.x).hypot(m.y - self.y)
    }

    /// [`FixGate::admits`] on a query object's [`range_m`] and a map
    /// object's [`FixGate::ring_m`].
    pub fn admits_ranges(&self, query_range_m: f64, map_ring_m: f64, slack_m: f64) -> bool {
        (map_ring_m - query_range_m).abs() <= self.radius_m + slack_m
    }

    /// Whether a pose `t_map_from_query` puts the sensor within the search's radius.
    pub fn holds(&self, pose: &Pose) -> bool {
        self.distance_m(pose) <= self.radius_m
    }

    /// Whether a pose may be an answer (within `answer_radius_m`).
    pub fn answers(&self, pose: &Pose) -> bool {
        self.distance_m(pose) <= self.answer_radius_m
    }

    fn distance_m(&self, pose: &Pose) -> f64 {
        let t = pose.translation.vector;
        (t.x - self.x).hypot(t.y - self.y)
    }

    /// A gate that answers wherever it looks.
    pub fn new(x: f64, y: f64, radius_m: f64) -> FixGate {
        FixGate { x, y, radius_m, answer_radius_m: radius_m, earlier_tests: 0.0 }
    }
}

/// A query object's horizontal range from its sensor, metres.
pub fn range_m(q: &Point3<f64>) -> f64 {
    q.x.hypot(q.y)
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    use super::*;

    #[test]
    fn the_ring_admits_partners_at_the_query_range_whatever_the_heading() {
        let gate = FixGate::new(10.0, 0.0, 3.0);
        let q = Point3::new(0.0, 20.0, 1.0); // 20 m to the vehicle's left
        assert!(gate.admits(&q, &Point3::new(30.0, 0.0, 1.0), 0.0)); // 20 m east of the fix
        assert!(gate.admits(&q, &Point3::new(10.0, -22.5, 1.0), 0.0)); // 22.5 m south: within 3 m
        assert!(!gate.admits(&q, &Point3::new(10.0, 5.0, 1.0), 0.0)); // only 5 m away
        assert!(gate.admits(&q, &Point3::new(10.0, -23.5, 1.0), 0.6)); // within 3 m + slack
        let near = Pose::from_parts(
            Translation3::new(12.0, 1.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 2.0),
        );
        assert!(gate.holds(&near));
        let beyond = Pose::from_parts(Translation3::new(14.0, 0.0, 0.0), UnitQuaternion::identity());
        assert!(!gate.holds(&beyond));
        let narrow = FixGate { answer_radius_m: 1.0, ..gate };
        assert!(narrow.holds(&near) && !narrow.answers(&near), "2.2 m off: a rival, not an answer");
    }
}
