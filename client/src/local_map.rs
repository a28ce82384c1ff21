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
//! The fusion is the map's own ([`objloc_core::landmark::fuse_pass`], the
//! one rule for both sides): each scan's objects within the fusion range of
//! their own sensor, vehicles moved to their centres from the side that
//! scan saw (the map's default [`ViewpointModel`]), associated per class
//! within the class's radius, repeated observations averaged, tracks seen
//! by fewer than three scans (or all of them, while the window holds fewer)
//! left out as transient. People and riders are left out: they move while
//! they are seen. The query tells the server it is a window
//! ([`LocalMap::window`]), so the server neither centres its vehicles again
//! nor drops its objects for lying behind the sensor, and widens each
//! object's σ by the odometry's share.

use std::collections::VecDeque;

use objloc_core::class::Permanence;
use objloc_core::landmark::{fuse_pass, FusionParams, PosedFrame};
use objloc_core::{Object, ObjectSet, Pose};
use objloc_proto::v1 as pb;

/// The default window: 30 m of travel (three seconds at city speed).
pub const DEFAULT_WINDOW_M: f64 = 30.0;
/// The odometry error a window states by default, % of distance.
pub const DEFAULT_ODOMETRY_SIGMA_PCT: f64 = 1.0;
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
            fusion: FusionParams::default(),
        }
    }

    /// States the odometry's error, % of the distance travelled (what the
    /// server widens each object's σ by).
    pub fn with_odometry_sigma_pct(mut self, pct: f64) -> LocalMap {
        self.odometry_sigma_pct = pct;
        self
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
        let objects = fused
            .iter()
            .map(|l| Object {
                position_m: [l.position.x as f32, l.position.y as f32, l.position.z as f32],
                class: l.class,
            })
            .collect();
        ObjectSet { label_set_version: latest.objects.label_set_version, objects }
    }

    /// What the request says of the window (the server's uncertainty model
    /// and its handling of the set depend on it).
    pub fn window(&self) -> pb::QueryWindow {
        pb::QueryWindow {
            window_m: self.span_m().clamp(0.1, 200.0),
            scans: self.scans.len() as u32,
            odometry_sigma_pct: self.odometry_sigma_pct,
        }
    }
}

#[cfg(test)]
mod tests {
    use objloc_core::fixtures::object_set as set;

    use super::*;

    #[test]
    fn the_window_fuses_what_its_scans_saw_into_the_latest_frame() {
        let mut map = LocalMap::new(30.0);
        // A pole 10 m ahead of the first scan, passed at 1 m per scan; a
        // person seen every time; a clutter object seen once.
        for i in 0..5 {
            let x = i as f32;
            let mut objects = vec![([10.0 - x, 2.0, 0.5], "pole"), ([5.0, -3.0, 0.8], "person")];
            if i == 2 {
                objects.push(([3.0, 3.0, 0.2], "trunk"));
            }
            map.add(&set(&objects), Pose::translation(f64::from(x), 0.0, 0.0));
        }
        let q = map.query();
        assert_eq!(q.len(), 1, "{:?}", q.objects);
        let p = q.objects[0].position_m;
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
