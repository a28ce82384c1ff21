//! How the world changes between a mapping drive and a query a week later
//! (`objloc eval-map --world-change SPEC`, `--map-world-change SPEC`; the
//! names are fixed in DESIGN.md): vehicles leave, are re-parked elsewhere,
//! or a row of them moves along by a slot or two; objects are occluded and
//! spurious ones appear.
//!
//! A change belongs to the **physical** object, not to the frame: an object
//! is keyed by where its frame's pose puts it in the world (its class and
//! the 2 m cell of its world x, y), and every draw about it derives from
//! (seed, that key), so a re-parked car is re-parked — to the same place —
//! in every frame that sees it, as a re-parked car would be. (An object
//! whose centroid wanders across a cell border between views can draw two
//! fates; at 0.2–0.3 m of centroid spread that is a few per cent of them.)
//! What belongs to a view — the row shift's vector (drawn per frame),
//! occlusion (`dropout`, per frame and object) and spurious objects (per
//! frame) — derives from (seed, frame).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::class::Class;
use crate::degrade::Degrade;
use crate::object::{Object, ObjectSet, Pose};

/// A change of the world, applied to each frame of a drive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WorldChange {
    /// Each vehicle removed with this probability.
    pub vehicles_dropped: f64,
    /// Each vehicle removed with this probability and one of its class
    /// added where it was, moved `vehicles_moved_m` in a uniform horizontal
    /// direction (re-parked).
    pub vehicles_moved: f64,
    /// How far a re-parked vehicle moves, metres (from, to).
    pub vehicles_moved_m: (f64, f64),
    /// This share of a frame's vehicles moved by one common vector along the
    /// sensor's x axis, 4–12 m forward or back (a row re-parked a slot or two
    /// along).
    pub row_shift: f64,
    /// Each object of a frame hidden with this probability (occlusion).
    pub dropout: f64,
    /// Spurious objects per frame, as a fraction of its objects (as
    /// `eval --degrade`).
    pub spurious: f64,
}

impl Default for WorldChange {
    fn default() -> Self {
        WorldChange {
            vehicles_dropped: 0.0,
            vehicles_moved: 0.0,
            vehicles_moved_m: (4.0, 12.0),
            row_shift: 0.0,
            dropout: 0.0,
            spurious: 0.0,
        }
    }
}

/// The cell that keys a physical object, metres.
const OBJECT_CELL_M: f64 = 2.0;
/// How far a row shift moves its vehicles, metres (one or two parking slots).
const ROW_SHIFT_M: (f64, f64) = (4.0, 12.0);

impl WorldChange {
    /// Parses `vehicles_dropped=0.5,vehicles_moved=0.5,vehicles_moved_m=4-12,
    /// row_shift=1,dropout=0.1,spurious=0.1` (any subset; empty = no change).
    ///
    /// # Errors
    /// An unknown key, a malformed value or one out of range, named.
    pub fn parse(spec: &str) -> Result<WorldChange, String> {
        let mut w = WorldChange::default();
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (key, value) = part.split_once('=').ok_or_else(|| format!("'{part}' is not key=value"))?;
            let (key, value) = (key.trim(), value.trim());
            if key == "vehicles_moved_m" {
                let (a, b) = value.split_once('-').ok_or_else(|| format!("vehicles_moved_m: '{value}' is not A-B"))?;
                let parse =
                    |v: &str| v.trim().parse::<f64>().map_err(|_| format!("vehicles_moved_m: '{v}' is not a number"));
                let (a, b) = (parse(a)?, parse(b)?);
                if !(a.is_finite() && b.is_finite() && 0.0 <= a && a <= b && b <= 1000.0) {
                    return Err(format!("vehicles_moved_m = {a}-{b}: need 0 ≤ A ≤ B ≤ 1000"));
                }
                w.vehicles_moved_m = (a, b);
                continue;
            }
            let v: f64 = value.parse().map_err(|_| format!("{key}: '{value}' is not a number"))?;
            let (slot, max) = match key {
                "vehicles_dropped" => (&mut w.vehicles_dropped, 1.0),
                "vehicles_moved" => (&mut w.vehicles_moved, 1.0),
                "row_shift" => (&mut w.row_shift, 1.0),
                "dropout" => (&mut w.dropout, 1.0),
                "spurious" => (&mut w.spurious, 10.0),
                other => {
                    return Err(format!(
                        "unknown world-change key '{other}' (vehicles_dropped, vehicles_moved, vehicles_moved_m, row_shift, dropout, spurious)"
                    ))
                }
            };
            if !(0.0..=max).contains(&v) {
                return Err(format!("{key} = {v} outside 0–{max}"));
            }
            *slot = v;
        }
        if w.vehicles_dropped + w.vehicles_moved > 1.0 {
            return Err("vehicles_dropped + vehicles_moved must be ≤ 1 (one fate per vehicle)".into());
        }
        Ok(w)
    }

    /// Whether nothing changes.
    pub fn is_none(&self) -> bool {
        self.vehicles_dropped == 0.0
            && self.vehicles_moved == 0.0
            && self.row_shift == 0.0
            && self.dropout == 0.0
            && self.spurious == 0.0
    }

    /// Frame `frame` (objects in its LiDAR frame, `t_world_from_lidar` its
    /// pose) as the changed world shows it.
    pub fn apply(&self, seed: u64, frame: u32, t_world_from_lidar: &Pose, set: &ObjectSet) -> ObjectSet {
        if self.is_none() {
            return set.clone();
        }
        let t_lidar_from_world = t_world_from_lidar.inverse();
        let mut view = ChaCha8Rng::seed_from_u64(mix(&[seed, 0x7669_6577, u64::from(frame)]));
        // The row shift of this view: one vector along the sensor's x axis.
        let shift = {
            let d = view.random_range(ROW_SHIFT_M.0..=ROW_SHIFT_M.1);
            if view.random_bool(0.5) {
                d
            } else {
                -d
            }
        };
        let mut objects = Vec::with_capacity(set.len());
        for o in &set.objects {
            let p = o.position_m.map(f64::from);
            let world = t_world_from_lidar * nalgebra::Point3::new(p[0], p[1], p[2]);
            let key = object_key(seed, o.class, world.x, world.y);
            let mut fate = ChaCha8Rng::seed_from_u64(key);
            if o.class.is_vehicle() {
                let u: f64 = fate.random();
                if u < self.vehicles_dropped {
                    continue;
                }
                if u < self.vehicles_dropped + self.vehicles_moved {
                    let d = fate.random_range(self.vehicles_moved_m.0..=self.vehicles_moved_m.1);
                    let a = fate.random_range(0.0..std::f64::consts::TAU);
                    let moved = nalgebra::Point3::new(world.x + d * a.cos(), world.y + d * a.sin(), world.z);
                    let q = t_lidar_from_world * moved;
                    objects.push(Object { position_m: [q.x as f32, q.y as f32, q.z as f32], class: o.class });
                    continue;
                }
                // Which vehicles the row shift takes: the object's own draw,
                // so the same cars move in every view (by that view's vector).
                if fate.random::<f64>() < self.row_shift {
                    objects
                        .push(Object { position_m: [(p[0] + shift) as f32, p[1] as f32, p[2] as f32], class: o.class });
                    continue;
                }
            }
            objects.push(*o);
        }
        let changed = ObjectSet::new(objects);
        if self.dropout == 0.0 && self.spurious == 0.0 {
            return changed;
        }
        Degrade { dropout: self.dropout, spurious: self.spurious, ..Degrade::default() }.apply(&changed, &mut view)
    }
}

