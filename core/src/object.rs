//! Objects, object sets and named poses.

use nalgebra::{Isometry3, Point3};

use crate::class::{Class, ClassFilter, LABEL_SET_VERSION};

/// A rigid transform named for its frames: `PoseFromTo` maps points of the
/// second frame into the first (`t_map_from_query · p_query = p_map`).
pub type Pose = Isometry3<f64>;

/// One object: a cluster centroid in its scan's LiDAR frame (metres, x forward,
/// z up) and its class.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Object {
    /// Centroid, metres, in the scan's LiDAR frame.
    pub position_m: [f32; 3],
    /// Semantic class.
    pub class: Class,
}

impl Object {
    /// The centroid as an f64 point, for geometry.
    pub fn point(&self) -> Point3<f64> {
        Point3::new(f64::from(self.position_m[0]), f64::from(self.position_m[1]), f64::from(self.position_m[2]))
    }
}

/// The objects of one scan, with the label-set version they were labelled in.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectSet {
    /// Version of the label set the classes belong to.
    pub label_set_version: u16,
    /// The objects, in no particular order.
    pub objects: Vec<Object>,
}

impl Default for ObjectSet {
    fn default() -> Self {
        ObjectSet { label_set_version: LABEL_SET_VERSION, objects: Vec::new() }
    }
}

impl ObjectSet {
    /// A set in the current label set.
    pub fn new(objects: Vec<Object>) -> Self {
        ObjectSet { label_set_version: LABEL_SET_VERSION, objects }
    }

    /// Number of objects.
    pub fn len(&self) -> usize {
        self.objects.len()
    }

    /// Whether the set has no objects.
    pub fn is_empty(&self) -> bool {
        self.objects.is_empty()
    }

    /// The objects whose class passes `filter`.
    pub fn filtered(&self, filter: ClassFilter) -> ObjectSet {
        ObjectSet {
            label_set_version: self.label_set_version,
            objects: self.objects.iter().copied().filter(|o| filter.keeps(o.class)).collect(),
        }
    }

    /// The set with every object mapped by `t_to_from` (a pose mapping this set's
    /// frame into another).
    pub fn transformed(&self, t_to_from: &Pose) -> ObjectSet {
        let objects = self
            .objects
            .iter()
            .map(|o| {
                let p = t_to_from * o.point();
                Object { position_m: [p.x as f32, p.y as f32, p.z as f32], class: o.class }
            })
            .collect();
        ObjectSet { label_set_version: self.label_set_version, objects }
    }

    /// Object counts per class, in class-id order.
    pub fn class_counts(&self) -> Vec<(Class, usize)> {
        let mut counts: std::collections::BTreeMap<Class, usize> = Default::default();
        for o in &self.objects {
            *counts.entry(o.class).or_default() += 1;
        }
        counts.into_iter().collect()
    }
}
