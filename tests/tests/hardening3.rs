//! Hardening, third round (issue 34), on a real server over loopback:
//! connections that handshake and wait make room for those that ask,
//! one address's wrong tokens lock no operator out, and a stated accuracy
//! opens no more map than the server searches.

mod common;

use std::net::{IpAddr, SocketAddr};
use std::time::{Duration, Instant};

use common::{counter, demo_request, upload_demo, with_token, Server, TOKEN};
use objloc_demo::Demo;
use objloc_proto::v1 as pb;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The HTTP/2 client preface, an empty SETTINGS and the ACK of the server's.
const H2_HELLO: &[u8] =
    b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00\x00\x00\x00\x04\x01\x00\x00\x00\x00";
/// A PING frame (8 bytes of payload, stream 0).
const H2_PING: &[u8] = b"\x00\x00\x08\x06\x00\x00\x00\x00\x00\x01\x02\x03\x04\x05\x06\x07\x08";

/// One HTTP localisation (one object: refused or not, it is answered).
fn query() -> serde_json::Value {
    serde_json::json!({"lat": 49.0112, "lon": 8.4233, "accuracy_m": 5.0,
                       "objects": [{"x": 1.0, "y": 2.0, "z": 0.0, "class": 80}]})
}

/// Reads and drops what the server sends on `peer`, pinging (HTTP/2) when
/// it is quiet for `every`, until it closes `peer` (true) or `stop` passes.
async fn ping_until_closed(peer: &mut tokio::net::TcpStream, h2: bool, every: Duration, stop: Instant) -> bool {
    let mut buf = [0u8; 512];
    while Instant::now() < stop {
        match tokio::time::timeout(every, peer.read(&mut buf)).await {
            Ok(Ok(0) | Err(_)) => return true,
            Ok(Ok(_)) => {}
            Err(_) if h2 && peer.write_all(H2_PING).await.is_err() => return true,
            Err(_) => {}
        }
    }
    false
}

/// A gRPC channel to `to` from the local address `from`.
async fn grpc_from(to: SocketAddr, from: IpAddr) -> Result<tonic::transport::Channel, tonic::transport::Error> {
    tonic::transport::Endpoint::from_shared(format!("http://{to}"))
        .unwrap()
        .local_address(Some(from))
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
}

/// A connection from `from` that says hello and then only pings (gRPC
/// port) or sends one byte (HTTP port), reconnecting whenever it is closed,
/// until `stop`; returns how many times it connected.
async fn hello_and_wait(from: IpAddr, to: SocketAddr, h2: bool, stop: Instant) -> usize {
    let mut connects = 0;
    while Instant::now() < stop {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.bind(SocketAddr::new(from, 0)).unwrap();
        let Ok(mut peer) = socket.connect(to).await else {
            tokio::time::sleep(Duration::from_millis(5)).await;
            continue;
        };
        connects += 1;
        if peer.write_all(if h2 { H2_HELLO } else { b"G" }).await.is_err() {
            continue;
        }
        ping_until_closed(&mut peer, h2, Duration::from_millis(100), stop).await;
    }
    connects
}

