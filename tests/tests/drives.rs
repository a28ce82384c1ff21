//! Drives as the unit of fusion (issue 24), on real servers over loopback
//! and real KITTI 00 data (the bundled first drive, 421 frames): the served
//! map is the same however a drive is batched — one request, one keyframe
//! per request, batches of 7 over HTTP in shuffled order, an upload killed
//! and resumed across a server restart — a reused identity with other
//! content is refused and writes nothing, a second drive with the same
//! frame numbers is stored, a drive that goes quiet is fused by itself, and
//! the open-drive bound holds.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::{with_token, Server, TOKEN};
use objloc_client::upload::{upload_drives, AckLog};
use objloc_client::{keyframe_message, ObjlocClient};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_core::geo::Enu;
use objloc_core::io::{http_json, read_poses_csv, Dataset};
use objloc_core::keyframe::KeyframeUpload;
use objloc_proto::v1 as pb;
use objloc_server::settings::{MapKind, Settings};

const ORIGIN: Enu = Enu { lat0: 49.011, lon0: 8.4237 };

/// The bundled first drive as drive `name`, every position moved `east_m`.
fn drive(name: &str, east_m: f64) -> Vec<KeyframeUpload> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/objects/kitti00");
    let frames = Dataset::read_all_frames(&dir).unwrap();
    let poses = read_poses_csv(&dir.join("poses.csv")).unwrap();
    frames
        .iter()
        .filter(|(f, _)| (628..=1424).contains(*f))
        .filter_map(|(f, set)| poses.get(f).map(|p| (*f, p, set)))
        .map(|(f, t, set)| {
            let objects = encode(set, Codec::Compact(CompactParams::default())).unwrap();
            let moved = nalgebra::Translation3::new(east_m, 0.0, 0.0) * t;
            KeyframeUpload::at_pose(name, u64::from(f), objects, &moved, &ORIGIN)
        })
        .collect()
}

async fn landmark_server(dir: &Path, tweak: impl FnOnce(&mut Settings)) -> Server {
    Server::start(dir, |st| {
        st.map_kind = Some(MapKind::Landmarks);
        tweak(st);
    })
    .await
}

async fn client(s: &Server) -> ObjlocClient {
    ObjlocClient::connect(&format!("http://{}", s.grpc), Duration::from_secs(30)).await.unwrap().with_token(TOKEN)
}

async fn stats(s: &Server) -> pb::StatsResponse {
    s.admin().await.stats(pb::StatsRequest {}).await.unwrap().into_inner()
}

fn messages(keyframes: &[KeyframeUpload]) -> Vec<pb::Keyframe> {
    keyframes.iter().map(keyframe_message).collect()
}

