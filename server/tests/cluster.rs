//! Cluster faults, for real: a `nats-server -js` (scripts/setup-nats.sh
//! installs it) and `objloc-server` nodes as child processes on loopback.
//! Each test checks one fault of issue 13: a node killed with -9 while it
//! replicates, NATS down and back, two nodes writing the same tiles at once;
//! then issue 24's drives over two nodes and issue 25's regional nodes (and
//! the renaming of a bucket from before them).

use std::collections::BTreeSet;
use std::path::Path;
use std::time::{Duration, Instant};

use futures::StreamExt as _;
use objloc_demo::Demo;
use objloc_server::cluster::local::{nats_server_binary, Nats, Node};
use serde_json::{json, Value};

const TOKEN: &str = "cluster-test-token";

fn bin() -> &'static Path {
    Path::new(env!("CARGO_BIN_EXE_objloc-server"))
}

fn nats_bin() -> std::path::PathBuf {
    nats_server_binary().expect("a nats-server for the cluster tests (scripts/setup-nats.sh)")
}

/// The HTTP upload form of demo keyframe `k`, under `id`, in the unnamed
/// drive (a landmark map fuses each upload of it as it comes).
fn keyframe_json(id: u64, k: &objloc_core::keyframe::KeyframeUpload) -> Value {
    let k = objloc_core::keyframe::KeyframeUpload { id, drive: String::new(), ..k.clone() };
    objloc_core::io::http_json::keyframe(&k).unwrap()
}

async fn readyz(http: &reqwest::Client, node: &Node) -> Option<Value> {
    let r = http.get(format!("{}/readyz", node.url())).timeout(Duration::from_secs(2)).send().await.ok()?;
    r.json().await.ok()
}

fn applied(r: &Value) -> u64 {
    r["cluster"]["applied_sequence"].as_u64().unwrap_or(0)
}

