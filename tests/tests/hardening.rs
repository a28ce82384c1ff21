//! Hardening, second round (issue 26), on a real server over loopback: a
//! made-up token buys no budget of its own, the mapped length follows
//! deletes, and keyframe ids have one range on every transport.

mod common;

use common::{upload_demo, with_token, Server, TOKEN};
use objloc_client::keyframe_message;
use objloc_demo::Demo;
use objloc_proto::v1 as pb;

/// One HTTP localisation (one object: refused or not, it is answered).
fn query() -> serde_json::Value {
    serde_json::json!({"lat": 49.0112, "lon": 8.4233, "accuracy_m": 5.0,
                       "objects": [{"x": 1.0, "y": 2.0, "z": 0.0, "class": 80}]})
}

/// Sends `n` localisations, each with the bearer token `token(i)` (none
/// when `None`); returns (answered, rate-limited, seconds taken).
async fn flood(s: &Server, n: usize, token: impl Fn(usize) -> Option<String>) -> (usize, usize, f64) {
    let http = reqwest::Client::new();
    let start = std::time::Instant::now();
    let (mut ok, mut limited) = (0, 0);
    for i in 0..n {
        let mut r = http.post(s.url("/v1/localize")).json(&query());
        if let Some(t) = token(i) {
            r = r.bearer_auth(t);
        }
        match r.send().await.unwrap().status().as_u16() {
            200 => ok += 1,
            429 => limited += 1,
            other => panic!("status {other}"),
        }
    }
    (ok, limited, start.elapsed().as_secs_f64())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_made_up_token_is_limited_exactly_like_no_token() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.rate_limit_per_s = 20.0;
        st.rate_limit_burst = 50.0;
    })
    .await;
    // The bound: the burst, and what the rate refills while the flood runs.
    let bound = |secs: f64| 50 + (20.0 * secs).ceil() as usize + 1;
    let (ok, limited, secs) = flood(&s, 300, |i| Some(format!("made-up-{i:06}-{}", i * 7919))).await;
    assert!(ok <= bound(secs), "{ok} answers to 300 made-up tokens in {secs:.2} s (bound {})", bound(secs));
    assert_eq!(ok + limited, 300);
    s.stop().await;
    // No token, on a fresh server: the same bound.
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.rate_limit_per_s = 20.0;
        st.rate_limit_burst = 50.0;
    })
    .await;
    let (none_ok, _, secs) = flood(&s, 300, |_| None).await;
    assert!(none_ok <= bound(secs) && none_ok >= 50, "{none_ok} answers without a token");
    // A verified token has a budget of its own, not the address's.
    let (token_ok, _, _) = flood(&s, 40, |_| Some(TOKEN.to_string())).await;
    assert_eq!(token_ok, 40, "the operator's token is its own client");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_mapped_length_follows_deletes_and_comes_back_with_the_upload() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    upload_demo(&s, &demo).await;
    let mut admin = s.admin().await;
    let first = admin.stats(pb::StatsRequest {}).await.unwrap().into_inner();
    assert!(first.mapped_km > 0.1, "{first:?}");
    let http = reqwest::Client::new();
    let tiles: serde_json::Value = http.get(s.url("/v1/tiles")).send().await.unwrap().json().await.unwrap();
    for t in tiles["tiles"].as_array().unwrap() {
        let key = t["key"].as_str().unwrap();
        let r = http.delete(s.url(&format!("/v1/tiles/{key}"))).bearer_auth(TOKEN).send().await.unwrap();
        assert!(r.status().is_success(), "{}", r.status());
    }
    let empty = admin.stats(pb::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!((empty.keyframes, empty.mapped_km), (0, 0.0), "{empty:?}");
    upload_demo(&s, &demo).await;
    let again = admin.stats(pb::StatsRequest {}).await.unwrap().into_inner();
    assert!((again.mapped_km - first.mapped_km).abs() < 1e-9, "{} km, was {} km", again.mapped_km, first.mapped_km);
    assert_eq!(again.keyframes, first.keyframes);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keyframe_ids_beyond_int64_are_refused_on_both_transports() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    let mut k = demo.keyframes().remove(0);
    k.id = 1 << 63;
    let req = with_token(
        futures::stream::iter([pb::UploadRequest { keyframes: vec![keyframe_message(&k)], ..Default::default() }]),
        TOKEN,
    );
    let e = s.admin().await.upload_keyframes(req).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("9223372036854775807"), "{}", e.message());
    // The largest int64 is an id like any other.
    k.id = (1 << 63) - 1;
    let req = with_token(
        futures::stream::iter([pb::UploadRequest { keyframes: vec![keyframe_message(&k)], ..Default::default() }]),
        TOKEN,
    );
    assert_eq!(s.admin().await.upload_keyframes(req).await.unwrap().into_inner().stored, 1);
    // HTTP JSON: 2⁶³ is refused with a 400, naming the range.
    let objects: Vec<serde_json::Value> =
        (0..5).map(|i| serde_json::json!({"x": i as f64, "y": 1.0, "z": 0.0, "class": 80})).collect();
    let body = format!(
        r#"{{"keyframes": [{{"id": 9223372036854775808, "lat": 49.0112, "lon": 8.4233, "height_m": 0.0,
            "q_wxyz": [1.0, 0.0, 0.0, 0.0], "objects": {}}}]}}"#,
        serde_json::Value::Array(objects)
    );
    let r = reqwest::Client::new()
        .post(s.url("/v1/keyframes"))
        .bearer_auth(TOKEN)
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    assert!(r.text().await.unwrap().contains("9223372036854775807"));
    let openapi: serde_json::Value = reqwest::get(s.url("/openapi.json")).await.unwrap().json().await.unwrap();
    let id = &openapi["components"]["schemas"]["KeyframeJson"]["properties"]["id"];
    assert_eq!((id["format"].as_str(), id["maximum"].as_i64()), (Some("int64"), Some(i64::MAX)), "{id}");
    s.stop().await;
}

