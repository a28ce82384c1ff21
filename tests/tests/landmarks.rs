//! Landmark maps end to end, on a real server over loopback and real KITTI
//! 00 data (tests/fixtures/objects/kitti00: the first drive's frames as the
//! mapping drive, the second drive's as vehicles): fusion on upload,
//! idempotence, transient removal, regions across tile borders, on-map
//! localisation over gRPC and HTTP, off-map refusal.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{with_token, Server, TOKEN};
use nalgebra::Point3;
use objloc_client::{keyframe_message, LocalMap, ObjlocClient};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_core::geo::{Enu, TileKey};
use objloc_core::io::{pose_from_row_major, read_poses_csv, Dataset};
use objloc_core::keyframe::KeyframeUpload;
use objloc_core::metrics::pose_error;
use objloc_core::world_change::WorldChange;
use objloc_core::{Class, Object, ObjectSet, Pose};
use objloc_proto::v1 as pb;
use objloc_server::settings::MapKind;

/// Where the fixture's world frame sits (any point works).
const ORIGIN: Enu = Enu { lat0: 49.011, lon0: 8.4237 };
const MAP_FRAMES: std::ops::RangeInclusive<u32> = 628..=1424;
const QUERY_FRAMES: std::ops::RangeInclusive<u32> = 3578..=4396;

struct Fixture {
    frames: BTreeMap<u32, ObjectSet>,
    poses: BTreeMap<u32, Pose>,
}

impl Fixture {
    fn load() -> Fixture {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/objects/kitti00");
        Fixture {
            frames: Dataset::read_all_frames(&dir).unwrap(),
            poses: read_poses_csv(&dir.join("poses.csv")).unwrap(),
        }
    }

    fn map_frames(&self) -> Vec<u32> {
        self.frames.keys().copied().filter(|f| MAP_FRAMES.contains(f) && self.poses.contains_key(f)).collect()
    }

