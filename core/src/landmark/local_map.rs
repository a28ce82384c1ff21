//! The vehicle's local map: its last `window_m` metres of object sets,
//! fused into the latest scan's frame with the odometry between them, sent
//! as one query (issue 30).
//!
//! One scan holds too little that lasts — ~5 poles and trunks among ~9
//! parked cars on kitti00 — and parked cars move between the mapping drive
//! and the query. Gathered over a few seconds of driving, the poles and
//! trunks are enough on their own. Every vehicle stack has odometry (wheels,
//! IMU, LiDAR); its error over 30 m is a few decimetres at most.
//!
//! The fusion is the map's own ([`fuse_pass`], the
//! one rule for both sides): each scan's objects within a single query's
//! range of their own sensor ([`QUERY_RANGE_M`]), vehicles moved to their centres from the side that
//! scan saw (the map's default [`ViewpointModel`]), associated per class
//! within the class's radius, repeated observations averaged, tracks seen
//! by fewer than three scans (or all of them, while the window holds fewer)
//! left out as transient — except what the latest scan sees, which is
//! kept as it saw it. People and riders are left out: they move while
//! they are seen. The query tells the server it is a window
//! ([`LocalMap::window`]), so the server neither centres its vehicles again
//! nor drops its objects for lying behind the sensor, and widens each
//! object's σ by the odometry's share.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::{fuse_pass, query_in_range, FusionParams, PosedFrame};
use crate::class::Permanence;
use crate::object::{Object, ObjectSet, Pose};

/// The default window: 30 m of travel (three seconds at city speed).
pub const DEFAULT_WINDOW_M: f64 = 30.0;
/// The odometry error a window states by default (and a request stating
/// none is taken to have), % of distance: wheel + IMU odometry of a
/// production car; LiDAR odometry does better.
pub const DEFAULT_ODOMETRY_SIGMA_PCT: f64 = 1.0;
/// How far from its own sensor a scan's objects join the window, metres: as
/// far as a single scan's query reaches (the server's `landmark_range_m`),
/// not the mapping drives' 30 m — a window must not see less than its
/// latest scan would on its own.
pub const QUERY_RANGE_M: f64 = 50.0;
/// Longest window a request may state, metres.
pub const MAX_WINDOW_M: f64 = 200.0;
/// Largest odometry error a window may state, % of distance.
pub const MAX_ODOMETRY_SIGMA_PCT: f64 = 10.0;

/// How a local-map query was built: the vehicle's last `window_m` metres of
/// scans fused into the latest scan's frame with its odometry (vehicles
/// already moved to their centres, objects beyond the fusion range of their
/// own scan left out). What a request carries beside such a set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Window {
    /// Travel the scans span, metres, (0, 200].
    pub window_m: f64,
    /// Scans fused, ≥ 1.
    pub scans: u32,
    /// The odometry's error, % of the distance travelled (translation; and
    /// heading, that many hundredths of a degree per metre), [0, 10].
    pub odometry_sigma_pct: f64,
}

impl Window {
    /// Checks what a window may state: a length in (0, 200] m, at least one
    /// scan, an odometry error in [0, 10] % (the server's request check and
    /// the Python package's `LocalMap` both).
    ///
    /// # Errors
    /// What is out of range, and the range.
    pub fn check(&self) -> Result<(), String> {
        if !(self.window_m.is_finite() && self.window_m > 0.0 && self.window_m <= MAX_WINDOW_M) {
            return Err(format!("window_m = {} must be within (0, {MAX_WINDOW_M}] m", self.window_m));
        }
        if self.scans == 0 {
            return Err("a window has at least one scan".into());
        }
        if !(0.0..=MAX_ODOMETRY_SIGMA_PCT).contains(&self.odometry_sigma_pct) {
            return Err(format!(
                "odometry_sigma_pct = {} must be within [0, {MAX_ODOMETRY_SIGMA_PCT}] %",
                self.odometry_sigma_pct
            ));
        }
        Ok(())
    }

