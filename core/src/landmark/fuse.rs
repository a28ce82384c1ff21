//! Fusing one pass (a drive, or one upload of it) into a landmark map.
//!
//! Within the pass, each observation (an object centroid moved into the map
//! frame by its frame's pose) joins the nearest same-class track whose mean
//! lies within the class's association radius, or starts a track; a track
//! takes at most one observation per frame. Tracks seen in fewer than
//! `min_observations` frames are transient (a passing car, a one-frame
//! clustering artefact) and dropped. The rest merge into the nearest
//! same-class landmark within the radius, or become landmarks. A landmark
//! the pass came within `view_range_m` of without seeing it is missed; after
//! `max_misses` such passes in a row it is removed.

use std::collections::HashMap;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::{Landmark, ViewpointModel};
use crate::class::{Class, Permanence};
use crate::object::{ObjectSet, Pose};
use crate::registration::CentroidNoise;

/// Parameters of [`fuse_pass`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusionParams {
    /// Frames of a pass that must see a track for it to be kept.
    pub min_observations: u32,
    /// A class's association radius is this × its centroid σ…
    pub radius_per_sigma: f64,
    /// …clamped to [`min_radius_m`, `max_radius_m`], metres.
    pub min_radius_m: f64,
    /// See `min_radius_m`.
    pub max_radius_m: f64,
    /// Observations farther than this from their sensor are not fused,
    /// metres (sparse, partial clusters).
    pub max_range_m: f64,
    /// A pass whose sensor came this close (horizontally) to a landmark and
    /// did not see it missed it, metres.
    pub view_range_m: f64,
    /// Consecutive misses after which a landmark is removed.
    pub max_misses: u32,
    /// The served map keeps at most `serve_per_cell` landmarks in each
    /// `serve_cell_m` square (of the tile's frame): what lasts first (the
    /// class's [`Permanence`], a convention: a parked car is gone by the
    /// time the map is used, a pole is not — issue 30), then the most
    /// observed (what the mapping drives saw most, a query most likely
    /// sees), then the most viewpoint-stable: a budget of bytes per area, so
    /// a street lined with parked cars costs no more than one with poles.
    /// (On the dev map of kitti00 the budget is binding: observations first
    /// served 152 of its 190 poles and trunks, lasting first serves all
    /// 190; README "A world that changes" has what it did to each scenario.
    /// 25 m / 12 sits inside a plateau: every budget from 20 m / 10 to
    /// 30 m / 18 localised all on-map queries of the dev drive's map and
    /// ≥ 99.1 % the other way round, when the decision was by count; README.)
    pub serve_cell_m: f64,
    /// See `serve_cell_m`.
    pub serve_per_cell: usize,
    /// Centroid σ per class (the association radius scales with it).
    pub noise: CentroidNoise,
    /// Where a vehicle's centre lies from its visible side's centroid: what
    /// fusion associates and stores, and what the server moves a query's
    /// objects to before registering them against the map.
    pub viewpoint: ViewpointModel,
}

impl Default for FusionParams {
    fn default() -> Self {
        FusionParams {
            min_observations: 3,
            radius_per_sigma: 2.5,
            min_radius_m: 0.5,
            max_radius_m: 2.0,
            max_range_m: 30.0,
            view_range_m: 20.0,
            max_misses: 2,
            serve_cell_m: 25.0,
            serve_per_cell: 12,
            noise: CentroidNoise::default(),
            viewpoint: ViewpointModel::default(),
        }
    }
}

impl FusionParams {
    /// Association radius of `class`, metres.
    pub fn radius_m(&self, class: Class) -> f64 {
        (self.radius_per_sigma * self.noise.sigma_m(class)).clamp(self.min_radius_m, self.max_radius_m)
    }

    /// Sanity checks.
    ///
    /// # Errors
    /// The first parameter out of range, named.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if self.min_observations == 0 || self.max_misses == 0 || self.serve_per_cell == 0 {
            return Err("fusion.min_observations, max_misses and serve_per_cell must be ≥ 1".into());
        }
        if ![
            self.radius_per_sigma,
            self.min_radius_m,
            self.max_radius_m,
            self.max_range_m,
            self.view_range_m,
            self.serve_cell_m,
        ]
        .into_iter()
        .all(positive)
            || self.min_radius_m > self.max_radius_m
        {
            return Err("fusion radii and ranges must be finite, > 0, min_radius_m ≤ max_radius_m".into());
        }
        self.noise.validate()?;
        self.viewpoint.validate()
    }
}