/// `POST /v1/keyframes` with JSON keyframes and the drives it ends.
async fn post_keyframes(s: &Server, keyframes: &[KeyframeUpload], close: &[&str]) -> reqwest::Response {
    let body = serde_json::json!({
        "keyframes": keyframes.iter().map(|k| http_json::keyframe(k).unwrap()).collect::<Vec<_>>(),
        "close_drives": close,
    });
    reqwest::Client::new().post(s.url("/v1/keyframes")).bearer_auth(TOKEN).json(&body).send().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_makes_the_same_map_however_it_is_batched_resumed_or_sent() {
    let keyframes = drive("kitti00-first", 0.0);
    let n = keyframes.len();

    // The reference: the whole drive in one gRPC request that ends it.
    let dir = tempfile::tempdir().unwrap();
    let one = landmark_server(dir.path(), |_| {}).await;
    let r = client(&one).await.upload(messages(&keyframes), vec!["kitti00-first".into()]).await.unwrap();
    assert_eq!((r.stored as usize, r.fused as usize, r.staged), (n, n, 0), "{r:?}");
    let reference = stats(&one).await;
    assert!(reference.landmarks > 300 && reference.map_bytes_per_km < 10_000.0, "{reference:?}");
    assert_eq!((reference.drives, reference.open_drives), (1, 0));
    one.stop().await;

    // One keyframe per request (a vehicle streaming its keyframes), through
    // objloc upload's client code: the drive stays open, nothing served,
    // until its last request ends it.
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path(), |_| {}).await;
    let mut c = client(&s).await;
    let head = messages(&keyframes[..n / 2]);
    for k in &head {
        c.upload(vec![k.clone()], Vec::new()).await.unwrap();
    }
    let open = stats(&s).await;
    assert_eq!((open.open_drives, open.staged_keyframes as usize, open.landmarks), (1, n / 2, 0), "{open:?}");
    let mut log = AckLog::in_memory();
    let up = upload_drives(&mut c, &messages(&keyframes), 1, &mut log, |_| {}).await.unwrap();
    // (The in-memory log knew nothing of the first half: it comes back unchanged.)
    assert_eq!((up.stored as usize, up.unchanged as usize, up.fused as usize), (n - n / 2, n / 2, n));
    assert!(up.ended && up.conflicts.is_empty());
    let batch1 = stats(&s).await;
    assert_eq!(batch1.map_digest, reference.map_digest, "batch 1 serves the map of one request");
    assert_eq!(batch1.landmarks, reference.landmarks);
    s.stop().await;

    // Batches of 7 over HTTP JSON in shuffled order, then a request that only ends the drive.
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path(), |_| {}).await;
    let mut batches: Vec<&[KeyframeUpload]> = keyframes.chunks(7).collect();
    // A shuffled order: by a hash of each batch's first id.
    batches.sort_by_key(|b| objloc_core::hash::fnv1a64(&b[0].id.to_le_bytes()));
    assert_ne!(batches[0][0].id, keyframes[0].id);
    for b in &batches {
        let r = post_keyframes(&s, b, &[]).await;
        assert_eq!(r.status(), 200);
    }
    let r: serde_json::Value = post_keyframes(&s, &[], &["kitti00-first"]).await.json().await.unwrap();
    assert_eq!(r["fused"], n, "{r}");
    assert_eq!(stats(&s).await.map_digest, reference.map_digest, "shuffled HTTP batches of 7");
    s.stop().await;

    // Batches of 50 with an acknowledgement file; the upload dies after 40 %
    // and the server restarts; the resumed upload sends only the rest.
    let dir = tempfile::tempdir().unwrap();
    let acks = dir.path().join("map.jsonl.acked");
    let s = landmark_server(&dir.path().join("store"), |_| {}).await;
    let cut = 2 * n / 5;
    // The batches the killed upload got acknowledged, logged as objloc
    // upload logs them (upload_drives would end the drive after them).
    let mut c = client(&s).await;
    for chunk in keyframes[..cut].chunks(50) {
        let r = c.upload(messages(chunk), Vec::new()).await.unwrap();
        let lines: String = chunk.iter().map(|k| format!("{}\t{}\t{}\n", r.map_id, k.drive, k.id)).collect();
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&acks)
            .and_then(|mut f| std::io::Write::write_all(&mut f, lines.as_bytes()))
            .unwrap();
    }
    s.stop().await;
    let s = landmark_server(&dir.path().join("store"), |_| {}).await;
    assert_eq!(stats(&s).await.staged_keyframes as usize, cut, "staged keyframes survive a restart");
    let mut log = AckLog::open(&acks).unwrap();
    let up = upload_drives(&mut client(&s).await, &messages(&keyframes), 50, &mut log, |_| {}).await.unwrap();
    assert_eq!((up.already_acknowledged, up.sent, up.fused as usize), (cut, n - cut, n), "{up:?}");
    assert_eq!(stats(&s).await.map_digest, reference.map_digest, "killed, restarted, resumed");
    // The same acknowledgement file against a wiped server: everything is sent.
    let fresh_dir = tempfile::tempdir().unwrap();
    let fresh = landmark_server(fresh_dir.path(), |_| {}).await;
    let up = upload_drives(&mut client(&fresh).await, &messages(&keyframes), 50, &mut log, |_| {}).await.unwrap();
    assert_eq!((up.already_acknowledged, up.sent), (0, n), "another map id: nothing counts as acknowledged");
    assert_eq!(stats(&fresh).await.map_digest, reference.map_digest);
    // The drive uploaded twice changes nothing.
    let again = upload_drives(&mut client(&fresh).await, &messages(&keyframes), 5000, &mut AckLog::in_memory(), |_| {})
        .await
        .unwrap();
    assert_eq!((again.stored, again.unchanged as usize, again.fused), (0, n, 0));
    assert_eq!(stats(&fresh).await.map_digest, reference.map_digest);
    fresh.stop().await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reused_identity_is_a_conflict_that_writes_nothing_and_another_drive_with_the_same_ids_is_stored() {
    let first = drive("first", 0.0);
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path(), |_| {}).await;
    let mut c = client(&s).await;
    c.upload(messages(&first), vec!["first".into()]).await.unwrap();
    let before = stats(&s).await;

    // The same (drive, id) with other content, beside new keyframes: refused, naming both.
    let mut moved = first[10].clone();
    moved.lat += 0.0001;
    let mut extra = drive("first-extra", 0.0)[..3].to_vec();
    extra.push(moved.clone());
    let e = c.upload(messages(&extra), Vec::new()).await.unwrap_err();
    let objloc_client::ClientError::Server { code, message } = e else { panic!("{e}") };
    assert_eq!(code, tonic::Code::AlreadyExists, "{message}");
    assert!(message.contains(&format!("(drive \"first\", id {})", moved.id)) && message.contains("fused in pass 1"));
    assert!(message.contains(&format!("{:.6}", moved.lat)), "the upload's keyframe is named too: {message}");
    let http = post_keyframes(&s, &[moved.clone()], &[]).await;
    assert_eq!(http.status(), 409);
    let body: serde_json::Value = http.json().await.unwrap();
    assert_eq!(body["error"], "keyframe_conflict", "{body}");
    let after = stats(&s).await;
    assert_eq!((after.map_digest, after.drives, after.staged_keyframes), (before.map_digest.clone(), 1, 0));

    // A staged (open) drive's keyframe with other content conflicts too.
    let open = drive("open", 0.0);
    c.upload(messages(&open[..5]), Vec::new()).await.unwrap();
    let mut other = open[2].clone();
    other.height_m += 1.0;
    let e = c.upload(messages(&[other]), Vec::new()).await.unwrap_err().to_string();
    assert!(e.contains("staged (its drive is open)"), "{e}");

    // A second drive of other streets numbering its frames the same: stored and fused.
    let second = drive("second", 2_000.0);
    let r = c.upload(messages(&second), vec!["second".into()]).await.unwrap();
    assert_eq!((r.stored as usize, r.unchanged, r.fused as usize), (second.len(), 0, second.len()), "{r:?}");
    let two = stats(&s).await;
    assert!(two.landmarks > before.landmarks + 300, "{} then {}", before.landmarks, two.landmarks);
    assert!((two.mapped_km - 2.0 * before.mapped_km).abs() < 0.05, "{} km then {} km", before.mapped_km, two.mapped_km);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_quiet_drive_is_fused_by_itself_and_open_drives_are_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path(), |st| {
        st.drive_quiet_s = 1;
        st.max_open_drives = 2;
    })
    .await;
    let mut c = client(&s).await;
    let a = drive("a", 0.0);
    let (b, third) = (drive("b", 3_000.0), drive("c", 6_000.0));
    c.upload(messages(&a), Vec::new()).await.unwrap();
    c.upload(messages(&b[..10]), Vec::new()).await.unwrap();
    // A third open drive is one too many: refused, nothing written.
    let req = with_token(
        futures::stream::iter([pb::UploadRequest { keyframes: messages(&third[..3]), ..Default::default() }]),
        TOKEN,
    );
    let e = s.admin().await.upload_keyframes(req).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{}", e.message());
    assert!(e.message().contains("max_open_drives"), "{}", e.message());
    assert_eq!(stats(&s).await.drives, 2);
    // Without an upload for drive_quiet_s, both drives end and are fused.
    let start = Instant::now();
    loop {
        let st = stats(&s).await;
        if st.open_drives == 0 {
            assert!(st.landmarks > 300, "{st:?}");
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(20), "the quiet drives were not fused: {st:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Now there is room for the third.
    assert!(c.upload(messages(&third[..3]), vec!["c".into()]).await.is_ok());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_close_naming_an_unknown_drive_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path(), |_| {}).await;
    let first = drive("kitti00-first", 0.0);
    // A real drive, uploaded and left open.
    assert!(post_keyframes(&s, &first[..20], &[]).await.status().is_success());
    let before = stats(&s).await;
    // Ending it together with a drive that does not exist: refused, and
    // neither the new keyframes nor the real drive's end are written.
    let r = post_keyframes(&s, &first[20..40], &["kitti00-first", "no-such-drive"]).await;
    assert_eq!(r.status(), 404);
    let body = r.text().await.unwrap();
    assert!(body.contains("no-such-drive") && body.contains("nothing of this upload was written"), "{body}");
    assert_eq!(stats(&s).await, before, "a failed request wrote");
    // The same without the unknown name ends the drive.
    let r = post_keyframes(&s, &first[20..40], &["kitti00-first"]).await;
    assert!(r.status().is_success(), "{}", r.text().await.unwrap());
    assert!(stats(&s).await.landmarks > 0);
    s.stop().await;
}

