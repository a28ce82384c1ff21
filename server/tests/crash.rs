//! Crash recovery for real: `kill -9` the server binary in the middle of a
//! bulk upload, reopen the sled store, and find every acknowledged keyframe.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use objloc_core::geo::TileKey;
use objloc_demo::Demo;
use objloc_server::store::{MapStore, SledStore};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn kill_9_during_bulk_upload_loses_no_acknowledged_keyframe() {
    let dir = tempfile::tempdir().unwrap();
    let (grpc, http) = (free_port(), free_port());
    let mut child = Command::new(env!("CARGO_BIN_EXE_objloc-server"))
        .args([
            "--data",
            dir.path().to_str().unwrap(),
            "--grpc",
            &format!("127.0.0.1:{grpc}"),
            "--http",
            &format!("127.0.0.1:{http}"),
            "--token",
            "crash-test-token",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let demo = Demo::load();
    let base = demo.keyframes();
    let acknowledged: Vec<(u64, f64, f64)> = rt.block_on(async {
        let http_client = reqwest::Client::new();
        let url = format!("http://127.0.0.1:{http}");
        let start = Instant::now();
        while http_client.get(format!("{url}/healthz")).send().await.is_err() {
            assert!(start.elapsed() < Duration::from_secs(20), "server did not start");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let mut acked = Vec::new();
        for batch in 0u64.. {
            let kfs: Vec<serde_json::Value> = base
                .iter()
                .take(20)
                .enumerate()
                .map(|(i, k)| {
                    let set = objloc_core::codec::decode(&k.objects).unwrap();
                    serde_json::json!({
                        "id": batch * 1000 + i as u64, "lat": k.lat, "lon": k.lon, "height_m": k.height_m, "q_wxyz": k.q_wxyz,
                        "objects": set.objects.iter().map(|o| serde_json::json!({"x": o.position_m[0], "y": o.position_m[1], "z": o.position_m[2], "class": o.class.id()})).collect::<Vec<_>>(),
                    })
                })
                .collect();
            if batch == 12 {
                // Kill while this batch is in flight.
                let send = http_client.post(format!("{url}/v1/keyframes")).bearer_auth("crash-test-token").json(&serde_json::json!({"keyframes": kfs})).send();
                let kill = async {
                    tokio::time::sleep(Duration::from_millis(1)).await;
                    Command::new("kill").args(["-9", &child.id().to_string()]).status().unwrap();
                };
                let (r, _) = tokio::join!(send, kill);
                if let Ok(r) = r {
                    if r.status().is_success() {
                        acked.extend(base.iter().take(20).enumerate().map(|(i, k)| (batch * 1000 + i as u64, k.lat, k.lon)));
                    }
                }
                break;
            }
            let r = http_client.post(format!("{url}/v1/keyframes")).bearer_auth("crash-test-token").json(&serde_json::json!({"keyframes": kfs})).send().await.unwrap();
            assert!(r.status().is_success(), "{}", r.text().await.unwrap());
            acked.extend(base.iter().take(20).enumerate().map(|(i, k)| (batch * 1000 + i as u64, k.lat, k.lon)));
        }
        acked
    });
    let _ = child.wait();
    assert!(acknowledged.len() >= 12 * 20);
    let store = SledStore::open(dir.path()).expect("the store reopens after kill -9");
    for (id, lat, lon) in &acknowledged {
        let tile = store.tile(TileKey::of(*lat, *lon)).unwrap();
        assert!(tile.iter().any(|k| k.id == *id), "acknowledged keyframe {id} lost");
    }
}
