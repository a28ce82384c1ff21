//! A vehicle's centroid is the centroid of its *visible* side, so it moves
//! with the viewpoint: seen from behind, the rear face; from the side, the
//! flank; in between, both. Fusing those views under one radius splits one
//! parked car into several view tracks (map bytes), and a query seeing it
//! from elsewhere finds none of them where it sees the car (recall).
//!
//! The model: a box of half-length `a` along the sensor's x axis (the
//! driving direction, along which parked and driving cars mostly lie) and
//! half-width `b`. From the unit bearing `v` (sensor → centroid), the rear
//! or front face shows with projected width ∝ b·|vₓ| and its centre lies
//! `a` towards the sensor, the flank with ∝ a·|v_y| and its centre `b`
//! towards it; the area-weighted mean of the two face centres lies
//!
//! ```text
//! a·b / (b·|vₓ| + a·|v_y|)
//! ```
//!
//! towards the sensor from the box centre, along `v` (the two faces'
//! offsets add up to a vector along the bearing). Undoing it, × `gain`,
//! moves each observation and each query object to an estimate of the
//! vehicle's centre, a point that does not depend on the viewpoint. Both
//! sides use the same function in their own sensor frame, so the map's
//! landmarks and the query's objects meet in the same space. `gain` < 1
//! because the LiDAR samples the near face densest and occlusion by the
//! next parked car hides part of the far face.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::class::Class;
use crate::object::Object;

/// Box sizes per class and the share of the visible-face offset undone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViewpointModel {
    /// Class name → `[half_length_m, half_width_m]`; classes not listed are
    /// left where they were seen (poles and trunks hardly move).
    pub boxes: BTreeMap<String, [f64; 2]>,
    /// Share of the modelled offset undone, in [0, 1]; 0 turns it off.
    pub gain: f64,
}

impl Default for ViewpointModel {
    fn default() -> Self {
        // A passenger car: 4.4 m × 1.8 m.
        ViewpointModel { boxes: BTreeMap::from([("car".to_string(), [2.2, 0.9])]), gain: 0.5 }
    }
}

impl ViewpointModel {
    /// The object moved from its visible side's centroid to its estimated
    /// centre, in the same (sensor) frame; unchanged for classes without a box.
    pub fn centre(&self, o: &Object) -> Object {
        let Some(&[a, b]) = self.boxes.get(o.class.name()) else {
            return *o;
        };
        let (x, y) = (f64::from(o.position_m[0]), f64::from(o.position_m[1]));
        let r = x.hypot(y);
        if self.gain == 0.0 || r < 1e-6 {
            return *o;
        }
        let (vx, vy) = (x / r, y / r);
        let shift = self.gain * a * b / (b * vx.abs() + a * vy.abs());
        Object { position_m: [(x + shift * vx) as f32, (y + shift * vy) as f32, o.position_m[2]], class: o.class }
    }

    /// The largest shift `centre` applies, metres.
    pub fn max_shift_m(&self) -> f64 {
        self.boxes.values().map(|&[a, b]| a.max(b)).fold(0.0, f64::max) * self.gain
    }

    /// Sanity checks.
    ///
    /// # Errors
    /// A gain outside [0, 1], a box size not finite and > 0, an unknown class.
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.gain) {
            return Err(format!("fusion.viewpoint.gain {} is not in [0, 1]", self.gain));
        }
        for (name, &[a, b]) in &self.boxes {
            if Class::from_name(name).is_none() {
                return Err(format!("fusion.viewpoint.boxes: unknown class {name:?}"));
            }
            if !(a.is_finite() && b.is_finite() && a > 0.0 && b > 0.0) {
                return Err(format!("fusion.viewpoint.boxes.{name}: sizes must be finite and > 0"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn car_at(x: f32, y: f32) -> Object {
        Object { position_m: [x, y, -1.0], class: Class::from_name("car").unwrap() }
    }

    #[test]
    fn the_visible_face_offset_is_undone_along_the_bearing() {
        let m = ViewpointModel { gain: 1.0, ..ViewpointModel::default() };
        // Straight ahead: the rear face, a half-length nearer than the centre.
        let c = m.centre(&car_at(10.0, 0.0));
        assert!((c.position_m[0] - 12.2).abs() < 1e-5 && c.position_m[1] == 0.0 && c.position_m[2] == -1.0);
        // Abeam on the left: the flank, a half-width nearer.
        let c = m.centre(&car_at(0.0, 5.0));
        assert!((c.position_m[1] - 5.9).abs() < 1e-5 && c.position_m[0].abs() < 1e-6);
        // Oblique: between the two, along the bearing, symmetric in sign.
        let (p, q) = (m.centre(&car_at(6.0, -6.0)), m.centre(&car_at(-6.0, 6.0)));
        let shift = f64::from(p.position_m[0]).hypot(f64::from(p.position_m[1])) - 72f64.sqrt();
        assert!((shift - 1.98 / (3.1 * 0.5f64.sqrt())).abs() < 1e-4, "{shift}");
        assert!((p.position_m[0] + q.position_m[0]).abs() < 1e-5 && (p.position_m[0] + p.position_m[1]).abs() < 1e-5);
    }

    #[test]
    fn other_classes_and_a_zero_gain_leave_objects_where_they_were_seen() {
        let pole = Object { position_m: [3.0, 4.0, 0.0], class: Class::from_name("pole").unwrap() };
        assert_eq!(ViewpointModel::default().centre(&pole), pole);
        let off = ViewpointModel { gain: 0.0, ..ViewpointModel::default() };
        assert_eq!(off.centre(&car_at(3.0, 4.0)), car_at(3.0, 4.0));
        assert!(ViewpointModel { gain: 1.5, ..off.clone() }.validate().is_err());
        let bad = ViewpointModel { boxes: BTreeMap::from([("tank".to_string(), [3.0, 1.0])]), gain: 0.5 };
        assert!(bad.validate().unwrap_err().contains("tank"));
    }
}