/// Issue 34's first attack, scaled to the test's table: every place held by
/// connections from four addresses that send the HTTP/2 preface and SETTINGS
/// (or one byte of HTTP) and then only pings, reconnecting when closed. A
/// handshake bought a place for the 5 min idle bound, and new clients got 2
/// of 260 answered; now the flood pushes out its own when it reconnects and
/// a newcomer pushes out one of the flood's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_that_say_hello_and_wait_make_room_for_a_client_that_asks() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.max_connections = 120;
        st.max_connections_per_client = 64;
        st.max_connections_per_network = 0; // the flood's addresses are spread over networks
    })
    .await;
    let stop = Instant::now() + Duration::from_secs(8);
    let flood: Vec<_> = (0..120u8)
        .map(|i| {
            let from = IpAddr::from([127, 0, 1 + i % 4, 1]);
            let (to, h2) = if i % 3 == 0 { (s.http, false) } else { (s.grpc, true) };
            tokio::spawn(hello_and_wait(from, to, h2, stop))
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // A vehicle on another address: each localisation on a new connection
    // (the worst case: it must win a place every time).
    let victim = IpAddr::from([127, 0, 9, 1]);
    let http = reqwest::Client::builder()
        .local_address(victim)
        .pool_max_idle_per_host(0)
        .timeout(Duration::from_secs(5))
        .build()
        .unwrap();
    let (mut answered, mut asked) = (0, 0);
    for _ in 0..100 {
        asked += 1;
        let r = http.post(s.url("/v1/localize")).json(&query()).send().await;
        answered += usize::from(r.is_ok_and(|r| r.status() == 200));
    }
    for i in 0..20 {
        asked += 1;
        let Ok(channel) = grpc_from(s.grpc, victim).await else { continue };
        let mut c = pb::localizer_client::LocalizerClient::new(channel);
        let r = c.localize(pb::LocalizeRequest { request_id: format!("v{i}"), ..Default::default() }).await;
        answered += usize::from(r.is_err_and(|e| e.code() == tonic::Code::InvalidArgument));
    }
    let mut connects = 0;
    for f in flood {
        connects += f.await.unwrap();
    }
    println!("victim: {answered} of {asked} answered; flood: {connects} connections");
    assert!(answered * 100 >= asked * 99, "the victim got {answered} of {asked} answered under the flood");
    let metrics = reqwest::get(s.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("objloc_connections_evicted_total"), "evictions are counted");
    s.stop().await;
}

/// A handshaken HTTP/2 connection that opens no stream is closed after
/// `http2_first_stream_timeout_ms`, long before the idle bound.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_handshake_without_a_stream_holds_a_place_for_seconds_not_the_idle_bound() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.http2_first_stream_timeout_ms = 1_000;
        st.http2_idle_timeout_ms = 300_000;
    })
    .await;
    let mut peer = tokio::net::TcpStream::connect(s.grpc).await.unwrap();
    peer.write_all(H2_HELLO).await.unwrap();
    let start = Instant::now();
    let closed = ping_until_closed(&mut peer, true, Duration::from_millis(200), start + Duration::from_secs(5)).await;
    assert!(closed, "a stream-less connection that pings is still open after 5 s");
    assert!(start.elapsed() >= Duration::from_millis(900), "closed before the bound: {:?}", start.elapsed());
    // A client that calls keeps its connection between calls.
    let mut c = s.localizer().await;
    for i in 0..3 {
        let r = c.localize(pb::LocalizeRequest { request_id: format!("i{i}"), ..Default::default() }).await;
        assert_eq!(r.unwrap_err().code(), tonic::Code::InvalidArgument, "call {i} answered");
        tokio::time::sleep(Duration::from_millis(600)).await;
    }
    s.stop().await;
}

/// Issue 34: a wrong-token flood from one address (thousands a second)
/// spent the failure budget all peers shared, and every operator on a
/// fresh address got 429. The budgets are per address, then per network;
/// a right token is checked before the shared one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_address_guessing_tokens_locks_no_operator_out() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await; // the default budgets
    let guesser = reqwest::Client::builder().local_address(IpAddr::from([127, 0, 0, 2])).build().unwrap();
    let url = s.url("/v1/tiles/17-1-1");
    let start = Instant::now();
    let guesses: Vec<_> = (0..8)
        .map(|t| {
            let (http, url) = (guesser.clone(), url.clone());
            tokio::spawn(async move {
                let mut codes = [0usize; 2];
                for i in 0..300 {
                    let r = http.delete(&url).bearer_auth(format!("guess-{t}-{i:08}")).send().await.unwrap();
                    match r.status().as_u16() {
                        401 => codes[0] += 1,
                        429 => codes[1] += 1,
                        other => panic!("a guess got {other}"),
                    }
                }
                codes
            })
        })
        .collect();
    let mut codes = [0usize; 2];
    for g in guesses {
        let c = g.await.unwrap();
        codes[0] += c[0];
        codes[1] += c[1];
    }
    // The address's burst of 10, and its 1/s while the flood ran.
    let bound = 10 + start.elapsed().as_secs_f64().ceil() as usize + 1;
    assert!(codes[0] <= bound, "{} of 2 400 guesses from one address were checked (bound {bound})", codes[0]);
    // Operators on a fresh address, a neighbour in its /24 and another
    // network: checked, and right (a 404: there is no such tile).
    for from in [[127, 0, 0, 3], [127, 0, 7, 7]] {
        let operator = reqwest::Client::builder().local_address(IpAddr::from(from)).build().unwrap();
        let r = operator.delete(&url).bearer_auth(TOKEN).send().await.unwrap();
        assert_eq!(r.status(), 404, "the operator at {from:?}: {}", r.text().await.unwrap());
    }
    let mut admin = s.admin().await;
    let r = admin.delete_tile(with_token(pb::DeleteTileRequest { key: "17-1-1".into() }, TOKEN)).await;
    assert_eq!(r.unwrap_err().code(), tonic::Code::NotFound, "over gRPC too");
    s.stop().await;
}