/// Waits until `node` answers ready (at most 30 s).
async fn wait_ready(http: &reqwest::Client, node: &mut Node) -> Value {
    let start = Instant::now();
    loop {
        if let Some(r) = readyz(http, node).await.filter(|r| r["ready"] == true) {
            return r;
        }
        assert!(node.exited().is_none(), "the node exited:\n{}", node.log_tail());
        assert!(start.elapsed() < Duration::from_secs(30), "the node did not get ready:\n{}", node.log_tail());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Waits until every node has applied what `leader` has (at most 30 s).
async fn wait_converged(http: &reqwest::Client, leader: &Node, nodes: &[&Node]) -> u64 {
    let target = applied(&readyz(http, leader).await.expect("the leader answers"));
    let start = Instant::now();
    for n in nodes {
        loop {
            if readyz(http, n).await.is_some_and(|r| applied(&r) >= target) {
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(30), "a node did not converge:\n{}", n.log_tail());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    target
}

async fn upload(http: &reqwest::Client, node: &Node, keyframes: Vec<Value>) -> reqwest::Response {
    http.post(format!("{}/v1/keyframes", node.url()))
        .bearer_auth(TOKEN)
        .json(&json!({"keyframes": keyframes}))
        .timeout(Duration::from_secs(30))
        .send()
        .await
        .expect("the node answers")
}

/// The map as a node serves it: every tile's listing and content.
async fn map_of(http: &reqwest::Client, node: &Node) -> (Value, Vec<Value>) {
    let tiles: Value = http.get(format!("{}/v1/tiles", node.url())).send().await.unwrap().json().await.unwrap();
    let mut content = Vec::new();
    for t in tiles["tiles"].as_array().unwrap() {
        let key = t["key"].as_str().unwrap();
        let mut view: Value =
            http.get(format!("{}/v1/tiles/{key}/view", node.url())).send().await.unwrap().json().await.unwrap();
        view.as_object_mut().unwrap().remove("updated");
        content.push(view);
    }
    (tiles, content)
}

/// Every keyframe id a keyframe map holds, with how often it is there.
async fn ids_of(http: &reqwest::Client, node: &Node) -> Vec<u64> {
    let tiles: Value = http.get(format!("{}/v1/tiles", node.url())).send().await.unwrap().json().await.unwrap();
    let mut ids = Vec::new();
    for t in tiles["tiles"].as_array().unwrap() {
        let key = t["key"].as_str().unwrap();
        let d: Value = http.get(format!("{}/v1/tiles/{key}", node.url())).send().await.unwrap().json().await.unwrap();
        ids.extend(d["keyframe_list"].as_array().unwrap().iter().map(|k| k["id"].as_u64().unwrap()));
    }
    ids
}

#[test]
fn a_node_killed_during_replication_restarts_and_converges_with_nothing_lost_or_twice() {
    let dir = tempfile::tempdir().unwrap();
    let _nats = Nats::start(&nats_bin(), &dir.path().join("nats")).unwrap();
    let url = _nats.url();
    let mut a = Node::start(bin(), &dir.path().join("a"), &url, "a", &["--token", TOKEN]).unwrap();
    let mut b = Node::start(bin(), &dir.path().join("b"), &url, "b", &["--token", TOKEN]).unwrap();
    let base = Demo::load().keyframes();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let http = reqwest::Client::new();
        wait_ready(&http, &mut a).await;
        wait_ready(&http, &mut b).await;
        // Node a takes 40 uploads of 20 new keyframes, one after another, while
        // node b is killed again and again as soon as it has caught up — i.e.
        // while it applies the records streaming in.
        let uploads = {
            let (http, url, base) = (http.clone(), a.url(), base.clone());
            tokio::spawn(async move {
                let mut expected = BTreeSet::new();
                for batch in 0u64..40 {
                    let kfs: Vec<Value> = base
                        .iter()
                        .skip((batch as usize * 8) % 200)
                        .take(20)
                        .enumerate()
                        .map(|(i, k)| keyframe_json(batch * 1000 + i as u64, k))
                        .collect();
                    let r = http
                        .post(format!("{url}/v1/keyframes"))
                        .bearer_auth(TOKEN)
                        .json(&json!({"keyframes": kfs}))
                        .send()
                        .await
                        .unwrap();
                    assert!(r.status().is_success(), "{}", r.text().await.unwrap());
                    expected.extend((0..20).map(|i| batch * 1000 + i));
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
                expected
            })
        };
        let mut kills = Vec::new();
        while !uploads.is_finished() {
            tokio::time::sleep(Duration::from_millis(15)).await;
            let behind = readyz(&http, &b).await.map(|r| applied(&r));
            b.kill9();
            kills.push(behind);
            b.restart().unwrap();
            wait_ready(&http, &mut b).await;
        }
        let expected = uploads.await.unwrap();
        eprintln!("node b killed {} times, at applied sequences {kills:?}", kills.len());
        assert!(kills.len() >= 2, "node b was killed during the uploads ({kills:?})");
        b.restart().unwrap();
        wait_ready(&http, &mut b).await;
        let sequence = wait_converged(&http, &a, &[&b]).await;
        assert!(sequence > 600, "30 uploads of 20 keyframes are more than 600 records ({sequence})");
        for node in [&a, &b] {
            let ids = ids_of(&http, node).await;
            let unique: BTreeSet<u64> = ids.iter().copied().collect();
            assert_eq!(unique.len(), ids.len(), "no keyframe twice");
            assert_eq!(unique, expected, "every acknowledged keyframe, none other");
        }
        assert_eq!(map_of(&http, &a).await, map_of(&http, &b).await, "the same map on both nodes");
    });
}

#[test]
fn without_nats_localisation_goes_on_uploads_fail_fast_and_after_it_returns_all_converge() {
    let dir = tempfile::tempdir().unwrap();
    let mut nats = Nats::start(&nats_bin(), &dir.path().join("nats")).unwrap();
    let url = nats.url();
    let mut a = Node::start(bin(), &dir.path().join("a"), &url, "a", &["--token", TOKEN, "--demo"]).unwrap();
    let demo = Demo::load();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let http = reqwest::Client::new();
        wait_ready(&http, &mut a).await;
        let mut b = Node::start(bin(), &dir.path().join("b"), &url, "b", &["--token", TOKEN]).unwrap();
        wait_ready(&http, &mut b).await;
        wait_converged(&http, &a, &[&b]).await;
        nats.kill();
        let start = Instant::now();
        while readyz(&http, &b).await.is_some_and(|r| r["cluster"]["connected"] == true) {
            assert!(start.elapsed() < Duration::from_secs(10), "the node did not notice NATS is gone");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        // Localisation from the local copy, on both nodes.
        for node in [&a, &b] {
            let q = &demo.queries[0];
            let body = objloc_core::io::http_json::localize_body(&q.objects, q.lat, q.lon, 5.0);
            let r: Value = http
                .post(format!("{}/v1/localize", node.url()))
                .json(&body)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            assert_eq!(r["status"], "localised", "{r}");
            assert!(r["map_sequence"].as_u64().unwrap() > 0);
            let ready = readyz(&http, node).await.unwrap();
            assert_eq!(ready["ready"], true, "a node without NATS still serves: {ready}");
        }
        // Writes fail at once, clearly, and write nothing locally.
        let before = map_of(&http, &a).await;
        let kf = keyframe_json(777_000, &demo.keyframes()[0]);
        let t = Instant::now();
        let r = upload(&http, &a, vec![kf.clone()]).await;
        let took = t.elapsed();
        assert_eq!(r.status(), reqwest::StatusCode::SERVICE_UNAVAILABLE);
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["error"], "map_store_unavailable", "{body}");
        assert!(body["message"].as_str().unwrap().contains("map store unavailable"), "{body}");
        assert!(took < Duration::from_secs(2), "fails fast ({took:?})");
        assert_eq!(map_of(&http, &a).await, before, "nothing written locally");
        // NATS back: the write goes through and both nodes have it.
        nats.restart().unwrap();
        let start = Instant::now();
        loop {
            let r = upload(&http, &a, vec![kf.clone()]).await;
            if r.status().is_success() {
                let o: Value = r.json().await.unwrap();
                assert_eq!(o["stored"], 1, "{o}");
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(20), "uploads did not recover after NATS returned");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        wait_converged(&http, &a, &[&b]).await;
        assert!(ids_of(&http, &b).await.contains(&777_000), "the other node has the write made after NATS returned");
        assert_eq!(map_of(&http, &a).await, map_of(&http, &b).await);
    });
}

#[test]
fn two_nodes_fusing_into_the_same_tiles_at_once_end_in_one_state_with_both_writes() {
    let dir = tempfile::tempdir().unwrap();
    let _nats = Nats::start(&nats_bin(), &dir.path().join("nats")).unwrap();
    let url = _nats.url();
    let args = ["--token", TOKEN, "--map-kind", "landmarks"];
    let mut a = Node::start(bin(), &dir.path().join("a"), &url, "a", &args).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let base = Demo::load().keyframes();
    rt.block_on(async {
        let http = reqwest::Client::new();
        wait_ready(&http, &mut a).await;
        let mut b = Node::start(bin(), &dir.path().join("b"), &url, "b", &args).unwrap();
        wait_ready(&http, &mut b).await;
        // The same drive split between the nodes: every tile gets both halves at once.
        let half = |parity: usize| -> Vec<Value> {
            base.iter().enumerate().filter(|(i, _)| i % 2 == parity).map(|(i, k)| keyframe_json(i as u64, k)).collect()
        };
        let (ra, rb) = tokio::join!(upload(&http, &a, half(0)), upload(&http, &b, half(1)));
        let (oa, ob): (Value, Value) = (ra.json().await.unwrap(), rb.json().await.unwrap());
        assert_eq!(oa["stored"].as_u64().unwrap() + ob["stored"].as_u64().unwrap(), base.len() as u64, "{oa} {ob}");
        wait_converged(&http, &a, &[&b]).await;
        wait_converged(&http, &b, &[&a]).await;
        let (map_a, map_b) = (map_of(&http, &a).await, map_of(&http, &b).await);
        assert!(!map_a.1.is_empty());
        assert_eq!(map_a, map_b, "one state on both nodes");
        // Both writes are in the map: the whole drive again changes nothing.
        let all: Vec<Value> = base.iter().enumerate().map(|(i, k)| keyframe_json(i as u64, k)).collect();
        let again: Value = upload(&http, &b, all).await.json().await.unwrap();
        assert_eq!(again["stored"], 0, "{again}");
        assert_eq!(again["unchanged"], base.len(), "{again}");
    });
}

#[test]
fn a_drive_split_between_two_nodes_and_another_ended_at_once_are_fused_into_one_map() {
    // Issue 24: drives, not requests, are fused; a drive's keyframes may
    // arrive on any node, and two drives may end on two nodes at once.
    let dir = tempfile::tempdir().unwrap();
    let _nats = Nats::start(&nats_bin(), &dir.path().join("nats")).unwrap();
    let url = _nats.url();
    let args = ["--token", TOKEN, "--map-kind", "landmarks"];
    let mut a = Node::start(bin(), &dir.path().join("a"), &url, "a", &args).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let as_drive = |name: &str, north_deg: f64| -> Vec<Value> {
        Demo::load()
            .keyframes()
            .into_iter()
            .map(|mut k| {
                k.drive = name.to_string();
                k.lat += north_deg;
                objloc_core::io::http_json::keyframe(&k).unwrap()
            })
            .collect()
    };
    let (x, y) = (as_drive("x", 0.0), as_drive("y", 0.02));
    rt.block_on(async {
        let http = reqwest::Client::new();
        wait_ready(&http, &mut a).await;
        let mut b = Node::start(bin(), &dir.path().join("b"), &url, "b", &args).unwrap();
        wait_ready(&http, &mut b).await;
        let post = |node: &Node, keyframes: Vec<Value>, close: Vec<&str>| {
            http.post(format!("{}/v1/keyframes", node.url()))
                .bearer_auth(TOKEN)
                .json(&json!({"keyframes": keyframes, "close_drives": close}))
                .timeout(Duration::from_secs(60))
                .send()
        };
        // Drive x: every other keyframe on each node, staged on both at once.
        let half =
            |parity: usize| x.iter().enumerate().filter(|(i, _)| i % 2 == parity).map(|(_, k)| k.clone()).collect();
        let (ra, rb) = tokio::join!(post(&a, half(0), vec![]), post(&b, half(1), vec![]));
        let (oa, ob): (Value, Value) = (ra.unwrap().json().await.unwrap(), rb.unwrap().json().await.unwrap());
        assert_eq!(oa["stored"].as_u64().unwrap() + ob["stored"].as_u64().unwrap(), x.len() as u64, "{oa} {ob}");
        assert_eq!(oa["fused"], 0, "staged until the drive ends: {oa}");
        wait_converged(&http, &a, &[&b]).await;
        // Drive x ends on node b while drive y arrives whole on node a and ends there.
        let (rx, ry) = tokio::join!(post(&b, vec![], vec!["x"]), post(&a, y.clone(), vec!["y"]));
        let (ox, oy): (Value, Value) = (rx.unwrap().json().await.unwrap(), ry.unwrap().json().await.unwrap());
        assert_eq!(
            (ox["fused"].as_u64(), oy["fused"].as_u64()),
            (Some(x.len() as u64), Some(y.len() as u64)),
            "{ox} {oy}"
        );
        wait_converged(&http, &a, &[&b]).await;
        wait_converged(&http, &b, &[&a]).await;
        let (map_a, map_b) = (map_of(&http, &a).await, map_of(&http, &b).await);
        assert_eq!(map_a, map_b, "one map on both nodes");
        // Both drives are in it: landmarks in x's tiles and in y's, 2 km north.
        let lats: Vec<f64> = map_a.0["tiles"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|t| t["landmarks"].as_u64().unwrap_or(0) > 0)
            .map(|t| t["lat"].as_f64().unwrap())
            .collect();
        let x_lat = x[0]["lat"].as_f64().unwrap();
        assert!(lats.iter().any(|l| (l - x_lat).abs() < 0.01), "x's landmarks: {lats:?}");
        assert!(lats.iter().any(|l| (l - x_lat - 0.02).abs() < 0.01), "y's landmarks: {lats:?}");
        // Either drive again, on the other node: nothing changes.
        let again: Value = post(&b, y.clone(), vec!["y"]).await.unwrap().json().await.unwrap();
        assert_eq!((again["stored"].as_u64(), again["fused"].as_u64()), (Some(0), Some(0)), "{again}");
    });
}

/// The tiles a node serves, by key, with their keyframe counts.
async fn tiles_of(http: &reqwest::Client, node: &Node) -> Vec<(String, u64)> {
    let tiles: Value = http.get(format!("{}/v1/tiles", node.url())).send().await.unwrap().json().await.unwrap();
    let mut out: Vec<(String, u64)> = tiles["tiles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| (t["key"].as_str().unwrap().to_string(), t["keyframes"].as_u64().unwrap_or(0)))
        .collect();
    out.sort();
    out
}

/// The zoom-12 cell of a tile key `17-x-y`.
fn cell_of(key: &str) -> String {
    let t = objloc_core::geo::TileKey::parse(key).unwrap();
    format!("12/{}/{}", t.x >> 5, t.y >> 5)
}

/// The zoom-12 cells of the demo map's tiles.
fn cells_of_the_demo(demo: &Demo) -> BTreeSet<String> {
    demo.keyframes().iter().map(|k| cell_of(&objloc_core::geo::TileKey::of(k.lat, k.lon).to_string())).collect()
}

/// The first `take` demo keyframes 0.2° (22 km) north, ids from `id0`:
/// another district of the city.
fn north_of_the_demo(demo: &Demo, id0: u64, take: usize) -> Vec<Value> {
    demo.keyframes()
        .iter()
        .take(take)
        .enumerate()
        .map(|(i, k)| {
            let mut k = k.clone();
            k.lat += 0.2;
            keyframe_json(id0 + i as u64, &k)
        })
        .collect()
}

#[test]
fn a_regional_node_follows_serves_and_stores_its_cells_only_and_refuses_the_rest() {
    // Issue 25: a node may follow a region of the map (JetStream subject
    // filters on the tile's cells); it refuses queries and writes outside it.
    let dir = tempfile::tempdir().unwrap();
    let _nats = Nats::start(&nats_bin(), &dir.path().join("nats")).unwrap();
    let url = _nats.url();
    let mut a = Node::start(bin(), &dir.path().join("a"), &url, "a", &["--token", TOKEN, "--demo"]).unwrap();
    let demo = Demo::load();
    let north = |id0, take| north_of_the_demo(&demo, id0, take);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let http = reqwest::Client::new();
        wait_ready(&http, &mut a).await;
        assert!(upload(&http, &a, north(100_000, usize::MAX)).await.status().is_success());
        let all = tiles_of(&http, &a).await;
        // The region: the zoom-12 cells of the demo's tiles (the copy lies in none).
        let demo_cells = cells_of_the_demo(&demo);
        let region = demo_cells.iter().cloned().collect::<Vec<_>>().join(",");
        let inside = |key: &str| demo_cells.contains(&cell_of(key));
        let want: Vec<(String, u64)> = all.iter().filter(|(k, _)| inside(k)).cloned().collect();
        assert!(!want.is_empty() && want.len() < all.len(), "tiles in and out of the region: {all:?}");
        let mut b =
            Node::start(bin(), &dir.path().join("b"), &url, "b", &["--token", TOKEN, "--region", &region]).unwrap();
        let ready = wait_ready(&http, &mut b).await;
        assert_eq!(ready["cluster"]["lag_records"], 0, "caught up with its region: {ready}");
        // Its totals are its region's: the same bytes per km of road as the whole map's, half its road.
        let whole = readyz(&http, &a).await.unwrap();
        let per_km = |r: &Value| r["map_bytes_per_km"].as_f64().unwrap();
        assert!((per_km(&ready) / per_km(&whole) - 1.0).abs() < 0.2, "{ready} {whole}");
        assert_eq!(tiles_of(&http, &b).await, want, "the region's tiles, none other");
        // Queries: inside, as the whole map answers; outside, refused.
        let q = &demo.queries[0];
        let ask = |node: &Node, lat: f64| {
            http.post(format!("{}/v1/localize", node.url()))
                .json(&objloc_core::io::http_json::localize_body(&q.objects, lat, q.lon, 5.0))
                .send()
        };
        let (ra, rb) = (ask(&a, q.lat).await.unwrap(), ask(&b, q.lat).await.unwrap());
        let (ra, rb): (Value, Value) = (ra.json().await.unwrap(), rb.json().await.unwrap());
        assert_eq!(rb["status"], "localised", "{rb}");
        assert_eq!(rb["pose"], ra["pose"], "the same answer as the whole map's");
        let out = ask(&b, q.lat + 0.2).await.unwrap();
        assert_eq!(out.status(), reqwest::StatusCode::MISDIRECTED_REQUEST);
        let body: Value = out.json().await.unwrap();
        assert_eq!(body["error"], "outside_region", "{body}");
        assert!(body["message"].as_str().unwrap().contains("does not follow"), "{body}");
        let there: Value = ask(&a, q.lat + 0.2).await.unwrap().json().await.unwrap();
        assert_eq!(there["status"], "localised", "the full node answers there: {there}");
        // Writes: refused, nothing written anywhere.
        let r = upload(&http, &b, north(900_000, 3)).await;
        assert_eq!(r.status(), reqwest::StatusCode::MISDIRECTED_REQUEST);
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["error"], "regional_read_only", "{body}");
        assert_eq!(tiles_of(&http, &a).await, all, "nothing written");
        // Live: new keyframes in both districts; b gets its own only.
        let mut home_kf = demo.keyframes()[5].clone();
        home_kf.lon += 0.000_05;
        let r = upload(&http, &a, vec![keyframe_json(500_000, &home_kf), north(600_000, 1).remove(0)]).await;
        assert!(r.status().is_success());
        let all = tiles_of(&http, &a).await;
        let want: Vec<(String, u64)> = all.iter().filter(|(k, _)| inside(k)).cloned().collect();
        let start = Instant::now();
        while tiles_of(&http, &b).await != want {
            assert!(start.elapsed() < Duration::from_secs(30), "the regional node did not follow:\n{}", b.log_tail());
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let ids = ids_of(&http, &b).await;
        assert!(ids.contains(&500_000) && ids.iter().all(|&i| i < 100_000 || i == 500_000), "{ids:?}");
        // Its copy is of its region: started as a whole-map node, or for
        // other cells, on the same --data, it refuses to start.
        b.kill9();
        for args in [vec!["--token", TOKEN], vec!["--token", TOKEN, "--region", "12/0/0"]] {
            let mut c = Node::start(bin(), &dir.path().join("b"), &url, "b", &args).unwrap();
            let start = Instant::now();
            while c.exited().is_none() {
                assert!(start.elapsed() < Duration::from_secs(20), "it started: {}", c.log_tail());
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            assert!(c.log_tail().contains("is a copy of region"), "{}", c.log_tail());
        }
    });
}

/// Makes the bucket what a build before regions wrote: every tile record
/// under its old name (`r{tree}.{hex}`), no `layout`. Each new name is
/// purged before its old one is put, so a copy replaying the stream ends
/// with the record.
async fn rename_to_the_layout_before_regions(nats: &str) {
    let js = async_nats::jetstream::new(async_nats::connect(nats).await.unwrap());
    let kv = js.get_key_value("objloc_map").await.unwrap();
    let names: Vec<String> = kv.keys().await.unwrap().map(Result::unwrap).collect().await;
    let mut renamed = 0;
    for name in names.iter().filter(|n| n.starts_with("t.")) {
        let value = kv.get(name).await.unwrap().expect("a listed key has a value");
        let old = name.splitn(5, '.').last().unwrap().to_string();
        kv.purge(name).await.unwrap();
        kv.put(&old, value).await.unwrap();
        renamed += 1;
    }
    assert!(renamed > 100, "tile records renamed ({renamed})");
    kv.purge("layout").await.unwrap();
}

/// The bucket's layout, and then the names that hold a value. In that
/// order: the layout is written after the last purge, so names listed after
/// reading it are the renamed bucket's (listed first, they could predate
/// purges still under way when the layout was then read).
async fn bucket_names(nats: &str) -> (Vec<String>, Option<String>) {
    let js = async_nats::jetstream::new(async_nats::connect(nats).await.unwrap());
    let kv = js.get_key_value("objloc_map").await.unwrap();
    let layout = kv.get("layout").await.unwrap().map(|v| String::from_utf8_lossy(&v).into_owned());
    let names: Vec<String> = kv.keys().await.unwrap().map(Result::unwrap).collect().await;
    (names, layout)
}

#[test]
fn a_bucket_from_before_regions_is_renamed_by_a_full_node_and_then_followed_by_a_regional_one() {
    let dir = tempfile::tempdir().unwrap();
    let _nats = Nats::start(&nats_bin(), &dir.path().join("nats")).unwrap();
    let url = _nats.url();
    let mut a = Node::start(bin(), &dir.path().join("a"), &url, "a", &["--token", TOKEN, "--demo"]).unwrap();
    let demo = Demo::load();
    let north = north_of_the_demo(&demo, 100_000, usize::MAX);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let http = reqwest::Client::new();
        wait_ready(&http, &mut a).await;
        assert!(upload(&http, &a, north).await.status().is_success());
        let before = map_of(&http, &a).await;
        a.kill9();
        rename_to_the_layout_before_regions(&url).await;
        let cells = cells_of_the_demo(&demo);
        let region = cells.iter().cloned().collect::<Vec<_>>().join(",");
        // A regional node cannot follow it yet, and says why.
        let mut early =
            Node::start(bin(), &dir.path().join("early"), &url, "early", &["--token", TOKEN, "--region", &region])
                .unwrap();
        let start = Instant::now();
        while early.exited().is_none() {
            assert!(start.elapsed() < Duration::from_secs(20), "it started: {}", early.log_tail());
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(early.log_tail().contains("written before regional nodes"), "{}", early.log_tail());
        // A full node of this build catches up, serves the same map, and renames the bucket.
        let mut c = Node::start(bin(), &dir.path().join("c"), &url, "c", &["--token", TOKEN]).unwrap();
        wait_ready(&http, &mut c).await;
        assert_eq!(map_of(&http, &c).await, before, "the old names read as before");
        let start = Instant::now();
        let names = loop {
            let (names, layout) = bucket_names(&url).await;
            if layout.as_deref() == Some("2") {
                break names;
            }
            assert!(start.elapsed() < Duration::from_secs(30), "not renamed:\n{}", c.log_tail());
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        let old = names.iter().filter(|n| objloc_server::cluster::keys::is_old_tiled_name(n)).count();
        assert_eq!(old, 0, "no old name keeps a value");
        assert!(names.iter().filter(|n| n.starts_with("t.")).count() > 100, "the records under their cells");
        assert_eq!(map_of(&http, &c).await, before, "the renaming changes no record on the node that did it");
        // The node that wrote the old map follows the purges as moves, not deletes.
        a.restart().unwrap();
        wait_ready(&http, &mut a).await;
        wait_converged(&http, &c, &[&a]).await;
        assert_eq!(map_of(&http, &a).await, before, "nothing lost on a copy that replays the renaming");
        // And a regional node now follows its part.
        let mut d =
            Node::start(bin(), &dir.path().join("d"), &url, "d", &["--token", TOKEN, "--region", &region]).unwrap();
        wait_ready(&http, &mut d).await;
        let want: Vec<(String, u64)> =
            tiles_of(&http, &c).await.into_iter().filter(|(k, _)| cells.contains(&cell_of(k))).collect();
        assert!(!want.is_empty());
        assert_eq!(tiles_of(&http, &d).await, want);
    });
}

/// Ends drive `name` on `node`; its answer (asserted a success).
async fn end_drive(http: &reqwest::Client, node: &Node, name: &str) -> Value {
    let r = http
        .post(format!("{}/v1/keyframes", node.url()))
        .bearer_auth(TOKEN)
        .json(&json!({"keyframes": [], "close_drives": [name]}))
        .timeout(Duration::from_secs(60))
        .send()
        .await
        .unwrap();
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert!(status.is_success(), "{body}");
    body
}

/// One drive named `name` of `copies` copies of the demo's keyframes, each
/// 0.02° (2.2 km) north of the last: a long drive's keyframes, in upload form.
fn long_drive(demo: &Demo, name: &str, copies: usize) -> Vec<Value> {
    let base = demo.keyframes();
    (0..copies)
        .flat_map(|copy| {
            base.iter().enumerate().map(move |(i, k)| {
                let mut k = k.clone();
                (k.drive, k.id, k.lat) = (name.into(), (copy * 1000 + i) as u64, k.lat + 0.02 * copy as f64);
                objloc_core::io::http_json::keyframe(&k).unwrap()
            })
        })
        .collect()
}

#[test]
fn a_drive_ended_with_more_records_than_jetstream_lets_wait_for_acknowledgement_is_written() {
    // Ending a drive writes its landmarks, bookkeeping, positions, fused
    // blocks and a staged removal per keyframe in one section: 5 520
    // keyframes are over 5 000 records, past what the JetStream context lets
    // await their acknowledgement at once (a write that big hung until its
    // timeout).
    let dir = tempfile::tempdir().unwrap();
    let _nats = Nats::start(&nats_bin(), &dir.path().join("nats")).unwrap();
    let url = _nats.url();
    let args = ["--token", TOKEN, "--map-kind", "landmarks"];
    let mut a = Node::start(bin(), &dir.path().join("a"), &url, "a", &args).unwrap();
    let drive = long_drive(&Demo::load(), "big", 23);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let http = reqwest::Client::new();
        wait_ready(&http, &mut a).await;
        for batch in drive.chunks(200) {
            let r = upload(&http, &a, batch.to_vec()).await;
            assert!(r.status().is_success(), "{}", r.text().await.unwrap());
        }
        let last = || objloc_server::cluster::local::stream_state(&url, "objloc_map");
        let staged = last().await.unwrap().1;
        let body = end_drive(&http, &a, "big").await;
        assert_eq!(body["fused"], drive.len(), "{body}");
        let written = last().await.unwrap().1 - staged;
        assert!(written > 5_000, "one section of more than 5 000 records ({written})");
    });
}