    /// Horizontal distance from frame `f`'s position to the nearest map frame's.
    fn distance_to_map(&self, f: u32) -> f64 {
        let p = self.poses[&f].translation.vector;
        self.map_frames()
            .iter()
            .map(|m| {
                let q = self.poses[m].translation.vector;
                (p.x - q.x).hypot(p.y - q.y)
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// Horizontal distance from frame `f`'s position to the mapping drive's
    /// first and last frames (its ends), the nearer.
    fn distance_to_map_ends(&self, f: u32) -> f64 {
        let p = self.poses[&f].translation.vector;
        let frames = self.map_frames();
        [frames[0], frames[frames.len() - 1]]
            .iter()
            .map(|m| {
                let q = self.poses[m].translation.vector;
                (p.x - q.x).hypot(p.y - q.y)
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// A map frame as an upload keyframe of drive [`drive_name`]`(id_offset)`
    /// (id = frame + `id_offset`, so one drive can be uploaded as another),
    /// with `extra` objects added.
    fn keyframe(&self, f: u32, id_offset: u64, extra: &[Object]) -> KeyframeUpload {
        let mut set = self.frames[&f].clone();
        set.objects.extend_from_slice(extra);
        let objects = encode(&set, Codec::Wire13).unwrap();
        KeyframeUpload::at_pose(&drive_name(id_offset), u64::from(f) + id_offset, objects, &self.poses[&f], &ORIGIN)
    }

    /// The mapping drive (every map frame) as an upload.
    fn drive(&self) -> Vec<KeyframeUpload> {
        self.map_frames().iter().map(|&f| self.keyframe(f, 0, &[])).collect()
    }

    /// The HTTP JSON localisation body of frame `f` with fix `fix` (σ 3 m).
    fn json_query(&self, f: u32, fix: &pb::GpsFix) -> serde_json::Value {
        objloc_core::io::http_json::localize_body(&self.frames[&f], fix.lat, fix.lon, 3.0)
    }

    /// The vehicle's fix: its true position moved by (de, dn) metres.
    fn fix(&self, f: u32, de: f64, dn: f64) -> pb::GpsFix {
        let p = self.poses[&f].translation.vector;
        let (lat, lon) = ORIGIN.to_geodetic(p.x + de, p.y + dn);
        pb::GpsFix { lat, lon, accuracy_m: Some(3.0), heading_deg: None }
    }

    /// Planar error of an answer (tile frame) against frame `f`'s truth: (m, yaw °).
    fn error(&self, f: u32, t_tile_from_vehicle: &[f64], tile: &str) -> (f64, f64) {
        let t = pose_from_row_major(t_tile_from_vehicle).unwrap();
        let tile = TileKey::parse(tile).unwrap();
        let err = pose_error(&tile.enu().moved_pose(&t, &ORIGIN), &self.poses[&f]);
        (err.rte_planar_m, err.rre_yaw_deg)
    }
}

/// The fixture's drive of keyframes `id_offset` above their frames.
fn drive_name(id_offset: u64) -> String {
    format!("fixture-{id_offset}")
}

/// Uploads keyframes as one gRPC stream of 100-keyframe messages; the last
/// ends their drives (a landmark map fuses each then).
async fn upload(s: &Server, keyframes: &[KeyframeUpload]) -> pb::UploadResponse {
    let mut chunks: Vec<pb::UploadRequest> = keyframes
        .chunks(100)
        .map(|c| pb::UploadRequest { keyframes: c.iter().map(keyframe_message).collect(), ..Default::default() })
        .collect();
    let mut drives: Vec<String> = keyframes.iter().map(|k| k.drive.clone()).collect();
    drives.dedup();
    if let Some(last) = chunks.last_mut() {
        last.close_drives = drives;
    }
    s.admin().await.upload_keyframes(with_token(futures::stream::iter(chunks), TOKEN)).await.unwrap().into_inner()
}

async fn stats(s: &Server) -> pb::StatsResponse {
    s.admin().await.stats(pb::StatsRequest {}).await.unwrap().into_inner()
}

/// A landmark server with the mapping drive uploaded (its folder kept with it).
async fn mapped_server(fx: &Fixture) -> (tempfile::TempDir, Server) {
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path()).await;
    upload(&s, &fx.drive()).await;
    (dir, s)
}

/// `POST /v1/localize` with a JSON body; the answer and its
/// `t_tile_from_vehicle` (empty when not localised).
async fn post_localize(s: &Server, body: &serde_json::Value) -> (serde_json::Value, Vec<f64>) {
    let r: serde_json::Value =
        reqwest::Client::new().post(s.url("/v1/localize")).json(body).send().await.unwrap().json().await.unwrap();
    let t = objloc_core::io::http_json::answer_pose(&r)
        .map_or(Vec::new(), |p| objloc_core::io::pose_to_row_major(&p).to_vec());
    (r, t)
}

async fn landmark_server(dir: &Path) -> Server {
    Server::start(dir, |st| st.map_kind = Some(MapKind::Landmarks)).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_is_fused_into_landmarks_and_uploading_it_again_changes_nothing() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path()).await;
    let drive = fx.drive();
    let first = upload(&s, &drive).await;
    assert_eq!(first.stored as usize, drive.len());
    let st = stats(&s).await;
    assert_eq!((st.map_kind.as_str(), st.keyframes), ("landmarks", 0), "{st:?}");
    // ~10 000 observations of the first drive become a few hundred landmarks.
    let observations: usize = fx.map_frames().iter().map(|f| fx.frames[f].len()).sum();
    assert!(st.landmarks > 200 && (st.landmarks as usize) < observations / 10, "{} landmarks", st.landmarks);
    assert!((0.5..0.7).contains(&st.mapped_km), "mapped {} km", st.mapped_km);
    assert!(st.map_bytes_per_km > 0.0 && st.map_bytes_per_km < 20_000.0, "{} B/km", st.map_bytes_per_km);
    let tiles: serde_json::Value = reqwest::get(s.url("/v1/tiles")).await.unwrap().json().await.unwrap();
    let listed: u64 = tiles["tiles"].as_array().unwrap().iter().map(|t| t["landmarks"].as_u64().unwrap()).sum();
    assert_eq!(listed, st.landmarks);
    let ready: serde_json::Value = reqwest::get(s.url("/readyz")).await.unwrap().json().await.unwrap();
    assert_eq!(ready["map_kind"], "landmarks");

    let again = upload(&s, &drive).await;
    assert_eq!((again.stored, again.unchanged as usize), (0, drive.len()));
    let after = stats(&s).await;
    assert_eq!(after, st, "a re-upload of a fused drive changes nothing");
    let ready_after: serde_json::Value = reqwest::get(s.url("/readyz")).await.unwrap().json().await.unwrap();
    assert_eq!(ready_after["map_version"], ready["map_version"]);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_car_seen_twice_is_transient_and_one_gone_from_later_drives_decays() {
    let fx = Fixture::load();
    let frames = fx.map_frames();
    // Two extra cars at fixed places of the world, in the vehicle frame of
    // each frame that sees them: one in 2 frames (passing by), one parked
    // through 12 frames of the first drive only.
    let car = Class::from_id(10).unwrap();
    let in_frame = |f: u32, world: Point3<f64>| {
        let p = fx.poses[&f].inverse() * world;
        Object { position_m: [p.x as f32, p.y as f32, p.z as f32], class: car }
    };
    let near = |i: usize, side: f64| {
        let t = fx.poses[&frames[i]].translation.vector;
        Point3::new(t.x + 0.3, t.y + side, t.z - 1.0)
    };
    let (passing, parked) = (near(100, 6.5), near(200, -7.5));
    let drive = |id_offset: u64, extras: bool| -> Vec<KeyframeUpload> {
        frames
            .iter()
            .enumerate()
            .map(|(i, &f)| {
                let mut extra = Vec::new();
                if extras && (100..102).contains(&i) {
                    extra.push(in_frame(f, passing));
                }
                if extras && (195..207).contains(&i) {
                    extra.push(in_frame(f, parked));
                }
                fx.keyframe(f, id_offset, &extra)
            })
            .collect()
    };
    let plain_dir = tempfile::tempdir().unwrap();
    let plain = landmark_server(plain_dir.path()).await;
    upload(&plain, &drive(0, false)).await;
    let base = stats(&plain).await.landmarks;
    plain.stop().await;

    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path()).await;
    upload(&s, &drive(0, true)).await;
    let one = stats(&s).await;
    assert_eq!(one.landmarks, base + 1, "the parked car is a landmark, the passing one is not");
    // Another drive (other ids) without the parked car: missed once, it is
    // no longer served; missed again, it is removed from the bookkeeping too.
    upload(&s, &drive(1_000_000, false)).await;
    let two = stats(&s).await;
    assert_eq!(two.landmarks, base, "missed by as many drives as saw it: not served");
    upload(&s, &drive(2_000_000, false)).await;
    let three = stats(&s).await;
    assert_eq!(three.landmarks, base);
    // The third drive adds its fused blocks (one per 256 ids, key: name
    // length, name, id / 256 8 B, pass 4 B; 9 B per keyframe: its id's low
    // byte and content hash), its positions by tile (key: tile 9 B, pass 4 B;
    // 8 B per keyframe) and its drive record (name, 25 B), and takes one
    // landmark's bookkeeping away.
    let third = drive(2_000_000, false);
    let name = drive_name(2_000_000).len() as u64;
    let blocks = third.iter().map(|k| k.id / 256).collect::<std::collections::BTreeSet<_>>().len() as u64;
    let tiles = third.iter().map(|k| TileKey::of(k.lat, k.lon)).collect::<std::collections::BTreeSet<_>>().len() as u64;
    let added = blocks * (1 + name + 8 + 4) + tiles * (9 + 4) + (frames.len() as u64) * (9 + 8) + name + 25;
    let removed = two.bookkeeping_bytes + added - three.bookkeeping_bytes;
    assert_eq!(removed, objloc_core::landmark::BOOK_BYTES as u64, "exactly one landmark's bookkeeping went");
    assert!((0.5..0.7).contains(&three.mapped_km), "three drives of one road are one road: {} km", three.mapped_km);
    s.stop().await;
}

/// On-map (within 5 m of the mapping drive) and off-map (> 30 m) query frames.
fn queries(fx: &Fixture) -> (Vec<u32>, Vec<u32>) {
    let (mut on, mut off) = (Vec::new(), Vec::new());
    for &f in fx.frames.keys().filter(|f| QUERY_FRAMES.contains(f) && fx.poses.contains_key(f)) {
        match fx.distance_to_map(f) {
            d if d <= 5.0 => on.push(f),
            d if d > 30.0 => off.push(f),
            _ => {}
        }
    }
    (on, off)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vehicles_localise_on_the_mapped_road_over_grpc_and_http_and_not_off_it() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path()).await;
    upload(&s, &fx.drive()).await;
    let (on, off) = queries(&fx);
    assert!(on.len() > 100 && off.len() > 100, "{} on, {} off", on.len(), off.len());
    let mut client =
        ObjlocClient::connect(&format!("http://{}", s.grpc), std::time::Duration::from_secs(5)).await.unwrap();
    let http = reqwest::Client::new();
    let codec = Codec::Compact(CompactParams::query());
    // Every 10th on-map frame, the fix 2–3 m off (σ 3 m), alternately over
    // gRPC (compact set) and HTTP (JSON objects).
    let picked: Vec<u32> = on.iter().copied().step_by(10).collect();
    let mut good = 0;
    for (i, &f) in picked.iter().enumerate() {
        let fix = fx.fix(f, 2.0, if i % 2 == 0 { 1.5 } else { -1.5 });
        let (t, tile, localised) = if i % 2 == 0 {
            let req = ObjlocClient::localize_request(&fx.frames[&f], codec, fix, format!("q{f}")).unwrap();
            let r = client.localize(req).await.unwrap().response;
            (r.t_tile_from_vehicle, r.tile, r.status == pb::localize_response::Status::Localised as i32)
        } else {
            let r: serde_json::Value = http
                .post(s.url("/v1/localize"))
                .json(&fx.json_query(f, &fix))
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            assert!(r["region"]["landmarks"].as_u64().unwrap() > 20, "{r}");
            assert!(r["keyframe"].is_null(), "a landmark answer names no keyframe: {r}");
            let t: Vec<f64> = r["t_tile_from_vehicle"]
                .as_array()
                .map_or(Vec::new(), |a| a.iter().map(|v| v.as_f64().unwrap()).collect());
            (t, r["tile"].as_str().unwrap_or("").to_string(), r["status"] == "localised")
        };
        if localised {
            let (m, deg) = fx.error(f, &t, &tile);
            assert!(m < 2.0 && deg < 5.0, "frame {f}: a wrong answer, {m:.2} m {deg:.1}°");
            good += usize::from(m < 0.5 && deg < 5.0);
        }
    }
    // Measured 18 of 19 under NFA ≤ 1 (issue 23): frame 3580, at the map's
    // first frame, is refused (an alias inside the map competes); 17 of 19
    // since a row of parked cars is one piece of evidence (issue 30).
    assert!(good * 100 >= picked.len() * 85, "{good} of {} on-map queries within 0.5 m / 5°", picked.len());
    // Off the map: no pose (the region holds landmarks, none agree).
    for &f in off.iter().step_by(10) {
        let req =
            ObjlocClient::localize_request(&fx.frames[&f], codec, fx.fix(f, 0.0, 0.0), format!("off{f}")).unwrap();
        let r = client.localize(req).await.unwrap().response;
        assert_ne!(r.status, pb::localize_response::Status::Localised as i32, "off-map frame {f} localised");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_region_across_a_tile_border_reads_every_tile_it_touches() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    // One stage, its region the fix's own (a widened search would report a
    // wider region once the answer's tile is gone).
    let s = Server::start(dir.path(), |st| {
        st.map_kind = Some(MapKind::Landmarks);
        st.fix_widening_m = Vec::new();
    })
    .await;
    upload(&s, &fx.drive()).await;
    // The on-map query nearest a tile border.
    let (on, _) = queries(&fx);
    let border_distance = |f: u32| {
        let p = fx.poses[&f].translation.vector;
        let (lat, lon) = ORIGIN.to_geodetic(p.x, p.y);
        let home = TileKey::of(lat, lon);
        (1..60).find(|&r| TileKey::within(lat, lon, f64::from(r)).iter().any(|t| *t != home)).unwrap_or(60)
    };
    let f = *on.iter().min_by_key(|&&f| border_distance(f)).unwrap();
    assert!(border_distance(f) < 15, "frame {f} is {} m from a border", border_distance(f));
    let ask = || async {
        let body = fx.json_query(f, &fx.fix(f, 0.0, 0.0));
        let r: serde_json::Value =
            reqwest::Client::new().post(s.url("/v1/localize")).json(&body).send().await.unwrap().json().await.unwrap();
        r
    };
    let r = ask().await;
    assert_eq!(r["status"], "localised", "{r}");
    assert!(r["region"]["tiles"].as_u64().unwrap() >= 2, "{r}");
    let t: Vec<f64> = r["t_tile_from_vehicle"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let (m, deg) = fx.error(f, &t, r["tile"].as_str().unwrap());
    assert!(m < 0.5 && deg < 5.0, "{m:.2} m {deg:.1}°");
    // Without the answer's own tile the region shrinks by what that tile held.
    let before = r["region"]["landmarks"].as_u64().unwrap();
    let del = reqwest::Client::new()
        .delete(s.url(&format!("/v1/tiles/{}", r["tile"].as_str().unwrap())))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert!(del.status().is_success(), "{}", del.status());
    let r2 = ask().await;
    let after = r2["region"]["landmarks"].as_u64().unwrap();
    assert!(after < before && after > 0, "{before} → {after}: the other tile's landmarks stay in the region");
    s.stop().await;
}

/// A vehicle whose GNSS lies: it states 3 m and is `off_m` metres off (a
/// direction per frame). Every 8th on-map frame, alternately over gRPC
/// (compact set) and HTTP (JSON); returns (localised, right, flagged).
async fn lying_fixes(s: &Server, fx: &Fixture, off_m: f64) -> (usize, usize, usize, usize) {
    // Inside the map: a query within its sensor's range of the map's first
    // or last frame sees half a map, and an alias shifted into it can
    // outvote the truth (frame 3580, 4 m from the first map frame, with the
    // fix pointing at the alias: a limitation the closing note of issue 23
    // states).
    let (on, _) = queries(fx);
    let picked: Vec<u32> = on.iter().copied().filter(|&f| fx.distance_to_map_ends(f) > 50.0).step_by(8).collect();
    let mut client =
        ObjlocClient::connect(&format!("http://{}", s.grpc), std::time::Duration::from_secs(5)).await.unwrap();
    let codec = Codec::Compact(CompactParams::query());
    let (mut localised, mut right, mut flagged) = (0, 0, 0);
    for (i, &f) in picked.iter().enumerate() {
        let bearing = f64::from(f) * 2.399_963; // the golden angle: directions all round
        let fix = fx.fix(f, off_m * bearing.cos(), off_m * bearing.sin());
        let (t, tile, ok, error_m, inconsistent) = if i % 2 == 0 {
            let req = ObjlocClient::localize_request(&fx.frames[&f], codec, fix, format!("lie{f}")).unwrap();
            let r = client.localize(req).await.unwrap().response;
            let ok = r.status == pb::localize_response::Status::Localised as i32;
            (r.t_tile_from_vehicle, r.tile, ok, r.fix_error_m, r.fix_inconsistent)
        } else {
            let (r, t) = post_localize(s, &fx.json_query(f, &fix)).await;
            let ok = r["status"] == "localised";
            (
                t,
                r["tile"].as_str().unwrap_or("").to_string(),
                ok,
                r["fix_error_m"].as_f64(),
                r["fix_inconsistent"] == true,
            )
        };
        if ok {
            localised += 1;
            let (m, deg) = fx.error(f, &t, &tile);
            assert!(m < 2.0 && deg < 5.0, "frame {f}, fix {off_m} m off: a wrong answer, {m:.2} m {deg:.1}°");
            right += usize::from(m < 0.5 && deg < 5.0);
            let e = error_m.expect("a landmark answer says how far its fix was");
            assert!((e - off_m).abs() < 2.0, "frame {f}: fix_error_m {e:.1}, the fix was {off_m} m off");
            flagged += usize::from(inconsistent);
        }
    }
    (picked.len(), localised, right, flagged)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lying_fix_gives_the_right_pose_or_none_over_grpc_and_http() {
    let fx = Fixture::load();
    let (_dir, s) = mapped_server(&fx).await;
    // 20 m off, 3 m stated: the search widens past the gate and says so.
    let (n, localised, right, flagged) = lying_fixes(&s, &fx, 20.0).await;
    // 13 of 21 since what lasts decides single scans (issue 30: the cars'
    // support no longer carries a widened search; 19 of 21 before). Wrong: never.
    assert!(right * 100 >= n * 55, "{right} of {n} right with a fix 20 m off ({localised} localised)");
    assert_eq!(flagged, localised, "every answer 20 m from a 3 m fix flags it");
    // The same street, the fix honest (2 m off): nothing flagged.
    let (n0, localised0, right0, flagged0) = lying_fixes(&s, &fx, 2.0).await;
    // 17 of 21 since a row of cars is one piece of evidence (issue 30).
    assert!(right0 * 100 >= n0 * 75, "{right0} of {n0} right with an honest fix");
    assert_eq!(flagged0, 0, "{localised0} answers, a 2 m error is within a 3 m fix's gate");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_rides_out_five_lying_fixes_in_a_row() {
    let fx = Fixture::load();
    let (_dir, s) = mapped_server(&fx).await;
    // 20 on-map frames in a row (KITTI: 10 Hz); fixes 6–10 are 40 m off (an
    // urban canyon), stating 3 m.
    let (on, _) = queries(&fx);
    // (The fixture keeps every other frame: 20 in a row are 40 frames, 4 s.)
    let start = on.windows(20).position(|w| w[19] - w[0] <= 40).expect("20 on-map frames in a row");
    let frames = &on[start..start + 20];
    let lying = 6..11;
    let codec = Codec::Compact(CompactParams::query());
    let reqs: Vec<pb::LocalizeRequest> = frames
        .iter()
        .enumerate()
        .map(|(i, &f)| {
            let fix = if lying.contains(&i) { fx.fix(f, 28.0, -28.3) } else { fx.fix(f, 1.5, 1.0) };
            let mut r = ObjlocClient::localize_request(&fx.frames[&f], codec, fix, format!("s{f}")).unwrap();
            r.timestamp_ns = Some(i64::from(f) * 100_000_000);
            r
        })
        .collect();
    let mut answers = s.localizer().await.localize_stream(futures::stream::iter(reqs)).await.unwrap().into_inner();
    let mut i = 0;
    let (mut during, mut after) = (0, 0);
    while let Some(r) = answers.message().await.unwrap() {
        let f = frames[i];
        if r.status == pb::localize_response::Status::Localised as i32 {
            let (m, deg) = fx.error(f, &r.t_tile_from_vehicle, &r.tile);
            assert!(m < 2.0 && deg < 5.0, "item {i} (frame {f}): a wrong answer, {m:.2} m {deg:.1}°");
            if lying.contains(&i) {
                assert!(r.fix_inconsistent, "item {i}: the answer 40 m from its fix does not flag it");
                during += 1;
            } else {
                assert!(!r.fix_inconsistent, "item {i}: an honest fix flagged");
                after += usize::from(i >= lying.end);
            }
        }
        i += 1;
    }
    assert_eq!(i, 20);
    // 2 of 5 since what lasts decides single scans (4–5 before issue 30).
    assert!(during >= 2, "{during} of 5 items with a lying fix localised");
    assert!(after >= 8, "{after} of 9 items after the burst localised");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_query_levelled_by_its_attitude_localises_in_3d_on_a_tilted_street() {
    let fx = Fixture::load();
    let (_dir, s) = mapped_server(&fx).await;
    // Frames 3790–3827 of the second drive: the LiDAR leans 2.9–3.5° against
    // the level map. The vehicle sends its IMU's roll and pitch (the ground
    // truth's, 0.2° off); the answer's roll and pitch are then right too.
    let (on, _) = queries(&fx);
    let tilted: Vec<u32> = on.iter().copied().filter(|f| (3790..=3827).contains(f)).collect();
    assert!(tilted.len() >= 8, "{} tilted on-map frames", tilted.len());
    let http = reqwest::Client::new();
    let mut client =
        ObjlocClient::connect(&format!("http://{}", s.grpc), std::time::Duration::from_secs(5)).await.unwrap();
    let codec = Codec::Compact(CompactParams::query());
    let (mut localised, mut leaning) = (0, 0.0f64);
    for (i, &f) in tilted.iter().enumerate() {
        let (roll, pitch, _) = fx.poses[&f].rotation.euler_angles();
        leaning = leaning.max(roll.to_degrees().hypot(pitch.to_degrees()));
        let (roll_deg, pitch_deg) = (roll.to_degrees() + 0.2, pitch.to_degrees() - 0.2);
        let fix = fx.fix(f, 1.5, -2.0);
        let (t, tile, ok) = if i % 2 == 0 {
            let mut body = fx.json_query(f, &fix);
            body["roll_deg"] = roll_deg.into();
            body["pitch_deg"] = pitch_deg.into();
            body["attitude_sigma_deg"] = 0.2.into();
            let (r, t) = post_localize(&s, &body).await;
            (t, r["tile"].as_str().unwrap_or("").to_string(), r["status"] == "localised")
        } else {
            let mut req = ObjlocClient::localize_request(&fx.frames[&f], codec, fix, format!("att{f}")).unwrap();
            req.attitude = Some(pb::Attitude { roll_deg, pitch_deg, sigma_deg: Some(0.2) });
            let r = client.localize(req).await.unwrap().response;
            (r.t_tile_from_vehicle, r.tile, r.status == pb::localize_response::Status::Localised as i32)
        };
        if ok {
            localised += 1;
            let t = pose_from_row_major(&t).unwrap();
            let e = pose_error(&TileKey::parse(&tile).unwrap().enu().moved_pose(&t, &ORIGIN), &fx.poses[&f]);
            assert!(e.rte_planar_m < 0.5 && e.rre_3d_deg < 1.0, "frame {f}: {e:?}");
        }
    }
    assert!(leaning > 2.5, "the stretch leans {leaning:.1}°");
    assert!(localised * 10 >= tilted.len() * 7, "{localised} of {} tilted frames localised", tilted.len());
    // Half an attitude is refused, named.
    let mut body = fx.json_query(tilted[0], &fx.fix(tilted[0], 0.0, 0.0));
    body["roll_deg"] = 1.0.into();
    let r = http.post(s.url("/v1/localize")).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 400);
    assert!(r.text().await.unwrap().contains("roll_deg and pitch_deg"));
    s.stop().await;
}

/// The query drive's on-map frames as a changed world shows them, each
/// with the local map of its last `window_m` of travel (true odometry).
fn changed_queries(fx: &Fixture, change: &str, window_m: f64) -> Vec<(u32, ObjectSet, LocalMap)> {
    let change = WorldChange::parse(change).unwrap();
    let frames: Vec<u32> =
        fx.frames.keys().copied().filter(|f| QUERY_FRAMES.contains(f) && fx.poses.contains_key(f)).collect();
    let changed: Vec<ObjectSet> = frames.iter().map(|f| change.apply(7, *f, &fx.poses[f], &fx.frames[f])).collect();
    let (on, _) = queries(fx);
    let mut out = Vec::new();
    for (j, f) in frames.iter().enumerate() {
        if !on.contains(f) {
            continue;
        }
        let mut map = LocalMap::new(window_m);
        let mut start = j;
        let mut travelled = 0.0;
        while start > 0 {
            let step =
                (fx.poses[&frames[start]].translation.vector - fx.poses[&frames[start - 1]].translation.vector).norm();
            if travelled + step > window_m {
                break;
            }
            travelled += step;
            start -= 1;
        }
        for k in start..=j {
            map.add(&changed[k], fx.poses[&frames[k]]);
        }
        out.push((*f, changed[j].clone(), map));
    }
    out
}

/// Localises frame `f`'s set (single scan, or a window) over gRPC or HTTP:
/// `Some((planar m, yaw °))` when localised.
async fn localise_changed(
    s: &Server,
    fx: &Fixture,
    client: &mut ObjlocClient,
    f: u32,
    set: &ObjectSet,
    window: Option<&LocalMap>,
    http: bool,
) -> Option<(f64, f64)> {
    let fix = fx.fix(f, 2.0, -1.5);
    if http {
        let mut body = objloc_core::io::http_json::localize_body(set, fix.lat, fix.lon, 3.0);
        if let Some(w) = window {
            let w = w.window();
            body["window"] = serde_json::json!({"window_m": w.window_m, "scans": w.scans, "odometry_sigma_pct": w.odometry_sigma_pct});
        }
        let (r, t) = post_localize(s, &body).await;
        assert!(r["significance"]["units"].is_u64(), "the answer says what decided: {r}");
        (r["status"] == "localised").then(|| fx.error(f, &t, r["tile"].as_str().unwrap()))
    } else {
        let codec = Codec::Compact(CompactParams::query());
        let req = match window {
            Some(w) => ObjlocClient::local_map_request(w, codec, fix, format!("w{f}")).unwrap(),
            None => ObjlocClient::localize_request(set, codec, fix, format!("s{f}")).unwrap(),
        };
        let r = client.localize(req).await.unwrap().response;
        (r.status == pb::localize_response::Status::Localised as i32)
            .then(|| fx.error(f, &r.t_tile_from_vehicle, &r.tile))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_local_map_localises_where_its_single_scan_refuses_with_every_car_re_parked() {
    let fx = Fixture::load();
    let (_dir, s) = mapped_server(&fx).await;
    let mut client =
        ObjlocClient::connect(&format!("http://{}", s.grpc), std::time::Duration::from_secs(5)).await.unwrap();
    let queries = changed_queries(&fx, "vehicles_moved=1", 30.0);
    let (mut single_ok, mut window_ok, mut rescued, mut n) = (0, 0, 0, 0);
    for (i, (f, scan, window)) in queries.iter().enumerate().step_by(4) {
        let http = i % 8 == 4;
        let single = localise_changed(&s, &fx, &mut client, *f, scan, None, http).await;
        let local = localise_changed(&s, &fx, &mut client, *f, &window.query(), Some(window), http).await;
        for (m, deg) in single.iter().chain(&local) {
            assert!(*m < 2.0 && *deg < 5.0, "frame {f}: a wrong answer ({m:.2} m, {deg:.1}°) under re-parked cars");
        }
        n += 1;
        single_ok += usize::from(single.is_some());
        window_ok += usize::from(local.is_some_and(|(m, d)| m < 0.5 && d < 5.0));
        rescued += usize::from(single.is_none() && local.is_some());
    }
    // Measured on the bundled fixture (every other frame, each fourth query):
    // single scans 40 % and windows 85 % with stop 38's rule, 79 % and 96 %
    // now; the single scans that stay refused are the stretches with too
    // little that lasts, which windows gather (8 of 10).
    assert!(window_ok * 100 >= n * 70, "windows localised {window_ok} of {n} (single scans {single_ok})");
    let refused = n - single_ok;
    assert!(
        refused > 0 && rescued * 2 >= refused,
        "{rescued} of the {refused} refused single scans (of {n}) localised as windows"
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_re_parked_row_of_cars_gives_the_right_pose_or_none() {
    let fx = Fixture::load();
    let (_dir, s) = mapped_server(&fx).await;
    let mut client =
        ObjlocClient::connect(&format!("http://{}", s.grpc), std::time::Duration::from_secs(5)).await.unwrap();
    // Every frame's parked cars moved one or two bays along the road (what
    // made 92 % of such answers follow the cars before issue 30).
    let queries = changed_queries(&fx, "row_shift=1", 30.0);
    let (mut single_ok, mut window_ok, mut n) = (0, 0, 0);
    for (i, (f, scan, window)) in queries.iter().enumerate().step_by(3) {
        let http = i % 2 == 1;
        let single = localise_changed(&s, &fx, &mut client, *f, scan, None, http).await;
        let local = localise_changed(&s, &fx, &mut client, *f, &window.query(), Some(window), http).await;
        for (m, deg) in single.iter().chain(&local) {
            assert!(*m < 2.0 && *deg < 5.0, "frame {f}: the pose followed the cars ({m:.2} m, {deg:.1}°)");
        }
        n += 1;
        single_ok += usize::from(single.is_some());
        window_ok += usize::from(local.is_some());
    }
    // Measured 41 of 63 (single scans 6) on the bundled fixture.
    assert!(window_ok * 100 >= n * 55, "windows localised {window_ok} of {n} (single scans {single_ok})");
    s.stop().await;
}

/// Streams `items` and returns the answers.
async fn stream(s: &Server, items: Vec<pb::LocalizeRequest>) -> Vec<pb::LocalizeResponse> {
    let answers = s.localizer().await.localize_stream(futures::stream::iter(items)).await.unwrap().into_inner();
    futures::StreamExt::collect::<Vec<_>>(answers).await.into_iter().map(Result::unwrap).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_with_odometry_keeps_the_window_the_vehicle_would_and_a_bad_pose_is_an_item_error() {
    let fx = Fixture::load();
    let (_dir, s) = mapped_server(&fx).await;
    let (on, _) = queries(&fx);
    // A stretch of the query drive with every car gone, its poses as odometry.
    let change = WorldChange::parse("vehicles_dropped=1").unwrap();
    let frames: Vec<u32> = on.iter().copied().skip(40).take(40).collect();
    // Both sides see the same f32 centroids: the 13-byte codec.
    let codec = Codec::Wire13;
    let odometry = |f: u32| pb::StreamOdometry {
        t_odom_from_vehicle: objloc_core::io::pose_to_row_major(&fx.poses[&f]).to_vec(),
        window_m: Some(30.0),
        odometry_sigma_pct: Some(1.0),
    };
    let (mut by_server, mut by_vehicle) = (Vec::new(), Vec::new());
    let mut map = LocalMap::new(30.0);
    for f in &frames {
        let set = change.apply(7, *f, &fx.poses[f], &fx.frames[f]);
        let fix = fx.fix(*f, 1.0, 1.0);
        let mut item = ObjlocClient::localize_request(&set, codec, fix, format!("o{f}")).unwrap();
        item.odometry = Some(odometry(*f));
        by_server.push(item);
        map.add(&set, fx.poses[f]);
        by_vehicle.push(ObjlocClient::local_map_request(&map, codec, fix, format!("o{f}")).unwrap());
    }
    let (a, b) = (stream(&s, by_server).await, stream(&s, by_vehicle).await);
    let mut localised = 0;
    for ((x, y), f) in a.iter().zip(&b).zip(&frames) {
        assert!(x.error.is_none(), "frame {f}: {:?}", x.error);
        assert_eq!((x.status, x.inliers, &x.reason), (y.status, y.inliers, &y.reason), "frame {f}");
        for (u, v) in x.t_tile_from_vehicle.iter().zip(&y.t_tile_from_vehicle) {
            assert!((u - v).abs() < 1e-4, "frame {f}: the server's window is not the vehicle's ({u} vs {v})");
        }
        if x.status == pb::localize_response::Status::Localised as i32 {
            let (m, deg) = fx.error(*f, &x.t_tile_from_vehicle, &x.tile);
            assert!(m < 2.0 && deg < 5.0, "frame {f}: wrong ({m:.2} m)");
            localised += 1;
        }
    }
    assert_eq!(a.len(), frames.len());
    assert!(localised * 2 >= frames.len(), "{localised} of {} stream items localised", frames.len());
    // A pose that is not one: that item is an error item, the stream goes on.
    let mut items: Vec<pb::LocalizeRequest> = by_server_items(&fx, &frames[..3], codec, &change, odometry);
    items[1].odometry.as_mut().unwrap().t_odom_from_vehicle[0] = f64::NAN;
    let answers = stream(&s, items).await;
    assert_eq!(answers.len(), 3);
    assert_eq!(answers[1].error.as_ref().map(|e| e.kind.as_str()), Some("invalid_argument"), "{:?}", answers[1]);
    assert!(answers[0].error.is_none() && answers[2].error.is_none());
    // Odometry outside a stream is refused, saying why.
    let mut client =
        ObjlocClient::connect(&format!("http://{}", s.grpc), std::time::Duration::from_secs(5)).await.unwrap();
    let mut req =
        ObjlocClient::localize_request(&fx.frames[&frames[0]], codec, fx.fix(frames[0], 0.0, 0.0), "x".into()).unwrap();
    req.odometry = Some(odometry(frames[0]));
    let Err(e) = client.localize(req).await else { panic!("odometry outside a stream was answered") };
    let e = e.to_string();
    assert!(e.contains("LocalizeStream"), "{e}");
    s.stop().await;
}

/// Stream items of `frames` (changed by `change`) with their odometry.
fn by_server_items(
    fx: &Fixture,
    frames: &[u32],
    codec: Codec,
    change: &WorldChange,
    odometry: impl Fn(u32) -> pb::StreamOdometry,
) -> Vec<pb::LocalizeRequest> {
    frames
        .iter()
        .map(|f| {
            let set = change.apply(7, *f, &fx.poses[f], &fx.frames[f]);
            let mut item = ObjlocClient::localize_request(&set, codec, fx.fix(*f, 1.0, 1.0), format!("o{f}")).unwrap();
            item.odometry = Some(odometry(*f));
            item
        })
        .collect()
}

/// Issue 34: a stated accuracy of hundreds of metres opened a region of the
/// whole street per query (and at ≥ 150 m blamed the vehicle's objects for
/// the region's size). The gate a fix opens is the server's bound
/// (`max_fix_gate_m`, said in the reason), and the work of one stage is
/// bounded by objects × landmarks (`max_search_pairs`: the nearest objects).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wide_stated_accuracy_opens_the_servers_bound_and_no_more() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    // The fixture's street is sparse (a few hundred landmarks per region):
    // a pair budget of 16 384 makes 400 objects more than one stage matches.
    let s = Server::start(dir.path(), |st| {
        st.map_kind = Some(MapKind::Landmarks);
        st.max_search_pairs = 16_384;
    })
    .await;
    upload(&s, &fx.drive()).await;
    let (on, _) = queries(&fx);
    let f = on[on.len() / 2];
    let fix = fx.fix(f, 2.0, 1.0);
    // 300 m stated: a 1 050 m gate asked for, 100 m searched.
    let mut body = fx.json_query(f, &fix);
    body["accuracy_m"] = serde_json::json!(300.0);
    let (answer, _) = post_localize(&s, &body).await;
    let radius = answer["region"]["radius_m"].as_f64().unwrap();
    assert!(radius <= 100.0 + 80.0, "a {radius:.0} m region for a 300 m fix: {answer}");
    if answer["status"] != "localised" {
        assert!(answer["reason"].as_str().unwrap().contains("max_fix_gate_m"), "{answer}");
    }
    // 400 objects (the frame's, repeated a metre apart), 100 m stated: the
    // nearest objects are matched, and a refusal says why.
    let mut objects = Vec::new();
    for k in 0..400 {
        let o = &fx.frames[&f].objects[k % fx.frames[&f].len()];
        let d = (k / fx.frames[&f].len()) as f32;
        objects.push(serde_json::json!({"x": o.position_m[0] + d, "y": o.position_m[1], "z": o.position_m[2], "class": o.class.id()}));
    }
    let big = serde_json::json!({"lat": fix.lat, "lon": fix.lon, "accuracy_m": 100.0, "objects": objects});
    let t = std::time::Instant::now();
    let (answer, _) = post_localize(&s, &big).await;
    assert!(answer["status"].is_string(), "answered: {answer}");
    if answer["status"] != "localised" {
        assert!(answer["reason"].as_str().unwrap().contains("max_search_pairs"), "{answer}");
    }
    println!("400 objects, 100 m: {} in {:.0} ms", answer["status"], t.elapsed().as_secs_f64() * 1e3);
    s.stop().await;
}