/// Which of a tile's landmarks (positions in the tile's frame) the map
/// serves: those [`Landmark::served`], at most `serve_per_cell` per cell,
/// lasting ones first (see [`FusionParams::serve_cell_m`]).
pub fn served_mask(landmarks: &[Landmark], params: &FusionParams) -> Vec<bool> {
    let cell = |l: &Landmark| {
        ((l.position.x / params.serve_cell_m).floor() as i64, (l.position.y / params.serve_cell_m).floor() as i64)
    };
    let mut order: Vec<usize> = (0..landmarks.len()).filter(|&i| landmarks[i].served()).collect();
    order.sort_by(|&a, &b| {
        let (la, lb) = (&landmarks[a], &landmarks[b]);
        let sigma = |l: &Landmark| l.sigma_m(params.noise.sigma_m(l.class));
        let lasting = |l: &Landmark| l.class.permanence() == Permanence::Lasting;
        lasting(lb)
            .cmp(&lasting(la))
            .then(lb.observations.cmp(&la.observations))
            .then(sigma(la).total_cmp(&sigma(lb)))
            .then(lb.passes.cmp(&la.passes))
            .then(a.cmp(&b))
    });
    let mut per_cell: HashMap<(i64, i64), usize> = HashMap::new();
    let mut mask = vec![false; landmarks.len()];
    for i in order {
        let n = per_cell.entry(cell(&landmarks[i])).or_default();
        if *n < params.serve_per_cell {
            *n += 1;
            mask[i] = true;
        }
    }
    mask
}

/// One frame of a pass: its objects and its pose in the map frame.
#[derive(Debug, Clone, Copy)]
pub struct PosedFrame<'a> {
    /// Maps the frame's LiDAR points into the map frame.
    pub t_map_from_frame: Pose,
    /// The frame's objects.
    pub objects: &'a ObjectSet,
}

/// What one pass did to the map.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FusionReport {
    /// Observations fused (within `max_range_m`).
    pub observations: usize,
    /// Tracks the pass formed.
    pub tracks: usize,
    /// Tracks dropped as transient (fewer than `min_observations` frames).
    pub transient: usize,
    /// Tracks merged into an existing landmark.
    pub merged: usize,
    /// Tracks that became new landmarks.
    pub added: usize,
    /// Landmarks in view that the pass did not see.
    pub missed: usize,
    /// Landmarks removed after `max_misses` misses.
    pub removed: usize,
}

impl FusionReport {
    /// Two passes' reports together.
    pub fn plus(&self, o: &FusionReport) -> FusionReport {
        FusionReport {
            observations: self.observations + o.observations,
            tracks: self.tracks + o.tracks,
            transient: self.transient + o.transient,
            merged: self.merged + o.merged,
            added: self.added + o.added,
            missed: self.missed + o.missed,
            removed: self.removed + o.removed,
        }
    }
}

/// A within-pass track: running sums of its observations.
struct Track {
    class: Class,
    sum: Vector3<f64>,
    sum_sq: f64,
    n: u32,
    last_frame: usize,
    cell: (i64, i64),
}

impl Track {
    fn mean(&self) -> Point3<f64> {
        Point3::from(self.sum / f64::from(self.n))
    }

    fn spread_m(&self) -> f64 {
        let m = self.sum / f64::from(self.n);
        (self.sum_sq / f64::from(self.n) - m.norm_squared()).max(0.0).sqrt()
    }
}