    /// σ its odometry adds to each fused object, metres: the RMS of an
    /// error growing linearly from 0 (the latest scan) to P % of the window
    /// (its oldest), for translation and, as large at these values, for
    /// heading's lateral effect — (P/100)·L/√3 each, √2 of it together.
    pub fn odometry_sigma_m(&self) -> f64 {
        self.odometry_sigma_pct / 100.0 * self.window_m / 3f64.sqrt() * std::f64::consts::SQRT_2
    }
}

/// Most scans a window keeps, however slowly the vehicle moves (a vehicle
/// stopped at a light must not grow its query without bound).
pub const MAX_SCANS: usize = 64;

/// One scan of the window.
struct Scan {
    /// The scan's pose in the vehicle's odometry frame.
    t_odom_from_scan: Pose,
    /// Its objects (people and riders left out).
    objects: ObjectSet,
}

/// The vehicle's last metres of scans, fused on demand into one query set.
pub struct LocalMap {
    window_m: f64,
    odometry_sigma_pct: f64,
    scans: VecDeque<Scan>,
    fusion: FusionParams,
}

impl LocalMap {
    /// A window of `window_m` metres of travel.
    ///
    /// # Panics
    /// A window that is not finite and positive (a programming error).
    pub fn new(window_m: f64) -> LocalMap {
        assert!(window_m.is_finite() && window_m > 0.0, "a window is a positive length, not {window_m}");
        LocalMap {
            window_m,
            odometry_sigma_pct: DEFAULT_ODOMETRY_SIGMA_PCT,
            scans: VecDeque::new(),
            fusion: FusionParams { max_range_m: QUERY_RANGE_M, ..FusionParams::default() },
        }
    }

    /// States the odometry's error, % of the distance travelled (what the
    /// server widens each object's σ by).
    pub fn with_odometry_sigma_pct(mut self, pct: f64) -> LocalMap {
        self.odometry_sigma_pct = pct;
        self
    }

    /// The window's length, metres.
    pub fn window_m(&self) -> f64 {
        self.window_m
    }

    /// States the odometry's error from now on, % of distance.
    pub fn set_odometry_sigma_pct(&mut self, pct: f64) {
        self.odometry_sigma_pct = pct;
    }

    /// Adds a scan: its objects and its pose in the vehicle's odometry frame
    /// (any frame the odometry keeps consistent; only relative poses are
    /// used). Scans older than the window's travel behind it are dropped.
    pub fn add(&mut self, objects: &ObjectSet, t_odom_from_scan: Pose) {
        let kept: Vec<Object> =
            objects.objects.iter().filter(|o| o.class.permanence() != Permanence::Dynamic).copied().collect();
        self.scans.push_back(Scan {
            t_odom_from_scan,
            objects: ObjectSet { label_set_version: objects.label_set_version, objects: kept },
        });
        // Keep the newest scans whose travel to the latest is within the window.
        let mut travelled = 0.0;
        let mut keep = 1;
        for pair in self.scans.iter().rev().collect::<Vec<_>>().windows(2) {
            travelled +=
                (pair[0].t_odom_from_scan.translation.vector - pair[1].t_odom_from_scan.translation.vector).norm();
            if travelled > self.window_m {
                break;
            }
            keep += 1;
        }
        let keep = keep.min(MAX_SCANS);
        while self.scans.len() > keep {
            self.scans.pop_front();
        }
    }

    /// Scans in the window.
    pub fn scans(&self) -> usize {
        self.scans.len()
    }

    /// Travel the window's scans span, metres.
    pub fn span_m(&self) -> f64 {
        let poses: Vec<&Pose> = self.scans.iter().map(|s| &s.t_odom_from_scan).collect();
        poses.windows(2).map(|p| (p[1].translation.vector - p[0].translation.vector).norm()).sum()
    }

