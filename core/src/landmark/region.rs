//! The region of a landmark map a query registers against: one rule for
//! the server and the benchmarks.
//!
//! The true position lies within the gate (k × the fix's σ) of the fix; a
//! query object at range r lies within gate + r of the fix; its landmark
//! within that + the association radius (a fused centroid's offset). Query
//! objects beyond `range_m` are not used (a centroid seen that far is a
//! fragment of the object, and the map fused none that far). The rest are
//! moved as fusion moved the map's observations (`ViewpointModel`).

use super::ViewpointModel;
use crate::object::{Object, ObjectSet};

/// The query's objects within `range_m` (horizontal) of its sensor, each at
/// its viewpoint-free centre, and the farthest one's range, metres.
pub fn query_in_range(set: &ObjectSet, range_m: f64, viewpoint: &ViewpointModel) -> (ObjectSet, f64) {
    let range = |o: &Object| f64::from(o.position_m[0]).hypot(f64::from(o.position_m[1]));
    let objects: Vec<Object> =
        set.objects.iter().filter(|o| range(o) <= range_m).map(|o| viewpoint.centre(o)).collect();
    let extent = objects.iter().map(range).fold(0.0, f64::max);
    (ObjectSet { label_set_version: set.label_set_version, objects }, extent)
}

/// Radius of the region around the fix, metres.
pub fn region_radius_m(gate_m: f64, query_extent_m: f64, association_radius_m: f64) -> f64 {
    gate_m + query_extent_m + association_radius_m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::class::Class;

    #[test]
    fn far_objects_are_left_out_and_the_region_covers_the_rest() {
        let pole = Class::from_id(80).unwrap();
        let set = ObjectSet::new(vec![
            Object { position_m: [3.0, 4.0, 9.0], class: pole },
            Object { position_m: [40.0, 0.0, 0.0], class: pole },
        ]);
        let (near, extent) = query_in_range(&set, 30.0, &ViewpointModel::default());
        assert_eq!((near.len(), extent), (1, 5.0));
        assert_eq!(region_radius_m(10.5, extent, 2.0), 17.5);
    }
}