/// Fuses one pass into `landmarks` (pass number `pass`, increasing over a
/// map's life); frames in the order they were driven.
pub fn fuse_pass(
    landmarks: &mut Vec<Landmark>,
    frames: &[PosedFrame],
    pass: u32,
    params: &FusionParams,
) -> FusionReport {
    let mut report = FusionReport::default();
    let tracks = tracks_of(frames, params, &mut report);
    report.tracks = tracks.len();
    let mut seen = vec![false; landmarks.len()];
    let mut kept: Vec<&Track> = tracks.iter().filter(|t| t.n >= params.min_observations).collect();
    report.transient = tracks.len() - kept.len();
    // Best-supported tracks claim their landmark first.
    kept.sort_by_key(|t| std::cmp::Reverse(t.n));
    for t in kept {
        let mean = t.mean();
        let radius = params.radius_m(t.class);
        let nearest = landmarks
            .iter()
            .enumerate()
            .filter(|(i, l)| !seen[*i] && l.class == t.class)
            .map(|(i, l)| (i, (l.position - mean).norm()))
            .filter(|(_, d)| *d <= radius)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match nearest {
            Some((i, _)) => {
                merge(&mut landmarks[i], t, pass);
                seen[i] = true;
                report.merged += 1;
            }
            None => {
                landmarks.push(Landmark {
                    class: t.class,
                    position: mean,
                    spread_m: t.spread_m(),
                    observations: t.n,
                    passes: 1,
                    misses: 0,
                    first_seen: pass,
                    last_seen: pass,
                });
                seen.push(true);
                report.added += 1;
            }
        }
    }
    let sensors: Vec<(f64, f64)> = frames
        .iter()
        .map(|f| (f.t_map_from_frame.translation.vector.x, f.t_map_from_frame.translation.vector.y))
        .collect();
    let in_view =
        |l: &Landmark| sensors.iter().any(|&(x, y)| (l.position.x - x).hypot(l.position.y - y) <= params.view_range_m);
    let mut keep = Vec::with_capacity(landmarks.len());
    for (l, seen) in landmarks.drain(..).zip(seen) {
        let mut l = l;
        if !seen && in_view(&l) {
            l.misses += 1;
            report.missed += 1;
        }
        if l.misses >= params.max_misses {
            report.removed += 1;
        } else {
            keep.push(l);
        }
    }
    *landmarks = keep;
    report
}

/// The pass's tracks (see the module comment).
fn tracks_of(frames: &[PosedFrame], params: &FusionParams, report: &mut FusionReport) -> Vec<Track> {
    let cell_m = params.max_radius_m;
    let cell_of = |p: &Point3<f64>| ((p.x / cell_m).floor() as i64, (p.y / cell_m).floor() as i64);
    let mut tracks: Vec<Track> = Vec::new();
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (f, frame) in frames.iter().enumerate() {
        for o in &frame.objects.objects {
            if o.point().coords.xy().norm() > params.max_range_m {
                continue;
            }
            let local = params.viewpoint.centre(o).point();
            report.observations += 1;
            let p = frame.t_map_from_frame * local;
            let radius = params.radius_m(o.class);
            let (cx, cy) = cell_of(&p);
            let mut best: Option<(usize, f64)> = None;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for &i in grid.get(&(cx + dx, cy + dy)).into_iter().flatten() {
                        let t = &tracks[i];
                        if t.class != o.class || t.last_frame == f + 1 {
                            continue;
                        }
                        let d = (t.mean() - p).norm();
                        if d <= radius && best.is_none_or(|(_, b)| d < b) {
                            best = Some((i, d));
                        }
                    }
                }
            }
            let i = match best {
                Some((i, _)) => i,
                None => {
                    tracks.push(Track {
                        class: o.class,
                        sum: Vector3::zeros(),
                        sum_sq: 0.0,
                        n: 0,
                        last_frame: 0,
                        cell: (cx, cy),
                    });
                    grid.entry((cx, cy)).or_default().push(tracks.len() - 1);
                    tracks.len() - 1
                }
            };
            let t = &mut tracks[i];
            t.sum += p.coords;
            t.sum_sq += p.coords.norm_squared();
            t.n += 1;
            t.last_frame = f + 1;
            // The mean moves as observations join: keep the track in the
            // cell of its mean so the 3×3 neighbourhood still finds it.
            let now = cell_of(&t.mean());
            if now != t.cell {
                let old = t.cell;
                t.cell = now;
                if let Some(v) = grid.get_mut(&old) {
                    v.retain(|&j| j != i);
                }
                grid.entry(now).or_default().push(i);
            }
        }
    }
    tracks
}

/// Merges a pass's track into a landmark: pooled mean and spread.
fn merge(l: &mut Landmark, t: &Track, pass: u32) {
    let (n1, n2) = (f64::from(l.observations.max(1)), f64::from(t.n));
    let m2 = t.mean();
    let mean = Point3::from((l.position.coords * n1 + m2.coords * n2) / (n1 + n2));
    let var = (n1 * (l.spread_m.powi(2) + (l.position - mean).norm_squared())
        + n2 * (t.spread_m().powi(2) + (m2 - mean).norm_squared()))
        / (n1 + n2);
    l.position = mean;
    l.spread_m = var.sqrt();
    l.observations = l.observations.saturating_add(t.n);
    l.passes += 1;
    l.misses = 0;
    l.last_seen = pass;
}

#[cfg(test)]
mod tests {
    use nalgebra::Translation3;

    use super::*;
    use crate::object::Object;