#[test]
fn a_drive_end_bigger_than_a_nats_message_is_written_in_parts_that_every_node_reads() {
    // NATS with a small max_payload (64 KiB, the default is 1 MiB): ending a
    // drive of 3 840 keyframes writes ~70 bytes of records for each in one
    // section — several messages' worth, as a long drive is at the default.
    let dir = tempfile::tempdir().unwrap();
    let limit = 64 * 1024;
    let _nats =
        Nats::start_with_config(&nats_bin(), &dir.path().join("nats"), &format!("max_payload: {limit}\n")).unwrap();
    let url = _nats.url();
    let demo = Demo::load();
    let cells = cells_of_the_demo(&demo);
    let region = cells.iter().cloned().collect::<Vec<_>>().join(",");
    // A regional node started before any full node (a cluster started at
    // once) has no map to follow yet, and says so (its orchestrator restarts it).
    let mut early = Node::start(bin(), &dir.path().join("early"), &url, "early", &["--region", &region]).unwrap();
    let start = Instant::now();
    while early.exited().is_none() {
        assert!(start.elapsed() < Duration::from_secs(20), "it started: {}", early.log_tail());
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(early.log_tail().contains("start one first"), "{}", early.log_tail());
    let args = ["--token", TOKEN, "--map-kind", "landmarks"];
    let mut a = Node::start(bin(), &dir.path().join("a"), &url, "a", &args).unwrap();
    let mut b = Node::start(bin(), &dir.path().join("b"), &url, "b", &args).unwrap();
    let drive = long_drive(&demo, "long", 16);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let http = reqwest::Client::new();
        for node in [&mut a, &mut b] {
            wait_ready(&http, node).await;
        }
        let mut r =
            Node::start(bin(), &dir.path().join("r"), &url, "r", &["--token", TOKEN, "--region", &region]).unwrap();
        wait_ready(&http, &mut r).await;
        for batch in drive.chunks(100) {
            let r = upload(&http, &a, batch.to_vec()).await;
            assert!(r.status().is_success(), "{}", r.text().await.unwrap());
        }
        let body = end_drive(&http, &a, "long").await;
        assert_eq!(body["fused"], drive.len(), "{body}");
        let js = async_nats::jetstream::new(async_nats::connect(&url).await.unwrap());
        let kv = js.get_key_value("objloc_map").await.unwrap();
        let part = kv.entry("journal.2").await.unwrap().expect("the drive's end was written in parts");
        assert_eq!(part.operation, async_nats::jetstream::kv::Operation::Delete, "its parts removed after it");
        // Every node reads it: the full one as the writer's map, the regional one its cells of it.
        wait_converged(&http, &a, &[&b]).await;
        let map = map_of(&http, &a).await;
        assert!(map.0["tiles"].as_array().unwrap().len() > 10, "{}", map.0);
        assert_eq!(map_of(&http, &b).await, map);
        let want: Vec<(String, u64)> =
            tiles_of(&http, &a).await.into_iter().filter(|(k, _)| cells.contains(&cell_of(k))).collect();
        assert!(!want.is_empty());
        let start = Instant::now();
        while tiles_of(&http, &r).await != want {
            assert!(start.elapsed() < Duration::from_secs(30), "the regional node did not follow:\n{}", r.log_tail());
            tokio::time::sleep(Duration::from_millis(50)).await;
        }

        // A writer that died after its commit point left a journal in
        // parts: the next section finishes it. Parts nothing names (a
        // writer that died before it) are never read.
        use objloc_server::cluster::{journal, keys};
        use objloc_server::store::{Tree, Write};
        let left: Vec<Write> =
            (0..3).map(|i| Write::put(Tree::Meta, format!("left_{i}").as_bytes(), &vec![i as u8; 30_000])).collect();
        let parts = journal::split(&left, limit).unwrap();
        assert!(parts.len() > 1);
        let mut sequences = Vec::new();
        for (i, p) in parts.iter().enumerate() {
            sequences.push(kv.put(journal::part_key(i), p.clone().into()).await.unwrap());
        }
        let unnamed = journal::split(&[Write::put(Tree::Meta, b"never_committed", b"1")], limit).unwrap();
        kv.put(journal::part_key(7), unnamed[0].clone().into()).await.unwrap();
        kv.put(keys::JOURNAL, journal::parts_message(&sequences).into()).await.unwrap();
        let mut more = demo.keyframes()[3].clone();
        (more.id, more.lon) = (90_000, more.lon + 0.000_05);
        let r_more = upload(&http, &b, vec![keyframe_json(90_000, &more)]).await;
        assert!(r_more.status().is_success(), "{}", r_more.text().await.unwrap());
        for w in &left {
            let got = kv.get(keys::record(Tree::Meta, &w.key)).await.unwrap();
            assert_eq!(got.as_deref(), w.value.as_deref(), "the left journal's records are published");
        }
        assert_eq!(kv.get(keys::record(Tree::Meta, b"never_committed")).await.unwrap(), None);
        assert_eq!(kv.get(keys::JOURNAL).await.unwrap(), None, "and the journal removed");
        assert_eq!(kv.get(journal::part_key(0)).await.unwrap(), None, "with its parts");
        wait_converged(&http, &b, &[&a]).await;
        assert_eq!(map_of(&http, &a).await, map_of(&http, &b).await);
    });
}