/// The seed of a physical object: (seed, class, its 2 m world cell).
fn object_key(seed: u64, class: Class, x: f64, y: f64) -> u64 {
    let cell = |v: f64| (v / OBJECT_CELL_M).floor() as i64 as u64;
    mix(&[seed, u64::from(class.id()), cell(x), cell(y)])
}

/// A key of a few words: the project's one hash ([`crate::hash`]) over their bytes.
fn mix(words: &[u64]) -> u64 {
    words.iter().fold(crate::hash::FNV_OFFSET, |h, w| crate::hash::fnv1a64_more(h, &w.to_le_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fixtures::object_set as set;

    #[test]
    fn a_re_parked_car_is_re_parked_to_the_same_place_in_every_view() {
        let w = WorldChange::parse("vehicles_moved=1").unwrap();
        // The same car and pole seen from two poses 5 m apart.
        let a = Pose::identity();
        let b = Pose::translation(5.0, 0.0, 0.0);
        let in_a = set(&[([10.0, 3.0, 0.0], "car"), ([2.0, -4.0, 0.0], "pole")]);
        let in_b = set(&[([5.0, 3.0, 0.0], "car"), ([-3.0, -4.0, 0.0], "pole")]);
        let (ca, cb) = (w.apply(7, 1, &a, &in_a), w.apply(7, 2, &b, &in_b));
        let car = |s: &ObjectSet, pose: &Pose| {
            let o = s.objects.iter().find(|o| o.class.is_vehicle()).unwrap();
            pose * nalgebra::Point3::new(f64::from(o.position_m[0]), f64::from(o.position_m[1]), 0.0)
        };
        let (wa, wb) = (car(&ca, &a), car(&cb, &b));
        assert!((wa - wb).norm() < 1e-4, "{wa} vs {wb}");
        let moved = (wa - nalgebra::Point3::new(10.0, 3.0, 0.0)).norm();
        assert!((4.0..=12.0).contains(&moved), "moved {moved} m");
        // The pole stays.
        assert!(ca.objects.iter().any(|o| o.class.name() == "pole" && o.position_m == [2.0, -4.0, 0.0]));
    }

    #[test]
    fn a_row_shift_moves_the_vehicles_along_the_sensor_s_x_axis_only() {
        let w = WorldChange::parse("row_shift=1").unwrap();
        let s = set(&[([10.0, 3.0, 0.0], "car"), ([16.0, 3.0, 0.0], "car"), ([2.0, -4.0, 0.0], "pole")]);
        let c = w.apply(3, 9, &Pose::identity(), &s);
        let cars: Vec<_> = c.objects.iter().filter(|o| o.class.is_vehicle()).collect();
        let d0 = cars[0].position_m[0] - 10.0;
        assert!((4.0..=12.0).contains(&d0.abs()), "{d0}");
        assert!((cars[1].position_m[0] - 16.0 - d0).abs() < 1e-4, "one common vector");
        assert!(cars.iter().all(|o| o.position_m[1] == 3.0));
    }

    #[test]
    fn specs_are_checked() {
        assert!(WorldChange::parse("").unwrap().is_none());
        assert!(WorldChange::parse("vehicles_dropped=0.5,vehicles_moved=0.5,vehicles_moved_m=2-6").is_ok());
        assert!(WorldChange::parse("vehicles_dropped=0.8,vehicles_moved=0.5").is_err());
        assert!(WorldChange::parse("cars=1").unwrap_err().contains("unknown world-change key"));
        assert!(WorldChange::parse("row_shift=2").is_err());
        assert!(WorldChange::parse("vehicles_moved_m=9-3").is_err());
    }
}
