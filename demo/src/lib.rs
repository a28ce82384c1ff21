//! The bundled demo map: real KITTI 00 object sets (two drives through the
//! same blocks, see `tests/fixtures/demo/`), geo-referenced at
//! [`DEMO_ORIGIN`] in Karlsruhe. The map holds the first drive (one keyframe
//! per 2 m); the queries are second-drive frames, ~2900 frames later, so no
//! query — nor any frame within 50 of one — is in the map.
//!
//! Poses go to ENU with [`objloc_core::io::kitti_enu_from_lidar`] (frame 0's
//! forward taken as north).

use std::collections::HashMap;

use objloc_core::codec::{encode, Codec};
use objloc_core::io::{kitti_enu_from_lidar, pose_from_row_major};
use objloc_core::{Class, Object, ObjectSet, Pose};

use objloc_core::degrade::gaussian;
use objloc_core::geo::Enu;
use objloc_core::keyframe::KeyframeUpload;

/// WGS84 of the demo map's origin (KITTI 00, frame 0), degrees: a documented
/// stand-in near the KITTI recording area in Karlsruhe (the raw OXTS fix is
/// not part of the odometry benchmark).
pub const DEMO_ORIGIN: (f64, f64) = (49.011_25, 8.423_30);

/// The drive the demo map's keyframes name.
pub const DEMO_DRIVE: &str = "kitti00-demo";

const MAP_OBJECTS: &str = include_str!("../../tests/fixtures/demo/map_objects.csv");
const QUERY_OBJECTS: &str = include_str!("../../tests/fixtures/demo/query_objects.csv");
const POSES: &str = include_str!("../../tests/fixtures/demo/poses.txt");
const QUERIES: &str = include_str!("../../tests/fixtures/demo/queries.csv");
/// KITTI `Tr_00_02` (velodyne → cam0), 3×4 row-major.
const TR_00_02: [f64; 12] = [
    4.276_802_385_584e-04,
    -9.999_672_484_946e-01,
    -8.084_491_683_471e-03,
    -1.198_459_927_713e-02,
    -7.210_626_507_497e-03,
    8.081_198_471_645e-03,
    -9.999_413_164_504e-01,
    -5.403_984_729_748e-02,
    9.999_738_645_903e-01,
    4.859_485_810_390e-04,
    -7.206_933_692_422e-03,
    -2.921_968_648_686e-01,
];

/// One demo query: a second-drive frame with its refined ground truth.
#[derive(Debug, Clone)]
pub struct DemoQuery {
    /// KITTI frame.
    pub frame: u32,
    /// Its objects (LiDAR frame).
    pub objects: ObjectSet,
    /// True WGS84 of the LiDAR origin (KITTI poses; add noise for a GPS fix).
    pub lat: f64,
    /// True WGS84 of the LiDAR origin.
    pub lon: f64,
    /// First-drive frame of its refined revisit pair.
    pub pair_frame: u32,
    /// Ground truth: the refined transform mapping the query's LiDAR points into `pair_frame`'s.
    pub t_pair_from_query: Pose,
}

/// The demo data, parsed.
pub struct Demo {
    poses: HashMap<u32, Pose>,
    /// Map keyframes (frame, objects).
    pub map: Vec<(u32, ObjectSet)>,
    /// Queries.
    pub queries: Vec<DemoQuery>,
}

fn parse_objects(text: &str) -> Vec<(u32, ObjectSet)> {
    let mut out: Vec<(u32, ObjectSet)> = Vec::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let frame: u32 = f[0].parse().expect("bundled demo data");
        let p = [f[1], f[2], f[3]].map(|v| v.parse::<f32>().expect("bundled demo data"));
        let class = Class::from_raw_label(f[5].parse().expect("bundled demo data")).expect("bundled demo data");
        match out.last_mut() {
            Some((fr, set)) if *fr == frame => set.objects.push(Object { position_m: p, class }),
            _ => out.push((frame, ObjectSet::new(vec![Object { position_m: p, class }]))),
        }
    }
    out
}