/// NATS and two landmark nodes with a 500 ms lease (write timeout 400 ms).
fn short_lease_cluster(dir: &Path) -> (Nats, Node, Node) {
    let nats = Nats::start(&nats_bin(), &dir.join("nats")).unwrap();
    let config = dir.join("objloc.toml");
    std::fs::write(&config, "cluster_lease_ms = 500\ncluster_write_timeout_ms = 400\n").unwrap();
    let args = ["--token", TOKEN, "--map-kind", "landmarks", "--config", config.to_str().unwrap()];
    let a = Node::start(bin(), &dir.join("a"), &nats.url(), "a", &args).unwrap();
    let b = Node::start(bin(), &dir.join("b"), &nats.url(), "b", &args).unwrap();
    (nats, a, b)
}

/// Posts an upload `body` to `node` until it is not busy (503: the lease
/// held by another node for the whole write timeout, nothing written);
/// its answer (asserted a success) and how long the last try took.
async fn until_written(http: &reqwest::Client, node: &Node, body: &Value) -> (Value, Duration) {
    loop {
        let start = Instant::now();
        let r = http
            .post(format!("{}/v1/keyframes", node.url()))
            .bearer_auth(TOKEN)
            .json(body)
            .timeout(Duration::from_secs(60))
            .send()
            .await
            .unwrap();
        if r.status() != reqwest::StatusCode::SERVICE_UNAVAILABLE {
            let status = r.status();
            let answer: Value = r.json().await.unwrap();
            assert!(status.is_success(), "{answer}");
            return (answer, start.elapsed());
        }
    }
}