/// `n` demo localisations over one gRPC connection from `from`: (answered, latencies in ms).
async fn vehicle(s: &Server, demo: &Demo, from: IpAddr, n: usize) -> (usize, Vec<f64>) {
    let mut c = pb::localizer_client::LocalizerClient::new(grpc_from(s.grpc, from).await.unwrap());
    let (mut answered, mut ms) = (0, Vec::new());
    for i in 0..n {
        let q = &demo.queries[i % demo.queries.len()];
        let req = demo_request(q, &q.objects, format!("v{i}"));
        let t = Instant::now();
        answered += usize::from(c.localize(req).await.is_ok());
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    (answered, ms)
}

/// Issue 34: map-wide reads (`Stats`, `/readyz`, `/metrics`, tile lists,
/// the trajectory) scanned the store on every call, with no budget: two
/// connections of Stats took a vehicle's p99 from 10 to 77 ms. Now they are
/// answered from what was computed once per map state; the flood costs
/// the vehicle no answer, and the store is scanned a handful of times, not
/// once per read.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_map_wide_reads_scans_the_map_once_per_state_and_costs_a_vehicle_no_answer() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |_| {}).await;
    let demo = Demo::load();
    upload_demo(&s, &demo).await;
    let me = IpAddr::from([127, 0, 3, 1]);
    let (alone, quiet) = vehicle(&s, &demo, me, 200).await;
    let misses_before = counter(&s, "objloc_read_cache_misses_total").await;
    let hits_before = counter(&s, "objloc_read_cache_hits_total").await;
    let stop = Instant::now() + Duration::from_secs(4);
    let flood: Vec<_> = (0..8u8)
        .map(|i| {
            let (grpc, http_url) = (s.grpc, s.url(""));
            tokio::spawn(async move {
                let from = IpAddr::from([127, 0, 4, 1 + i]);
                let mut admin = pb::map_admin_client::MapAdminClient::new(grpc_from(grpc, from).await.unwrap());
                let http = reqwest::Client::builder().local_address(from).build().unwrap();
                let mut reads = 0;
                while Instant::now() < stop {
                    admin.stats(pb::StatsRequest {}).await.unwrap();
                    admin.list_tiles(pb::ListTilesRequest {}).await.unwrap();
                    for path in ["readyz", "metrics", "v1/tiles"] {
                        assert_eq!(http.get(format!("{http_url}/{path}")).send().await.unwrap().status(), 200);
                    }
                    reads += 5;
                }
                reads
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (answered, loaded) = vehicle(&s, &demo, me, 200).await;
    let mut reads = 0;
    for f in flood {
        reads += f.await.unwrap();
    }
    let misses = counter(&s, "objloc_read_cache_misses_total").await - misses_before;
    let hits = counter(&s, "objloc_read_cache_hits_total").await - hits_before;
    let p = |v: &[f64], q: f64| v[((v.len() as f64 * q) as usize).min(v.len() - 1)];
    println!(
        "vehicle alone: p50 {:.1} / p99 {:.1} ms; under {reads} map-wide reads from 8 clients: p50 {:.1} / p99 {:.1} ms, \
         {answered}/200 answered; the store scanned {misses} times",
        p(&quiet, 0.5),
        p(&quiet, 0.99),
        p(&loaded, 0.5),
        p(&loaded, 0.99)
    );
    assert_eq!((alone, answered), (200, 200), "the vehicle is answered alone and under the flood");
    assert!(reads > 200, "{reads} reads");
    assert!(misses <= 10.0, "{misses} scans of the store for {reads} reads of one map state");
    assert!(hits >= reads as f64 / 2.0, "{hits} reads answered from memory of {reads}");
    // A write moves the state on: the next read sees it.
    let before: u64 = s.admin().await.stats(pb::StatsRequest {}).await.unwrap().into_inner().tiles;
    let mut admin = s.admin().await;
    let key = admin.list_tiles(pb::ListTilesRequest {}).await.unwrap().into_inner().tiles[0].key.clone();
    admin.delete_tile(with_token(pb::DeleteTileRequest { key }, TOKEN)).await.unwrap();
    let after = admin.stats(pb::StatsRequest {}).await.unwrap().into_inner().tiles;
    assert_eq!(after + 1, before, "the delete is in the next Stats");
    s.stop().await;
}
