//! Semantic classes and the versioned label set.
//!
//! A [`Class`] is a canonical SemanticKITTI id (the ids of `semantic-kitti.yaml`'s
//! `labels`, after its `learning_map` folds moving objects and merged classes into
//! the 19 evaluated ones: `moving-car` → `car`, `bus` → `other-vehicle`, …).
//! The label set is versioned: its version travels in every encoded object set
//! and in every map, so a map built with one labelling is never silently matched
//! against queries of another.

use serde::{Deserialize, Serialize};

/// The version of [`LABEL_SET`]. Bump it when an id's meaning, the static set or
/// the class numbering changes.
pub const LABEL_SET_VERSION: u16 = 1;

/// One semantic class: a canonical SemanticKITTI id (e.g. 80 = pole).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct Class(u16);

/// What the label set knows of one class.
#[derive(Debug, Clone, Copy)]
pub struct ClassInfo {
    /// Canonical SemanticKITTI id.
    pub id: u16,
    /// SemanticKITTI name.
    pub name: &'static str,
    /// The `class_idx` column of the dataset CSVs (informative only).
    pub class_idx: u8,
    /// The 0–18 training id segmentation networks output.
    pub train_id: u8,
    /// Part of the paper's static set (sidewalk, building, fence, vegetation,
    /// trunk, pole, traffic-sign).
    pub is_static: bool,
    /// How long an object of this class stays where it was seen.
    pub permanence: Permanence,
}

/// How long an object of a class stays where a drive saw it: what a map
/// weeks old can rely on. A convention of the label set (as polex and
/// Kümmerle et al. rely on poles and facades), not a fit: the ground and
/// what is built or grown into it lasts; a parked vehicle is there for hours
/// to days and then moves; people and riders move while they are seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Permanence {
    /// Poles, trunks, signs, buildings, fences, vegetation, the ground.
    Lasting,
    /// Vehicles: parked in rows, re-parked between drives.
    SemiStatic,
    /// People and riders.
    Dynamic,
}

const fn info(id: u16, name: &'static str, class_idx: u8, train_id: u8, is_static: bool) -> ClassInfo {
    let permanence = match train_id {
        0..=4 => Permanence::SemiStatic,
        5..=7 => Permanence::Dynamic,
        _ => Permanence::Lasting,
    };
    ClassInfo { id, name, class_idx, train_id, is_static, permanence }
}

/// Label set version 1: the 19 SemanticKITTI evaluation classes. `class_idx`
/// 0–11 follow the shared data (4 unused); the rest are ours.
pub const LABEL_SET: [ClassInfo; 19] = [
    info(10, "car", 0, 0, false),
    info(11, "bicycle", 12, 1, false),
    info(15, "motorcycle", 13, 2, false),
    info(18, "truck", 1, 3, false),
    info(20, "other-vehicle", 2, 4, false),
    info(30, "person", 14, 5, false),
    info(31, "bicyclist", 15, 6, false),
    info(32, "motorcyclist", 16, 7, false),
    info(40, "road", 17, 8, false),
    info(44, "parking", 18, 9, false),
    info(48, "sidewalk", 3, 10, true),
    info(49, "other-ground", 19, 11, false),
    info(50, "building", 5, 12, true),
    info(51, "fence", 6, 13, true),
    info(70, "vegetation", 7, 14, true),
    info(71, "trunk", 8, 15, true),
    info(72, "terrain", 9, 16, false),
    info(80, "pole", 10, 17, true),
    info(81, "traffic-sign", 11, 18, true),
];

/// Which classes a run keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ClassFilter {
    /// The paper's static set.
    #[default]
    Static,
    /// Every class of the label set.
    All,
}

impl ClassFilter {
    /// Whether `class` passes the filter.
    pub fn keeps(self, class: Class) -> bool {
        match self {
            ClassFilter::All => true,
            ClassFilter::Static => class.info().is_static,
        }
    }

    /// The lowercase name used on the command line and in JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            ClassFilter::Static => "static",
            ClassFilter::All => "all",
        }
    }
}

impl Class {
    /// A value for unused slots of fixed-size arrays (id 0, `unlabeled`, which
    /// no object carries); never compared as a real class.
    pub(crate) const PLACEHOLDER: Class = Class(0);

    /// The class with canonical SemanticKITTI id `id`, if the label set has it.
    pub fn from_id(id: u16) -> Option<Class> {
        LABEL_SET.iter().any(|c| c.id == id).then_some(Class(id))
    }