/// Waits until both nodes are ready, and stages `drive` on the first.
async fn stage_on_the_first(http: &reqwest::Client, nodes: [&mut Node; 2], drive: &[Value]) {
    let [a, b] = nodes;
    wait_ready(http, a).await;
    wait_ready(http, b).await;
    for batch in drive.chunks(400) {
        until_written(http, a, &json!({ "keyframes": batch })).await;
    }
}

#[test]
fn a_write_longer_than_the_lease_keeps_it_while_another_node_tries_to_write() {
    // A lease of 500 ms (write timeout 400 ms) and a drive end that takes
    // longer (14 400 keyframes): the writer renews its lease; the other
    // node, trying to write all the while, never takes it over half-way.
    let dir = tempfile::tempdir().unwrap();
    let (_nats, mut a, mut b) = short_lease_cluster(dir.path());
    let url = _nats.url();
    let demo = Demo::load();
    let drive = long_drive(&demo, "long", 60);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let http = reqwest::Client::new();
        stage_on_the_first(&http, [&mut a, &mut b], &drive).await;
        // Every change of the lease, in order, from now on.
        let js = async_nats::jetstream::new(async_nats::connect(&url).await.unwrap());
        let kv = js.get_key_value("objloc_map").await.unwrap();
        let mut watch = kv.watch("lease").await.unwrap();
        let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let other = {
            let (http, b_url, done) = (http.clone(), b.url(), std::sync::Arc::clone(&done));
            let north = north_of_the_demo(&demo, 100_000, 40);
            tokio::spawn(async move {
                let (mut ok, mut busy) = (0, 0);
                for k in north.iter().cycle() {
                    if done.load(std::sync::atomic::Ordering::Acquire) {
                        break;
                    }
                    let r = http
                        .post(format!("{b_url}/v1/keyframes"))
                        .bearer_auth(TOKEN)
                        .json(&json!({"keyframes": [k]}))
                        .send()
                        .await
                        .unwrap();
                    if r.status().is_success() {
                        ok += 1;
                    } else {
                        assert_eq!(r.status(), reqwest::StatusCode::SERVICE_UNAVAILABLE, "{}", r.text().await.unwrap());
                        busy += 1;
                    }
                }
                (ok, busy)
            })
        };
        tokio::time::sleep(Duration::from_millis(100)).await;
        // Its end waits for the lease like any write: busy when b held it
        // for the whole write timeout; then again.
        let (body, took) = until_written(&http, &a, &json!({"keyframes": [], "close_drives": ["long"]})).await;
        done.store(true, std::sync::atomic::Ordering::Release);
        let (ok, busy) = other.await.unwrap();
        assert_eq!(body["fused"], drive.len(), "{body}");
        assert!(took > Duration::from_millis(600), "the section outlasts the lease ({took:?})");
        assert!(ok > 0 && busy > 0, "the other node wrote before and after, and waited during ({ok} ok, {busy} busy)");
        // The lease's history: a holder's lease ends with its delete, never
        // with another node's put over it; a's was renewed.
        let (mut last, mut renewals, mut changes) = (None::<String>, 0, 0);
        while let Ok(Some(Ok(e))) = tokio::time::timeout(Duration::from_millis(500), watch.next()).await {
            changes += 1;
            let holder = (e.operation == async_nats::jetstream::kv::Operation::Put)
                .then(|| serde_json::from_slice::<Value>(&e.value).unwrap()["node"].as_str().unwrap().to_string());
            if let (Some(before), Some(now)) = (&last, &holder) {
                assert_eq!(before, now, "node {now} took the lease over from {before} (change {changes})");
                renewals += usize::from(now == "a");
            }
            last = holder;
        }
        assert!(renewals >= 2, "a renewed its lease during its section ({renewals} renewals, {changes} changes)");
    });
}

