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
    /// How far the true position may lie from the fix, metres (a multiple
    /// of the fix's σ that the caller chooses).
    pub radius_m: f64,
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

    /// Whether a pose `t_map_from_query` puts the sensor within the fix's radius.
    pub fn holds(&self, pose: &Pose) -> bool {
        let t = pose.translation.vector;
        (t.x - self.x).hypot(t.y - self.y) <= self.radius_m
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
        let gate = FixGate { x: 10.0, y: 0.0, radius_m: 3.0 };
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
        assert!(!gate.holds(&Pose::from_parts(Translation3::new(14.0, 0.0, 0.0), UnitQuaternion::identity())));
    }
}