    /// Folds a raw SemanticKITTI label (lower 16 bits of a `.label` entry, e.g.
    /// 252 moving-car) into its canonical class through the learning map.
    /// `None` for unlabeled, outlier, other-structure and other-object.
    pub fn from_raw_label(raw: u16) -> Option<Class> {
        let id = match raw {
            252 => 10,
            253 => 31,
            254 => 30,
            255 => 32,
            13 | 16 | 256 | 257 | 259 => 20,
            258 => 18,
            60 => 40,
            other => other,
        };
        Class::from_id(id)
    }

    /// The class of a 0–18 training id (`learning_map` minus one).
    pub fn from_train_id(train_id: u16) -> Option<Class> {
        LABEL_SET.iter().find(|c| u16::from(c.train_id) == train_id).map(|c| Class(c.id))
    }

    /// The class whose SemanticKITTI name is `name`.
    pub fn from_name(name: &str) -> Option<Class> {
        LABEL_SET.iter().find(|c| c.name == name).map(|c| Class(c.id))
    }

    /// Canonical SemanticKITTI id.
    pub fn id(self) -> u16 {
        self.0
    }

    /// Everything the label set says of this class.
    pub fn info(self) -> &'static ClassInfo {
        LABEL_SET.iter().find(|c| c.id == self.0).expect("a Class is only built from ids of LABEL_SET")
    }

    /// SemanticKITTI name.
    pub fn name(self) -> &'static str {
        self.info().name
    }

    /// How long objects of this class stay put ([`Permanence`]).
    pub fn permanence(self) -> Permanence {
        self.info().permanence
    }

    /// A vehicle (car, truck, other-vehicle, bicycle, motorcycle): parked in
    /// rows, where a row shifted by a slot aligns with itself.
    pub fn is_vehicle(self) -> bool {
        self.permanence() == Permanence::SemiStatic
    }

    /// Every class of the label set, in id order.
    pub fn all() -> impl Iterator<Item = Class> {
        LABEL_SET.iter().map(|c| Class(c.id))
    }
}

impl std::fmt::Display for Class {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_map_folds_moving_and_merged_classes() {
        assert_eq!(Class::from_raw_label(252).unwrap().name(), "car");
        assert_eq!(Class::from_raw_label(13).unwrap().name(), "other-vehicle");
        assert_eq!(Class::from_raw_label(60).unwrap().name(), "road");
        assert!(Class::from_raw_label(0).is_none());
        assert!(Class::from_raw_label(52).is_none());
        assert!(Class::from_raw_label(99).is_none());
    }

    #[test]
    fn train_ids_follow_learning_map_minus_one() {
        let names: Vec<_> = (0..19).map(|t| Class::from_train_id(t).unwrap().name()).collect();
        assert_eq!(names[0], "car");
        assert_eq!(names[10], "sidewalk");
        assert_eq!(names[12], "building");
        assert_eq!(names[17], "pole");
        assert_eq!(names[18], "traffic-sign");
        assert!(Class::from_train_id(19).is_none());
    }

    #[test]
    fn static_set_is_the_papers() {
        let statics: Vec<_> = Class::all().filter(|c| c.info().is_static).map(Class::name).collect();
        assert_eq!(statics, ["sidewalk", "building", "fence", "vegetation", "trunk", "pole", "traffic-sign"]);
    }

    #[test]
    fn permanence_follows_what_moves() {
        let of = |p: Permanence| Class::all().filter(|c| c.permanence() == p).map(Class::name).collect::<Vec<_>>();
        assert_eq!(of(Permanence::SemiStatic), ["car", "bicycle", "motorcycle", "truck", "other-vehicle"]);
        assert_eq!(of(Permanence::Dynamic), ["person", "bicyclist", "motorcyclist"]);
        assert!(Class::from_name("pole").unwrap().permanence() == Permanence::Lasting);
        assert!(Class::from_name("trunk").unwrap().permanence() == Permanence::Lasting);
    }

    #[test]
    fn class_idx_matches_shared_data() {
        for (name, idx) in [
            ("car", 0),
            ("truck", 1),
            ("other-vehicle", 2),
            ("sidewalk", 3),
            ("building", 5),
            ("fence", 6),
            ("vegetation", 7),
            ("trunk", 8),
            ("terrain", 9),
            ("pole", 10),
            ("traffic-sign", 11),
        ] {
            assert_eq!(Class::from_name(name).unwrap().info().class_idx, idx, "{name}");
        }
    }
}