/// Issue 34: one token's forgotten drives held every place of
/// `max_open_drives`, and the only way to end one fused its junk. A token
/// holds at most `max_open_drives_per_token`, and an operator can abort a
/// drive (HTTP `DELETE /v1/drives/{name}`, gRPC `AbortDrive`): its staged
/// keyframes are dropped, never served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_holds_its_share_of_open_drives_and_an_aborted_drive_is_never_fused() {
    const OTHER: &str = "another-operator-token";
    let dir = tempfile::tempdir().unwrap();
    let s = landmark_server(dir.path(), |st| {
        st.tokens.push(OTHER.into());
        st.max_open_drives = 8;
        st.max_open_drives_per_token = 2;
    })
    .await;
    let mut mine = client(&s).await;
    let mut theirs =
        ObjlocClient::connect(&format!("http://{}", s.grpc), Duration::from_secs(30)).await.unwrap().with_token(OTHER);
    let five = |name: &str| messages(&drive(name, 0.0)[..5]);
    for name in ["a1", "a2"] {
        mine.upload(five(name), Vec::new()).await.unwrap();
    }
    let e = mine.upload(five("a3"), Vec::new()).await.unwrap_err().to_string();
    assert!(e.contains("max_open_drives_per_token"), "{e}");
    theirs.upload(five("b1"), Vec::new()).await.expect("another token opens its own");
    let open = stats(&s).await;
    assert_eq!((open.open_drives, open.staged_keyframes, open.landmarks), (3, 15, 0), "{open:?}");

    // Abort: a token is needed, the drive must be open, and what was staged goes.
    let http = reqwest::Client::new();
    assert_eq!(http.delete(s.url("/v1/drives/a1")).send().await.unwrap().status(), 401);
    assert_eq!(http.delete(s.url("/v1/drives/no-such")).bearer_auth(TOKEN).send().await.unwrap().status(), 404);
    let r: serde_json::Value =
        http.delete(s.url("/v1/drives/a1")).bearer_auth(TOKEN).send().await.unwrap().json().await.unwrap();
    assert_eq!(r["dropped"], 5, "{r}");
    let mut admin = s.admin().await;
    let r = admin.abort_drive(with_token(pb::AbortDriveRequest { drive: "a2".into() }, TOKEN)).await.unwrap();
    assert_eq!(r.into_inner().dropped, 5);
    let after = stats(&s).await;
    assert_eq!((after.open_drives, after.staged_keyframes, after.landmarks, after.drives), (1, 5, 0, 1), "{after:?}");
    // The token's share is back, and an aborted drive's keyframes are new again.
    let again = mine.upload(five("a1"), vec!["a1".into()]).await.unwrap();
    assert_eq!((again.stored, again.fused), (5, 5), "{again:?}");
    mine.upload(five("a3"), Vec::new()).await.expect("a3 opens now");
    s.stop().await;
}
