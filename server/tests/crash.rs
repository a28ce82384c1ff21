//! Crash recovery for real: `kill -9` the server binary in the middle of a
//! bulk upload, reopen the sled store, and find every acknowledged keyframe.

use std::process::Command;
use std::time::{Duration, Instant};

use objloc_core::geo::TileKey;
use objloc_demo::Demo;
use objloc_server::cluster::local::free_port;
use objloc_server::store::{MapStore, SledStore};

/// The HTTP upload body's form of demo keyframe `k`, under `id` (its drive's).
fn keyframe_json(id: u64, k: &objloc_core::keyframe::KeyframeUpload) -> serde_json::Value {
    objloc_core::io::http_json::keyframe(&objloc_core::keyframe::KeyframeUpload { id, ..k.clone() }).unwrap()
}

/// Starts the server on the store `dir`, on free ports, and waits (at most
/// 20 s) until it has bound them and answers; its output goes to
/// `dir.log`. A port taken between `free_port` and the server's bind (the
/// other test's server runs beside it) is tried again on others; any other
/// exit fails with the log.
async fn start_up(dir: &std::path::Path, client: &reqwest::Client) -> (std::process::Child, String) {
    let log = dir.with_extension("log");
    for _ in 0..5 {
        let (grpc, http) = (free_port(), free_port());
        let out = std::fs::File::create(&log).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_objloc-server"))
            .args(["--data", dir.to_str().unwrap(), "--grpc", &format!("127.0.0.1:{grpc}")])
            .args(["--http", &format!("127.0.0.1:{http}"), "--token", "crash-test-token"])
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap();
        let url = format!("http://127.0.0.1:{http}");
        let start = Instant::now();
        loop {
            // Its own listeners, not another server's on a reused port.
            let bound = std::fs::read_to_string(&log).unwrap_or_default().contains("objloc-server listening");
            if bound && client.get(format!("{url}/healthz")).send().await.is_ok_and(|r| r.status().is_success()) {
                return (child, url);
            }
            if let Some(status) = child.try_wait().unwrap() {
                let text = std::fs::read_to_string(&log).unwrap_or_default();
                assert!(text.contains("Address already in use"), "the server exited ({status}):\n{text}");
                break;
            }
            let text = || std::fs::read_to_string(&log).unwrap_or_default();
            assert!(start.elapsed() < Duration::from_secs(20), "the server at {url} did not start:\n{}", text());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    panic!("no free pair of ports in five tries");
}

#[test]
fn kill_9_during_bulk_upload_loses_no_acknowledged_keyframe() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let demo = Demo::load();
    let base = demo.keyframes();
    let mut child = None;
    let acknowledged: Vec<(u64, f64, f64)> = rt.block_on(async {
        let http_client = reqwest::Client::new();
        let (server, url) = start_up(&store, &http_client).await;
        let child = child.insert(server);
        let mut acked = Vec::new();
        for batch in 0u64.. {
            let kfs: Vec<serde_json::Value> =
                base.iter().take(20).enumerate().map(|(i, k)| keyframe_json(batch * 1000 + i as u64, k)).collect();
            if batch == 12 {
                // Kill while this batch is in flight.
                let send = http_client
                    .post(format!("{url}/v1/keyframes"))
                    .bearer_auth("crash-test-token")
                    .json(&serde_json::json!({"keyframes": kfs}))
                    .send();
                let kill = async {
                    tokio::time::sleep(Duration::from_millis(1)).await;
                    Command::new("kill").args(["-9", &child.id().to_string()]).status().unwrap();
                };
                let (r, _) = tokio::join!(send, kill);
                if let Ok(r) = r {
                    if r.status().is_success() {
                        acked.extend(
                            base.iter().take(20).enumerate().map(|(i, k)| (batch * 1000 + i as u64, k.lat, k.lon)),
                        );
                    }
                }
                break;
            }
            let r = http_client
                .post(format!("{url}/v1/keyframes"))
                .bearer_auth("crash-test-token")
                .json(&serde_json::json!({"keyframes": kfs}))
                .send()
                .await
                .unwrap();
            assert!(r.status().is_success(), "{}", r.text().await.unwrap());
            acked.extend(base.iter().take(20).enumerate().map(|(i, k)| (batch * 1000 + i as u64, k.lat, k.lon)));
        }
        acked
    });
    let _ = child.expect("started").wait();
    assert!(acknowledged.len() >= 12 * 20);
    let store = SledStore::open(&store).expect("the store reopens after kill -9");
    for (id, lat, lon) in &acknowledged {
        let tile = store.tile(TileKey::of(*lat, *lon)).unwrap();
        assert!(tile.iter().any(|k| k.id == *id), "acknowledged keyframe {id} lost");
    }
}

/// One operation of the crash loop: what it touched, so the check after the
/// crash knows what must (or may) be there.
enum Op {
    /// Keyframes `from..from + 20` of the demo, under new ids (id, its tile).
    Upload(usize, Vec<(u64, TileKey)>),
    Delete(TileKey),
}

/// A xorshift generator: the kill moments are seeded, so a failing run can
/// be replayed (`OBJLOC_CRASH_SEED`).
fn next(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

/// Crash loop: `OBJLOC_CRASH_RUNS` runs (default 5; 50 by hand) over one
/// store, each killing the server with -9 at a seeded moment of a workload
/// of uploads (20 keyframes each) and tile deletes. After each crash the
/// store reopens and matches what was acknowledged: every acknowledged
/// upload present (unless an acknowledged delete removed its tile since),
/// every acknowledged delete's keyframes gone, and the operation in flight
/// at the kill all there or not at all — never half.
#[test]
fn crash_loop_at_seeded_moments_keeps_every_acknowledged_write_and_no_half() {
    let runs: usize = std::env::var("OBJLOC_CRASH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(5);
    let mut seed: u64 = std::env::var("OBJLOC_CRASH_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(0x5eed_1234);
    let dir = tempfile::tempdir().unwrap();
    let store_dir = dir.path().join("store");
    let demo = Demo::load();
    let base = demo.keyframes();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    // What the store must hold: id → (tile, present).
    let mut expected: std::collections::HashMap<u64, (TileKey, bool)> = std::collections::HashMap::new();
    let mut next_id = 0u64;
    let (mut acked_writes, mut in_flight_seen) = (0usize, 0usize);
    for run in 0..runs {
        let kill_after = Duration::from_millis(20 + next(&mut seed) % 400);
        let mut child = None;
        let (acked, in_flight) = rt.block_on(async {
            let client = reqwest::Client::new();
            let (server, url) = start_up(&store_dir, &client).await;
            let child = child.insert(server);
            let started = Instant::now();
            let mut acked: Vec<Op> = Vec::new();
            loop {
                let op = if next(&mut seed).is_multiple_of(4) && !expected.is_empty() {
                    let tiles: Vec<TileKey> = expected.values().filter(|v| v.1).map(|v| v.0).collect();
                    if tiles.is_empty() {
                        continue;
                    }
                    Op::Delete(tiles[(next(&mut seed) as usize) % tiles.len()])
                } else {
                    let from = (next(&mut seed) as usize) % (base.len() - 20);
                    let ks: Vec<(u64, TileKey)> = (0..20)
                        .map(|i| (next_id + i, TileKey::of(base[from + i as usize].lat, base[from + i as usize].lon)))
                        .collect();
                    Op::Upload(from, ks)
                };
                let request = match &op {
                    Op::Upload(from, ks) => {
                        let body: Vec<serde_json::Value> =
                            ks.iter().enumerate().map(|(i, (id, _))| keyframe_json(*id, &base[from + i])).collect();
                        client.post(format!("{url}/v1/keyframes")).json(&serde_json::json!({"keyframes": body}))
                    }
                    Op::Delete(t) => client.delete(format!("{url}/v1/tiles/{t}")),
                };
                let send = request.bearer_auth("crash-test-token").send();
                let remaining = kill_after.saturating_sub(started.elapsed());
                tokio::select! {
                    r = send => {
                        let ok = r.is_ok_and(|r| r.status().is_success() || r.status() == 404);
                        if ok { acked.push(op); } else { return (acked, Some(op)); }
                    }
                    () = tokio::time::sleep(remaining) => {
                        Command::new("kill").args(["-9", &child.id().to_string()]).status().unwrap();
                        return (acked, Some(op));
                    }
                }
                if let Some(Op::Upload(..)) = acked.last() {
                    next_id += 20;
                }
            }
        });
        let mut child = child.expect("started");
        Command::new("kill").args(["-9", &child.id().to_string()]).status().unwrap();
        let _ = child.wait();
        // The model after the acknowledged operations, in order.
        for op in &acked {
            match op {
                Op::Upload(_, ks) => {
                    for (id, tile) in ks {
                        expected.insert(*id, (*tile, true));
                    }
                }
                Op::Delete(t) => {
                    for v in expected.values_mut().filter(|v| v.0 == *t) {
                        v.1 = false;
                    }
                }
            }
        }
        acked_writes += acked.len();
        let store = SledStore::open(&store_dir).expect("the store reopens after kill -9");
        let present = |id: u64, tile: TileKey| store.tile(tile).unwrap().iter().any(|k| k.id == id);
        // The in-flight operation's keyframes are checked below (all or none).
        let uncertain = |tile: TileKey| matches!(&in_flight, Some(Op::Delete(t)) if *t == tile);
        for (id, (tile, there)) in expected.iter().filter(|(_, v)| !uncertain(v.0)) {
            assert_eq!(present(*id, *tile), *there, "run {run}: keyframe {id} in {tile} should be there: {there}");
        }
        // The operation in flight: all or nothing, and the model follows the store.
        match in_flight {
            Some(Op::Upload(_, ks)) => {
                let seen: Vec<bool> = ks.iter().map(|(id, t)| present(*id, *t)).collect();
                assert!(
                    seen.iter().all(|s| *s) || seen.iter().all(|s| !*s),
                    "run {run}: half an upload visible: {seen:?}"
                );
                if seen[0] {
                    in_flight_seen += 1;
                    for (id, tile) in &ks {
                        expected.insert(*id, (*tile, true));
                    }
                }
                next_id += 20;
            }
            Some(Op::Delete(t)) => {
                let ids: Vec<u64> = expected.iter().filter(|(_, v)| v.0 == t && v.1).map(|(id, _)| *id).collect();
                let seen: Vec<bool> = ids.iter().map(|id| present(*id, t)).collect();
                assert!(seen.iter().all(|s| *s) || seen.iter().all(|s| !*s), "run {run}: half a delete visible");
                if seen.first() == Some(&false) {
                    in_flight_seen += 1;
                    for id in ids {
                        expected.insert(id, (t, false));
                    }
                }
            }
            None => {}
        }
    }
    eprintln!(
        "{runs} kill -9 runs: {acked_writes} acknowledged writes all found, {} keyframes tracked, {in_flight_seen} in-flight writes landed whole, none half",
        expected.len()
    );
}