impl Demo {
    /// Parses the bundled files (compiled into the binary).
    pub fn load() -> Demo {
        let tr = pose_from_row_major(&TR_00_02).expect("Tr is a rotation");
        let poses = POSES
            .lines()
            .map(|l| {
                let v: Vec<f64> = l.split_whitespace().map(|t| t.parse().expect("bundled demo data")).collect();
                (v[0] as u32, kitti_enu_from_lidar(&pose_from_row_major(&v[1..]).expect("bundled demo data"), &tr))
            })
            .collect();
        let query_sets: HashMap<u32, ObjectSet> = parse_objects(QUERY_OBJECTS).into_iter().collect();
        let origin = Enu { lat0: DEMO_ORIGIN.0, lon0: DEMO_ORIGIN.1 };
        let mut demo = Demo { poses, map: parse_objects(MAP_OBJECTS), queries: Vec::new() };
        for line in QUERIES.lines().skip(1) {
            let f: Vec<&str> = line.split(',').collect();
            let (src, que): (u32, u32) = (f[0].parse().expect("demo"), f[1].parse().expect("demo"));
            let v: Vec<f64> = f[3].split_whitespace().map(|t| t.parse().expect("demo")).collect();
            let t_src_from_que = pose_from_row_major(&v).expect("demo");
            let p = demo.poses[&src].translation.vector;
            let (lat, lon) = origin.to_geodetic(p.x, p.y);
            demo.queries.push(DemoQuery {
                frame: src,
                objects: query_sets[&src].clone(),
                lat,
                lon,
                pair_frame: que,
                t_pair_from_query: t_src_from_que.inverse(),
            });
        }
        demo
    }

    /// Pose of frame `f`'s LiDAR in the demo ENU frame (KITTI poses).
    pub fn t_enu_from_lidar(&self, f: u32) -> Option<&Pose> {
        self.poses.get(&f)
    }

    /// The map keyframes as an upload (one drive, [`DEMO_DRIVE`]).
    pub fn keyframes(&self) -> Vec<KeyframeUpload> {
        let origin = Enu { lat0: DEMO_ORIGIN.0, lon0: DEMO_ORIGIN.1 };
        self.map
            .iter()
            .map(|(frame, set)| {
                // The demo's objects come from the shared data (GOSMatch's
                // clustering), not from `objloc extract`: no fingerprint.
                let objects = encode(set, Codec::Wire13).expect("bundled demo data encodes");
                KeyframeUpload::at_pose(DEMO_DRIVE, u64::from(*frame), objects, &self.poses[frame], &origin)
            })
            .collect()
    }

    /// The GPS fix `objloc demo` (and the bag `objloc bag --demo` writes)
    /// gives query `index`: its true position moved by N(0, σ²) east and
    /// north, drawn from stream `index` of `seed` (the same fix whatever
    /// else is drawn).
    pub fn noisy_fix(&self, index: usize, sigma_m: f64, seed: u64) -> (f64, f64) {
        use rand::SeedableRng;
        let q = &self.queries[index];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(index as u64);
        let here = Enu { lat0: q.lat, lon0: q.lon };
        here.to_geodetic(sigma_m * gaussian(&mut rng), sigma_m * gaussian(&mut rng))
    }

    /// Ground truth of `query` in the demo ENU frame: the refined pair
    /// transform on the first-drive frame it pairs with (the map's frame).
    pub fn t_enu_from_query(&self, query: &DemoQuery) -> Option<Pose> {
        Some(self.poses.get(&query.pair_frame)? * query.t_pair_from_query)
    }

    /// Ground truth of `query` in keyframe `keyframe`'s LiDAR frame: the refined
    /// pair transform, carried to the matched keyframe along the first drive
    /// with the KITTI poses (accurate over a few frames).
    pub fn t_keyframe_from_query(&self, query: &DemoQuery, keyframe: u32) -> Option<Pose> {
        let k = self.poses.get(&keyframe)?;
        let pair = self.poses.get(&query.pair_frame)?;
        Some(k.inverse() * pair * query.t_pair_from_query)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_queries_are_far_from_map_frames() {
        let d = Demo::load();
        assert!(d.map.len() > 200 && d.queries.len() > 50);
        for q in &d.queries {
            assert!(d.map.iter().all(|(f, _)| f.abs_diff(q.frame) > 50), "query {} too close to a map frame", q.frame);
        }
    }
}