    /// The window's objects fused into the latest scan's frame (empty before
    /// the first scan).
    pub fn query(&self) -> ObjectSet {
        let Some(latest) = self.scans.back() else { return ObjectSet::new(Vec::new()) };
        let t_latest_from_odom = latest.t_odom_from_scan.inverse();
        let frames: Vec<PosedFrame> = self
            .scans
            .iter()
            .map(|s| PosedFrame { t_map_from_frame: t_latest_from_odom * s.t_odom_from_scan, objects: &s.objects })
            .collect();
        let params = FusionParams {
            min_observations: self.fusion.min_observations.min(self.scans.len() as u32),
            ..self.fusion.clone()
        };
        let mut fused = Vec::new();
        fuse_pass(&mut fused, &frames, 1, &params);
        let mut objects: Vec<Object> = fused
            .iter()
            .map(|l| Object {
                position_m: [l.position.x as f32, l.position.y as f32, l.position.z as f32],
                class: l.class,
            })
            .collect();
        // What the latest scan sees is kept, transient test or not: an object
        // just come into view has had no time to be seen three times (on
        // every other KITTI frame, a window without it lost to its own scan).
        let (kept, _) = query_in_range(&latest.objects, params.max_range_m, &params.viewpoint);
        for o in kept.objects {
            let radius = params.radius_m(o.class);
            let p = o.point();
            if !fused.iter().any(|l| l.class == o.class && (l.position - p).norm() <= radius) {
                objects.push(o);
            }
        }
        ObjectSet { label_set_version: latest.objects.label_set_version, objects }
    }

    /// What the request says of the window (the server's uncertainty model
    /// and its handling of the set depend on it).
    pub fn window(&self) -> Window {
        Window {
            window_m: self.span_m().clamp(0.1, MAX_WINDOW_M),
            scans: self.scans.len() as u32,
            odometry_sigma_pct: self.odometry_sigma_pct,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fixtures::object_set as set;

    #[test]
    fn the_window_fuses_what_its_scans_saw_into_the_latest_frame() {
        let mut map = LocalMap::new(30.0);
        // A pole 10 m ahead of the first scan, passed at 1 m per scan; a
        // person seen every time; a clutter object seen once; a trunk just
        // come into view in the latest scan.
        for i in 0..5 {
            let x = i as f32;
            let mut objects = vec![([10.0 - x, 2.0, 0.5], "pole"), ([5.0, -3.0, 0.8], "person")];
            if i == 2 {
                objects.push(([3.0, 3.0, 0.2], "trunk"));
            }
            if i == 4 {
                objects.push(([25.0, -6.0, 0.3], "trunk"));
            }
            map.add(&set(&objects), Pose::translation(f64::from(x), 0.0, 0.0));
        }
        let q = map.query();
        assert_eq!(q.len(), 2, "{:?}", q.objects);
        assert!(q.objects.iter().any(|o| o.class.name() == "trunk" && o.position_m == [25.0, -6.0, 0.3]));
        let p = q.objects.iter().find(|o| o.class.name() == "pole").unwrap().position_m;
        assert!((p[0] - 6.0).abs() < 1e-4 && (p[1] - 2.0).abs() < 1e-4, "{p:?}: the pole in the latest frame");
        assert_eq!(map.window().scans, 5);
        assert!((map.window().window_m - 4.0).abs() < 1e-9);
    }

    #[test]
    fn scans_beyond_the_window_s_travel_are_dropped() {
        let mut map = LocalMap::new(10.0);
        for i in 0..30 {
            map.add(&set(&[([1.0, 1.0, 0.0], "pole")]), Pose::translation(f64::from(i), 0.0, 0.0));
        }
        assert_eq!(map.scans(), 11, "10 m of 1 m steps: 11 scans");
        assert!(map.span_m() <= 10.0);
        // Standing still, the window is bounded by its scan count.
        for _ in 0..200 {
            map.add(&set(&[([1.0, 1.0, 0.0], "pole")]), Pose::translation(29.0, 0.0, 0.0));
        }
        assert_eq!(map.scans(), MAX_SCANS);
    }

    #[test]
    fn one_scan_is_its_own_query() {
        let mut map = LocalMap::new(30.0);
        map.add(&set(&[([4.0, 1.0, 0.0], "pole"), ([7.0, -2.0, 0.0], "trunk")]), Pose::identity());
        assert_eq!(map.query().len(), 2);
    }
}
