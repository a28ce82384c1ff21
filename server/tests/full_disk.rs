//! A store on a small filesystem that fills up: uploads are refused with a
//! clear `store_full` error and nothing of them is kept, while localisation,
//! tile reads, readiness and deletes go on.
//!
//! The filesystem is a 16 MiB tmpfs mounted in a private mount namespace
//! (`unshare -rm`: no root needed where user namespaces are allowed). Where
//! they are not, set `OBJLOC_SKIP_MOUNT_TESTS=1` to skip this test; without it
//! the test fails and says why, so it never passes silently.

use std::io::Write as _;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use objloc_demo::Demo;
use objloc_server::cluster::local::free_port;
use serde_json::{json, Value};

const TOKEN: &str = "full-disk-token";

use objloc_core::io::http_json::objects as objects_json;

/// Whether this machine lets an unprivileged process mount a tmpfs of its own.
fn can_mount() -> bool {
    Command::new("unshare")
        .args(["-rm", "sh", "-c", "d=$(mktemp -d) && mount -t tmpfs -o size=1m tmpfs \"$d\""])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

struct Server(std::process::Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn a_full_disk_refuses_uploads_with_store_full_and_keeps_serving() {
    if !can_mount() {
        assert!(
            std::env::var("OBJLOC_SKIP_MOUNT_TESTS").is_ok_and(|v| v == "1"),
            "`unshare -rm` cannot mount a tmpfs here (user namespaces off?): set OBJLOC_SKIP_MOUNT_TESTS=1 to skip the \
             full-disk test"
        );
        eprintln!("skipped: no private tmpfs mounts on this machine (OBJLOC_SKIP_MOUNT_TESTS=1)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("small");
    std::fs::create_dir(&mnt).unwrap();
    let config = dir.path().join("objloc.toml");
    // 16 MiB disk, 8 MiB kept free: the demo map fits, a few drives more do not.
    std::fs::File::create(&config).unwrap().write_all(b"min_free_bytes = 8388608\n").unwrap();
    let (grpc, http) = (free_port(), free_port());
    let server = Command::new("unshare")
        .args(["-rm", "sh", "-c", "mount -t tmpfs -o size=16m tmpfs \"$1\" && shift && exec \"$@\"", "sh"])
        .arg(&mnt)
        .arg(env!("CARGO_BIN_EXE_objloc-server"))
        .args(["--data", mnt.join("store").to_str().unwrap(), "--config", config.to_str().unwrap()])
        .args(["--grpc", &format!("127.0.0.1:{grpc}"), "--http", &format!("127.0.0.1:{http}")])
        .args(["--token", TOKEN, "--demo"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _server = Server(server);
    let url = format!("http://127.0.0.1:{http}");
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let client = reqwest::Client::new();
        let start = Instant::now();
        while client.get(format!("{url}/readyz")).send().await.map_or(true, |r| !r.status().is_success()) {
            assert!(start.elapsed() < Duration::from_secs(30), "the server on the small disk did not become ready");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let demo = Demo::load();
        let query = &demo.queries[0];
        let localise = || {
            client.post(format!("{url}/v1/localize")).json(&json!({
                "lat": query.lat, "lon": query.lon, "accuracy_m": 5.0, "objects": objects_json(&query.objects)
            }))
        };
        let before: Value = localise().send().await.unwrap().json().await.unwrap();
        assert_eq!(before["status"], "localised", "{before}");

        // Drives at new places (shifted north), until the disk says no.
        let base = demo.keyframes();
        let (mut refused, mut stored_drives) = (None, 0u32);
        for drive in 1..200u64 {
            let keyframes: Vec<Value> = base
                .iter()
                .enumerate()
                .map(|(i, k)| {
                    let set = objloc_core::codec::decode(&k.objects).unwrap();
                    json!({"id": drive * 100_000 + i as u64, "lat": k.lat + 0.01 * drive as f64, "lon": k.lon,
                           "height_m": k.height_m, "q_wxyz": k.q_wxyz, "objects": objects_json(&set)})
                })
                .collect();
            let tiles_before: Value = client.get(format!("{url}/v1/tiles")).send().await.unwrap().json().await.unwrap();
            let r = client
                .post(format!("{url}/v1/keyframes"))
                .bearer_auth(TOKEN)
                .json(&json!({"keyframes": keyframes}))
                .send()
                .await
                .unwrap();
            match r.status().as_u16() {
                200 => stored_drives += 1,
                507 => {
                    let body: Value = r.json().await.unwrap();
                    refused = Some((drive, body, tiles_before));
                    break;
                }
                s => panic!("upload of drive {drive}: {s} {}", r.text().await.unwrap()),
            }
        }
        let (drive, body, tiles_before) = refused.expect("200 drives fitted on a 16 MiB disk: nothing was refused");
        assert!(stored_drives >= 1, "the first drive after the demo map should fit");
        assert_eq!(body["error"], "store_full", "{body}");
        let message = body["message"].as_str().unwrap();
        assert!(message.contains("nothing was written") && message.contains("min_free_bytes"), "{message}");

        // Nothing of the refused upload is visible. (Retrying it is not
        // asserted: a smaller write may still fit above the reserve, and
        // sled may reclaim space between two requests.)
        let tiles_after: Value = client.get(format!("{url}/v1/tiles")).send().await.unwrap().json().await.unwrap();
        assert_eq!(tiles_after, tiles_before, "the refused upload changed the map");
        eprintln!("drive {drive} refused after {stored_drives} stored: {}", body["message"]);

        // Serving goes on: localisation, readiness, tile reads, deletes.
        let after: Value = localise().send().await.unwrap().json().await.unwrap();
        assert_eq!(after["status"], "localised", "{after}");
        assert_eq!(
            after["t_tile_from_vehicle"], before["t_tile_from_vehicle"],
            "the same query on the same map answers the same"
        );
        assert!(client.get(format!("{url}/readyz")).send().await.unwrap().status().is_success());
        let tiles = tiles_after["tiles"].as_array().expect("tiles listing");
        let key = tiles.last().unwrap()["key"].as_str().unwrap().to_string();
        let got = client.get(format!("{url}/v1/tiles/{key}")).send().await.unwrap();
        assert!(got.status().is_success(), "reading tile {key} on a full disk: {}", got.status());
        let deleted = client.delete(format!("{url}/v1/tiles/{key}")).bearer_auth(TOKEN).send().await.unwrap();
        assert!(
            deleted.status().is_success(),
            "deleting on a full disk: {} {}",
            deleted.status(),
            deleted.text().await.unwrap()
        );
        let tiles_now: Value = client.get(format!("{url}/v1/tiles")).send().await.unwrap().json().await.unwrap();
        assert_eq!(tiles_now["tiles"].as_array().unwrap().len(), tiles.len() - 1, "the delete took effect");
        let metrics = client.get(format!("{url}/metrics")).send().await.unwrap().text().await.unwrap();
        assert!(metrics.contains("objloc_store_full_refusals_total"), "refusals are counted");
    });
}