#[test]
fn a_writer_paused_past_its_lease_has_its_write_refused_and_loses_nothing() {
    // The writer of a long section is stopped (SIGSTOP) for three times its
    // lease while another node takes the lease over and writes; resumed, its
    // section is refused (nothing of it written), and done again it is whole.
    let dir = tempfile::tempdir().unwrap();
    let (_nats, mut a, mut b) = short_lease_cluster(dir.path());
    let url = _nats.url();
    let demo = Demo::load();
    let drive = long_drive(&demo, "long", 60);
    let signal = |node: &Node, sig: &str| {
        let pid = node.pid().unwrap().to_string();
        assert!(std::process::Command::new("kill").args([sig, &pid]).status().unwrap().success());
    };
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let http = reqwest::Client::new();
        stage_on_the_first(&http, [&mut a, &mut b], &drive).await;
        let end = json!({"keyframes": [], "close_drives": ["long"]});
        let ending = {
            let r = http.post(format!("{}/v1/keyframes", a.url())).bearer_auth(TOKEN).json(&end).send();
            tokio::spawn(r)
        };
        // Stopped once its section has begun: it holds the lease.
        let js = async_nats::jetstream::new(async_nats::connect(&url).await.unwrap());
        let kv = js.get_key_value("objloc_map").await.unwrap();
        let start = Instant::now();
        loop {
            let holder = kv.get("lease").await.unwrap().map(|v| serde_json::from_slice::<Value>(&v).unwrap());
            if holder.is_some_and(|h| h["node"] == "a") {
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(20), "a never took the lease");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        // Into its fusion (~1 s of the section's 1.4 s), past its copy's catch-up.
        tokio::time::sleep(Duration::from_millis(150)).await;
        signal(&a, "-STOP");
        let start = Instant::now();
        let mut written = 0;
        for k in north_of_the_demo(&demo, 100_000, 40).into_iter().cycle() {
            if start.elapsed() > Duration::from_millis(1500) {
                break;
            }
            until_written(&http, &b, &json!({ "keyframes": [k] })).await;
            written += 1;
        }
        signal(&a, "-CONT");
        let refused = ending.await.unwrap().unwrap();
        assert!(written > 0, "b wrote while a was stopped");
        assert_eq!(refused.status(), reqwest::StatusCode::SERVICE_UNAVAILABLE);
        let body: Value = refused.json().await.unwrap();
        // Refused for the takeover (or, stopped before its copy caught up or
        // while it read a leftover journal, for the timeout that ran out
        // meanwhile): either way before a write of its own.
        let message = body["message"].as_str().unwrap();
        let before_a_write = ["took the write lease over", "did not reach sequence", "reading the journal: timed out"];
        assert!(before_a_write.iter().any(|m| message.contains(m)), "{body}");
        // Nothing of it was written: ended again, the whole drive is fused.
        let (body, _) = until_written(&http, &a, &end).await;
        assert_eq!(body["fused"], drive.len(), "{body}");
        wait_converged(&http, &a, &[&b]).await;
        assert_eq!(map_of(&http, &a).await, map_of(&http, &b).await);
    });
}