    fn pole() -> Class {
        Class::from_id(80).unwrap()
    }
    fn car() -> Class {
        Class::from_id(10).unwrap()
    }

    /// A vehicle driving along x past fixed objects (`world`) and, in
    /// `transient_frames`, a car at (5, 3).
    fn drive(world: &[(f64, f64, Class)], frames: usize, transient_frames: usize) -> Vec<(Pose, ObjectSet)> {
        (0..frames)
            .map(|f| {
                let x = f as f64;
                let mut objects: Vec<Object> = world
                    .iter()
                    .map(|&(wx, wy, class)| Object { position_m: [(wx - x) as f32, wy as f32, 0.5], class })
                    .collect();
                if f < transient_frames {
                    objects.push(Object { position_m: [(5.0 - x) as f32, 3.0, 0.5], class: car() });
                }
                (Pose::from_parts(Translation3::new(x, 0.0, 0.0), Default::default()), ObjectSet::new(objects))
            })
            .collect()
    }

    fn posed(d: &[(Pose, ObjectSet)]) -> Vec<PosedFrame<'_>> {
        d.iter().map(|(p, o)| PosedFrame { t_map_from_frame: *p, objects: o }).collect()
    }

    #[test]
    fn repeated_observations_become_one_landmark_and_transients_are_dropped() {
        let world = [(4.0, 2.0, pole()), (8.0, -3.0, pole()), (6.0, 5.0, car())];
        let d = drive(&world, 10, 2);
        let mut map = Vec::new();
        let r = fuse_pass(&mut map, &posed(&d), 1, &FusionParams::default());
        assert_eq!(map.len(), 3, "{r:?}");
        assert_eq!(r.transient, 1, "the car seen in 2 frames is transient: {r:?}");
        let p = map.iter().find(|l| l.class == pole() && l.position.y > 0.0).unwrap();
        assert!((p.position - Point3::new(4.0, 2.0, 0.5)).norm() < 1e-6 && p.observations == 10);
    }

    #[test]
    fn a_second_pass_merges_and_a_missing_landmark_decays() {
        let world = [(4.0, 2.0, pole()), (8.0, -3.0, pole()), (6.0, 5.0, car())];
        let params = FusionParams::default();
        let mut map = Vec::new();
        fuse_pass(&mut map, &posed(&drive(&world, 10, 0)), 1, &params);
        // The car has left: two later passes see only the poles.
        let later = drive(&world[..2], 10, 0);
        let r = fuse_pass(&mut map, &posed(&later), 2, &params);
        assert_eq!((r.merged, r.added, r.missed, r.removed), (2, 0, 1, 0), "{r:?}");
        let car_l = map.iter().find(|l| l.class == car()).unwrap();
        assert!(!car_l.served(), "missed by as many passes as saw it");
        assert!(map.iter().filter(|l| l.class == pole()).all(|l| l.passes == 2 && l.served()));
        let r = fuse_pass(&mut map, &posed(&later), 3, &params);
        assert_eq!(r.removed, 1);
        assert_eq!(map.len(), 2);
    }

    #[test]
    fn a_full_cell_serves_what_lasts_before_what_was_seen_most() {
        let params = FusionParams::default();
        let landmark = |x: f64, class: Class, observations: u32| Landmark {
            class,
            position: Point3::new(x, 1.0, 0.5),
            spread_m: 0.1,
            observations,
            passes: 1,
            misses: 0,
            first_seen: 1,
            last_seen: 1,
        };
        // One 25 m cell: a row of cars seen in many frames, three poles seen in few.
        let mut ls: Vec<Landmark> = (0..params.serve_per_cell).map(|i| landmark(i as f64 * 2.0, car(), 20)).collect();
        ls.extend((0..3).map(|i| landmark(1.0 + i as f64 * 2.0, pole(), 3)));
        let mask = served_mask(&ls, &params);
        assert_eq!(mask.iter().filter(|&&m| m).count(), params.serve_per_cell);
        assert!(ls.iter().zip(&mask).filter(|(l, _)| l.class == pole()).all(|(_, &m)| m), "every pole served");
        let cars = ls.iter().zip(&mask).filter(|(l, &m)| m && l.class == car()).count();
        assert_eq!(cars, params.serve_per_cell - 3, "the cars fill what is left");
        // Another cell has room for all of its landmarks.
        let far = [landmark(100.0, car(), 2), landmark(102.0, pole(), 2)];
        assert!(served_mask(&far, &params).iter().all(|&m| m));
    }
}