/// Whether the server closes `peer` within `secs` seconds (what it sends
/// before, HTTP/2 SETTINGS or pings, is read and dropped).
async fn closed_within(peer: &mut tokio::net::TcpStream, secs: u64) -> bool {
    use tokio::io::AsyncReadExt;
    let mut buf = [0u8; 1024];
    let read_to_end = async {
        while let Ok(n) = peer.read(&mut buf).await {
            if n == 0 {
                break;
            }
        }
    };
    tokio::time::timeout(std::time::Duration::from_secs(secs), read_to_end).await.is_ok()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_peer_is_closed_on_both_ports_within_the_head_bound() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.http_header_read_timeout_ms = 1_000).await;
    // Peers that connect and send nothing, and one that sends half a preface.
    let mut grpc = tokio::net::TcpStream::connect(s.grpc).await.unwrap();
    let mut http = tokio::net::TcpStream::connect(s.http).await.unwrap();
    let mut trickle = tokio::net::TcpStream::connect(s.grpc).await.unwrap();
    tokio::io::AsyncWriteExt::write_all(&mut trickle, b"PRI * HTTP/2.0\r\n").await.unwrap();
    let start = std::time::Instant::now();
    for (name, peer) in [("gRPC", &mut grpc), ("HTTP", &mut http), ("gRPC, half a preface", &mut trickle)] {
        let closed = closed_within(peer, 5).await;
        assert!(closed, "{name}: a silent peer still open after {:.1} s", start.elapsed().as_secs_f64());
    }
    assert!(start.elapsed() < std::time::Duration::from_secs(4), "{:?}", start.elapsed());
    // A real client is served as before.
    let mut c = s.localizer().await;
    let r = c.localize(pb::LocalizeRequest { request_id: "after".into(), ..Default::default() }).await;
    assert_eq!(r.unwrap_err().code(), tonic::Code::InvalidArgument, "answered (a request without a fix)");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_address_flooding_with_the_largest_sets_leaves_another_its_answers() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    upload_demo(&s, &demo).await;
    let q = &demo.queries[0];
    let objects = |n: usize| -> Vec<serde_json::Value> {
        (0..n)
            .map(|i| {
                let o = &q.objects.objects[i % q.objects.len()];
                let d = (i / q.objects.len()) as f32 * 0.37;
                serde_json::json!({"x": o.position_m[0] + d, "y": o.position_m[1] - d, "z": o.position_m[2], "class": o.class.id()})
            })
            .collect()
    };
    let hog_body = serde_json::json!({"lat": q.lat, "lon": q.lon, "accuracy_m": 5.0, "objects": objects(512)});
    let victim_body =
        serde_json::json!({"lat": q.lat, "lon": q.lon, "accuracy_m": 5.0, "objects": objects(q.objects.len())});
    let stop = std::time::Instant::now() + std::time::Duration::from_secs(4);
    // 64 connections from 127.0.0.1, as fast as they can.
    let hogs: Vec<_> = (0..64)
        .map(|_| {
            let (url, body) = (s.url("/v1/localize"), hog_body.clone());
            tokio::spawn(async move {
                let http = reqwest::Client::new();
                let (mut ok, mut refused) = (0usize, 0usize);
                while std::time::Instant::now() < stop {
                    match http.post(&url).json(&body).send().await.unwrap().status().as_u16() {
                        200 => ok += 1,
                        503 => refused += 1,
                        other => panic!("hog: status {other}"),
                    }
                }
                (ok, refused)
            })
        })
        .collect();
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    // The victim, from 127.0.0.2, one query at a time.
    let victim = reqwest::Client::builder().local_address(std::net::IpAddr::from([127, 0, 0, 2])).build().unwrap();
    let mut ms = Vec::new();
    while std::time::Instant::now() < stop {
        let t = std::time::Instant::now();
        let r = victim.post(s.url("/v1/localize")).json(&victim_body).send().await.unwrap();
        assert_eq!(r.status(), 200, "the victim was refused: {}", r.text().await.unwrap());
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (mut ok, mut refused) = (0, 0);
    for h in hogs {
        let (o, r) = h.await.unwrap();
        ok += o;
        refused += r;
    }
    ms.sort_by(f64::total_cmp);
    println!(
        "victim: {} queries, p50 {:.1} ms, p99 {:.1} ms; hog: {ok} answered, {refused} refused beyond its share",
        ms.len(),
        ms[ms.len() / 2],
        ms[(ms.len() * 99 / 100).min(ms.len() - 1)]
    );
    assert!(ms.len() >= 10, "{} victim queries in 3.7 s", ms.len());
    assert!(ok > 0, "the hog is served too, in its turns: {ok} answered, {refused} refused");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_sockets_filling_the_server_make_room_for_a_real_client() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.max_connections = 200;
        st.max_connections_per_client = 64;
    })
    .await;
    // 200 zero-byte connections from four addresses (50 each, within the
    // per-client bound), half on each port: the server is full.
    let mut silent = Vec::new();
    for i in 0..200u32 {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.bind(std::net::SocketAddr::from(([127, 0, 0, 10 + (i % 4) as u8], 0))).unwrap();
        let to = if i % 2 == 0 { s.grpc } else { s.http };
        silent.push(socket.connect(to).await.unwrap());
    }
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    // A real client, on both transports, is answered: each new connection
    // pushes out the oldest silent one.
    for round in 0..5 {
        let r = reqwest::Client::new().post(s.url("/v1/localize")).json(&query()).send().await;
        assert_eq!(r.map(|r| r.status().as_u16()).ok(), Some(200), "HTTP round {round}");
        let mut c = s.localizer().await;
        let e = c.localize(pb::LocalizeRequest { request_id: format!("r{round}"), ..Default::default() }).await;
        assert_eq!(e.unwrap_err().code(), tonic::Code::InvalidArgument, "gRPC round {round}: answered");
    }
    let metrics = reqwest::get(s.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("objloc_connections_evicted_total"), "evictions are counted");
    drop(silent);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_http2_connection_without_streams_is_closed_after_the_idle_bound() {
    use tokio::io::AsyncWriteExt;
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| st.http2_idle_timeout_ms = 1_000).await;
    // A gRPC peer that handshakes (preface + SETTINGS, then SETTINGS ACK)
    // and opens no stream: closed after the idle bound, pings or not.
    let mut peer = tokio::net::TcpStream::connect(s.grpc).await.unwrap();
    peer.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00").await.unwrap();
    peer.write_all(b"\x00\x00\x00\x04\x01\x00\x00\x00\x00").await.unwrap();
    let start = std::time::Instant::now();
    assert!(closed_within(&mut peer, 5).await, "a stream-less HTTP/2 connection still open after 5 s");
    assert!(start.elapsed() >= std::time::Duration::from_millis(900), "closed before the bound: {:?}", start.elapsed());
    // A client that calls is not cut between calls shorter than the bound.
    let mut c = s.localizer().await;
    for i in 0..3 {
        let r = c.localize(pb::LocalizeRequest { request_id: format!("i{i}"), ..Default::default() }).await;
        assert_eq!(r.unwrap_err().code(), tonic::Code::InvalidArgument, "call {i} answered");
        tokio::time::sleep(std::time::Duration::from_millis(600)).await;
    }
    s.stop().await;
}
